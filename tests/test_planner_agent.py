"""The MBRL loop of the planners (Algorithm 1 of the OHOB paper) on the toy point-mass."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax.dynamics import EnsembleConfig
from mbpo_jax.planners.agent import AgentConfig, MBRLAgent

CEM = (("horizon", 5), ("population", 64), ("num_elites", 8), ("iterations", 3))
TINY_MODEL = EnsembleConfig(
    num_members=3,
    num_elites=2,
    hidden_sizes=(32, 32),
    weight_decays=None,
    learn_reward=False,
    max_epochs=20,
    batch_size=64,
)


def _agent(**kw):
    base = dict(
        env="point_mass",
        env_options=(("dim", 2),),
        planner="pets",
        planner_options=(*CEM, ("num_particles", 1)),
        episode_length=20,
        init_episodes=2,
        epochs=2,
        ensemble=TINY_MODEL,
    )
    return MBRLAgent(AgentConfig(**{**base, **kw}))


def test_true_dynamics_mpc_beats_random_and_is_deterministic():
    agent = _agent(
        true_dynamics=True,
        planner="poplin_a_init",
        planner_options=(
            *CEM,
            ("num_particles", 1),
            ("hidden", (8,)),
            ("policy_steps", 20),
            ("policy_batch", 16),
        ),
    )
    s0 = agent.init([0, 1])
    assert s0.env_steps.tolist() == [40, 40] and s0.buffer.size.tolist() == [40, 40]
    s1, m = agent.train_epoch(s0)
    assert m["eval/return_mean"].shape == (2,)
    # compare the MPC episode with the optimal and the do-nothing policies from its start state
    env = agent.env
    x0 = s1.buffer.data.obs[:, 40]  # [S, 2], first state of the MPC episode

    def ret(policy, x):
        def body(x, _):
            x2 = x + env.step_size * policy(x)
            return x2, -jnp.abs(x2).sum()

        return jax.lax.scan(body, x, None, length=20)[1].sum()

    opt = jax.vmap(lambda x: ret(env.optimal_action, x))(x0)
    zero = jax.vmap(lambda x: ret(jnp.zeros_like, x))(x0)
    mpc = m["eval/return_mean"]
    assert bool(jnp.all(mpc <= opt + 1e-4)) and bool(jnp.all(mpc > 0.5 * (opt + zero))), (
        mpc,
        opt,
        zero,
    )
    assert s1.buffer.size.tolist() == [60, 60] and s1.policy_buffer.size.tolist() == [20, 20]
    assert np.isfinite(np.asarray(m["policy/bc_loss"])).all()
    leaves_before = jax.tree.leaves(s0.planner.policy)
    leaves_after = jax.tree.leaves(s1.planner.policy)
    assert any(not np.allclose(a, b) for a, b in zip(leaves_before, leaves_after, strict=True))
    # same seeds -> identical run; different seeds -> different data
    _s1b, mb = agent.train_epoch(agent.init([0, 1]))
    np.testing.assert_array_equal(m["eval/return_mean"], mb["eval/return_mean"])
    assert float(m["eval/return_mean"][0]) != float(m["eval/return_mean"][1])


@pytest.mark.slow
def test_learned_model_loop_improves_and_reports_mbpo_metrics():
    agent = _agent(propagation="tsinf", planner_options=(*CEM, ("num_particles", 4)), epochs=3)
    state = agent.init(1)
    returns = []
    for _ in range(3):
        state, m = agent.train_epoch(state)
        returns.append(float(m["eval/return_mean"][0]))
    for key in ("eval/return_mean", "train/return", "model/holdout_mse", "buffer/env_size"):
        assert key in m
    assert state.buffer.size.tolist() == [100] and state.env_steps.tolist() == [100]
    # a random policy on this task returns about -10 to -20 over 20 steps; the MPC on a model
    # fitted to 40-80 transitions does far better by the third episode
    assert returns[-1] > -8.0, returns


def test_seeds_fit_with_shared_trip_counts_as_each_seed_alone():
    """Under `train_epoch`'s seed vmap the seeds' fits share their loops' trip counts (the
    largest seed's; a seed with fewer minibatches takes masked steps): each seed's fitted
    model is the one it gets alone."""
    agent = _agent()
    s0 = agent.init([0, 1])
    # seed 1 fits on fewer rows: fewer minibatches an epoch, a smaller holdout
    rows = jnp.asarray([40, 24], s0.buffer.size.dtype)
    s0 = s0.replace(buffer=s0.buffer.replace(size=rows, pos=rows))
    both, m = agent.train_epoch(s0)
    for i in (0, 1):
        alone, mi = agent.train_epoch(jax.tree.map(lambda x, i=i: x[i : i + 1], s0))
        for a, b in zip(
            jax.tree.leaves(both.model.params), jax.tree.leaves(alone.model.params), strict=True
        ):
            np.testing.assert_allclose(a[i], b[0], rtol=1e-4, atol=1e-5)
        for name in ("model/holdout_mse", "model/epochs"):
            np.testing.assert_allclose(m[name][i], mi[name][0], rtol=1e-4, err_msg=name)
    # the two seeds' fits did differ in length, so the shared count was exercised
    assert int(m["model/num_train"][0]) > int(m["model/num_train"][1])


def test_seed_vmap_shares_the_fits_trip_counts(monkeypatch, while_predicates):
    """With the seed axis the fit's minibatch and holdout loops take one trip count for all
    seeds, so their predicates are not batched; without it they are (as `model_fit`'s test
    shows for the fit alone), and a batched predicate selects every carried buffer."""
    from mbpo_jax.planners import agent as agent_module

    agent = _agent()
    s0 = agent.init([0, 1])

    def predicates():
        epoch = jax.make_jaxpr(agent.train_epoch.__wrapped__, static_argnums=0)
        return while_predicates(epoch(agent, s0).jaxpr)

    shared = predicates()
    monkeypatch.setattr(agent_module, "SEED_AXIS", None)
    jax.clear_caches()  # the traces are cached by function and arguments, not by the global
    batched = predicates()
    jax.clear_caches()
    assert len(shared) == len(batched)
    # the fit's three shared loops (the holdout before the epochs, the minibatches, the
    # holdout after each epoch); its epoch loop stays per seed
    assert batched.count((2,)) - shared.count((2,)) == 3, (shared, batched)


def test_config_validation():
    with pytest.raises(ValueError, match="planner"):
        AgentConfig(planner="nope").validate()
    with pytest.raises(ValueError, match="propagation"):
        AgentConfig(propagation="ts2").validate()
    with pytest.raises(ValueError, match="init_episodes"):
        AgentConfig(init_episodes=0).validate()


def test_mbmf_behaviour_clone_then_finetune():
    from mbpo_jax import replay
    from mbpo_jax.planners import mbmf
    from mbpo_jax.sac import SAC, SACConfig

    agent = _agent(
        true_dynamics=True,
        planner="random_shooting",
        planner_options=(("horizon", 3), ("population", 128)),
        init_episodes=1,
    )
    st, _ = agent.train_epoch(agent.init(1))
    pb = jax.tree.map(lambda x: x[0], st.policy_buffer)
    sac = SAC(SACConfig(hidden_sizes=(16, 16), batch_size=16), 2, 2)
    s0 = sac.init(jax.random.key(0))
    s1, losses = mbmf.behaviour_clone(
        sac,
        s0,
        pb.data.obs,
        pb.data.action,
        jax.random.key(1),
        count=pb.size,
        steps=200,
        batch_size=16,
    )
    assert float(losses[-20:].mean()) < 0.5 * float(losses[:20].mean())
    valid = jnp.arange(pb.capacity) < pb.size  # the 20 MPC transitions
    buf = replay.insert(replay.init(jax.tree.map(lambda x: x[0], pb.data), 200), pb.data, valid)
    s2, buf, m = mbmf.finetune(
        sac, agent.env, s1, buf, jax.random.key(2), steps=40, episode_length=20
    )
    assert int(buf.size) == 60 and float(m["finetune/episodes"]) == 2.0
    assert np.isfinite(float(m["finetune/return"]))
    assert int(s2.step) == int(s1.step) + 40
