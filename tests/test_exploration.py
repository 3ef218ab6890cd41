"""mbpo_jax.exploration: MAX's utility against numerical integration, its exploration MDP and
the explorer it learns."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax import replay
from mbpo_jax.exploration import MAXConfig, imagine, jensen_renyi_divergence, learn_explorer
from mbpo_jax.sac import SACConfig


def _renyi2_by_quadrature(means, variances, grid):
    """-log int p^2 of the equal mixture (and of each member) on a dense 1-D or 2-D grid."""
    axes = np.meshgrid(*grid, indexing="ij")
    cell = np.prod([g[1] - g[0] for g in grid])
    pdfs = []
    for mu, var in zip(means, variances, strict=True):
        log_p = sum(
            -0.5 * (x - m) ** 2 / v - 0.5 * np.log(2 * np.pi * v)
            for x, m, v in zip(axes, mu, var, strict=True)
        )
        pdfs.append(np.exp(log_p))
    mixture = np.mean(pdfs, axis=0)
    h_mix = -np.log(np.sum(mixture**2) * cell)
    h_members = [-np.log(np.sum(p**2) * cell) for p in pdfs]
    return h_mix - np.mean(h_members)


@pytest.mark.parametrize("dims", [1, 2])
def test_jensen_renyi_divergence_matches_numerical_integration(dims):
    rng = np.random.default_rng(dims)
    members = 4
    means = rng.normal(0.0, 1.0, (members, dims))
    variances = rng.uniform(0.2, 1.5, (members, dims))
    grid = [np.linspace(-9.0, 9.0, 1201 if dims == 1 else 601)] * dims
    want = _renyi2_by_quadrature(means, variances, grid)
    got = jensen_renyi_divergence(
        jnp.asarray(means[:, None], jnp.float32),
        jnp.asarray(np.log(variances)[:, None], jnp.float32),
    )
    assert got.shape == (1,)
    np.testing.assert_allclose(float(got[0]), want, rtol=2e-4, atol=2e-5)
    assert want > 0.05  # separated members: the divergence is not a rounding error


def test_jensen_renyi_divergence_is_zero_for_agreeing_members_and_grows_with_spread():
    mean = jnp.broadcast_to(jnp.array([0.3, -1.0, 2.0]), (5, 3))
    logvar = jnp.broadcast_to(jnp.log(jnp.array([0.5, 1.0, 2.0])), (5, 3))
    assert abs(float(jensen_renyi_divergence(mean, logvar))) < 1e-5
    spread = jnp.arange(5.0)[:, None] * jnp.array([1.0, 0.0, 0.0])
    values = [float(jensen_renyi_divergence(mean + s * spread, logvar)) for s in (0.1, 0.5, 2.0)]
    assert 0 < values[0] < values[1] < values[2]
    # two members: exactly -log((1 + exp(-d^2 / 4v)) / 2) in 1-D with variance v each
    d, v = 1.3, 0.7
    two = jensen_renyi_divergence(jnp.array([[0.0], [d]]), jnp.log(jnp.array([[v], [v]])))
    np.testing.assert_allclose(float(two), -math.log((1 + math.exp(-(d**2) / (4 * v))) / 2), 1e-5)


def test_jensen_renyi_divergence_ignores_the_units_of_each_dimension():
    """An affine change of units per dimension shifts every Renyi entropy alike."""
    key = jax.random.PRNGKey(0)
    mean = jax.random.normal(key, (7, 10, 4))
    logvar = jax.random.uniform(jax.random.PRNGKey(1), (7, 10, 4), minval=-2.0, maxval=1.0)
    scale, shift = jnp.array([10.0, 0.1, 3.0, 1.0]), jnp.array([5.0, -2.0, 0.0, 1.0])
    base = jensen_renyi_divergence(mean, logvar)
    scaled = jensen_renyi_divergence(mean * scale + shift, logvar + 2 * jnp.log(scale))
    assert base.shape == (10,)
    np.testing.assert_allclose(scaled, base, rtol=1e-4, atol=1e-5)


OBS, ACT = 2, 1


@pytest.fixture
def setup(tiny_branching):
    def make(members=4, hidden=(16,)):
        return tiny_branching(
            OBS, ACT, members, hidden, SACConfig(hidden_sizes=(16,), batch_size=32), 500
        )

    return make


def _never(obs, action, next_obs):
    return jnp.zeros(obs.shape[:-1], bool)


def test_imagined_transitions_are_rewarded_by_the_members_divergence(setup):
    model, ms, sac, env_buf, buf = setup()
    params = sac.init(jax.random.PRNGKey(3)).policy_params
    # episodes end once the first coordinate is positive: those rollouts stop there
    ends = lambda obs, action, next_obs: next_obs[..., 0] > 0.0
    run = jax.jit(
        lambda key: imagine(
            model, ms, sac, params, env_buf, buf, ends, key, batch_size=16, horizon=4
        )
    )
    out, mean_utility, terminated = run(jax.random.PRNGKey(4))
    n = int(out.size)
    assert 16 <= n < 64 and 0 < float(terminated) <= 1  # some, not all, rollouts ended early
    rows = jax.tree.map(lambda x: np.asarray(x[:n]), out.data)
    mean, logvar = model.predict(ms, jnp.asarray(rows.obs), jnp.asarray(rows.action))
    want = jensen_renyi_divergence(mean[..., :OBS], logvar[..., :OBS])
    np.testing.assert_allclose(rows.reward, want, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(mean_utility), rows.reward.mean(), rtol=1e-5)
    np.testing.assert_array_equal(rows.terminal, (rows.next_obs[:, 0] > 0).astype(np.float32))
    # the first 16 rows are the start states, drawn from D_env
    env_rows = {tuple(np.round(r, 5)) for r in np.asarray(env_buf.data.obs)}
    assert all(tuple(np.round(r, 5)) in env_rows for r in rows.obs[:16])
    # the same key, the same transitions
    again, _, _ = run(jax.random.PRNGKey(4))
    np.testing.assert_array_equal(np.asarray(again.data.reward), np.asarray(out.data.reward))


def test_learn_explorer_leaves_no_imagined_data_and_repeats_for_a_key(setup):
    model, ms, sac, env_buf, buf = setup()
    config = MAXConfig(rollout_batch_size=16, horizon=2, rounds=2, updates_per_round=3)
    run = jax.jit(lambda b, key: learn_explorer(model, ms, sac, env_buf, b, _never, key, config))
    filled = replay.insert(buf, jax.tree.map(lambda x: x[:10], env_buf.data))
    agent, out, metrics = run(filled, jax.random.PRNGKey(5))
    assert (int(out.size), int(out.pos)) == (0, 0)
    assert float(metrics.utility) > 0 and float(metrics.terminated) == 0.0
    assert np.isfinite(float(metrics.critic_loss))
    fresh = sac.init(jax.random.split(jax.random.PRNGKey(5))[0])
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), agent.policy_params,
                         fresh.policy_params)  # fmt: skip
    assert max(jax.tree.leaves(moved)) > 0  # the updates ran on a fresh agent
    again, _, _ = run(filled, jax.random.PRNGKey(5))
    for a, b in zip(jax.tree.leaves(agent), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_explorer_seeks_the_actions_where_the_members_disagree(setup):
    """A small problem with a known answer: for this untrained ensemble the members disagree
    most at the action -1 (utility 0.0216 against 0.0090 at 0 and 0.0123 at +1, averaged over
    D_env's states), so the explorer should learn to push its actions there."""
    model, ms, sac, env_buf, buf = setup(members=5, hidden=(32,))
    obs = env_buf.data.obs
    utility = lambda a: jensen_renyi_divergence(*[x[..., :OBS] for x in model.predict(ms, obs, a)])
    at = {a: float(utility(jnp.full((64, ACT), a)).mean()) for a in (-1.0, 0.0, 1.0)}
    assert at[-1.0] > 1.7 * at[1.0] and at[1.0] > at[0.0]
    config = MAXConfig(rollout_batch_size=64, horizon=1, rounds=20, updates_per_round=100)
    agent, _, _ = jax.jit(
        lambda key: learn_explorer(model, ms, sac, env_buf, buf, _never, key, config)
    )(jax.random.PRNGKey(6))
    actions = sac.act(agent.policy_params, obs, jax.random.PRNGKey(7), True)
    uniform = jax.random.uniform(jax.random.PRNGKey(8), (64, ACT), minval=-1, maxval=1)
    assert float(jnp.mean(actions)) < -0.4
    assert float(utility(actions).mean()) > 1.3 * float(utility(uniform).mean())
