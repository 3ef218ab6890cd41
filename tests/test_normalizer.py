import jax
import jax.numpy as jnp
import numpy as np

from mbpo_jax import normalizer


def _data(rows=50, dim=3, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(rows, dim)) * [1.0, 5.0, 0.1] + [0.0, -3.0, 7.0]).astype(np.float32)


def test_init_is_identity():
    s = normalizer.init(4)
    x = jnp.arange(8.0).reshape(2, 4)
    np.testing.assert_allclose(normalizer.normalize(s, x), x)
    np.testing.assert_allclose(normalizer.denormalize(s, x), x)
    assert float(s.count) == 0.0


def test_fit_uses_only_first_size_rows():
    x = _data()
    x_padded = np.concatenate([x[:30], np.full((20, 3), 1e6, np.float32)])
    s = normalizer.fit(jnp.asarray(x_padded), size=jnp.int32(30))
    np.testing.assert_allclose(s.mean, x[:30].mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(s.std, x[:30].std(0), rtol=1e-5)
    assert float(s.count) == 30.0


def test_fit_mask_and_traced_size_under_jit():
    x = jnp.asarray(_data())
    mask = jnp.arange(50) % 2 == 0
    s = normalizer.fit(x, mask=mask)
    np.testing.assert_allclose(s.mean, np.asarray(x)[::2].mean(0), rtol=1e-5, atol=1e-5)
    fit = jax.jit(normalizer.fit)
    a, b = fit(x, jnp.int32(10)), fit(x, jnp.int32(40))
    np.testing.assert_allclose(b.var, np.asarray(x)[:40].var(0), rtol=1e-4)
    assert not np.allclose(a.mean, b.mean)


def test_update_equals_fit_of_concatenation():
    x = _data(rows=60)
    s = normalizer.fit(jnp.asarray(x[:25]))
    s = normalizer.update(s, jnp.asarray(np.concatenate([x[25:], np.zeros((5, 3))])), size=35)
    ref = normalizer.fit(jnp.asarray(x))
    np.testing.assert_allclose(s.mean, ref.mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(s.var, ref.var, rtol=1e-4)
    assert float(s.count) == 60.0
    # Merging into empty statistics is a plain fit.
    s0 = normalizer.update(normalizer.init(3), jnp.asarray(x))
    np.testing.assert_allclose(s0.mean, ref.mean, rtol=1e-5, atol=1e-5)


def test_roundtrip_constant_feature_and_empty():
    x = _data()
    x[:, 1] = 4.0
    s = normalizer.fit(jnp.asarray(x))
    assert float(s.std[1]) == 1.0  # constant feature: centred, not scaled
    z = normalizer.normalize(s, jnp.asarray(x))
    assert np.all(np.isfinite(z))
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(normalizer.denormalize(s, z), x, rtol=1e-5, atol=1e-4)
    e = normalizer.fit(jnp.asarray(x), size=0)
    np.testing.assert_allclose(e.mean, 0.0)
    np.testing.assert_allclose(e.var, 1.0)
