"""Fitting the dynamics ensemble to convergence on D_env, in one compiled program.

The "D_env -> ensemble training" step of MBPO's flow (papers/001, section II-A "Dynamics model";
Janner et al. 2019, MBPO, appendix C; MBRL-Lib's `ModelTrainer`): a fresh random holdout split,
normalisers refit on the training split, shuffled minibatch epochs for every member at once,
per-member early stopping on the holdout MSE with a best snapshot per member, and elites by
holdout MSE. Every loop is a `lax.while_loop` over trip counts that depend on the traced buffer
size, so the cost grows with the data and the program never changes.

The model itself (network, loss, prediction) is `mbpo_jax/dynamics.py`; `DynamicsEnsemble.fit`
calls `fit` here, and the benchmarks call `sgd_step` (the fit's inner step) directly.
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from mbpo_jax import normalizer, shuffle
from mbpo_jax.replay import ReplayBuffer

if TYPE_CHECKING:  # dynamics.py imports this module
    from mbpo_jax.dynamics import DynamicsEnsemble, EnsembleState

PRNGKey = jax.Array
Params = Any


def _masked_permutation(key: PRNGKey, n: jax.Array, length: int) -> jax.Array:
    """int32 [length]: entries [0, n) are a uniform random permutation of 0..n-1."""
    u = jax.random.uniform(key, (length,))
    u = jnp.where(jnp.arange(length) < n, u, 2.0)
    return jnp.argsort(u).astype(jnp.int32)


def _select_members(mask: jax.Array, new: Any, old: Any) -> Any:
    """Per-member `where` over stacked pytrees; mask bool [M]."""

    def sel(a, b):
        return jnp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(sel, new, old)


def holdout_rows(model: DynamicsEnsemble, capacity: int) -> int:
    """Static number H of holdout slots (>= 1) for a buffer of `capacity` rows."""
    c = model.config
    return max(1, min(c.max_holdout, math.floor(capacity * c.holdout_ratio)))


def _mse(
    model: DynamicsEnsemble, params: Params, x: jax.Array, y: jax.Array, weights: jax.Array
) -> jax.Array:
    """float32 [M] weighted MSE of every member's mean on normalised data x [N, I], y [N, T]."""
    mean, _ = jax.vmap(lambda p: model.net.apply(p, x))(params)
    per_row = jnp.mean(jnp.square(mean - y), axis=-1)
    return jnp.sum(per_row * weights, axis=-1) / jnp.maximum(jnp.sum(weights), 1.0)


def holdout_mse(
    model: DynamicsEnsemble,
    params: Params,
    x: jax.Array,
    y: jax.Array,
    count: jax.Array,
    chunk: int,
    axis_name: str | None = None,
) -> jax.Array:
    """float32 [M] MSE of every member's mean on the first `count` rows of x [H, I], y [H, T].

    With chunk = K > 0, H must be a multiple of K (`fit` pads it) and the rows are
    evaluated K at a time, ceil(count / K) chunks (the largest over `axis_name`'s seeds
    when given, so the loop's predicate is not batched): rows past the last chunk that
    holds one of the `count` rows cost nothing. K = 0: all H rows in one pass. `model` is the
    `DynamicsEnsemble` whose members `params` stacks.
    """
    if chunk == 0:
        return _mse(model, params, x, y, (jnp.arange(x.shape[0]) < count).astype(jnp.float32))
    if x.shape[0] % chunk:
        raise ValueError(f"holdout rows {x.shape[0]} are not a multiple of {chunk}")
    trips = (count + chunk - 1) // chunk
    if axis_name is not None:
        trips = jax.lax.pmax(trips, axis_name)

    def body(carry):
        i, total = carry
        xb = jax.lax.dynamic_slice_in_dim(x, i * chunk, chunk)
        yb = jax.lax.dynamic_slice_in_dim(y, i * chunk, chunk)
        mean, _ = jax.vmap(lambda p: model.net.apply(p, xb))(params)
        per_row = jnp.mean(jnp.square(mean - yb), axis=-1)  # [M, chunk]
        w = (i * chunk + jnp.arange(chunk) < count).astype(jnp.float32)
        return i + 1, total + per_row @ w

    init = (jnp.zeros_like(trips), jnp.zeros((model.config.num_members,), jnp.float32))
    _, total = jax.lax.while_loop(lambda c: c[0] < trips, body, init)
    return total / jnp.maximum(count, 1).astype(jnp.float32)


