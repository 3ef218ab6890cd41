"""MBPO end to end on the pure-JAX point mass (the `point_mass` preset: seconds per epoch on CPU).

One 2-seed run of 8 epochs is shared by the tests, so the epoch compiles once for S=2 and once
for the single-seed comparison.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax import checkpoint
from mbpo_jax.config import override, preset
from mbpo_jax.mbpo import MBPO, commit

EPOCHS = 8


def _copy(tree):
    return jax.tree.map(jnp.copy, tree)


def _assert_same_run(got, want, tol):
    """Two runs that should take the same steps: every integer leaf (keys, counters, buffer
    positions) equal, every float leaf within `tol`.

    Two different programs (chunked and per-step, one seed and two) round differently under
    the CPU's loop emitters (mbpo_jax/xla_cpu.py), and SAC's updates grow that: about 7e-3
    relative on some weights after one learning epoch (bitwise under the MLIR fusion emitters).
    A wrong key, fit schedule or seed is O(1) off, and shows in the integers first.
    """
    for (path, a), b in zip(
        jax.tree_util.tree_leaves_with_path(got), jax.tree.leaves(want), strict=True
    ):
        a, b, where = np.asarray(a), np.asarray(b), jax.tree_util.keystr(path)
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=tol, atol=tol, err_msg=where)
        else:
            np.testing.assert_array_equal(a, b, err_msg=where)


@pytest.fixture(scope="module")
def run():
    """Epoch 1 explores (random policy); epochs 2-8 learn, with k = 1, 2, 3, 3, ..."""
    algo = MBPO(preset("point_mass").validate())
    state = algo.init(seeds=[0, 1])
    states, metrics = [_copy(state)], []
    for _ in range(EPOCHS):
        state, m = algo.train_epoch(state)
        states.append(_copy(state))
        metrics.append(jax.device_get(m))
    return algo, states, metrics


def test_epochs_run_finite_and_compile_once(run):
    algo, _, metrics = run
    assert algo._train_epoch_jit._cache_size() == 1
    for m in metrics[1:]:
        for name, v in m.items():
            assert v.shape == (2,), name
            assert np.all(np.isfinite(v)), name
    # the exploration epoch neither fits the model nor updates SAC
    assert metrics[0]["model/fits"][0] == 0
    # the fits' loops are shared by the seeds, so they ran the same minibatch steps, at least
    # one an epoch of the slowest seed's
    for m in metrics[1:]:
        steps = m["model/loop_steps"] * m["model/fits"]
        assert steps[0] == steps[1] and steps[0] == np.round(steps[0])
        assert np.all(m["model/loop_steps"] >= m["model/epochs"].max())
    assert np.isnan(metrics[0]["rollout/length"][0]) and np.isnan(metrics[0]["sac/critic_loss"][0])


def test_buffer_sizes_and_schedule(run):
    algo, states, metrics = run
    cfg = algo.config
    np.testing.assert_array_equal(states[-1].seeds.env_buffer.size, [100 * EPOCHS] * 2)
    assert int(states[-1].step) == 100 * EPOCHS and int(states[-1].epoch) == EPOCHS
    # k follows the schedule (0, 2, 1, 3) over the learning epochs 0, 1, 2, ...
    assert [float(m["rollout/length"][0]) for m in metrics[1:5]] == [1.0, 2.0, 3.0, 3.0]
    assert [float(m["model/fits"][0]) for m in metrics[:3]] == [0, 2, 2]
    # the point mass never terminates: each fit inserts 256 * k rows into a ring of 256*3*2
    assert cfg.model_capacity == 256 * 3 * 2
    sizes = [int(s.seeds.model_buffer.size[0]) for s in states]
    assert sizes[:5] == [0, 0, 512, 1536, 1536]


def test_sac_updates_are_per_transition_whatever_num_envs(run):
    """G updates per transition: 2 envs per seed take half the vectorised steps and twice the
    updates per step, so an epoch makes the same number of updates as with 1 env."""
    algo, states, _ = run
    cfg = algo.config
    np.testing.assert_array_equal(states[2].seeds.sac.step, [100 * cfg.num_sac_updates] * 2)
    two = MBPO(dataclasses.replace(cfg, num_envs=2).validate())
    assert two.config.updates_per_step == 2 * cfg.num_sac_updates and two.chunk_steps == 25
    state = two.init(seeds=[0])
    for _ in range(2):  # one exploration epoch, one learning epoch
        state, metrics = two.train_epoch(state)
    assert int(state.step) == 100 and int(state.seeds.env_buffer.size[0]) == 200
    assert int(state.seeds.sac.step[0]) == 100 * cfg.num_sac_updates
    assert float(metrics["model/fits"][0]) == 2 and np.isfinite(metrics["sac/critic_loss"][0])


def test_real_model_mix_in_sac_batches(run):
    algo, states, _ = run
    cfg = algo.config
    assert cfg.sac_real_batch == 6  # round(0.1 * 64)
    s = jax.tree.map(lambda x: x[0], states[-1].seeds)
    # mark the buffers so that each batch row tells where it came from
    mark = lambda buf, v: buf.replace(
        data=buf.data._replace(reward=jnp.full(buf.capacity, v, jnp.float32))
    )
    s = s.replace(env_buffer=mark(s.env_buffer, 1.0), model_buffer=mark(s.model_buffer, -1.0))
    rewards = np.asarray(algo.sac_batches(s, jax.random.PRNGKey(0)).reward)
    assert rewards.shape == (cfg.num_sac_updates, cfg.sac.batch_size)
    np.testing.assert_array_equal((rewards > 0).sum(axis=1), 6)
    np.testing.assert_array_equal((rewards < 0).sum(axis=1), 58)


def test_seeds_differ_and_seed0_equals_single_run(run):
    algo, states, _ = run
    p = jax.tree.leaves(states[3].seeds.sac.policy_params)
    assert not np.allclose(p[0][0], p[0][1])
    single = MBPO(algo.config)
    state = single.init(seeds=[0])
    for _ in range(3):
        state, _ = single.train_epoch(state)
    seed0 = jax.tree.map(lambda x: x[:1], states[3].seeds)
    _assert_same_run(state.seeds, seed0, tol=2e-2)  # seen: 3.8e-3 (5.4e-7 under fusion emitters)


def test_resume_continues_exactly(run, tmp_path):
    algo, states, metrics = run
    checkpoint.save(str(tmp_path), 2, states[2])
    step, restored = checkpoint.restore(str(tmp_path), algo.init(seeds=[0, 1]))
    assert step == 2
    restored, _ = algo.train_epoch(commit(restored))
    restored, m4 = algo.train_epoch(restored)
    assert algo._train_epoch_jit._cache_size() == 1  # a resumed state reuses the program
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(states[4]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for name, v in m4.items():
        np.testing.assert_array_equal(v, metrics[3][name], err_msg=name)


def test_compile_ahead_runs_the_same_programs(run):
    algo, states, metrics = run
    key = jax.random.PRNGKey(3)
    fresh = MBPO(algo.config)
    state = fresh.init(seeds=[0, 1])
    assert fresh.compile(state) > 0
    for epoch in range(2):  # an exploration and a learning epoch
        state, m = fresh.train_epoch(state)
        for name, v in jax.device_get(m).items():
            np.testing.assert_array_equal(v, metrics[epoch][name], err_msg=name)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(states[2]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(fresh.evaluate(state, key), algo.evaluate(states[2], key), strict=True):
        np.testing.assert_array_equal(a, b)
    # the ahead-of-time executables ran, not jit's
    assert fresh._train_epoch_jit._cache_size() == 0 and fresh._evaluate_jit._cache_size() == 0
    # a state of other shapes (one seed) still runs, through jit
    fresh.train_epoch(fresh.init(seeds=[0]))
    assert fresh._train_epoch_jit._cache_size() == 1


def test_compile_with_seeds_builds_init_too(run):
    """`compile(seeds=...)` compiles init beside the others; nothing traces afterwards."""
    algo, states, metrics = run
    fresh = MBPO(algo.config)
    # init's jit is the class's, shared by equal configs, so the fixture's init is in its cache
    init_traces = fresh._init_seeds._cache_size()
    assert fresh.compile(seeds=[0, 1]) > 0
    state = fresh.init(seeds=[0, 1])
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(states[0]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    state, m = fresh.train_epoch(state)
    for name, v in jax.device_get(m).items():
        np.testing.assert_array_equal(v, metrics[0][name], err_msg=name)
    fresh.evaluate(state, jax.random.PRNGKey(3))
    # init's, the epoch's and the evaluation's ahead-of-time programs ran, not jit's
    assert fresh._init_seeds._cache_size() == init_traces
    assert fresh._train_epoch_jit._cache_size() == 0 and fresh._evaluate_jit._cache_size() == 0
    with pytest.raises(ValueError, match="a state or seeds"):
        fresh.compile(state, seeds=[0])
    with pytest.raises(ValueError, match="a state or seeds"):
        fresh.compile()


def test_learns_point_mass_better_than_random(run):
    algo, states, _ = run
    key = jax.random.PRNGKey(7)
    r0 = algo.evaluate(states[0], key).returns
    episodes = algo.evaluate(states[-1], key)
    r1 = episodes.returns
    assert r0.shape == episodes.lengths.shape == (2, algo.config.eval_episodes)
    # the point mass never terminates: every test episode runs to the time limit
    np.testing.assert_array_equal(episodes.lengths, algo.config.episode_length)
    np.testing.assert_array_equal(r1, algo.evaluate(states[-1], key).returns)  # deterministic
    # the exact optimum and a uniform random policy on the same start states
    env = algo.env
    x = jax.random.uniform(jax.random.PRNGKey(0), (4096, 1), minval=-1, maxval=1)
    xr, opt, rnd = x, 0.0, 0.0
    for t in range(algo.config.episode_length):
        x = x + env.step_size * env.optimal_action(x)
        noise = jax.random.uniform(jax.random.PRNGKey(t), x.shape, minval=-1, maxval=1)
        xr = xr + env.step_size * noise
        opt += float(-jnp.abs(x).sum(-1).mean())
        rnd += float(-jnp.abs(xr).sum(-1).mean())
    after = np.asarray(r1.mean(axis=1))
    print(f"point mass: random {rnd:.2f}, optimal {opt:.2f}, untrained {r0.mean(1)}, "
          f"trained {after} after {EPOCHS * 100} steps")  # fmt: skip
    # every seed closes at least 40% of the gap between random and optimal (seen: 70%, 50%)
    assert np.all(after > rnd + 0.4 * (opt - rnd))


@pytest.mark.parametrize("name", ["hopper-cpu-quick"])
def test_mjx_epoch_traces_with_stable_structure(name):
    """The epoch traces on a real MJX env (2 seeds) and returns a state of the same structure,
    so the second epoch reuses the compiled program. Tracing only: no XLA compile."""
    import dataclasses

    cfg = dataclasses.replace(preset(name), rollout_batch_size=64).validate()
    algo = MBPO(cfg)
    # Init traced, not compiled (an MJX reset's compile is most of a cold run of this test):
    # the trace is where an env built inside the jitted init would capture its tracers, and
    # `checking_leaks` fails on any tracer that outlives it (checked by hand: an init that
    # stores its key on the env raises "Leaked trace BatchTrace"), so no later jitted reset
    # (18 s to compile) is needed to expose one.
    with jax.checking_leaks():  # the env must not be built inside the jitted init
        state = jax.eval_shape(lambda: algo.init(seeds=[0, 1]))
    new_state, metrics = jax.eval_shape(algo._train_epoch, state)
    assert jax.tree.structure(new_state) == jax.tree.structure(state)
    for a, b in zip(jax.tree.leaves(new_state), jax.tree.leaves(state), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert metrics["train/return"].shape == (2,)


def test_chunked_epoch_equals_the_per_step_epoch(run):
    """The fit-interval chunks (two `lax.cond`s per chunk) replay the per-step epoch: the same
    keys, fits and buffer positions, the same floats up to rounding (`_assert_same_run`)."""
    algo, states, metrics = run
    assert algo.chunk_steps == 50  # the point mass fits every 50 steps, after 100 exploring
    per_step = jax.jit(algo._epoch_per_step)
    state = _copy(states[0])
    for epoch in range(2):  # one exploration epoch, one learning epoch with two fits
        seeds, step, outs = per_step(state)
        state, m = algo._epoch_metrics(state, seeds, step, *outs)
        _assert_same_run(state, states[epoch + 1], tol=2e-2)  # seen: 7e-3 relative
        for name, v in jax.device_get(m).items():
            np.testing.assert_allclose(v, metrics[epoch][name], rtol=2e-2, atol=2e-2, err_msg=name)


def test_moments_barrier_runs_the_same_epochs(run):
    """`EnsembleConfig.moments_barrier` (the default) inside the whole epoch, the fits under
    the seed vmap with their shared trip count: the same two epochs as without it, up to
    rounding."""
    barrier, states, metrics = run
    assert barrier.config.ensemble.moments_barrier
    cfg = dataclasses.replace(
        barrier.config,
        ensemble=dataclasses.replace(barrier.config.ensemble, moments_barrier=False),
    ).validate()
    plain, state = MBPO(cfg), _copy(states[0])
    for _ in range(2):  # one exploration epoch, one learning epoch with two fits
        state, m = plain.train_epoch(state)
    _assert_same_run(state, states[2], tol=2e-2)
    # and the barrier is there: the compiled epoch copies fewer buffers (on this CPU the fit's
    # minibatch step 8 -> 5, its two flat moments no longer copied)
    copies = [
        jax.jit(a._train_epoch).lower(states[0]).compile().as_text().count(" copy(")
        for a in (plain, barrier)
    ]
    assert copies[1] < copies[0], copies
    np.testing.assert_array_equal(m["model/fits"], metrics[1]["model/fits"])


def test_compact_fits_give_the_model_phase_of_the_seed_vmap(while_predicates):
    """`MBPOConfig.compact_fits`: the seeds' fits in `model_fit.fit_seeds` (widths 3, 2, 1),
    then their rollouts, give every seed the model phase of the plain seed vmap, up to
    rounding. Patience 2 and a cap of 200 epochs stop the three seeds' fits apart. (Whole
    learning epochs drift apart from that rounding through SAC and the env steps, as any two
    programs' do, `_assert_same_run`.)"""
    cfg = override(preset("point_mass"), ["ensemble.patience=2", "ensemble.max_epochs=200"])
    plain = MBPO(dataclasses.replace(cfg, compact_fits=False).validate())
    compact = MBPO(cfg.validate())
    assert compact.config.compact_fits  # the default
    state, _ = plain.train_epoch(plain.init(seeds=[0, 1, 2]))  # exploration: D_env filled
    k = jnp.int32(1)
    (want, ref), (got, m) = (
        jax.jit(a._model_phase_seeds)(state.seeds, k) for a in (plain, compact)
    )
    ref, m = jax.device_get((ref, m))
    assert sorted(m) == sorted(ref)
    np.testing.assert_array_equal(m["model/epochs"], [93, 168, 112])
    for name in ("model/epochs", "model/member_epochs", "model/num_train", "model/loop_steps"):
        np.testing.assert_array_equal(m[name], ref[name], err_msg=name)
    # seen: 1.2e-3 on one Adam moment of the 168-epoch seed, 3e-6 on a rollout
    _assert_same_run(got, want, tol=5e-3)
    # and the whole epoch compiles and runs with it
    state, m = compact.train_epoch(state)
    assert np.isfinite(np.asarray(m["model/holdout_mse"])).all()

    # `compact_widths` reaches the fits: at 4 seeds "every" adds the width-3 phase to the
    # halving widths 4, 2, 1, and with it an epoch loop holding its minibatch and holdout loops
    def loops(widths):
        algo = MBPO(dataclasses.replace(cfg, compact_widths=widths).validate())
        seeds = jax.eval_shape(lambda: algo.init(seeds=[0, 1, 2, 3])).seeds
        return len(while_predicates(jax.make_jaxpr(algo._model_phase_seeds)(seeds, k).jaxpr))

    assert loops("every") - loops("halving") == 3


