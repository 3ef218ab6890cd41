import jax
import jax.numpy as jnp
import numpy as np

from mbpo_jax import brax_compat


def test_device_put_replicated_adds_a_device_axis():
    x = {"a": jnp.arange(3.0), "b": (jnp.ones((2, 2)),)}
    out = brax_compat.device_put_replicated(x, jax.devices()[:1])
    assert out["a"].shape == (1, 3) and out["b"][0].shape == (1, 2, 2)
    np.testing.assert_array_equal(out["a"][0], x["a"])


def test_patch_jax_installs_only_when_missing(monkeypatch):
    monkeypatch.delattr(jax, "device_put_replicated", raising=False)
    brax_compat.patch_jax()
    assert jax.device_put_replicated is brax_compat.device_put_replicated
    sentinel = object()
    monkeypatch.setattr(jax, "device_put_replicated", sentinel)
    brax_compat.patch_jax()
    assert jax.device_put_replicated is sentinel