def sgd_step(
    model: DynamicsEnsemble,
    params: Params,
    opt_state: optax.OptState,
    active: jax.Array,
    x: jax.Array,
    y: jax.Array,
    weights: jax.Array,
) -> tuple[Params, optax.OptState, jax.Array]:
    """One Adam step of every member on its own minibatch (vmapped over members).

    Args:
        model: the DynamicsEnsemble.
        params, opt_state: stacked over [M].
        active: bool [M]; inactive (early-stopped) members are left unchanged.
        x: [M, N, O + A] normalised inputs, y: [M, N, T] normalised targets.
        weights: [N] row weights shared by the members (padding of the last batch).

    Returns:
        (params, opt_state, data loss [M]).
    """
    opt = model.optimizer

    def one(p, o, xb, yb):
        (_, data), g = jax.value_and_grad(model.member_loss, has_aux=True)(p, xb, yb, weights)
        updates, o = opt.update(g, o, p)
        return optax.apply_updates(p, updates), o, data

    if not model.config.moments_barrier:
        new_p, new_o, data = jax.vmap(one)(params, opt_state, x, y)
        return (
            _select_members(active, new_p, params),
            _select_members(active, new_o, opt_state),
            data,
        )
    # `EnsembleConfig.moments_barrier`: the moments first, written once, then the step read
    # from them (the parameter update above goes unused, and XLA drops it)
    _, new_o, data = jax.vmap(one)(params, opt_state, x, y)
    new_o = jax.lax.optimization_barrier(_select_members(active, new_o, opt_state))
    steps = jax.vmap(model.adam_updates)(new_o, params)
    return _select_members(active, optax.apply_updates(params, steps), params), new_o, data


# ----------------------------------------------------------------- fit


class _FitData(NamedTuple):
    """One seed's read-only inputs to the fit's epochs (capacity C, holdout slots H)."""

    xn: jax.Array  # [C, I] normalised inputs
    yn: jax.Array  # [C, T] normalised targets
    pool: jax.Array  # int32 [M, C] each member's training rows
    n_train: jax.Array  # int32 scalar
    n_batches: jax.Array  # int32 scalar, ceil(n_train / batch_size)
    n_trips: jax.Array  # int32 scalar, this seed's own trips of `steps_per_trip` minibatches
    xh: jax.Array  # [H', I] holdout inputs, H' = H padded to whole chunks
    yh: jax.Array  # [H', T]
    hold_count: jax.Array  # int32 scalar, valid holdout rows
    n_hold: jax.Array  # int32 scalar
    in_stats: normalizer.NormalizerState
    tgt_stats: normalizer.NormalizerState


class _FitCarry(NamedTuple):
    """The epoch loop's state (Step 4 of `fit`); member arrays are [M, ...]."""

    epoch: jax.Array
    key: PRNGKey
    params: Params
    opt_state: optax.OptState
    best: Params
    best_mse: jax.Array
    active: jax.Array
    since: jax.Array
    loss: jax.Array
    m_epochs: jax.Array


