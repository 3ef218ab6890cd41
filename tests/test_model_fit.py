"""Tests of fitting the dynamics ensemble (`mbpo_jax/model_fit.py`, through `DynamicsEnsemble.fit`).

Few distinct configs on purpose: each `fit` program costs seconds of CPU compile, so one fitted
probabilistic model (module fixture) serves several tests and a tiny config the rest. The test
system is linear with a state-dependent noise level, so a fit has a known optimum to recover.
"""

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax import replay
from mbpo_jax.dynamics import DynamicsEnsemble, EnsembleConfig
from mbpo_jax.model_fit import holdout_mse
from mbpo_jax.types import Transition

# ----------------------------------------------------------------------------- synthetic system
# s' = A s + B a + sigma(s) eps, sigma(s) = 0.02 + 0.1 |s_0| (both dims); r = s_0 - a / 2 + 0.05 eps
A_MAT = np.array([[0.9, 0.2], [-0.2, 0.9]], np.float32)
B_MAT = np.array([[0.0], [0.5]], np.float32)


def _true_mean(s, a):
    return s @ A_MAT.T + a @ B_MAT.T, s[:, 0] - 0.5 * a[:, 0]


def _true_std(s):
    return np.repeat(0.02 + 0.1 * np.abs(s[:, :1]), 2, axis=1), np.full(s.shape[0], 0.05)


def _system_data(n, seed):
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    a = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    mean_s, mean_r = _true_mean(s, a)
    std_s, std_r = _true_std(s)
    s2 = (mean_s + std_s * rng.normal(size=mean_s.shape)).astype(np.float32)
    r = (mean_r + std_r * rng.normal(size=mean_r.shape)).astype(np.float32)
    return s, a, s2, r


def _buffer(s, a, s2, r, capacity):
    example = Transition(s[0], a[0], r[0], s2[0], np.float32(0))
    buf = replay.init(example, capacity)
    return replay.insert(buf, Transition(s, a, r, s2, np.zeros(len(r), np.float32)))


MAIN_CFG = EnsembleConfig(
    num_members=3,
    num_elites=2,
    hidden_sizes=(64, 64),
    weight_decays=None,
    batch_size=128,
    max_epochs=150,
    max_holdout=1000,
    patience=20,
    # Above MBPO's 1e-3: on this small problem the variance head is still lagging at the
    # best-holdout-MSE snapshot with 1e-3 (the snapshot rule is MBPO's, on the mean only).
    learning_rate=3e-3,
)
TINY_CFG = EnsembleConfig(
    num_members=3,
    num_elites=2,
    hidden_sizes=(8,),
    weight_decays=None,
    batch_size=16,
    max_epochs=3,  # a few epochs suffice for these tests, and keep the eager run short
    max_holdout=30,
    patience=2,
)


@pytest.fixture(scope="module", params=["float32", "bfloat16"])
def fitted(request):
    """The main fit, with float32 products and with bfloat16 ones (`mbpo_jax.precision`):
    both must recover the system's mean and noise level."""
    cfg = dataclasses.replace(MAIN_CFG, matmul_dtype=request.param)
    model = DynamicsEnsemble(cfg, obs_size=2, action_size=1)
    buf = _buffer(*_system_data(4000, seed=0), capacity=4096)
    state = _jit(model, "init")(jax.random.PRNGKey(0))
    state, metrics = jax.jit(model.fit)(state, buf, jax.random.key(1))
    return model, state, jax.device_get(metrics)


TINY_FIT = {}


@functools.cache
def _jit(model, name):
    """One jitted method per (model, name), so each program compiles once per module."""
    return jax.jit(getattr(model, name), static_argnames=("mode",) if name == "step" else ())


def _tiny():
    """Tiny model, a 256-row buffer of system data, and a trace-counted jitted fit."""
    if not TINY_FIT:
        model = DynamicsEnsemble(TINY_CFG, obs_size=2, action_size=1)
        s, a, s2, r = _system_data(256, seed=3)
        traces = []

        def fit(state, buf, key):
            traces.append(1)
            return model.fit(state, buf, key)

        TINY_FIT.update(model=model, data=(s, a, s2, r), fit=jax.jit(fit), traces=traces)
    return TINY_FIT


