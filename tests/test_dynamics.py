"""Tests of the deep-ensemble dynamics model.

Few distinct configs on purpose: each `fit` program costs seconds of CPU compile, so one fitted
probabilistic model (module fixture) serves several tests and a tiny config the rest.
"""

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax import normalizer, replay
from mbpo_jax.dynamics import DynamicsEnsemble, EnsembleConfig, gaussian_nll, mbpo_weight_decays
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
_JIT = {}


def _jit(model, name):
    """One cached jitted method per (model, name), so each program compiles once per module."""
    key = (model, name)
    if key not in _JIT:
        _JIT[key] = jax.jit(
            getattr(model, name), static_argnames=("mode",) if name == "step" else ()
        )
    return _JIT[key]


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


# ----------------------------------------------------------------------------- config


def test_config_defaults_and_validate():
    c = EnsembleConfig()
    c.validate()
    assert (c.num_members, c.num_elites, c.hidden_sizes) == (7, 5, (200,) * 4)
    assert c.layer_weight_decays == mbpo_weight_decays(4) == (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
    bad = {
        "num_elites": {"num_elites": 8},
        "weight_decays": {"hidden_sizes": (8, 8)},
        "holdout_ratio": {"holdout_ratio": 1.0},
        "activation": {"activation": "swishy"},
        "patience": {"patience": 0},
        "steps_per_trip": {"steps_per_trip": 0},
    }
    for field, kw in bad.items():
        with pytest.raises(ValueError, match=field):
            dataclasses.replace(c, **kw).validate()
    with pytest.raises(ValueError, match="num_members"):
        DynamicsEnsemble(dataclasses.replace(c, num_members=0), 2, 1)
    hash(DynamicsEnsemble(c, 2, 1))  # static under jit


# ----------------------------------------------------------------------------- loss


def test_gaussian_nll_matches_numpy():
    rng = np.random.default_rng(0)
    m, lv, t = (rng.normal(size=(7, 5)).astype(np.float32) for _ in range(3))
    ref = np.mean(0.5 * ((t - m) ** 2 / np.exp(lv) + lv + np.log(2 * np.pi)))
    np.testing.assert_allclose(gaussian_nll(m, lv, t), ref, rtol=1e-5)


def _np_softplus(x):
    return np.logaddexp(0.0, x)


def test_member_loss_matches_independent_numpy():
    model = DynamicsEnsemble(
        dataclasses.replace(TINY_CFG, hidden_sizes=(5, 4), weight_decays=(0.1, 0.2, 0.3)), 2, 1
    )
    state = _jit(model, "init")(jax.random.PRNGKey(4))
    member = jax.tree.map(lambda p: np.asarray(p[1]), state.params)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(9, 3)).astype(np.float32)
    y = rng.normal(size=(9, 3)).astype(np.float32)
    w = (rng.uniform(size=9) < 0.7).astype(np.float32)

    p = member["params"]
    h = x
    for name in ("hidden_0", "hidden_1"):
        h = h @ p[name]["kernel"] + p[name]["bias"]
        h = h / (1.0 + np.exp(-h))  # silu
    out = h @ p["out"]["kernel"] + p["out"]["bias"]
    mu, raw = out[:, :3], out[:, 3:]
    hi, lo = p["max_logvar"], p["min_logvar"]
    lv = hi - _np_softplus(hi - raw)
    lv = lo + _np_softplus(lv - lo)
    per_row = np.mean((mu - y) ** 2 * np.exp(-lv) + lv, axis=1)
    data = np.sum(w * per_row) / np.sum(w)
    decay = sum(
        c * 0.5 * np.sum(p[n]["kernel"] ** 2)
        for c, n in zip((0.1, 0.2, 0.3), ("hidden_0", "hidden_1", "out"), strict=True)
    )
    total = data + 0.01 * (hi.sum() - lo.sum()) + decay

    got_total, got_data = jax.jit(model.member_loss)(member, x, y, w)
    np.testing.assert_allclose(got_data, data, rtol=1e-4)
    np.testing.assert_allclose(got_total, total, rtol=1e-4)
    # MBPO's data term is 2 * NLL - log(2 pi) on the valid rows.
    keep = w > 0
    nll = gaussian_nll(mu[keep], lv[keep], y[keep])
    np.testing.assert_allclose(2 * nll - np.log(2 * np.pi), data, rtol=1e-4)