def _prepare(
    model: DynamicsEnsemble,
    state: EnsembleState,
    buffer: ReplayBuffer,
    key: PRNGKey,
    axis_name: str | None,
) -> tuple[_FitData, _FitCarry]:
    """Steps 1-2 of `fit` (split, normalisers, index pools) and the epoch loop's first carry."""
    c = model.config
    m_count = c.num_members
    cap = buffer.capacity
    if cap >= 2**30:
        raise ValueError(f"fit needs a buffer capacity below 2**30 rows, got {cap}")
    size = jnp.asarray(buffer.size, jnp.int32)
    data = buffer.data
    x = model.inputs(data.obs, data.action)  # [C, I]
    y = model.targets(data.obs, data.reward, data.next_obs)  # [C, T]
    k_split, k_boot, k_loop = jax.random.split(key, 3)
    rows = jnp.arange(cap, dtype=jnp.int32)

    # 1. Holdout split (MBPO: min(int(n * ratio), 5000) rows, fresh every fit).
    perm = _masked_permutation(k_split, size, cap)
    n_hold = jnp.minimum(
        jnp.floor(size.astype(jnp.float32) * c.holdout_ratio).astype(jnp.int32),
        c.max_holdout,
    )
    n_train = size - n_hold
    train_valid = rows < n_train
    train_idx = jnp.take(perm, n_hold + rows, mode="clip")  # [C], valid where train_valid
    scatter_at = jnp.where(train_valid, train_idx, cap)  # out of range -> dropped
    train_mask = jnp.zeros((cap,), bool).at[scatter_at].set(True, mode="drop")

    # 2. Normalisers on the training split (MBPO fits its scaler on the train inputs).
    in_stats = normalizer.fit(x, mask=train_mask)
    tgt_stats = normalizer.fit(y, mask=train_mask)
    xn = normalizer.normalize(in_stats, x)
    yn = normalizer.normalize(tgt_stats, y)

    h_rows = holdout_rows(model, cap)
    hold_idx = perm[:h_rows]  # training rows when n_hold == 0
    hold_count = jnp.where(n_hold > 0, n_hold, jnp.minimum(n_train, h_rows))
    chunk = min(c.holdout_chunk, h_rows)
    if chunk:  # padded to whole chunks; the pad rows are never counted
        hold_idx = jnp.pad(hold_idx, (0, -h_rows % chunk))

    # Per-member index pools: the training rows, or a bootstrap resample of them.
    if c.bootstrap:
        draw = jax.random.randint(k_boot, (m_count, cap), 0, jnp.maximum(n_train, 1))
        pool = train_idx[draw]
    else:
        pool = jnp.broadcast_to(train_idx, (m_count, cap))
    n_batches = (n_train + c.batch_size - 1) // c.batch_size
    d = _FitData(
        xn=xn,
        yn=yn,
        pool=pool,
        n_train=n_train,
        n_batches=n_batches,
        n_trips=(n_batches + c.steps_per_trip - 1) // c.steps_per_trip,
        xh=xn[hold_idx],
        yh=yn[hold_idx],
        hold_count=hold_count,
        n_hold=n_hold,
        in_stats=in_stats,
        tgt_stats=tgt_stats,
    )
    carry = _FitCarry(
        epoch=jnp.int32(0),
        key=k_loop,
        params=state.params,
        opt_state=state.opt_state,
        best=state.params,
        best_mse=_hold_mse(model, d, state.params, axis_name),
        active=jnp.ones((m_count,), bool),
        since=jnp.zeros((m_count,), jnp.int32),
        loss=jnp.zeros((m_count,), jnp.float32),
        m_epochs=jnp.zeros((m_count,), jnp.int32),
    )
    return d, carry


def _hold_mse(
    model: DynamicsEnsemble, d: _FitData, params: Params, axis_name: str | None
) -> jax.Array:
    """float32 [M] holdout MSE of `params` (`holdout_mse`). `d.xh` holds whole chunks, so the
    smaller of `holdout_chunk` and its rows is the chunk `_prepare` padded to."""
    chunk = min(model.config.holdout_chunk, d.xh.shape[0])
    return holdout_mse(model, params, d.xh, d.yh, d.hold_count, chunk, axis_name)


def _shared_trips(d: _FitData, axis_name: str | None) -> jax.Array:
    """The minibatch loop's trip count: the seed's own, or the largest over `axis_name`."""
    return d.n_trips if axis_name is None else jax.lax.pmax(d.n_trips, axis_name)


def _running(model: DynamicsEnsemble, carry: _FitCarry) -> jax.Array:
    """bool [...]: the epoch loop goes on (Step 4 of `fit`) for a carry with any leading axes."""
    return (carry.epoch < model.config.max_epochs) & jnp.any(carry.active, axis=-1)