def _tiny_buffer(size):
    s, a, s2, r = _tiny()["data"]
    buf = _buffer(s, a, s2, r, capacity=256)
    return buf.replace(size=jnp.int32(size))


# ----------------------------------------------------------------------------- fitting


def test_fit_recovers_mean_and_noise_level(fitted):
    model, state, _ = fitted
    s, a, _, _ = _system_data(2000, seed=5)
    mean, lv = _jit(model, "predict")(state, s, a)
    mean = np.asarray(mean[state.elites])
    std = np.exp(0.5 * np.asarray(lv[state.elites]))
    mean_s, mean_r = _true_mean(s, a)
    std_s, std_r = _true_std(s)
    true_mean = np.concatenate([mean_s - s, mean_r[:, None]], axis=-1)
    true_std = np.concatenate([std_s, std_r[:, None]], axis=-1)
    # Mean: average error below 0.3 noise standard deviations in every output.
    z = np.abs(mean - true_mean) / true_std
    assert np.all(z.mean(axis=(0, 1)) < 0.3), z.mean(axis=(0, 1))
    # Noise level: median predicted/true std within [0.75, 1.35] per output, and the
    # heteroscedastic shape (std growing with |s_0|) is recovered: correlation > 0.8.
    ratio = np.median(std / true_std, axis=(0, 1))
    assert np.all((ratio > 0.75) & (ratio < 1.35)), ratio
    for d in range(2):
        corr = np.corrcoef(std[:, :, d].mean(0), true_std[:, d])[0, 1]
        assert corr > 0.8, (d, corr)


def test_fit_metrics_early_stopping_and_elites(fitted):
    _, state, m = fitted
    assert m["epochs"] < MAIN_CFG.max_epochs  # stopped by patience, not the cap
    assert np.all(m["member_epochs"] <= m["epochs"]) and np.all(m["member_epochs"] > 0)
    assert int(m["num_holdout"]) == 800 and int(m["num_train"]) == 3200
    np.testing.assert_array_equal(state.elites, np.argsort(m["holdout_mse"])[:2])
    np.testing.assert_allclose(state.holdout_mse, m["holdout_mse"])
    assert np.all(np.isfinite(m["holdout_mse"])) and np.isfinite(m["train_loss"])
    assert state.elites.dtype == jnp.int32 and state.elites.shape == (2,)
    # Normalisers were refit on the training split (80% of the rows).
    assert float(state.input_stats.count) == 3200.0
    np.testing.assert_allclose(state.input_stats.std, np.sqrt(1 / 3), rtol=0.1)


def test_no_retrace_as_data_grows_and_holdout_sizes():
    t = _tiny()
    model, fit = t["model"], t["fit"]
    state = _jit(model, "init")(jax.random.PRNGKey(0))
    n0 = len(t["traces"])
    for size, n_hold in ((0, 0), (4, 0), (100, 20), (250, 30)):  # cap max_holdout = 30
        state2, m = fit(state, _tiny_buffer(size), jax.random.key(size))
        assert int(m["num_holdout"]) == n_hold and int(m["num_train"]) == size - n_hold
        assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state2.params))
    assert len(t["traces"]) - n0 <= 1
    assert len(t["traces"]) == 1


def test_empty_buffer_leaves_params_unchanged():
    t = _tiny()
    state = _jit(t["model"], "init")(jax.random.PRNGKey(0))
    state2, m = t["fit"](state, _tiny_buffer(0), jax.random.key(0))
    chex_equal = jax.tree.map(np.array_equal, state.params, state2.params)
    assert all(jax.tree.leaves(chex_equal))
    assert int(m["epochs"]) == TINY_CFG.patience


