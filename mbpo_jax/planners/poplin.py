"""POPLIN: model-predictive control guided by a policy network (Wang & Ba 2019).

Survey (003), "Exploring Model-based Planning with Policy Networks":

- POPLIN-A-Init: the policy is run on the model from s_i to give a_pi = (a_i, ..., a_{i+H-1});
  CEM searches offsets delta ~ N(mu, Sigma), mu_0 = 0, Sigma_0 = sigma_0^2 I, and scores the
  open-loop sequence a_pi + delta.
- POPLIN-A-Replan: CEM over delta as well, but each candidate is closed loop,
  a_t = pi(s_t) + delta_t and s_{t+1} ~ p(. | s_t, a_t), re-querying the policy every step.
- POPLIN-P: CEM over a perturbation omega of the policy's parameters, a_t = pi_{theta+omega}(s_t);
  one omega per candidate for the whole horizon (POPLIN-P-Uni) or one per step (POPLIN-P-Sep).

The policy is distilled from the actions the planner executed by behaviour cloning (POPLIN's
"BC" policy-training variant): minimise ||pi(s) - a_planner||^2 with Adam.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from functools import partial
from typing import Any, ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from mbpo_jax.planners.cem import cem_search
from mbpo_jax.planners.common import (
    PlanInfo,
    Planner,
    PlannerState,
    PRNGKey,
    rollout,
    shift,
)

VARIANTS = ("a_init", "a_replan", "p_uni", "p_sep")


class PolicyMLP(nn.Module):
    """Deterministic policy s -> tanh(MLP(s)) in [-1, 1]^A."""

    hidden: Sequence[int]
    action_size: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        return jnp.tanh(nn.Dense(self.action_size)(x))


@dataclasses.dataclass(frozen=True)
class POPLINConfig:
    """POPLIN hyperparameters.

    Attributes:
        variant: "a_init", "a_replan" (POPLIN-A), "p_uni" or "p_sep" (POPLIN-P).
        horizon: H.
        population: N.
        num_elites: elites per CEM refit.
        iterations: CEM iterations per control step.
        num_particles: P.
        hidden: hidden layer sizes of the policy network.
        alpha: CEM momentum.
        init_std: sigma_0 of the search noise (actions for A, parameters for P).
        policy_lr: Adam learning rate of the distillation.
        policy_batch: minibatch size of the distillation.
        policy_steps: gradient steps per `fit_policy` call.
        discount: per-step discount of the predicted reward.
    """

    variant: str = "a_init"
    horizon: int = 30
    population: int = 500
    num_elites: int = 50
    iterations: int = 5
    num_particles: int = 20
    hidden: tuple[int, ...] = (64, 64)
    alpha: float = 0.1
    init_std: float = 0.3
    policy_lr: float = 1e-3
    policy_batch: int = 256
    policy_steps: int = 200
    discount: float = 1.0

    def validate(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"POPLINConfig.variant {self.variant!r} not in {VARIANTS}")
        for name in (
            "horizon",
            "population",
            "num_elites",
            "iterations",
            "num_particles",
            "policy_batch",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"POPLINConfig.{name} must be positive, got {getattr(self, name)}")
        if self.policy_steps < 0:
            raise ValueError(f"POPLINConfig.policy_steps must be >= 0, got {self.policy_steps}")
        if self.num_elites > self.population:
            raise ValueError(
                f"POPLINConfig.num_elites ({self.num_elites}) exceeds population "
                f"({self.population})"
            )
        if any(h <= 0 for h in self.hidden):
            raise ValueError(f"POPLINConfig.hidden sizes must be positive, got {self.hidden}")
        if not 0.0 <= self.alpha < 1.0:
            raise ValueError(f"POPLINConfig.alpha must be in [0, 1), got {self.alpha}")
        if self.init_std <= 0 or self.policy_lr <= 0:
            raise ValueError("POPLINConfig.init_std and policy_lr must be positive")
        if not 0.0 < self.discount <= 1.0:
            raise ValueError(f"POPLINConfig.discount must be in (0, 1], got {self.discount}")


@dataclasses.dataclass(frozen=True)
class POPLIN(Planner):
    """POPLIN-A / POPLIN-P MPC with a behaviour-cloned policy network.

    Attributes:
        obs_size: O, needed to build the policy network.
    """

    obs_size: int = 0
    distills: ClassVar[bool] = True

    def __post_init__(self):
        super().__post_init__()
        if self.obs_size <= 0:
            raise ValueError(f"POPLIN needs obs_size > 0, got {self.obs_size}")

    @property
    def network(self) -> PolicyMLP:
        return PolicyMLP(tuple(self.config.hidden), self.action_size)

    @property
    def optimizer(self) -> optax.GradientTransformation:
        return optax.adam(self.config.policy_lr)

    def policy_apply(self, policy: Any, obs: jax.Array) -> jax.Array:
        """pi_theta(obs): [..., O] -> [..., A]."""
        return self.network.apply(policy, obs)

    def init(self, key: PRNGKey, obs_size: int | None = None) -> PlannerState:
        """Zero warm start, a freshly initialised policy and its Adam state."""
        del obs_size
        policy = self.network.init(key, jnp.zeros((self.obs_size,)))
        return PlannerState(
            mean=jnp.zeros((self.config.horizon, self.action_size)),
            policy=policy,
            opt_state=self.optimizer.init(policy),
        )

    def num_policy_params(self) -> int:
        """D, the size of the flattened policy parameters POPLIN-P searches over."""
        shapes = jax.eval_shape(self.network.init, jax.random.PRNGKey(0), jnp.zeros(self.obs_size))
        return sum(int(jnp.size(x)) for x in jax.tree.leaves(shapes))

    # --- candidate scoring -------------------------------------------------------------------
    def _perturbed_actions(self, policy: Any, omega: jax.Array, s: jax.Array) -> jax.Array:
        """POPLIN-P actions pi_{theta + omega_n}(s_n): omega [N, D], s [N, P, O] -> [N, P, A]."""
        flat, unravel = ravel_pytree(policy)
        return jax.vmap(lambda w, s_n: self.policy_apply(unravel(flat + w), s_n))(omega, s)

    def candidate_returns(
        self,
        state: PlannerState,
        params: Any,
        obs: jax.Array,
        samples: jax.Array,
        key: PRNGKey,
        a_pi: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        """Scores CEM samples of the variant's search space.

        Args:
            state: planner state (holds the policy).
            params: model parameters.
            obs: [O] current observation.
            samples: [N, H, A] action offsets (A variants), [N, D] (p_uni) or [N, H, D] (p_sep)
                parameter perturbations.
            key: PRNG key.
            a_pi: [H, A] POPLIN-A-Init's policy sequence (computed once per control step).

        Returns:
            (returns [N], actions [H, N, A] particle 0 of each candidate executed).
        """
        c, policy = self.config, state.policy
        n, h = samples.shape[0], c.horizon
        if c.variant == "a_init":
            if a_pi is None:
                raise ValueError("POPLIN-A-Init scoring needs the policy sequence a_pi")
            seqs = a_pi[None] + samples
            fn = lambda s, a_t: jnp.broadcast_to(a_t[:, None], (*s.shape[:2], a_t.shape[-1]))
            xs = jnp.swapaxes(seqs, 0, 1)
        elif c.variant == "a_replan":
            fn = lambda s, d_t: self.policy_apply(policy, s) + d_t[:, None]
            xs = jnp.swapaxes(samples, 0, 1)
        elif c.variant == "p_uni":
            fn = lambda s, _: self._perturbed_actions(policy, samples, s)
            xs = jnp.zeros((h,))
        else:  # p_sep
            fn = lambda s, w_t: self._perturbed_actions(policy, w_t, s)
            xs = jnp.swapaxes(samples, 0, 1)
        return rollout(self.model, params, obs, fn, xs, key, n, c.num_particles, c.discount)

    def _policy_sequence(
        self, state: PlannerState, params: Any, obs: jax.Array, key: PRNGKey
    ) -> jax.Array:
        """POPLIN-A-Init's a_pi: the policy iterated on the model from obs (one particle)."""
        fn = lambda s, _: self.policy_apply(state.policy, s)
        _, acts = rollout(self.model, params, obs, fn, jnp.zeros((self.config.horizon,)), key, 1, 1)
        return acts[:, 0]  # [H, A]

    def _search_shape(self) -> tuple[int, ...]:
        c = self.config
        if c.variant in ("a_init", "a_replan"):
            return (c.horizon, self.action_size)
        d = self.num_policy_params()
        return (d,) if c.variant == "p_uni" else (c.horizon, d)

    # --- MPC step --------------------------------------------------------------------------
    @partial(jax.jit, static_argnums=0)
    def plan(
        self, state: PlannerState, params: Any, obs: jax.Array, key: PRNGKey
    ) -> tuple[jax.Array, PlannerState, PlanInfo]:
        """One control step: CEM in the variant's space, execute the first action.

        Args:
            state: planner state; for POPLIN-A, `state.mean` [H, A] warm-starts the offsets.
            params: model parameters.
            obs: [O] current observation.
            key: PRNG key.

        Returns:
            action [A], the next state, PlanInfo.
        """
        c = self.config
        k_pi, k_cem, k_eval = jax.random.split(key, 3)
        is_a = c.variant in ("a_init", "a_replan")
        a_pi = self._policy_sequence(state, params, obs, k_pi) if c.variant == "a_init" else None
        # POPLIN-P restarts the parameter noise at 0 each step: the distilled policy already
        # carries what was learnt; POPLIN-A warm-starts the offsets like PETS.
        mean0 = state.mean if is_a else jnp.zeros(self._search_shape())
        var0 = jnp.full_like(mean0, c.init_std**2)
        score = lambda x, k: self.candidate_returns(state, params, obs, x, k, a_pi)[0]
        mean, _, stats = cem_search(
            score, mean0, var0, k_cem, c.population, c.num_elites, c.iterations, c.alpha, False
        )
        ret, acts = self.candidate_returns(state, params, obs, mean[None], k_eval, a_pi)
        action = acts[0, 0]
        new_mean = shift(mean) if is_a else state.mean
        return action, state.replace(mean=new_mean), PlanInfo(ret[0], stats)

    # --- distillation ----------------------------------------------------------------------
    @partial(jax.jit, static_argnums=0)
    def fit_policy(
        self,
        state: PlannerState,
        obs: jax.Array,
        actions: jax.Array,
        key: PRNGKey,
        count: jax.Array | None = None,
    ) -> tuple[PlannerState, dict[str, jax.Array]]:
        """Behaviour cloning of the planner's actions into the policy (MSE, Adam).

        Args:
            state: planner state.
            obs: [B, O] observations where the planner acted.
            actions: [B, A] the planner's executed actions.
            key: PRNG key.
            count: traced number of valid leading rows; all B if None.

        Returns:
            (state with the new policy and optimiser state, {"bc_loss": last minibatch loss}).
        """
        c = self.config
        total = obs.shape[0] if count is None else jnp.maximum(count, 1)
        opt = self.optimizer

        def loss_fn(policy, o, a):
            return jnp.mean(jnp.sum(jnp.square(self.policy_apply(policy, o) - a), axis=-1))

        def step(carry, k):
            policy, opt_state = carry
            idx = jax.random.randint(k, (c.policy_batch,), 0, total)
            loss, g = jax.value_and_grad(loss_fn)(policy, obs[idx], actions[idx])
            updates, opt_state = opt.update(g, opt_state, policy)
            return (optax.apply_updates(policy, updates), opt_state), loss

        (policy, opt_state), losses = jax.lax.scan(
            step, (state.policy, state.opt_state), jax.random.split(key, c.policy_steps)
        )
        last = losses[-1] if c.policy_steps > 0 else jnp.float32(0)
        return state.replace(policy=policy, opt_state=opt_state), {"bc_loss": last}
