"""A hand-written PD controller for the OHOB cube: tilt the plate toward the hole.

Shows that `envs.make("ohob_cube")` is solvable and its signs are right. The hinges' centring
springs turn a held action into a held tilt (0.30 rad at |a| = 1), so the controller commands the
tilt directly. With the right-handed conventions (+theta_y rolls the ball to +x, +theta_x rolls
it to -y), tilting toward the hole is

    tau_y = -(k_p x + k_d xdot)
    tau_x = +(k_p y + k_d ydot)

where the k_d term brakes the ball so it does not oscillate about the hole (the plate's own
2 Hz mode is damped by its hinges, so it needs no feedback). N episodes run from random starts
in one compiled call (vmap over episodes, `lax.scan` over steps).

    python -m scripts.ohob_controller --episodes 256
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import jax.numpy as jnp
from flax import struct

import envs
from envs.ohob_cube import OBS_X, OBS_XDOT, OBS_Y, OBS_YDOT, OHOBCube


@struct.dataclass
class PDGains:
    """Gains of `pd_action`, in action units per inch and per in/s.

    k_p = 0.3 commands 0.09 rad of tilt per inch (ball natural frequency ~5 rad/s, well below
    the plate's 12 rad/s, so the plate's lag costs little phase); k_d = 0.12 damps it.
    """

    k_p: float = 0.3
    k_d: float = 0.12


def pd_action(obs: jax.Array, gains: PDGains) -> jax.Array:
    """PD action tilting the plate toward the hole. obs [..., 8] -> action [..., 2] in [-1, 1]."""
    tau_y = -(gains.k_p * obs[..., OBS_X] + gains.k_d * obs[..., OBS_XDOT])
    # +theta_x rolls the ball toward -y, hence the opposite sign
    tau_x = gains.k_p * obs[..., OBS_Y] + gains.k_d * obs[..., OBS_YDOT]
    return jnp.clip(jnp.stack([tau_y, tau_x], axis=-1), -1.0, 1.0)


@struct.dataclass
class EvalResult:
    """Outcome of `evaluate` over N episodes.

    Attributes:
        captured: bool [N], captured within the step budget.
        steps: int32 [N], steps to capture (the budget where not captured).
        returns: [N], undiscounted return up to and including the capture step.
    """

    captured: jax.Array
    steps: jax.Array
    returns: jax.Array

    @property
    def success_rate(self) -> float:
        return float(jnp.mean(self.captured))

    @property
    def mean_steps_to_capture(self) -> float:
        """Mean steps over the captured episodes (nan if none)."""
        n = jnp.sum(self.captured)
        return float(jnp.where(n > 0, jnp.sum(self.steps * self.captured) / n, jnp.nan))


@functools.partial(jax.jit, static_argnames=("env", "num_steps"))
def _run(env: OHOBCube, keys: jax.Array, gains: PDGains, num_steps: int) -> EvalResult:
    state = jax.vmap(env.reset)(keys)
    step = jax.vmap(env.step)

    def body(carry, t):
        state, done, steps, ret = carry
        state = step(state, pd_action(state.obs, gains))
        live = jnp.logical_not(done)
        ret = ret + jnp.where(live, state.reward, 0.0)
        now = live & (state.done > 0)
        steps = jnp.where(now, t + 1, steps)
        return (state, done | now, steps, ret), None

    n = keys.shape[0]
    init = (state, jnp.zeros(n, bool), jnp.full(n, num_steps, jnp.int32), jnp.zeros(n))
    (_, done, steps, ret), _ = jax.lax.scan(body, init, jnp.arange(num_steps))
    return EvalResult(captured=done, steps=steps, returns=ret)


def evaluate(
    env: OHOBCube, key: jax.Array, num_episodes: int, num_steps: int, gains: PDGains
) -> EvalResult:
    """Runs the PD controller for `num_episodes` random starts, `num_steps` steps each.

    One jitted call (compiled once per env, episode count and step budget; the gains are traced):
    the episodes are vmapped and the steps scanned. Each episode counts only up to its first
    capture (the termination); the physics after it is ignored.
    """
    return _run(env, jax.random.split(key, num_episodes), gains, num_steps)


def main(argv: list[str] | None = None) -> EvalResult:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--steps", type=int, default=OHOBCube.episode_length)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--k-p", type=float, default=PDGains.k_p)
    parser.add_argument("--k-d", type=float, default=PDGains.k_d)
    parser.add_argument("--physics", default="faithful", choices=["faithful", "fast"])
    args = parser.parse_args(argv)

    env = envs.make("ohob_cube", physics=args.physics)
    gains = PDGains(k_p=args.k_p, k_d=args.k_d)
    t0 = time.perf_counter()
    result = evaluate(env, jax.random.PRNGKey(args.seed), args.episodes, args.steps, gains)
    jax.block_until_ready(result.captured)
    elapsed = time.perf_counter() - t0
    print(
        f"episodes {args.episodes}  step budget {args.steps} ({args.steps * env.dt:.1f} s)  "
        f"gains k_p={gains.k_p} k_d={gains.k_d}"
    )
    print(
        f"success rate {result.success_rate:.3f}  "
        f"mean steps to capture {result.mean_steps_to_capture:.1f} "
        f"({result.mean_steps_to_capture * env.dt:.2f} s)  "
        f"mean return {float(jnp.mean(result.returns)):.1f}  "
        f"(wall {elapsed:.1f} s incl. compile)"
    )
    return result


if __name__ == "__main__":
    main()