def test_fit_deterministic_for_key():
    t = _tiny()
    state = _jit(t["model"], "init")(jax.random.PRNGKey(0))
    buf = _tiny_buffer(200)
    a, _ = t["fit"](state, buf, jax.random.key(7))
    b, _ = t["fit"](state, buf, jax.random.key(7))
    c, _ = t["fit"](state, buf, jax.random.key(8))
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not all(
        np.array_equal(x, y)
        for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(c.params), strict=True)
    )


def test_steps_per_trip_changes_nothing_but_the_loop():
    """Minibatch steps taken 1, 3 or 8 per while trip (idle steps at an epoch's end): one fit."""
    t = _tiny()
    buf = _tiny_buffer(200)  # 160 train rows: 10 minibatches of 16 (2 or 6 idle at 3 or 8)
    state = _jit(t["model"], "init")(jax.random.PRNGKey(0))
    ref, ref_m = t["fit"](state, buf, jax.random.key(7))
    for spt in (3, 8):  # the reference is the CPU default, 1
        model = DynamicsEnsemble(dataclasses.replace(TINY_CFG, steps_per_trip=spt), 2, 1)
        got, m = jax.jit(model.fit)(state, buf, jax.random.key(7))
        chex.assert_trees_all_close(got, ref, atol=1e-6)
        np.testing.assert_allclose(m["train_loss_per_member"], ref_m["train_loss_per_member"], 1e-6)
        assert int(m["epochs"]) == int(ref_m["epochs"])


def test_flat_adam_fits_as_the_per_leaf_adam_does():
    """`flat_adam`: the same Adam on one flat vector per member: the same fit, other buffers."""
    assert TINY_CFG.flat_adam  # the default
    buf = _tiny_buffer(200)
    leafwise = DynamicsEnsemble(dataclasses.replace(TINY_CFG, flat_adam=False), 2, 1)
    state = leafwise.init(jax.random.PRNGKey(0))
    assert len(jax.tree.leaves(state.opt_state[0].mu)) == len(jax.tree.leaves(state.params))
    ref, ref_m = jax.jit(leafwise.fit)(state, buf, jax.random.key(7))
    model = DynamicsEnsemble(TINY_CFG, 2, 1)
    flat_state = model.init(jax.random.PRNGKey(0))
    chex.assert_trees_all_equal(flat_state.params, state.params)
    # one moment vector per member instead of one per leaf
    mu = flat_state.opt_state[0].mu
    assert mu.ndim == 2 and mu.shape[0] == TINY_CFG.num_members
    assert mu.shape[1] == sum(x[0].size for x in jax.tree.leaves(state.params))
    got, m = jax.jit(model.fit)(flat_state, buf, jax.random.key(7))
    chex.assert_trees_all_close(got.params, ref.params, atol=1e-6)
    np.testing.assert_allclose(m["train_loss_per_member"], ref_m["train_loss_per_member"], 1e-6)
    assert int(m["epochs"]) == int(ref_m["epochs"])
    np.testing.assert_array_equal(got.elites, ref.elites)


def test_moments_barrier_fits_as_without_it_with_members_stopping_apart():
    """`moments_barrier`: the moments written first and the step read from them (the freeze of
    stopped members included): the same fit, per leaf and flat."""
    buf = _tiny_buffer(200)
    # patience 1 stops the members at different epochs, so the freeze is exercised
    cfg = dataclasses.replace(TINY_CFG, max_epochs=60, patience=1)
    for flat in (False, True):
        fits = []
        for barrier in (False, True):
            c = dataclasses.replace(cfg, flat_adam=flat, moments_barrier=barrier)
            model = DynamicsEnsemble(c, 2, 1)
            fits.append(
                jax.jit(model.fit)(model.init(jax.random.PRNGKey(0)), buf, jax.random.key(7))
            )
        (ref, ref_m), (got, m) = fits
        epochs = np.asarray(ref_m["member_epochs"])
        assert len(set(epochs.tolist())) > 1 and epochs.max() < cfg.max_epochs, epochs
        np.testing.assert_array_equal(m["member_epochs"], epochs)
        # up to float rounding over 50 epochs (the fusions differ, so may their FMAs)
        chex.assert_trees_all_close(got, ref, atol=1e-5)


