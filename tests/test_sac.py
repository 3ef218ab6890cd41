import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax.sac import SAC, SACConfig
from mbpo_jax.types import Transition

OBS, ACT, B = 2, 1, 5
CFG = SACConfig(hidden_sizes=(4,), batch_size=B, discount=0.9, reward_scale=2.0, init_alpha=0.5)


def _batch(key, b=B, obs=OBS, act=ACT):
    k = jax.random.split(key, 4)
    return Transition(
        obs=jax.random.normal(k[0], (b, obs)),
        action=jnp.tanh(jax.random.normal(k[1], (b, act))),
        reward=jax.random.normal(k[2], (b,)),
        next_obs=jax.random.normal(k[3], (b, obs)),
        terminal=(jnp.arange(b) % 2).astype(jnp.float32),
    )


def _sac(cfg=CFG, obs=OBS, act=ACT):
    return SAC(cfg, obs, act)


# compiled once, shared by the tests (CPU CI time is mostly compilation)
SAC0 = _sac()
INIT = jax.jit(SAC0.init)
UPDATE = jax.jit(SAC0.update)
LOSSES = jax.jit(SAC0.losses)
SAC0_FUSED = _sac(dataclasses.replace(CFG, passes="fused"))


def _trainable(state):
    return {"policy": state.policy_params, "q": state.q_params, "log_alpha": state.log_alpha}


# --- numpy reference (float64, no abstraction) ---------------------------------------------
def _np_policy(p, obs, cfg):
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), p["mlp"])
    h = np.maximum(obs @ p["hidden_0"]["kernel"] + p["hidden_0"]["bias"], 0)
    out = h @ p["out"]["kernel"] + p["out"]["bias"]
    mean, z = np.split(out, 2, axis=-1)
    log_std = cfg.log_std_min + 0.5 * (cfg.log_std_max - cfg.log_std_min) * (np.tanh(z) + 1)
    return mean, log_std


def _np_q(p, obs, act):
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), p["mlp"])
    x = np.concatenate([obs, act], -1)
    qs = []
    for m in range(2):
        h = np.maximum(x @ p["hidden_0"]["kernel"][m] + p["hidden_0"]["bias"][m], 0)
        qs.append((h @ p["out"]["kernel"][m] + p["out"]["bias"][m])[:, 0])
    return np.stack(qs)


def _np_sample(mean, log_std, noise):
    u = mean + np.exp(log_std) * noise
    logp = -0.5 * noise**2 - log_std - 0.5 * np.log(2 * np.pi) - np.log(1 - np.tanh(u) ** 2)
    return np.tanh(u), logp.sum(-1)


PASSES = pytest.mark.parametrize("passes", ["grouped", "fused"])


def _losses_fn(passes):
    return LOSSES if passes == "grouped" else jax.jit(SAC0_FUSED.losses)