def _conds_in_loop_bodies(jaxpr, length, found=None):
    """For every scan of `length` iterations: the `cond`s its body runs at each iteration
    (directly or inside calls, not inside nested loops or conds)."""
    found = [] if found is None else found

    def subjaxprs(eqn):
        for value in eqn.params.values():
            for v in value if isinstance(value, tuple | list) else (value,):
                if hasattr(v, "eqns") or hasattr(v, "jaxpr"):
                    yield getattr(v, "jaxpr", v)

    def direct_conds(body):
        n = 0
        for eqn in body.eqns:
            if eqn.primitive.name == "cond":
                n += 1
            elif eqn.primitive.name not in ("scan", "while"):
                n += sum(direct_conds(sub) for sub in subjaxprs(eqn))
        return n

    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan" and eqn.params["length"] == length:
            found.append(direct_conds(eqn.params["jaxpr"].jaxpr))
        for sub in subjaxprs(eqn):
            _conds_in_loop_bodies(sub, length, found)
    return found


def test_chunked_epoch_takes_the_fit_and_learn_decisions_once_per_chunk(run):
    """Per step, the chunked epoch runs only the env's own auto-reset `cond`; the per-step
    epoch adds two (fit? learn?), each a host round trip on a GPU."""
    algo, states, _ = run
    state = states[0]
    env_only = jax.make_jaxpr(
        lambda s: jax.lax.scan(lambda s, _: algo._env_phase(s, jnp.bool_(False)), s, None, 50)
    )(state.seeds).jaxpr
    (env_conds,) = _conds_in_loop_bodies(env_only, 50)
    chunked = jax.make_jaxpr(algo._epoch_chunked)(state).jaxpr
    per_step = jax.make_jaxpr(algo._epoch_per_step)(state).jaxpr
    # the chunk loop (2 chunks of 50 steps) decides once per chunk: fit? explore or learn?
    assert _conds_in_loop_bodies(chunked, 2) == [2]
    # ... and its two step loops (explore and learn branches) run the env's conds alone
    assert _conds_in_loop_bodies(chunked, 50) == [env_conds, env_conds]
    assert _conds_in_loop_bodies(per_step, 100) == [env_conds + 2]