def test_adam_updates_recover_the_step_optax_returned():
    """`DynamicsEnsemble.adam_updates` against optax's own step, after a few updates (so the
    bias corrections are not 1), for one member's per-leaf and flat Adam."""
    for flat in (False, True):
        model = DynamicsEnsemble(dataclasses.replace(TINY_CFG, flat_adam=flat), 2, 1)
        params = jax.tree.map(lambda x: x[0], model.init(jax.random.PRNGKey(0)).params)
        opt = model.optimizer
        state = opt.init(params)
        # both jitted, as in the fit: eager and compiled powers b2^t differ in the last bit,
        # which 1 - b2^t magnifies to 2e-5
        update = jax.jit(opt.update)
        for i in range(3):
            grads = jax.tree.map(
                lambda x, i=i: jax.random.normal(jax.random.PRNGKey(i), x.shape), params
            )
            step, state = update(grads, state, params)
        got = jax.jit(model.adam_updates)(state, params)
        chex.assert_trees_all_close(got, step, rtol=1e-6)
        assert int(state[0].count) == 3


def test_holdout_mse_in_chunks_equals_one_pass_and_skips_chunks_past_the_count():
    model = DynamicsEnsemble(dataclasses.replace(TINY_CFG, holdout_chunk=16), 2, 1)
    params = model.init(jax.random.PRNGKey(0)).params
    kx, ky = jax.random.split(jax.random.PRNGKey(1))
    x = jax.random.normal(kx, (64, 3))
    y = jax.random.normal(ky, (64, model.target_size))
    # independent reference: each member's mean on the first `count` rows, numpy MSE
    means = np.asarray(jax.vmap(lambda p: model.net.apply(p, x))(params)[0])
    for count in (0, 1, 16, 17, 50, 64):
        sq = (means[:, :count] - np.asarray(y)[:count]) ** 2
        want = sq.mean(axis=(1, 2)) if count else 0.0  # no valid rows: 0, not numpy's NaN
        for chunk in (0, 16, 32):
            got = jax.jit(holdout_mse, static_argnums=(0, 5))(model, params, x, y, count, chunk)
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    # rows past the last chunk that holds a counted row are not evaluated: NaN there is unseen
    poisoned = x.at[32:].set(jnp.nan)
    got = holdout_mse(model, params, poisoned, y, 20, 16)
    want = np.mean((means[:, :20] - np.asarray(y)[:20]) ** 2, axis=(1, 2))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert np.isnan(holdout_mse(model, params, poisoned, y, 20, 0)).all()
    with pytest.raises(ValueError, match="not a multiple of 16"):
        holdout_mse(model, params, x[:40], y[:40], 20, 16)


def test_holdout_chunks_change_the_fit_only_by_rounding():
    """The tiny buffer's 51 holdout slots in chunks of 16 (4 trips) or in one pass: one fit."""
    t = _tiny()
    buf = _tiny_buffer(200)
    state = _jit(t["model"], "init")(jax.random.PRNGKey(0))
    ref, ref_m = t["fit"](state, buf, jax.random.key(7))  # TINY_CFG: one chunk of all 51
    for chunk in (16, 0):
        model = DynamicsEnsemble(dataclasses.replace(TINY_CFG, holdout_chunk=chunk), 2, 1)
        got, m = jax.jit(model.fit)(state, buf, jax.random.key(7))
        chex.assert_trees_all_close(got, ref, atol=1e-6)
        assert int(m["epochs"]) == int(ref_m["epochs"])
        np.testing.assert_allclose(m["holdout_mse"], ref_m["holdout_mse"], rtol=1e-5)