@PASSES
def test_losses_match_hand_computation(passes):
    state = INIT(jax.random.PRNGKey(0))
    # make targets differ from the critics so the test sees which is used where
    target = jax.tree.map(lambda x: x + 0.1, state.q_params)
    batch = _batch(jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    _, m = _losses_fn(passes)(_trainable(state), target, batch, key)

    b = jax.tree.map(lambda x: np.asarray(x, np.float64), batch)
    noise = np.asarray(jax.random.normal(key, (2 * B, ACT)), np.float64)
    mean, log_std = _np_policy(state.policy_params, b.obs, CFG)
    a_pi, logp_pi = _np_sample(mean, log_std, noise[:B])
    mean_n, log_std_n = _np_policy(state.policy_params, b.next_obs, CFG)
    a_n, logp_n = _np_sample(mean_n, log_std_n, noise[B:])
    alpha = CFG.init_alpha

    v = _np_q(target, b.next_obs, a_n).min(0) - alpha * logp_n
    y = CFG.reward_scale * b.reward + CFG.discount * (1 - b.terminal) * v
    q = _np_q(state.q_params, b.obs, b.action)
    critic = np.mean(0.5 * (q[0] - y) ** 2 + 0.5 * (q[1] - y) ** 2)
    actor = np.mean(alpha * logp_pi - _np_q(state.q_params, b.obs, a_pi).min(0))
    alpha_loss = -alpha * np.mean(logp_pi - ACT)  # default target entropy = -|A|

    np.testing.assert_allclose(m["critic_loss"], critic, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(m["actor_loss"], actor, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(m["alpha_loss"], alpha_loss, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(m["entropy"], -logp_pi.mean(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(m["alpha"], alpha, rtol=1e-6)


@PASSES
def test_fused_gradient_equals_separate_gradients(passes):
    """The joint backward pass must give each group exactly its own loss's gradient.

    With passes="fused" the stop-gradient critic members and the s' rows of the policy pass
    share the backward pass with those that need it; they must still contribute nothing.
    """
    sac = SAC0 if passes == "grouped" else SAC0_FUSED
    state = INIT(jax.random.PRNGKey(0))
    target = jax.tree.map(lambda x: x + 0.1, state.q_params)
    batch = _batch(jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    grads, _ = jax.jit(jax.grad(sac.losses, has_aux=True))(_trainable(state), target, batch, key)

    noise = jax.random.normal(key, (2 * B, ACT))
    te = -float(ACT)

    def sample(pp, obs, eps):
        mean, log_std = sac.policy.apply({"params": pp}, obs)
        u = mean + jnp.exp(log_std) * eps
        logp = -0.5 * eps**2 - log_std - 0.5 * jnp.log(2 * jnp.pi) - jnp.log(1 - jnp.tanh(u) ** 2)
        return jnp.tanh(u), logp.sum(-1)

    def q_fn(qp, obs, act):
        return sac.critic().apply({"params": qp}, obs, act)

    def critic_loss(qp):
        a_n, logp_n = sample(state.policy_params, batch.next_obs, noise[B:])
        alpha = jnp.exp(state.log_alpha)
        v = jnp.min(q_fn(target, batch.next_obs, a_n), 0) - alpha * logp_n
        y = CFG.reward_scale * batch.reward + CFG.discount * (1 - batch.terminal) * v
        return jnp.mean(jnp.sum(0.5 * (q_fn(qp, batch.obs, batch.action) - y) ** 2, 0))

    def actor_loss(pp):
        a, logp = sample(pp, batch.obs, noise[:B])
        alpha = jnp.exp(state.log_alpha)
        return jnp.mean(alpha * logp - jnp.min(q_fn(state.q_params, batch.obs, a), 0))

    def alpha_loss(log_alpha):
        _, logp = sample(state.policy_params, batch.obs, noise[:B])
        return -jnp.exp(log_alpha) * jnp.mean(logp + te)

    chex.assert_trees_all_close(
        grads["q"], jax.jit(jax.grad(critic_loss))(state.q_params), atol=1e-5
    )
    chex.assert_trees_all_close(
        grads["policy"], jax.jit(jax.grad(actor_loss))(state.policy_params), atol=1e-5
    )
    chex.assert_trees_all_close(
        grads["log_alpha"], jax.jit(jax.grad(alpha_loss))(state.log_alpha), atol=1e-5
    )


def test_targets_move_by_tau():
    tau = CFG.tau
    state = INIT(jax.random.PRNGKey(0))
    state = state.replace(target_q_params=jax.tree.map(lambda x: x + 1.0, state.q_params))
    new, _ = UPDATE(state, _batch(jax.random.PRNGKey(1)), jax.random.PRNGKey(2))
    expected = jax.tree.map(
        lambda t, q: (1 - tau) * t + tau * q, state.target_q_params, new.q_params
    )
    chex.assert_trees_all_close(new.target_q_params, expected, atol=1e-6)
    # the move is tau times the gap (~1 here), not zero and not the whole gap
    moved = new.target_q_params["mlp"]["out"]["bias"] - state.target_q_params["mlp"]["out"]["bias"]
    np.testing.assert_allclose(np.abs(np.asarray(moved)), tau, rtol=0.05)
    assert int(new.step) == 1


@pytest.mark.parametrize("direction", [+1, -1])
def test_temperature_moves_toward_target_entropy(direction):
    batch = _batch(jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    state = INIT(jax.random.PRNGKey(0))
    _, m = LOSSES(_trainable(state), state.target_q_params, batch, key)
    # target entropy above the current entropy -> alpha must grow, below -> shrink
    te = float(m["entropy"]) + direction * 1.0
    sac = _sac(dataclasses.replace(CFG, target_entropy=te))
    update = jax.jit(sac.update)
    alphas = [float(jnp.exp(state.log_alpha))]
    for i in range(5):
        state, _ = update(state, batch, jax.random.fold_in(key, i))
        alphas.append(float(jnp.exp(state.log_alpha)))
    assert np.all(direction * np.diff(alphas) > 0), alphas


def test_same_key_same_result_and_keys_matter():
    batch = _batch(jax.random.PRNGKey(1))
    update = UPDATE
    init = INIT
    s1, m1 = update(init(jax.random.PRNGKey(0)), batch, jax.random.PRNGKey(3))
    s2, m2 = update(init(jax.random.PRNGKey(0)), batch, jax.random.PRNGKey(3))
    chex.assert_trees_all_equal(s1, s2)
    chex.assert_trees_all_equal(m1, m2)
    _, m3 = update(init(jax.random.PRNGKey(0)), batch, jax.random.PRNGKey(4))
    assert float(m1["actor_loss"]) != float(m3["actor_loss"])
    p0 = init(jax.random.PRNGKey(0)).q_params["mlp"]["out"]["kernel"]
    p1 = init(jax.random.PRNGKey(1)).q_params["mlp"]["out"]["kernel"]
    assert not np.allclose(p0, p1)


def test_update_many_equals_sequential_updates():
    sac = SAC0
    g = 3
    batches = jax.vmap(_batch)(jax.random.split(jax.random.PRNGKey(1), g))
    key = jax.random.PRNGKey(5)
    state = INIT(jax.random.PRNGKey(0))
    many, m = jax.jit(sac.update_many)(state, batches, key)
    seq, ms = state, []
    update = UPDATE
    for i, k in enumerate(jax.random.split(key, g)):
        seq, mi = update(seq, jax.tree.map(lambda x, i=i: x[i], batches), k)
        ms.append(mi)
    chex.assert_trees_all_close(many, seq, atol=1e-5)
    np.testing.assert_allclose(m["critic_loss"], np.mean([x["critic_loss"] for x in ms]), rtol=1e-5)
    assert int(many.step) == g


def test_fused_passes_and_broadcast_critic_input_train_like_grouped_passes():
    """Three updates of a two-layer SAC: the same parameters whichever way the passes run and
    the critics' shared input enters their first layer."""
    cfg = dataclasses.replace(CFG, hidden_sizes=(8, 8))
    batches = jax.vmap(lambda k: _batch(k, b=16, obs=3, act=2))(
        jax.random.split(jax.random.PRNGKey(1), 3)
    )
    states = []
    for passes, critic_input in (
        ("grouped", "shared"),
        ("fused", "shared"),
        ("grouped", "broadcast"),
    ):
        sac = SAC(dataclasses.replace(cfg, passes=passes, critic_input=critic_input), 3, 2)
        state = sac.init(jax.random.PRNGKey(0))
        states.append(jax.jit(sac.update_many)(state, batches, jax.random.PRNGKey(5))[0])
    chex.assert_trees_all_close(states[0], states[1], atol=1e-5)
    chex.assert_trees_all_close(states[0], states[2], atol=1e-5)
    # bfloat16 products take the broadcast too ("Still to run" runs SAC in bfloat16 with it)
    low = []
    for critic_input in ("shared", "broadcast"):
        c = dataclasses.replace(cfg, matmul_dtype="bfloat16", critic_input=critic_input)
        sac = SAC(c, 3, 2)
        state = sac.init(jax.random.PRNGKey(0))
        low.append(jax.jit(sac.update_many)(state, batches, jax.random.PRNGKey(5))[0])
    chex.assert_trees_all_close(low[0], low[1], atol=1e-6)
    # and they are bfloat16's values, not float32's
    gaps = jax.tree.map(lambda a, b: jnp.max(jnp.abs(a - b)), low[1].q_params, states[2].q_params)
    assert max(float(g) for g in jax.tree.leaves(gaps)) > 1e-5


def test_act_shapes_bounds_and_determinism():
    sac = _sac(obs=3, act=2)
    state = jax.jit(sac.init)(jax.random.PRNGKey(0))
    act = jax.jit(sac.act, static_argnames="deterministic")
    obs = 10.0 * jax.random.normal(jax.random.PRNGKey(1), (4, 7, 3))
    a = act(state.policy_params, obs, jax.random.PRNGKey(2))
    assert a.shape == (4, 7, 2)
    assert bool(jnp.all(jnp.abs(a) <= 1.0))
    d1 = act(state.policy_params, obs, jax.random.PRNGKey(2), deterministic=True)
    d2 = act(state.policy_params, obs, jax.random.PRNGKey(3), deterministic=True)
    chex.assert_trees_all_equal(d1, d2)
    a2 = act(state.policy_params, obs, jax.random.PRNGKey(3))
    assert not np.allclose(a, a2)
    assert act(state.policy_params, obs[0, 0], jax.random.PRNGKey(2)).shape == (2,)


def test_vmap_over_seeds():
    sac = SAC0
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    states = jax.jit(jax.vmap(sac.init))(keys)
    batch = _batch(jax.random.PRNGKey(1))
    new, m = jax.jit(jax.vmap(sac.update, in_axes=(0, None, 0)))(states, batch, keys)
    assert m["critic_loss"].shape == (3,)
    single, _ = UPDATE(INIT(keys[1]), batch, keys[1])
    chex.assert_trees_all_close(jax.tree.map(lambda x: x[1], new), single, atol=1e-5)


@pytest.mark.parametrize(
    "field,value",
    [
        ("hidden_sizes", ()),
        ("hidden_sizes", (0,)),
        ("batch_size", 0),
        ("learning_rate", 0.0),
        ("discount", 1.5),
        ("tau", 0.0),
        ("init_alpha", -1.0),
        ("log_std_min", 3.0),
        ("reward_scale", 0.0),
        ("passes", "joint"),
        ("critic_input", "stacked"),
    ],
)
def test_config_validate_names_field(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(SACConfig(), **{field: value}).validate()
    with pytest.raises(ValueError, match=field):
        SAC(dataclasses.replace(SACConfig(), **{field: value}), 3, 2)


def test_defaults():
    c = SACConfig()
    assert c.hidden_sizes == (256, 256) and c.batch_size == 256
    assert c.passes == "grouped" and c.critic_input == "broadcast"
    assert c.learning_rate == 3e-4 and c.discount == 0.99 and c.tau == 0.005
    assert SAC(c, 11, 3).target_entropy == -3.0
    hash(SAC(c, 11, 3))  # static under jit