def test_exploration_off_the_fit_grid_decides_per_step():
    """120 exploration steps and fits every 50: the fits fall mid-chunk (at 120 and 170), so
    the epoch keeps the per-step decisions and still fits on schedule."""
    import dataclasses

    cfg = dataclasses.replace(preset("point_mass"), init_exploration_steps=120).validate()
    algo = MBPO(cfg)
    assert algo.chunk_steps is None
    state = algo.init(seeds=1)
    fits = []
    for _ in range(2):
        state, m = algo.train_epoch(state)
        fits.append(float(m["model/fits"][0]))
    assert fits == [0.0, 2.0]
    assert int(state.seeds.model_buffer.size[0]) > 0


def test_max_exploration_gathers_the_models_data_and_leaves_the_policy_alone(run):
    """`init_exploration="max"` on the fixture's seeds: its first 50 transitions are the
    random run's (the same keys), the next 50 come from an explorer re-learnt after a fit, the
    task policy does not move while exploring, and no imagined transition is left in D_model
    when learning starts."""
    _, states, metrics = run
    cfg = override(
        preset("point_mass"),
        [
            "init_exploration=max",
            "exploration.random_steps=50",
            "exploration.rollout_batch_size=64",
            "exploration.horizon=2",
            "exploration.rounds=2",
            "exploration.updates_per_round=5",
        ],
    ).validate()
    algo = MBPO(cfg)
    state = algo.init(seeds=[0, 1])
    explored, m1 = algo.train_epoch(state)
    explored_copy, m1 = _copy(explored), jax.device_get(m1)
    learnt, m2 = algo.train_epoch(explored)
    m2 = jax.device_get(m2)
    random_buf, max_buf = states[1].seeds.env_buffer, explored_copy.seeds.env_buffer
    assert (int(max_buf.size[0]), int(random_buf.size[0])) == (100, 100)
    for a, b in zip(jax.tree.leaves(max_buf.data), jax.tree.leaves(random_buf.data), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_array_equal(a[:, :50], b[:, :50])
    acted = np.asarray(max_buf.data.action[:, 50:100])
    assert not np.allclose(acted, np.asarray(random_buf.data.action[:, 50:100]))
    assert np.all(np.abs(acted) <= 1.0)
    # the task policy and its critics are the fresh init's: exploration trains the model only
    for a, b in zip(
        jax.tree.leaves(explored_copy.seeds.sac), jax.tree.leaves(states[0].seeds.sac), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.asarray(explored_copy.seeds.model_buffer.size) == 0)
    np.testing.assert_array_equal(m1["max/fits"], [1.0, 1.0])
    assert np.all(m1["max/utility"] > 0) and np.all(np.isfinite(m1["max/critic_loss"]))
    assert np.all(np.isfinite(m1["max/fit_holdout_mse"]))
    assert np.all(m1["model/fits"] == 0) and np.all(np.isnan(m1["model/holdout_mse"]))
    # then MBPO learns as usual, and the MAX metrics are absent (NaN) from its epochs
    np.testing.assert_array_equal(m2["model/fits"], [2.0, 2.0])
    np.testing.assert_array_equal(m2["max/fits"], [0.0, 0.0])
    assert np.all(np.isnan(m2["max/utility"]))
    assert np.all(np.isfinite(m2["sac/critic_loss"])) and np.all(learnt.seeds.model_buffer.size > 0)
    assert algo._train_epoch_jit._cache_size() == 1
    assert "max/fits" not in metrics[0]  # a random run logs no MAX metrics
    # exploring steps act with the explorer's stochastic actions when told to use it
    seeds = algo.init(seeds=[0, 1]).seeds
    explorer = jax.vmap(algo.sac.init)(jax.random.split(jax.random.PRNGKey(9), 2)).policy_params
    phase = jax.jit(lambda s, use: algo._env_phase(s, jnp.bool_(True), (explorer, use)))
    keys = jax.vmap(lambda k: jax.random.split(k, 3))(seeds.key)
    want = jax.vmap(lambda p, o, k: algo.sac.act(p, o, k, False))(
        explorer, seeds.env_state.obs, keys[:, 1]
    )
    used, _ = phase(seeds, jnp.bool_(True))
    # one environment per seed: its action is row 0 of each seed's D_env
    np.testing.assert_allclose(used.env_buffer.data.action[:, 0], want[:, 0], rtol=1e-6, atol=1e-6)
    unused, _ = phase(algo.init(seeds=[0, 1]).seeds, jnp.bool_(False))
    assert not np.allclose(unused.env_buffer.data.action[:, 0], want[:, 0])


def test_without_a_learnt_reward_the_imagined_steps_get_the_environments_reward():
    """`ensemble.learn_reward=false`: the ensemble predicts the next state only, and D_model's
    rewards are the environment's obs-space reward of each imagined step."""
    cfg = override(preset("point_mass"), ["ensemble.learn_reward=false"]).validate()
    algo = MBPO(cfg)
    state = algo.init(seeds=[0])
    for _ in range(2):  # explore, then fit and roll out
        state, m = algo.train_epoch(state)
    buf = state.seeds.model_buffer
    n = int(buf.size[0])
    assert n > 0 and algo.model.target_size == algo.env.observation_size
    d = jax.tree.map(lambda x: np.asarray(x[0, :n]), buf.data)
    want = np.asarray(algo.env.reward_fn(d.obs, d.action, d.next_obs))
    np.testing.assert_allclose(d.reward, want, rtol=1e-6)
    assert np.all(np.isfinite(jax.device_get(m["sac/critic_loss"])))