def _epoch(
    model: DynamicsEnsemble, d: _FitData, carry: _FitCarry, axis_name: str | None
) -> _FitCarry:
    """Steps 3-4 of `fit` for one epoch: minibatch steps, holdout MSE, snapshots, stopping."""
    c = model.config
    m_count, bs, spt = c.num_members, c.batch_size, c.steps_per_trip
    n_pos = jnp.maximum(d.n_train, 1)
    n_trips = _shared_trips(d, axis_name)
    key, k = jax.random.split(carry.key)
    active = carry.active
    # Per-member epoch orders (mbpo_jax/shuffle.py): the affine bijection j -> (a j + b)
    # mod n_train over the pool, a fresh (a, b) per member and epoch, so no epoch sorts the
    # capacity. The pool is already in uniform random order: `train_idx` comes from the
    # holdout split's uniform permutation, a bootstrap pool is i.i.d. draws from it.
    base, offsets, stride = shuffle.affine_orders(k, d.n_train, (m_count,), bs, d.pool.shape[1] + 1)

    def step(inner, b):
        params, opt_state, loss_sum, base = inner
        start = b * bs
        pos = (base[:, None] + offsets) % n_pos  # [M, bs]
        bidx = jnp.take_along_axis(d.pool, pos, axis=1)  # [M, bs]
        w = ((start + jnp.arange(bs)) < d.n_train).astype(jnp.float32)
        real = b < d.n_batches  # steps past the epoch's last minibatch change nothing
        params, opt_state, loss = sgd_step(
            model, params, opt_state, active & real, d.xn[bidx], d.yn[bidx], w
        )
        inner = (params, opt_state, loss_sum + jnp.where(real, loss, 0.0))
        return (*inner, (base + stride) % n_pos), None

    def body(trip_carry):
        t, *inner = trip_carry
        inner, _ = jax.lax.scan(step, tuple(inner), t * spt + jnp.arange(spt))
        return t + 1, *inner

    init = (jnp.int32(0), carry.params, carry.opt_state, jnp.zeros((m_count,), jnp.float32), base)
    _, params, opt_state, loss_sum, _ = jax.lax.while_loop(lambda t: t[0] < n_trips, body, init)
    epoch_loss = loss_sum / jnp.maximum(d.n_batches, 1).astype(jnp.float32)
    loss = jnp.where(active, epoch_loss, carry.loss)
    m_epochs = carry.m_epochs + active.astype(jnp.int32)
    mse = _hold_mse(model, d, params, axis_name)
    # MBPO `_save_best`: relative improvement (best - mse) / best > threshold.
    improved = active & ((carry.best_mse - mse) > c.improvement_threshold * carry.best_mse)
    since = jnp.where(improved, 0, carry.since + active.astype(jnp.int32))
    return _FitCarry(
        epoch=carry.epoch + 1,
        key=key,
        params=params,
        opt_state=opt_state,
        best=_select_members(improved, params, carry.best),
        best_mse=jnp.where(improved, mse, carry.best_mse),
        active=active & (since < c.patience),
        since=since,
        loss=loss,
        m_epochs=m_epochs,
    )


def _finish(
    model: DynamicsEnsemble,
    state: EnsembleState,
    d: _FitData,
    carry: _FitCarry,
    loop_steps: jax.Array,
) -> tuple[EnsembleState, dict[str, jax.Array]]:
    """Step 5 of `fit`: the snapshots restored, elites by holdout MSE, the metrics."""
    elites = jnp.argsort(carry.best_mse)[: model.config.num_elites].astype(jnp.int32)
    new_state = state.replace(
        params=carry.best,
        opt_state=carry.opt_state,
        input_stats=d.in_stats,
        target_stats=d.tgt_stats,
        elites=elites,
        holdout_mse=carry.best_mse,
    )
    metrics = {
        "train_loss": jnp.mean(carry.loss),
        "train_loss_per_member": carry.loss,
        "holdout_mse": carry.best_mse,
        "epochs": carry.epoch,
        "member_epochs": carry.m_epochs,
        "loop_steps": loop_steps,
        "num_train": d.n_train,
        "num_holdout": d.n_hold,
    }
    return new_state, metrics


