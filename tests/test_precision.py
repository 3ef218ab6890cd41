import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from mbpo_jax.dynamics import EnsembleConfig
from mbpo_jax.networks import MLP, EnsembleMLP, TwinQ
from mbpo_jax.precision import MATMUL_DTYPES, bf16_dot_general, bf16_matmul
from mbpo_jax.sac import SAC, SACConfig
from mbpo_jax.types import Transition


def _bf16(a) -> np.ndarray:
    """Rounded to bfloat16, then as float64 for an exact reference."""
    return np.asarray(jnp.asarray(a).astype(jnp.bfloat16).astype(jnp.float32), np.float64)


def _normal(key, *shapes):
    return [
        jax.random.normal(k, s)
        for k, s in zip(jax.random.split(key, len(shapes)), shapes, strict=True)
    ]


def test_products_and_their_gradients_are_bf16_operands_summed_in_float32():
    x, w, g = _normal(jax.random.PRNGKey(0), (2, 5, 64), (64, 3), (2, 5, 3))
    y, vjp = jax.jit(lambda x, w: jax.vjp(bf16_matmul, x, w))(x, w)
    dx, dw = jax.jit(vjp)(g)
    for got, shape in ((y, (2, 5, 3)), (dx, x.shape), (dw, w.shape)):
        assert got.dtype == jnp.float32 and got.shape == shape
    np.testing.assert_allclose(y, _bf16(x) @ _bf16(w), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(dx, _bf16(g) @ _bf16(w).T, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(dw, np.einsum("bni,bno->io", _bf16(x), _bf16(g)), 1e-6, 1e-6)
    # the sums are float32: most weight gradients are not bfloat16 numbers (a product's
    # cotangent rounded on its way back through a cast would make them all so)
    assert np.mean(_bf16(dw) != np.asarray(dw, np.float64)) > 0.9
    # and the rounding is real: the float32 product differs by about bfloat16's precision
    err = np.abs(np.asarray(y) - np.asarray(x @ w)).max() / np.abs(np.asarray(x @ w)).max()
    assert 1e-4 < err < 2e-2, err


def test_members_with_one_shared_input_sum_their_input_gradients():
    """vmap over member kernels with the input shared: dx is the sum of each member's."""
    x, w, g = _normal(jax.random.PRNGKey(1), (6, 16), (4, 16, 8), (4, 6, 8))

    def loss(x, w):
        return jnp.sum(jax.vmap(bf16_matmul, in_axes=(None, 0))(x, w) * g)

    dx, dw = jax.jit(jax.grad(loss, argnums=(0, 1)))(x, w)
    want_dx = sum(_bf16(g[m]) @ _bf16(w[m]).T for m in range(4))
    np.testing.assert_allclose(dx, want_dx, rtol=1e-5, atol=1e-5)
    for m in range(4):
        np.testing.assert_allclose(dw[m], _bf16(x).T @ _bf16(g[m]), rtol=1e-5, atol=1e-5)


def test_bad_operands_and_contractions_are_refused_by_name():
    x, w = _normal(jax.random.PRNGKey(2), (3, 4), (4, 2))
    with pytest.raises(TypeError, match="float32"):
        bf16_matmul(x.astype(jnp.float16), w)
    with pytest.raises(TypeError, match=r"float32\[3, 4\] and float32\[3, 2\]"):
        bf16_matmul(x, w[:3])
    with pytest.raises(NotImplementedError, match="dimension numbers"):
        bf16_dot_general(x, w.T, (((1,), (1,)), ((), ())))
    with pytest.raises(ValueError, match="matmul_dtype must be one of"):
        SACConfig(matmul_dtype="float16").validate()
    with pytest.raises(ValueError, match="matmul_dtype must be one of"):
        EnsembleConfig(matmul_dtype="bf16").validate()
    with pytest.raises(ValueError, match="matmul_dtype must be one of"):
        MLP((4,), 2, matmul_dtype="half").init(jax.random.PRNGKey(0), x)


@pytest.mark.parametrize(
    "module, x_shape",
    [
        (MLP((32, 32), 3), (5, 7)),
        (EnsembleMLP((32,), 3, num_members=4), (4, 5, 7)),
        (EnsembleMLP((32,), 3, num_members=4, shared_input=True), (5, 7)),
    ],
    ids=["mlp", "ensemble", "ensemble-shared"],
)
def test_bf16_networks_keep_the_float32_parameters_and_outputs_to_bf16_precision(module, x_shape):
    (x,) = _normal(jax.random.PRNGKey(3), x_shape)
    params = module.init(jax.random.PRNGKey(4), x)
    mixed = module.clone(matmul_dtype="bfloat16")
    mixed_params = mixed.init(jax.random.PRNGKey(4), x)
    jax.tree.map(np.testing.assert_array_equal, mixed_params, params)  # same tree, same init
    want = np.asarray(jax.jit(module.apply)(params, x))
    got = np.asarray(jax.jit(mixed.apply)(params, x))
    assert got.dtype == np.float32 and got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0.05, atol=0.02 * np.abs(want).max())
    assert not np.array_equal(got, want)  # the products really were rounded


def test_bf16_sac_gradient_points_where_the_float32_one_does():
    """The summed SAC loss's gradient, both ways: cosine > 0.999 per parameter group."""
    obs, act, b = 11, 3, 256
    k = jax.random.split(jax.random.PRNGKey(5), 5)
    batch = Transition(
        obs=jax.random.normal(k[0], (b, obs)),
        action=jax.random.uniform(k[1], (b, act), minval=-1, maxval=1),
        reward=jax.random.normal(k[2], (b,)),
        next_obs=jax.random.normal(k[3], (b, obs)),
        terminal=jnp.zeros((b,)),
    )
    cfg = SACConfig(hidden_sizes=(64, 64))
    grads = []
    for dtype in MATMUL_DTYPES:
        sac = SAC(dataclasses.replace(cfg, matmul_dtype=dtype), obs, act)
        state = sac.init(jax.random.PRNGKey(6))  # the same parameters for both

        def total(trainable, sac=sac, state=state):
            return sac.losses(trainable, state.target_q_params, batch, k[4])[0]

        trainable = {
            "policy": state.policy_params,
            "q": state.q_params,
            "log_alpha": state.log_alpha,
        }
        grads.append(jax.jit(jax.grad(total))(trainable))
    for part in ("policy", "q"):
        a, b_ = (np.concatenate([np.ravel(v) for v in jax.tree.leaves(g[part])]) for g in grads)
        cos = a @ b_ / np.linalg.norm(a) / np.linalg.norm(b_)
        assert cos > 0.999, (part, cos)
        assert not np.array_equal(a, b_)


def test_twin_q_and_dense_layers_pass_the_dtype_down():
    module = TwinQ((8,), matmul_dtype="bfloat16")
    obs, act = jnp.ones((2, 3)), jnp.ones((2, 1))
    jaxpr = jax.make_jaxpr(lambda p: module.apply(p, obs, act))(
        module.init(jax.random.PRNGKey(0), obs, act)
    )
    text = str(jaxpr)
    assert text.count("custom_vjp_call") == 2  # both layers, through bf16_matmul
    dense = nn.Dense(4, dot_general=bf16_dot_general)
    p = dense.init(jax.random.PRNGKey(0), obs)
    assert "custom_vjp_call" in str(jax.make_jaxpr(dense.apply)(p, obs))