def test_logvar_within_bounds_even_for_extreme_outputs():
    model = DynamicsEnsemble(TINY_CFG, 2, 1)
    state = _jit(model, "init")(jax.random.PRNGKey(0))
    params = state.params
    out = params["params"]["out"]
    params["params"]["out"] = {"kernel": out["kernel"] * 1e3, "bias": out["bias"]}
    state = state.replace(params=params)
    x = jax.random.normal(jax.random.key(0), (500, 3)) * 30.0
    _, lv = _jit(model, "predict")(state, x[:, :2], x[:, 2:])  # identity normalisers
    hi = params["params"]["max_logvar"][:, None, :]
    lo = params["params"]["min_logvar"][:, None, :]
    assert np.all(np.isfinite(lv))
    # Soft bounds: the upper one can be exceeded by softplus(hi - lo) - (hi - lo) ~ 3e-5.
    assert np.all(lv <= hi + 1e-4) and np.all(lv >= lo - 1e-4)
    assert float(lv.max()) > 0.0 and float(lv.min()) < -9.0  # both bounds are actually reached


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
            got = jax.jit(model._holdout_mse, static_argnums=4)(params, x, y, count, chunk)
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    # rows past the last chunk that holds a counted row are not evaluated: NaN there is unseen
    poisoned = x.at[32:].set(jnp.nan)
    got = model._holdout_mse(params, poisoned, y, 20, 16)
    want = np.mean((means[:, :20] - np.asarray(y)[:20]) ** 2, axis=(1, 2))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert np.isnan(model._holdout_mse(params, poisoned, y, 20, 0)).all()
    with pytest.raises(ValueError, match="not a multiple of 16"):
        model._holdout_mse(params, x[:40], y[:40], 20, 16)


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


