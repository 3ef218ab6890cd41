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

import math
from typing import TYPE_CHECKING, Any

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
    c = model.config
    m_count, bs = c.num_members, c.batch_size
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
    xh, yh = xn[hold_idx], yn[hold_idx]

    def hold_mse(params):
        return holdout_mse(model, params, xh, yh, hold_count, chunk, axis_name)

    # Per-member index pools: the training rows, or a bootstrap resample of them.
    if c.bootstrap:
        draw = jax.random.randint(k_boot, (m_count, cap), 0, jnp.maximum(n_train, 1))
        pool = train_idx[draw]
    else:
        pool = jnp.broadcast_to(train_idx, (m_count, cap))
    n_batches = (n_train + bs - 1) // bs

    # Per-member epoch orders (mbpo_jax/shuffle.py): the affine bijection j -> (a j + b)
    # mod n_train over the pool, a fresh (a, b) per member and epoch, so no epoch sorts the
    # capacity. The pool is already in uniform random order: `train_idx` comes from the
    # holdout split's uniform permutation, a bootstrap pool is i.i.d. draws from it.
    n_pos = jnp.maximum(n_train, 1)

    spt = c.steps_per_trip
    n_trips = (n_batches + spt - 1) // spt
    if axis_name is not None:
        n_trips = jax.lax.pmax(n_trips, axis_name)

    def run_epoch(params, opt_state, active, k):
        base, offsets, stride = shuffle.affine_orders(k, n_train, (m_count,), bs, cap + 1)

        def step(carry, b):
            params, opt_state, loss_sum, base = carry
            start = b * bs
            pos = (base[:, None] + offsets) % n_pos  # [M, bs]
            bidx = jnp.take_along_axis(pool, pos, axis=1)  # [M, bs]
            w = ((start + jnp.arange(bs)) < n_train).astype(jnp.float32)
            real = b < n_batches  # steps past the epoch's last minibatch change nothing
            params, opt_state, loss = sgd_step(
                model, params, opt_state, active & real, xn[bidx], yn[bidx], w
            )
            carry = (params, opt_state, loss_sum + jnp.where(real, loss, 0.0))
            return (*carry, (base + stride) % n_pos), None

        def cond(carry):
            return carry[0] < n_trips

        def body(carry):
            t, *inner = carry
            inner, _ = jax.lax.scan(step, tuple(inner), t * spt + jnp.arange(spt))
            return t + 1, *inner

        init = (jnp.int32(0), params, opt_state, jnp.zeros((m_count,), jnp.float32), base)
        _, params, opt_state, loss_sum, _ = jax.lax.while_loop(cond, body, init)
        return params, opt_state, loss_sum / jnp.maximum(n_batches, 1).astype(jnp.float32)

    def cond(carry):
        epoch, active = carry[0], carry[6]
        return (epoch < c.max_epochs) & jnp.any(active)

    def body(carry):
        epoch, key, params, opt_state, best, best_mse, active, since, loss, m_epochs = carry
        key, k = jax.random.split(key)
        params, opt_state, epoch_loss = run_epoch(params, opt_state, active, k)
        loss = jnp.where(active, epoch_loss, loss)
        m_epochs = m_epochs + active.astype(jnp.int32)
        mse = hold_mse(params)
        # MBPO `_save_best`: relative improvement (best - mse) / best > threshold.
        improved = active & ((best_mse - mse) > c.improvement_threshold * best_mse)
        best = _select_members(improved, params, best)
        best_mse = jnp.where(improved, mse, best_mse)
        since = jnp.where(improved, 0, since + active.astype(jnp.int32))
        active = active & (since < c.patience)
        return epoch + 1, key, params, opt_state, best, best_mse, active, since, loss, m_epochs

    init_mse = hold_mse(state.params)
    carry = (
        jnp.int32(0),
        k_loop,
        state.params,
        state.opt_state,
        state.params,
        init_mse,
        jnp.ones((m_count,), bool),
        jnp.zeros((m_count,), jnp.int32),
        jnp.zeros((m_count,), jnp.float32),
        jnp.zeros((m_count,), jnp.int32),
    )
    epoch, _, _, opt_state, best, best_mse, _, _, loss, m_epochs = jax.lax.while_loop(
        cond, body, carry
    )
    elites = jnp.argsort(best_mse)[: c.num_elites].astype(jnp.int32)
    # under the seed vmap the epoch loop's predicate is per seed, so it runs the most epochs
    loop_epochs = epoch if axis_name is None else jax.lax.pmax(epoch, axis_name)
    new_state = state.replace(
        params=best,
        opt_state=opt_state,
        input_stats=in_stats,
        target_stats=tgt_stats,
        elites=elites,
        holdout_mse=best_mse,
    )
    metrics = {
        "train_loss": jnp.mean(loss),
        "train_loss_per_member": loss,
        "holdout_mse": best_mse,
        "epochs": epoch,
        "member_epochs": m_epochs,
        "loop_steps": loop_epochs * n_trips * spt,
        "num_train": n_train,
        "num_holdout": n_hold,
    }
    return new_state, metrics