def test_seeds_sharing_the_trip_count_fit_as_each_seed_alone(while_predicates):
    """`fit(..., axis_name)` under a seed vmap: one trip count (the largest) for all seeds.

    Seeds of different data sizes (200 and 120 rows: 11 and 6 minibatches of 16) must each fit
    as they do alone; the smaller one's extra trips are masked steps.
    """
    t = _tiny()
    model = t["model"]
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    states = jax.vmap(model.init)(keys)
    bufs = jax.tree.map(lambda a, b: jnp.stack([a, b]), _tiny_buffer(200), _tiny_buffer(120))
    fit_keys = jax.random.split(jax.random.key(7), 2)

    def shared(state, buf, key):
        return model.fit(state, buf, key, axis_name="s")

    got, m = jax.jit(jax.vmap(shared, axis_name="s"))(states, bufs, fit_keys)
    for i in range(2):
        pick = functools.partial(jax.tree.map, lambda x, i=i: x[i])
        ref, ref_m = t["fit"](pick(states), pick(bufs), fit_keys[i])
        chex.assert_trees_all_close(pick(got), ref, atol=1e-6)
        assert int(m["epochs"][i]) == int(ref_m["epochs"])
        np.testing.assert_allclose(
            m["train_loss_per_member"][i], ref_m["train_loss_per_member"], rtol=1e-5
        )
    assert int(m["num_train"][0]) != int(m["num_train"][1])
    # the loop's steps: the slowest seed's epochs times the larger seed's minibatches, for
    # both seeds; alone, each seed's own epochs times its own minibatches
    bs = model.config.batch_size
    batches = [-(-int(n) // bs) for n in m["num_train"]]
    assert batches[0] > batches[1]
    assert m["loop_steps"].tolist() == [max(m["epochs"].tolist()) * batches[0]] * 2
    for i in range(2):
        pick = functools.partial(jax.tree.map, lambda x, i=i: x[i])
        _, ref_m = t["fit"](pick(states), pick(bufs), fit_keys[i])
        assert int(ref_m["loop_steps"]) == int(ref_m["epochs"]) * batches[i]

    # the predicates' shapes: the epoch loop stays per seed; the holdout loops (before the
    # epochs and in each) and the minibatch loop are shared
    def predicates(fn):
        return while_predicates(
            jax.make_jaxpr(jax.vmap(fn, axis_name="s"))(states, bufs, fit_keys).jaxpr
        )

    assert predicates(shared) == [(), (2,), (), ()]
    assert predicates(model.fit) == [(2,)] * 4


FIVE_SIZES = [200, 120, 256, 90, 160]


def _five_seeds():
    """Five seeds of the sizes FIVE_SIZES for `fit_seeds`, patience 1 and a high cap, so
    their fits stop after different numbers of epochs: (config, model, (states, buffers,
    keys), the plain seed vmap's (states, metrics))."""
    cfg = dataclasses.replace(TINY_CFG, max_epochs=200, patience=1)
    model = DynamicsEnsemble(cfg, 2, 1)
    keys = jax.random.split(jax.random.PRNGKey(0), len(FIVE_SIZES))
    states = jax.vmap(model.init)(keys)
    bufs = jax.tree.map(lambda *x: jnp.stack(x), *[_tiny_buffer(n) for n in FIVE_SIZES])
    fit_keys = jax.random.split(jax.random.key(11), len(FIVE_SIZES))

    def shared(state, buf, key):
        return model.fit(state, buf, key, axis_name="s")

    ref = jax.jit(jax.vmap(shared, axis_name="s"))(states, bufs, fit_keys)
    return cfg, model, (states, bufs, fit_keys), ref


def test_fit_seeds_narrowing_as_seeds_stop_fits_each_seed_as_the_seed_vmap_does(
    while_predicates,
):
    """`model_fit.fit_seeds`: 5 seeds of different data sizes (widths 5, 3, 2, 1), which stop
    after different numbers of epochs, each fit as under the plain seed vmap (and so alone),
    with no batched loop predicate: the epoch loops run per phase, not per seed."""
    from mbpo_jax import model_fit

    cfg, model, (states, bufs, fit_keys), (ref, ref_m) = _five_seeds()
    sizes = FIVE_SIZES
    got, m = jax.jit(functools.partial(model_fit.fit_seeds, model))(states, bufs, fit_keys)
    epochs = m["epochs"].tolist()
    assert epochs == ref_m["epochs"].tolist()
    assert sorted(epochs) == [44, 50, 72, 74, 95]  # every seed stops on its own, apart
    np.testing.assert_array_equal(m["member_epochs"], ref_m["member_epochs"])
    chex.assert_trees_all_close(got, ref, atol=1e-5)
    for name in ("train_loss_per_member", "holdout_mse"):
        np.testing.assert_allclose(m[name], ref_m[name], rtol=1e-5)
    np.testing.assert_array_equal(m["num_train"], ref_m["num_train"])
    # each phase runs its seeds' largest minibatch count: widths 5, 3, 2, 1 over epochs 50,
    # 22, 2 and 21, while the plain vmap runs the 95 epochs at the 15 minibatches of the
    # largest seed (a phase's seeds: those still training, then stopped ones by index)
    batches = [-(-int(n) // cfg.batch_size) for n in m["num_train"]]
    assert (batches, epochs) == ([11, 6, 15, 5, 9], [50, 95, 44, 74, 72])
    steps, done, order = 0, 0, np.arange(len(sizes))
    for width, after in [(5, 3), (3, 2), (2, 1), (1, 0)]:
        running = np.asarray(epochs) > done
        seeds = order[np.argsort(~running, kind="stable")][:width]
        end = sorted(epochs, reverse=True)[after]
        steps += (end - done) * max(batches[i] for i in seeds)
        done = end
    assert steps == 50 * 15 + 22 * 9 + 2 * 6 + 21 * 6 == 1086
    assert m["loop_steps"].tolist() == [steps] * 5
    assert ref_m["loop_steps"].tolist() == [95 * 15] * 5
    jaxpr = jax.make_jaxpr(functools.partial(model_fit.fit_seeds, model))(states, bufs, fit_keys)
    predicates = while_predicates(jaxpr.jaxpr)
    assert predicates and set(predicates) == {()}
    # one epoch loop a phase (widths 5, 3, 2, 1), each holding the minibatch and holdout loops
    assert len(predicates) == 1 + 4 * 3, predicates
    # one seed: a single phase, the plain fit's
    one = functools.partial(jax.tree.map, lambda x: x[:1])
    got1, m1 = jax.jit(functools.partial(model_fit.fit_seeds, model))(
        *map(one, (states, bufs)), fit_keys[:1]
    )
    ref1, r1 = jax.jit(model.fit)(
        *(jax.tree.map(lambda x: x[0], t) for t in (states, bufs)), fit_keys[0]
    )
    assert int(m1["epochs"][0]) == int(r1["epochs"]) == epochs[0]
    assert int(m1["loop_steps"][0]) == int(r1["loop_steps"]) == epochs[0] * batches[0]
    chex.assert_trees_all_close(jax.tree.map(lambda x: x[0], got1), ref1, atol=1e-5)


def test_fit_seeds_with_a_phase_for_every_stop_fits_each_seed_as_the_seed_vmap_does(
    while_predicates,
):
    """`fit_seeds(..., schedule="every")`: the five seeds in phases of widths 5, 4, 3, 2, 1,
    each ending as a seed stops, fit as under the plain seed vmap, in fewer minibatch steps
    than the halving phases' 1,086 (each phase runs its seeds' largest minibatch count)."""
    from mbpo_jax import model_fit

    assert model_fit.phase_widths(8) == [8, 4, 2, 1]
    assert model_fit.phase_widths(8, "every") == [8, 7, 6, 5, 4, 3, 2, 1]
    assert model_fit.phase_widths(1, "every") == model_fit.phase_widths(1) == [1]
    with pytest.raises(ValueError, match=r"phase widths.*'thirds'"):
        model_fit.phase_widths(4, "thirds")
    cfg, model, (states, bufs, fit_keys), (ref, ref_m) = _five_seeds()
    fit = functools.partial(model_fit.fit_seeds, model, schedule="every")
    got, m = jax.jit(fit)(states, bufs, fit_keys)
    epochs = m["epochs"].tolist()
    assert epochs == ref_m["epochs"].tolist() == [50, 95, 44, 74, 72]
    np.testing.assert_array_equal(m["member_epochs"], ref_m["member_epochs"])
    chex.assert_trees_all_close(got, ref, atol=1e-5)
    # the still-training seeds' largest minibatch count over each stretch between two stops
    batches = [-(-int(n) // cfg.batch_size) for n in m["num_train"]]
    ends = sorted(epochs, reverse=True)
    steps, done = 0, 0
    for width in range(5, 0, -1):
        end = ends[width - 1]
        steps += (end - done) * max(b for b, e in zip(batches, epochs, strict=True) if e > done)
        done = end
    assert steps == 44 * 15 + 6 * 11 + 22 * 9 + 2 * 6 + 21 * 6 == 1062
    assert m["loop_steps"].tolist() == [steps] * 5
    predicates = while_predicates(jax.make_jaxpr(fit)(states, bufs, fit_keys).jaxpr)
    assert set(predicates) == {()} and len(predicates) == 1 + 5 * 3, predicates


def test_jit_and_non_jit_agree():
    t = _tiny()
    model = t["model"]
    s, a, s2, r = _system_data(40, seed=3)
    buf = _buffer(s, a, s2, r, capacity=256)
    key = jax.random.key(2)
    state = _jit(model, "init")(jax.random.PRNGKey(1))
    jit_state, jit_m = t["fit"](state, buf, key)
    # Un-jitted call: the set-up runs op by op, the while loops compile on their own. (A fully
    # eager `disable_jit` fit agrees too but compiles every primitive: ~1 min of CI CPU.)
    ref_state, ref_m = model.fit(state, buf, key)
    assert int(jit_m["epochs"]) == int(ref_m["epochs"])
    for x, y in zip(
        jax.tree.leaves(jit_state.params), jax.tree.leaves(ref_state.params), strict=True
    ):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(jit_state.elites, ref_state.elites)
    np.testing.assert_allclose(jit_m["holdout_mse"], ref_m["holdout_mse"], rtol=1e-4)
    # Prediction and sampling fully eager vs jit.
    key = jax.random.key(5)
    p_jit = _jit(model, "predict")(jit_state, s[:8], a[:8])
    n_jit = _jit(model, "step")(jit_state, s[:8], a[:8], key)
    with jax.disable_jit():
        p_eager = model.predict(jit_state, s[:8], a[:8])
        n_eager = model.step(jit_state, s[:8], a[:8], key)
    for x, y in zip(
        jax.tree.leaves((p_jit, n_jit)), jax.tree.leaves((p_eager, n_eager)), strict=True
    ):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)


def test_deterministic_variant_without_reward_with_bootstrap():
    cfg = dataclasses.replace(TINY_CFG, probabilistic=False, learn_reward=False, bootstrap=True)
    model = DynamicsEnsemble(cfg, 2, 1)
    state = _jit(model, "init")(jax.random.PRNGKey(0))
    assert "max_logvar" not in state.params["params"]
    s, a, s2, r = _system_data(256, seed=3)
    state, m = jax.jit(model.fit)(state, _buffer(s, a, s2, r, 256), jax.random.key(0))
    assert np.all(np.isfinite(m["holdout_mse"])) and np.all(m["holdout_mse"] < 1.0)
    mean, lv = _jit(model, "predict")(state, s[:6], a[:6])
    assert mean.shape == lv.shape == (3, 6, 2)
    assert np.all(np.isneginf(lv))  # documented: zero variance
    nxt, rew = _jit(model, "step")(state, s[:6], a[:6], jax.random.key(1), mode="random_elite")
    elite_means = np.asarray(mean[state.elites])
    # No noise: each row equals one elite's mean exactly; reward comes from env.reward_fn.
    assert np.all(np.any(np.all(np.isclose(elite_means, nxt - s[:6], atol=1e-6), -1), 0))
    np.testing.assert_array_equal(rew, np.zeros(6))