def fit(
    model: DynamicsEnsemble,
    state: EnsembleState,
    buffer: ReplayBuffer,
    key: PRNGKey,
    axis_name: str | None = None,
) -> tuple[EnsembleState, dict[str, jax.Array]]:
    """Trains every member to convergence on the valid rows of `buffer`, in one program.

    Training continues from `state.params` and `state.opt_state` (as MBPO does between
    fits). Steps (MBPO appendix C / MBRL-Lib `ModelTrainer`):

    1. Random split of the `buffer.size` valid rows: n_hold = min(floor(size *
       holdout_ratio), max_holdout) holdout rows, the rest train. If n_hold = 0 the
       holdout MSE is measured on (up to H) training rows instead.
    2. Input and target normalisers refit on the training split.
    3. Epochs: each member visits its training rows (its bootstrap resample if
       `bootstrap`) in its own random order, a fresh one every epoch (an affine bijection
       over the holdout split's uniform shuffle, `mbpo_jax/shuffle.py`), in minibatches of
       `batch_size` rows (the last one partial, masked) -> one Adam step per minibatch for
       all members at once, taken `steps_per_trip` at a time.
    4. After each epoch, holdout MSE per member (normalised targets, all T dims; only the
       holdout's `holdout_chunk`-row chunks that hold valid rows are evaluated). A member
       whose MSE improved by more than `improvement_threshold` relative to its best keeps a
       snapshot; after `patience` epochs without such an improvement it stops training.
       The best starts at the MSE of the incoming params, so a fit never makes a member
       worse on the holdout. The loop ends when every member has stopped or after
       `max_epochs` epochs.
    5. Each member is restored to its snapshot; elites = argsort(holdout MSE)[:B].

    The loops are `lax.while_loop`s over traced trip counts (epochs, ceil(n_train /
    batch_size / steps_per_trip) trips of minibatches): compute scales with the current
    size. Only the holdout split sorts the full capacity C, once per fit; an epoch adds
    O(M * batch_size) index work per minibatch.

    Args:
        model: the DynamicsEnsemble (its config sets the sizes, counts and rates above).
        state: current EnsembleState.
        buffer: D_env; rows [0, buffer.size) are used, `terminal` is ignored.
        key: PRNG key.
        axis_name: the name of a `vmap` axis over seeds that this fit runs under, or None.
            Given, the seeds share one minibatch-loop trip count (their largest; a seed
            with fewer minibatches takes masked steps that change nothing), and one
            holdout-loop trip count, so those loops' predicates are not batched. A batched
            predicate makes XLA select every loop-carried buffer (parameters and Adam
            moments of every seed) between its old and new value at each trip. Same
            results either way.

    Returns:
        (new state, metrics) with metrics
          train_loss: float32 scalar, mean over members of the data loss of each member's
              last training epoch (NLL form or MSE, see `member_loss`);
          train_loss_per_member: float32 [M];
          holdout_mse: float32 [M] of the kept snapshots (normalised targets);
          epochs: int32 scalar, epochs run;
          member_epochs: int32 [M], epochs each member trained;
          loop_steps: int32 scalar, minibatch steps the compiled loop ran, masked ones
              included (epochs x trips x steps_per_trip). Given `axis_name`, the shared
              loops' count, which every seed runs: the most epochs of any seed times the
              shared trips. What a fit costs under the seed vmap, where the slowest seed's
              epochs set the work (the epoch loop runs until every seed has stopped);
          num_train, num_holdout: int32 scalars.
    """
    d, carry = _prepare(model, state, buffer, key, axis_name)
    carry = jax.lax.while_loop(
        lambda c: _running(model, c), lambda c: _epoch(model, d, c, axis_name), carry
    )
    # under the seed vmap the epoch loop's predicate is per seed, so it runs the most epochs
    loop_epochs = carry.epoch if axis_name is None else jax.lax.pmax(carry.epoch, axis_name)
    loop_steps = loop_epochs * _shared_trips(d, axis_name) * model.config.steps_per_trip
    return _finish(model, state, d, carry, loop_steps)


def _take(tree: Any, order: jax.Array | None, width: int) -> Any:
    """The seeds order[:width] of a tree stacked over seeds (all of them for order None)."""
    return tree if order is None else jax.tree.map(lambda x: x[order[:width]], tree)


