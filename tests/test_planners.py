"""Planners on true dynamics with known optima (a single integrator with a quadratic cost whose
open-loop optimum is a least-squares problem, and the toy point-mass), plus the invariants:
CEM narrows, MPPI weights sum to one, TS-inf keeps particles on members, POPLIN-P perturbs only
parameters, determinism for a key, one compile."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from mbpo_jax import planners
from mbpo_jax.planners import ensemble, mppi
from mbpo_jax.planners.common import PlanningModel, score_sequences

STEP = 0.5
H = 4
X0 = jnp.array([0.6, -0.4])


def _dyn(params, obs, action, key, particle):
    del params, key, particle
    return obs + STEP * action


def _rew(obs, action, next_obs):
    return -jnp.sum(next_obs**2, -1) - 0.1 * jnp.sum(action**2, -1)


LQ = PlanningModel(_dyn, _rew, None)


def lq_optimum(x0: np.ndarray, horizon: int) -> np.ndarray:
    """Open-loop optimum [H, O] of sum_t ||x_t||^2 + 0.1 ||a_t||^2, x_t = x0 + STEP sum a_s."""
    o = len(x0)
    rows, rhs = [], []
    for t in range(1, horizon + 1):
        for d in range(o):
            r = np.zeros(horizon * o)
            r[[s * o + d for s in range(t)]] = STEP
            rows.append(r)
            rhs.append(-x0[d])
    rows += list(np.sqrt(0.1) * np.eye(horizon * o))
    rhs += [0.0] * (horizon * o)
    return np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0].reshape(horizon, o)


A_STAR = lq_optimum(np.asarray(X0), H)
J_STAR = float(score_sequences(LQ, None, X0, jnp.asarray(A_STAR)[None], jax.random.key(0), 1)[0])
CEM_KW = dict(horizon=H, population=100, num_elites=10, iterations=8, num_particles=1)

# planner -> (overrides, relative tolerance on the planned return vs J*, atol on action 0)
CASES = {
    "pets": (CEM_KW, 0.05, 0.1),
    # gamma is relative to the return scale (|J*| ~ 0.16 here, so gamma=1000 ~ 10 on a scale of 100)
    "pddm": (dict(horizon=H, population=200, iterations=8, gamma=1000.0, sigma=0.3), 0.1, 0.15),
    "poplin_a_init": ({**CEM_KW, "hidden": (8,), "init_std": 0.5}, 0.1, 0.15),
    "poplin_a_replan": ({**CEM_KW, "hidden": (8,), "init_std": 0.5}, 0.1, 0.15),
    "poplin_p": ({**CEM_KW, "hidden": (8,), "init_std": 0.5}, 0.25, 0.25),
}


def _make(name, model=LQ, **kw):
    return planners.make(name, model, 2, 2, **kw)


def test_lq_optimum_is_known():
    assert A_STAR[0, 0] < -0.5 and A_STAR[0, 1] > 0.3 and np.abs(A_STAR).max() < 1.0
    assert -0.3 < J_STAR < -0.1


@pytest.mark.parametrize("name", sorted(CASES))
def test_plan_reaches_lq_optimum_and_is_deterministic(name):
    kw, rtol, atol = CASES[name]
    p = _make(name, **kw)
    st = p.init(jax.random.key(3))
    a1, st1, info = p.plan(st, None, X0, jax.random.key(1))
    a2, st2, _ = p.plan(st, None, X0, jax.random.key(1))
    np.testing.assert_array_equal(a1, a2)  # same key, same everything
    chex.assert_trees_all_equal(st1, st2)
    assert a1.shape == (2,) and bool(jnp.all(jnp.abs(a1) <= 1.0))
    # predicted return of the executed plan within rtol of the optimum (returns are negative)
    assert float(info.predicted_return) >= J_STAR * (1 + rtol), (name, info.predicted_return)
    assert float(info.predicted_return) <= J_STAR + 1e-4
    np.testing.assert_allclose(a1, A_STAR[0], atol=atol)


def test_random_shooting_short_horizon_optimum():
    # 2 steps x 2 dims is small enough for uniform sampling to land near the optimum
    a2 = lq_optimum(np.asarray(X0), 2)
    j2 = float(score_sequences(LQ, None, X0, jnp.asarray(a2)[None], jax.random.key(0), 1)[0])
    p = _make("random_shooting", horizon=2, population=4000)
    a, _st, info = p.plan(p.init(None), None, X0, jax.random.key(1))
    assert j2 * 1.1 <= float(info.predicted_return) <= j2 + 1e-4
    np.testing.assert_allclose(a, a2[0], atol=0.25)
    np.testing.assert_array_equal(a, p.plan(p.init(None), None, X0, jax.random.key(1))[0])


def test_cem_distribution_narrows_and_warm_starts():
    p = _make("pets", **CEM_KW)
    _, st, info = p.plan(p.init(jax.random.key(0)), None, X0, jax.random.key(1))
    std = np.asarray(info.stats.std)
    assert std[0] == pytest.approx(0.5) and np.all(np.diff(std) < 0)
    elite = np.asarray(info.stats.elite_return)
    assert elite[-1] > elite[0]
    # warm start: the solution shifted by one, last step back at the initial mean 0
    np.testing.assert_allclose(st.mean[-1], 0.0)
    assert float(jnp.abs(st.mean[0]).max()) > 0.05


def test_mppi_weights_and_filtered_noise():
    ret = jax.random.normal(jax.random.key(0), (50,)) * 30.0
    w = mppi.mppi_weights(ret, 10.0)
    assert float(w.sum()) == pytest.approx(1.0, abs=1e-6) and bool(jnp.all(w >= 0))
    assert int(jnp.argmax(w)) == int(jnp.argmax(ret))
    w_inf = mppi.mppi_weights(ret.at[3].set(-jnp.inf), 10.0)
    assert float(w_inf[3]) == 0.0 and float(w_inf.sum()) == pytest.approx(1.0, abs=1e-6)
    # n_t = beta u_t + (1 - beta) n_{t-1}, n_{-1} = 0 (same u as the function draws)
    key, beta, sigma = jax.random.key(1), 0.3, 0.9
    n = mppi.filtered_noise(key, (4, 6, 2), beta, sigma)
    u = sigma * jax.random.normal(key, (4, 6, 2))
    ref, prev = [], jnp.zeros((4, 2))
    for t in range(6):
        prev = beta * u[:, t] + (1 - beta) * prev
        ref.append(prev)
    np.testing.assert_allclose(n, jnp.stack(ref, 1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(mppi.filtered_noise(key, (4, 6, 2), 1.0, sigma), u, rtol=1e-6)


class _FakeEnsemble:
    """The DynamicsEnsemble.step contract; next_obs = obs + 1 + member, so a trajectory shows
    which member moved it at every step."""

    def step(self, state, obs, action, key, mode="random_elite", member_idx=None):
        if mode == "member":
            m = member_idx.astype(obs.dtype)
        elif mode == "random_elite":
            m = state.elites[jax.random.randint(key, obs.shape[:-1], 0, state.elites.shape[0])]
        elif mode == "stratified_elite":  # rows split evenly over the elites
            slot = jax.random.permutation(key, obs.shape[0])
            m = state.elites[slot % state.elites.shape[0]]
        else:
            m = jnp.zeros(obs.shape[:-1])
        return obs + 1.0 + m[:, None].astype(obs.dtype), jnp.zeros(obs.shape[:-1])


class _FakeState:
    """Holds `elites` like an EnsembleState."""

    def __init__(self, elites):
        self.elites = elites


def test_ts_inf_keeps_each_particle_on_one_member():
    fake = _FakeEnsemble()
    elites = jnp.array([4, 1, 6], jnp.int32)
    traj = []

    def dyn_record(state, obs, action, key, particle):
        nxt = ensemble.ensemble_model(fake, _rew, None, "tsinf").dynamics_fn(
            state, obs, action, key, particle
        )
        traj.append(nxt - obs)
        return nxt

    model = PlanningModel(dyn_record, lambda o, a, n: n[..., 0], None)
    open_loop = lambda s, a_t: jnp.zeros((*s.shape[:2], 1))
    with jax.disable_jit():  # so the recorded increments are concrete
        planners.rollout(
            model,
            _FakeState(elites),
            jnp.zeros(1),
            open_loop,
            jnp.zeros(5),
            jax.random.key(0),
            3,
            6,
        )
    inc = np.stack([np.asarray(t[:, 0]) for t in traj])  # [H, N*P] = 1 + member
    assert inc.shape == (5, 18)
    np.testing.assert_array_equal(inc, inc[:1].repeat(5, 0))  # constant over the horizon
    particle = np.tile(np.arange(6), 3)
    np.testing.assert_array_equal(inc[0], 1 + np.asarray(elites)[particle % 3])
    assert np.isin(inc - 1, np.asarray(elites)).all()
    # TS-1 resamples the member per step, so the increments change along the horizon
    traj.clear()
    ts1 = ensemble.ensemble_model(fake, _rew, None, "ts1")
    model = PlanningModel(
        lambda s, o, a, k, p: traj.append(ts1.dynamics_fn(s, o, a, k, p) - o) or o + traj[-1],
        lambda o, a, n: n[..., 0],
        None,
    )
    with jax.disable_jit():
        planners.rollout(
            model,
            _FakeState(elites),
            jnp.zeros(1),
            open_loop,
            jnp.zeros(5),
            jax.random.key(0),
            3,
            6,
        )
    inc = np.stack([np.asarray(t[:, 0]) for t in traj])
    assert np.isin(inc - 1, np.asarray(elites)).all()
    assert (inc != inc[:1]).any()
    # TS-1 is the stratified mode: at every step each elite moves 18 / 3 rows
    for e in np.asarray(elites):
        np.testing.assert_array_equal((inc - 1 == e).sum(1), 6)


def test_poplin_p_perturbs_only_parameters():
    p = _make("poplin_p", **{**CEM_KW, "hidden": (8,), "population": 16})
    st = p.init(jax.random.key(0))
    d = p.num_policy_params()
    omega = 0.3 * jax.random.normal(jax.random.key(1), (16, d))
    _, acts = p.candidate_returns(st, None, X0, omega, jax.random.key(2))
    flat, unravel = jax.flatten_util.ravel_pytree(st.policy)
    # every executed action is exactly pi_{theta + omega_n}(s_t) on that candidate's own states
    x = jnp.broadcast_to(X0, (16, 2))
    for t in range(H):
        expect = jax.vmap(lambda w, s: p.policy_apply(unravel(flat + w), s))(omega, x)
        np.testing.assert_allclose(acts[t], expect, rtol=1e-5, atol=1e-6)
        x = x + STEP * expect
    # zero noise is the policy itself
    _, acts0 = p.candidate_returns(st, None, X0, jnp.zeros((1, d)), jax.random.key(2))
    np.testing.assert_allclose(acts0[0, 0], p.policy_apply(st.policy, X0), rtol=1e-6)
    _a, st2, _ = p.plan(st, None, X0, jax.random.key(3))
    chex.assert_trees_all_equal(st2.policy, st.policy)  # planning never changes theta itself


def test_poplin_behaviour_cloning_fits_planner_actions():
    p = _make("poplin_a_init", **{**CEM_KW, "hidden": (16,), "policy_steps": 300})
    st = p.init(jax.random.key(0))
    obs = jax.random.uniform(jax.random.key(1), (256, 2), minval=-1, maxval=1)
    target = -0.8 * obs  # a smooth "planner" to imitate
    before = float(jnp.mean(jnp.sum((p.policy_apply(st.policy, obs) - target) ** 2, -1)))
    st2, m = p.fit_policy(st, obs, target, jax.random.key(2), count=jnp.int32(200))
    after = float(jnp.mean(jnp.sum((p.policy_apply(st2.policy, obs) - target) ** 2, -1)))
    assert after < 0.1 * before and float(m["bc_loss"]) < 0.1 * before


def test_compiles_once():
    p = _make("pets", **{**CEM_KW, "iterations": 2})

    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(st, params, obs, key):
        return p.plan(st, params, obs, key)

    st = p.init(jax.random.key(0))
    for i in range(3):
        _a, st, _ = f(st, jnp.float32(i), X0 * i, jax.random.key(i))
    chex.clear_trace_counter()


def test_point_mass_mpc_episode_near_optimal():
    env = envs.make("point_mass", dim=2)
    model = planners.true_model(env)
    p = planners.make(
        "pets", model, 2, 2, horizon=6, population=100, num_elites=10, iterations=5, num_particles=1
    )
    x0 = jnp.array([0.55, -0.33])

    def episode(policy, key, T=12):
        def body(c, k):
            x, st = c
            a, st = policy(st, x, k)
            x2 = x + env.step_size * jnp.clip(a, -1, 1)
            return (x2, st), env.reward_fn(x, a, x2)

        return jax.lax.scan(body, (x0, p.init(key)), jax.random.split(key, T))[1].sum()

    mpc = jax.jit(lambda k: episode(lambda st, x, k: p.plan(st, None, x, k)[:2], k))
    opt = episode(lambda st, x, k: (env.optimal_action(x), st), jax.random.key(0))
    zero = episode(lambda st, x, k: (jnp.zeros(2), st), jax.random.key(0))
    ret = float(mpc(jax.random.key(0)))
    # L1 cost: jitter around the origin costs first order, so allow 25% of the optimum
    assert float(opt) * 1.25 <= ret <= float(opt) + 1e-4, (ret, float(opt))
    assert ret > 0.5 * float(zero) + 0.5 * float(opt)


def test_config_validation_names_field():
    with pytest.raises(ValueError, match="num_elites"):
        planners.CEMConfig(population=10, num_elites=20).validate()
    with pytest.raises(ValueError, match="beta"):
        planners.MPPIConfig(beta=0.0).validate()
    with pytest.raises(ValueError, match="variant"):
        planners.POPLINConfig(variant="x").validate()
    with pytest.raises(TypeError, match="unknown option"):
        planners.make("pets", LQ, 2, 2, bogus=1)
    with pytest.raises(ValueError, match="valid"):
        planners.make("nope", LQ, 2, 2)
