"""How far a learnt model stays right: open-loop prediction error on real trajectories of D_env.

MBPO keeps its branched rollouts short because a model's error compounds with the horizon
(Janner et al. 2019, section 4.2 and Fig. 3). This measures that error for a trained run:
segments of H consecutive real steps are taken from D_env, the model is started from each
segment's first observation and driven by the segment's real actions, and its h-step
prediction is compared with the real observation h steps later (h = 1..H). The error is the
squared error per observation dimension divided by that dimension's variance over D_env
(the caller's `obs_var`), averaged over dimensions: 1.0 is as far off as a random observation
of the data, and the no-change prediction (the first observation held) is reported beside it
as the floor any useful model must beat.

    model error = mean_d (obs_hat_{t+h,d} - obs_{t+h,d})^2 / Var_d(obs)

D_env holds each vectorised step's `num_envs` transitions in consecutive rows, so one
environment's steps are `num_envs` rows apart. A segment is kept only if each step's
`next_obs` is the next step's `obs` (an auto-reset breaks that, since `next_obs` holds the
true final observation) and no step before its last terminated.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbpo_jax.replay import ReplayBuffer
from mbpo_jax.types import PRNGKey, Transition


class Segments(NamedTuple):
    """Real segments of H steps, each row one segment.

    Attributes:
        obs: [S, H + 1, O] observations, the start first.
        actions: [S, H, A] the actions taken.
        rewards: [S, H] the rewards received.
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray


def chronological(buf: ReplayBuffer) -> Transition:
    """The buffer's valid rows, oldest first (a full ring buffer's oldest row is at `pos`)."""
    size, pos, capacity = int(buf.size), int(buf.pos), buf.capacity
    order = (np.arange(size) + (pos - size)) % capacity
    return jax.tree.map(lambda x: np.asarray(x)[order], buf.data)


def segments(
    rows: Transition, num_envs: int, horizon: int, last: int | None = None
) -> tuple[Segments, np.ndarray]:
    """Every valid segment of `horizon` steps among the newest `last` rows (all if None).

    Args:
        rows: Transition with [N, ...] leaves, oldest first (`chronological`).
        num_envs: environments per vectorised step (their rows interleave).
        horizon: H, steps per segment.
        last: only segments whose steps all lie in the newest `last` rows.

    Returns:
        (Segments with S segments, starts [S]: each one's first row in `rows`).
    """
    if horizon <= 0 or num_envs <= 0:
        raise ValueError(f"horizon and num_envs must be positive, got {horizon}, {num_envs}")
    n = len(rows.obs)
    first = 0 if last is None else max(n - last, 0)
    span = (horizon - 1) * num_envs  # from a segment's first row to its last
    starts = np.arange(first, max(n - span, first))
    if len(starts) == 0:
        empty = np.zeros((0, horizon + 1, rows.obs.shape[-1]), rows.obs.dtype)
        return Segments(
            empty, np.zeros((0, horizon, rows.action.shape[-1])), np.zeros((0, horizon))
        ), starts
    steps = starts[:, None] + num_envs * np.arange(horizon)[None]  # [S, H] row of each step
    joined = np.all(rows.next_obs[steps[:, :-1]] == rows.obs[steps[:, 1:]], axis=(1, 2)) & np.all(
        rows.terminal[steps[:, :-1]] == 0, axis=1
    )
    steps, starts = steps[joined], starts[joined]
    obs = np.concatenate([rows.obs[steps[:, :1]], rows.next_obs[steps]], axis=1)
    return Segments(obs, rows.action[steps], rows.reward[steps]), starts


class OpenLoopErrors(NamedTuple):
    """Per horizon h = 1..H, averaged over the segments (see the module docstring).

    Attributes:
        model: [H] the model's normalised squared error.
        no_change: [H] the same for holding the first observation.
        reward_abs: [H] the model's mean absolute reward error at step h.
    """

    model: np.ndarray
    no_change: np.ndarray
    reward_abs: np.ndarray


def open_loop_errors(
    step: Callable[[Any, jax.Array, jax.Array, PRNGKey], tuple[jax.Array, jax.Array]],
    state: Any,
    segs: Segments,
    obs_var: np.ndarray,
    key: PRNGKey,
) -> OpenLoopErrors:
    """The model `step` run open loop on each segment's real actions.

    Args:
        step: (state, obs [S, O], action [S, A], key) -> (next_obs [S, O], reward [S]), e.g.
            `functools.partial(DynamicsEnsemble.step, mode="mean")` of one ensemble. It is a
            static argument of the compiled rollout: pass the same object for every state
            (several seeds' ensembles), and segments of one count, to compile once.
        state: the model's state (`EnsembleState`).
        segs: S segments of H steps (`segments`).
        obs_var: [O] per-dimension variance that normalises the error (dimensions of zero
            variance are left out).
        key: PRNG key of the model's sampling.
    """
    if len(segs.obs) == 0:
        raise ValueError("no segments to predict: D_env holds no run of that many steps")
    keep = np.asarray(obs_var) > 0
    actions = jnp.swapaxes(jnp.asarray(segs.actions), 0, 1)  # [H, S, A]
    pred, reward = _rollout(step, state, jnp.asarray(segs.obs[:, 0]), actions, key)
    pred = np.swapaxes(np.asarray(pred), 0, 1)  # [S, H, O]
    real = segs.obs[:, 1:]

    def normalised(x):
        return np.mean((x - real)[..., keep] ** 2 / obs_var[keep], axis=-1).mean(axis=0)

    reward_err = np.abs(np.swapaxes(np.asarray(reward), 0, 1) - segs.rewards).mean(axis=0)
    return OpenLoopErrors(normalised(pred), normalised(segs.obs[:, :1]), reward_err)


@functools.partial(jax.jit, static_argnums=0)
def _rollout(step, state, obs0, actions, key):
    def body(obs_hat, xs):
        action, k = xs
        nxt, reward = step(state, obs_hat, action, k)
        return nxt, (nxt, reward)

    keys = jax.random.split(key, actions.shape[0])
    _, (pred, reward) = jax.lax.scan(body, obs0, (actions, keys))
    return pred, reward