def _put(tree: Any, order: jax.Array | None, width: int, sub: Any) -> Any:
    """`tree` with the seeds order[:width] replaced by `sub` (`_take`'s inverse)."""
    if order is None:
        return sub
    return jax.tree.map(lambda a, b: a.at[order[:width]].set(b), tree, sub)


PHASE_WIDTHS = ("halving", "every")


def phase_widths(num_seeds: int, schedule: str = "halving") -> list[int]:
    """The widths of `fit_seeds`' phases, widest first.

    "halving": S, ceil(S / 2), ..., 1 (log2 S + 1 programs); "every": S, S - 1, ..., 1, a
    phase for each seed that stops, so no stopped seed is carried past the next one's stop,
    at S programs to compile.
    """
    if schedule not in PHASE_WIDTHS:
        raise ValueError(f"phase widths: must be one of {PHASE_WIDTHS}, got {schedule!r}")
    if schedule == "every":
        return list(range(num_seeds, 0, -1))
    widths = [num_seeds]
    while widths[-1] > 1:
        widths.append((widths[-1] + 1) // 2)
    return widths


def fit_seeds(
    model: DynamicsEnsemble,
    states: EnsembleState,
    buffers: ReplayBuffer,
    keys: PRNGKey,
    schedule: str = "halving",
) -> tuple[EnsembleState, dict[str, jax.Array]]:
    """`fit` for S seeds at once (leading axis S on every argument), narrowing as they stop.

    Under a plain seed vmap every seed's fit runs until the slowest seed's has stopped, each
    epoch at the cost of all S seeds (on an H100 the vmapped fits of 8 seeds ran 2.26x the
    steps of one seed's, benchmarks/RESULTS.md, session BH). Here the epochs run in phases of
    narrowing width (`phase_widths`: S, ceil(S / 2), ..., 1 by default): each phase vmaps the
    epoch over that many seeds, the ones still training gathered first, until no more than
    the next width still train; then their carries go back and the next, narrower phase takes
    over. A seed that has stopped is left as it is. Every seed takes the epochs it takes
    alone, so the results are those of `jax.vmap(fit, axis_name=...)` up to the rounding of
    batched products of other widths; the phases' loops add programs to compile (one per
    width).

    Args:
        model: the DynamicsEnsemble.
        states: EnsembleState stacked over [S].
        buffers: ReplayBuffer stacked over [S] (one capacity).
        keys: [S] PRNG keys.
        schedule: the phases' widths, "halving" or "every" (`phase_widths`).

    Returns:
        (new states, metrics) stacked over [S], as `fit` returns them; `loop_steps` is the
        minibatch steps of every phase together, whatever their width (the same for each
        seed).
    """
    axis = "fit_seeds"
    vmap_seeds = functools.partial(jax.vmap, axis_name=axis)
    d, carry = vmap_seeds(lambda s, b, k: _prepare(model, s, b, k, axis))(states, buffers, keys)
    num_seeds = keys.shape[0]
    widths = phase_widths(num_seeds, schedule)
    epoch_fn = vmap_seeds(lambda dd, cc: _epoch(model, dd, cc, axis))
    steps = jnp.int32(0)
    for width, after in zip(widths, [*widths[1:], 0], strict=True):
        # the seeds still training first (at most `width` are, past the first phase)
        idx = None if width == num_seeds else jnp.argsort(~_running(model, carry), stable=True)
        sub_d, sub_c = _take(d, idx, width), _take(carry, idx, width)

        def cond(loop, after=after):
            return jnp.sum(_running(model, loop[0])) > after

        def body(loop, sub_d=sub_d):
            c, n = loop
            running = _running(model, c)
            new = epoch_fn(sub_d, c)
            keep = lambda a, b: jnp.where(running.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
            return jax.tree.map(keep, new, c), n + 1

        sub_c, epochs = jax.lax.while_loop(cond, body, (sub_c, jnp.int32(0)))
        steps = steps + epochs * jnp.max(sub_d.n_trips) * model.config.steps_per_trip
        carry = _put(carry, idx, width, sub_c)
    loop_steps = jnp.broadcast_to(steps, (num_seeds,))
    return jax.vmap(lambda s, dd, cc, n: _finish(model, s, dd, cc, n))(states, d, carry, loop_steps)