def test_seeds_sharing_the_trip_count_fit_as_each_seed_alone():
    """`fit(..., axis_name)` under a seed vmap: one trip count (the largest) for all seeds.

    Seeds of different data sizes (200 and 120 rows: 10 and 6 minibatches of 16) must each fit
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

    # the predicates' shapes: the epoch loop stays per seed; the holdout loops (before the
    # epochs and in each) and the minibatch loop are shared
    def predicates(fn):
        jaxpr = jax.make_jaxpr(jax.vmap(fn, axis_name="s"))(states, bufs, fit_keys).jaxpr
        found = []

        def walk(j):
            for eqn in j.eqns:
                if eqn.primitive.name == "while":
                    found.append(eqn.params["cond_jaxpr"].jaxpr.outvars[0].aval.shape)
                for value in eqn.params.values():
                    for sub in value if isinstance(value, tuple) else (value,):
                        sub = getattr(sub, "jaxpr", sub)  # a ClosedJaxpr's own jaxpr
                        if hasattr(sub, "eqns"):
                            walk(sub)

        walk(jaxpr)
        return found

    assert predicates(shared) == [(), (2,), (), ()]
    assert predicates(model.fit) == [(2,)] * 4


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


# ----------------------------------------------------------------------------- prediction


def _marked_state(model, elites):
    """State where member m predicts delta = reward = m with tiny noise (normalisers identity)."""
    state = _jit(model, "init")(jax.random.PRNGKey(0))
    p = state.params["params"]
    m_count = model.config.num_members
    t_size = model.target_size
    members = jnp.arange(m_count, dtype=jnp.float32)[:, None]
    bias = jnp.concatenate([jnp.tile(members, (1, t_size)), jnp.full((m_count, t_size), -50.0)], 1)
    p["out"] = {"kernel": jnp.zeros_like(p["out"]["kernel"]), "bias": bias}
    return state.replace(params={"params": p}, elites=jnp.asarray(elites, jnp.int32))


def test_random_elite_draws_every_elite_equally_often():
    cfg = dataclasses.replace(TINY_CFG, num_members=5, num_elites=3)
    model = DynamicsEnsemble(cfg, 2, 1)
    state = _marked_state(model, elites=[4, 1, 2])
    n = 30_000
    obs = jnp.zeros((n, 2))
    nxt, rew = _jit(model, "step")(state, obs, jnp.zeros((n, 1)), jax.random.key(3))
    drawn = np.rint(np.asarray(rew)).astype(int)
    np.testing.assert_array_equal(drawn, np.rint(np.asarray(nxt[:, 0])).astype(int))
    counts = np.bincount(drawn, minlength=5)
    assert counts[0] == counts[3] == 0  # non-elites never drawn
    # Binomial sd = sqrt(n / 3 * 2 / 3) ~ 82: a 600-row band is > 7 sd.
    assert np.all(np.abs(counts[[4, 1, 2]] - n / 3) < 600), counts
    assert 0 < float(jnp.std(nxt[:, 0] - jnp.rint(nxt[:, 0]))) < 0.02  # noise is sampled


STRAT_CFG = dataclasses.replace(TINY_CFG, num_members=5, num_elites=3)
STRAT_ELITES = (4, 1, 2)


def _random_state(model, seed=0, elites=STRAT_ELITES):
    """Random-init members (distinct predictions), the given elites, non-identity normalisers."""
    state = _jit(model, "init")(jax.random.PRNGKey(seed))
    i, t = model.input_size, model.target_size
    return state.replace(
        elites=jnp.asarray(elites, jnp.int32),
        input_stats=normalizer.NormalizerState(
            mean=jnp.linspace(-0.5, 0.5, i), var=jnp.linspace(0.5, 2.0, i), count=jnp.float32(9)
        ),
        target_stats=normalizer.NormalizerState(
            mean=jnp.linspace(0.1, 0.3, t), var=jnp.linspace(0.2, 0.4, t), count=jnp.float32(9)
        ),
    )


def _stratified_members(model, state, obs, act, key):
    """Member used by every row of a "stratified_elite" step, recovered independently.

    Every member's Gaussian sample is rebuilt from `predict` (all M members, one pass over all
    rows) and the noise `step` draws from `key`; each row must match exactly one member.
    """
    nxt, rew = _jit(model, "step")(state, obs, act, key, mode="stratified_elite")
    assert nxt.shape == obs.shape and rew.shape == obs.shape[:-1]
    assert nxt.dtype == rew.dtype == jnp.float32
    out = np.asarray(nxt - obs)
    if model.config.learn_reward:
        out = np.concatenate([out, np.asarray(rew)[..., None]], -1)
    else:
        np.testing.assert_array_equal(rew, np.zeros(obs.shape[:-1]))
    mean, lv = (np.asarray(v) for v in _jit(model, "predict")(state, obs, act))
    noise = np.asarray(jax.random.normal(jax.random.split(key)[1], mean.shape[1:]))
    cand = mean + np.exp(0.5 * lv) * noise  # [M, ..., T]
    err = np.max(np.abs(cand - out[None]), axis=-1)  # [M, ...]
    match = err < 1e-4
    assert np.all(match.sum(0) == 1), err  # (a) exactly one member's sample per row
    assert np.all(np.sort(err, axis=0)[1] > 1e-3)  # unambiguous: the others are far off
    return np.argmax(match, axis=0)


def test_stratified_elite_rows_use_their_own_elite_with_equal_counts():
    model = DynamicsEnsemble(STRAT_CFG, 2, 1)
    state = _random_state(model)
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.uniform(-1, 1, (30, 2)), jnp.float32)
    act = jnp.asarray(rng.uniform(-1, 1, (30, 1)), jnp.float32)
    key = jax.random.key(7)
    # N = 30 divisible by B = 3: exactly N / B rows per elite, non-elites never used.
    members = _stratified_members(model, state, obs, act, key)
    assert np.isin(members, STRAT_ELITES).all()  # (c)
    np.testing.assert_array_equal(np.bincount(members, minlength=5)[list(STRAT_ELITES)], 10)
    # (d) same key -> same result; another key -> another assignment.
    again = _jit(model, "step")(state, obs, act, key, mode="stratified_elite")
    first = _jit(model, "step")(state, obs, act, key, mode="stratified_elite")
    for x, y in zip(again, first, strict=True):
        np.testing.assert_array_equal(x, y)
    other = _stratified_members(model, state, obs, act, jax.random.key(8))
    assert (other != members).any()
    np.testing.assert_array_equal(np.bincount(other, minlength=5)[list(STRAT_ELITES)], 10)


def test_stratified_elite_leading_axes_and_deterministic_model():
    model = DynamicsEnsemble(STRAT_CFG, 2, 1)
    state = _random_state(model, seed=1)
    rng = np.random.default_rng(1)
    obs = jnp.asarray(rng.uniform(-1, 1, (2, 7, 2)), jnp.float32)
    act = jnp.asarray(rng.uniform(-1, 1, (2, 7, 1)), jnp.float32)
    members = _stratified_members(model, state, obs, act, jax.random.key(0))
    assert members.shape == (2, 7)
    # N = 14 not divisible by B = 3: 15 slots of 5 per elite, 1 padding -> counts 5, 5, 4.
    np.testing.assert_array_equal(
        np.sort(np.bincount(members.ravel(), minlength=5)), [0, 0, 4, 5, 5]
    )
    assert np.isin(members, STRAT_ELITES).all()
    # Deterministic model without reward head (the config of the test above, so its init is
    # compiled once): each row is one elite's mean, zero reward; 3 members, elites 2 and 0.
    cfg = dataclasses.replace(TINY_CFG, probabilistic=False, learn_reward=False, bootstrap=True)
    det = DynamicsEnsemble(cfg, 2, 1)
    state = _random_state(det, elites=(2, 0))
    members = _stratified_members(det, state, obs, act, jax.random.key(0))
    np.testing.assert_array_equal(np.bincount(members.ravel(), minlength=3), [7, 0, 7])


def test_stratified_elite_each_row_draws_each_elite_uniformly():
    model = DynamicsEnsemble(STRAT_CFG, 2, 1)
    state = _marked_state(model, elites=STRAT_ELITES)  # member m predicts reward ~ m
    n, k = 10, 3000
    obs, act = jnp.zeros((n, 2)), jnp.zeros((n, 1))
    step = jax.jit(
        jax.vmap(lambda key: model.step(state, obs, act, key, mode="stratified_elite")[1])
    )
    drawn = np.rint(np.asarray(step(jax.random.split(jax.random.key(0), k)))).astype(int)
    counts = np.stack([np.bincount(row, minlength=5) for row in drawn.T])  # [N, M] over keys
    assert np.all(counts[:, [0, 3]] == 0)
    # Per row, Binomial(k, 1/3): sd ~ 26, a 150 band is ~6 sd.
    assert np.all(np.abs(counts[:, list(STRAT_ELITES)] - k / 3) < 150), counts
    # Within each call: 12 slots of 4 per elite, 2 padding -> 2..4 rows per elite.
    per_call = np.stack([np.bincount(row, minlength=5) for row in drawn])  # [K, M]
    assert np.all((per_call[:, list(STRAT_ELITES)] >= 2) & (per_call[:, list(STRAT_ELITES)] <= 4))


def test_member_and_mean_modes_and_shapes():
    cfg = dataclasses.replace(TINY_CFG, num_members=5, num_elites=3)
    model = DynamicsEnsemble(cfg, 2, 1)
    state = _marked_state(model, elites=[4, 1, 2])
    obs = jnp.ones((6, 2))
    act = jnp.zeros((6, 1))
    idx = jnp.array([0, 1, 2, 3, 4, 0])
    step = _jit(model, "step")
    nxt, rew = step(state, obs, act, jax.random.key(0), mode="member", member_idx=idx)
    assert nxt.shape == (6, 2) and rew.shape == (6,)
    assert nxt.dtype == rew.dtype == jnp.float32
    np.testing.assert_allclose(rew, idx, atol=0.05)
    np.testing.assert_allclose(nxt, obs + idx[:, None], atol=0.05)
    nxt, rew = step(state, obs, act, jax.random.key(0), mode="mean")
    np.testing.assert_allclose(rew, np.full(6, 7 / 3), rtol=1e-6)  # mean of elites 4, 1, 2
    mean, lv = _jit(model, "predict")(state, obs, act)
    assert mean.shape == lv.shape == (5, 6, 3)
    np.testing.assert_allclose(mean[:, 0, 2], np.arange(5), atol=1e-6)
    assert _jit(model, "disagreement")(state, obs, act).shape == (6,)
    # Leading batch axes pass through.
    nxt, rew = step(state, jnp.ones((2, 3, 2)), jnp.zeros((2, 3, 1)), jax.random.key(1))
    assert nxt.shape == (2, 3, 2) and rew.shape == (2, 3)
    with pytest.raises(ValueError, match="member_idx"):
        model.step(state, obs, act, jax.random.key(0), mode="member")
    with pytest.raises(ValueError, match="mode"):
        model.step(state, obs, act, jax.random.key(0), mode="ts1")


def test_predict_denormalises_with_target_stats():
    model = DynamicsEnsemble(TINY_CFG, 2, 1)
    state = _marked_state(model, elites=[0, 1])
    stats = normalizer.NormalizerState(
        mean=jnp.array([1.0, 2.0, 3.0]), var=jnp.array([4.0, 9.0, 16.0]), count=jnp.float32(10)
    )
    state = state.replace(target_stats=stats)
    mean, lv = _jit(model, "predict")(state, jnp.zeros((1, 2)), jnp.zeros((1, 1)))
    np.testing.assert_allclose(mean[2, 0], 2.0 * np.array([2.0, 3.0, 4.0]) + [1.0, 2.0, 3.0])
    raw = lv[2, 0] - 2.0 * np.log([2.0, 3.0, 4.0])
    np.testing.assert_allclose(raw, raw[0], rtol=1e-5)  # same normalised logvar in every dim
