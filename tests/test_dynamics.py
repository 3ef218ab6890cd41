"""Tests of the deep-ensemble dynamics model: config, loss, bounds and prediction.

Its fitting is tested in `tests/test_model_fit.py`.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax import normalizer
from mbpo_jax.dynamics import DynamicsEnsemble, EnsembleConfig, gaussian_nll, mbpo_weight_decays

# Prediction and loss only (no fit), so the training fields keep their defaults.
TINY_CFG = EnsembleConfig(num_members=3, num_elites=2, hidden_sizes=(8,), weight_decays=None)
_JIT = {}


def _jit(model, name):
    """One cached jitted method per (model, name), so each program compiles once per module."""
    key = (model, name)
    if key not in _JIT:
        _JIT[key] = jax.jit(
            getattr(model, name), static_argnames=("mode",) if name == "step" else ()
        )
    return _JIT[key]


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
