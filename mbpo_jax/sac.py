"""Soft Actor-Critic as pure functions: `init`, `update`, `update_many`, `act`.

    sac = SAC(SACConfig(), obs_size, action_size)
    state = sac.init(key)
    state, metrics = sac.update(state, batch, key)            # batch: Transition [B, ...]
    state, metrics = sac.update_many(state, batches, key)     # batches: Transition [G, B, ...]
    action = sac.act(state.policy_params, obs, key, deterministic=False)

One update is one fused program (MBPO spends most of its time here):

* all three losses (critic, actor, temperature) are computed from the parameters at the start of
  the step, as in Brax's SAC, so they share one forward pass and one backward pass through the
  sum of the losses; `stop_gradient` keeps each loss's gradient on its own parameters, so the
  joint gradient equals the three separate gradients (Brax runs three backward passes and
  re-runs the policy for each loss);
* the twin critics are one 2-member batched MLP (one matmul per layer for both). How the
  networks are evaluated is `SACConfig.passes`, the same losses and gradients either way:
  "grouped" runs three twin-critic passes, grouped by which gradient is needed so no backward
  work is wasted, and two policy passes; the target pass has no backward at all (fewest FLOPs:
  a single 6-member pass was measured 1.8x slower on CPU, since a stacked parameter array's
  backward computes the weight gradients of all members). "fused" runs one policy pass over
  [obs; next_obs] and one 6-member critic pass, half the kernels for about 1.5x the FLOPs, for
  accelerators where an update of this size costs its kernel launches, not its arithmetic.
* one Adam over the joint parameter tree {policy, q, log_alpha}, then Polyak averaging.

References (equation numbers of Haarnoja et al. 2018b, arXiv:1812.05905, unless noted):
    Eq. 3  soft state value V(s') = E_{a'~pi}[min_i Q_targ,i(s', a') - alpha log pi(a'|s')]
    Eq. 5  critic loss J_Q = E[1/2 (Q_i(s, a) - (r + gamma (1 - d) V(s')))^2], per critic
    Eq. 7  actor loss J_pi = E[alpha log pi(a~|s) - min_i Q_i(s, a~)], a~ reparameterised (Eq. 8)
    Eq. 18 temperature loss J(alpha) = E[-alpha (log pi(a~|s) + target_entropy)]
    Alg. 1 Polyak targets theta_targ <- tau theta + (1 - tau) theta_targ
    Twin critics with the minimum in the target: Fujimoto et al. 2018 (TD3), used by SAC 2018b.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mbpo_jax.networks import TanhGaussianPolicy, TwinQ, tanh_gaussian_sample
from mbpo_jax.precision import check_matmul_dtype
from mbpo_jax.types import PRNGKey, Transition

Params = Any
PASSES = ("grouped", "fused")
CRITIC_INPUTS = ("shared", "broadcast")


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Hyperparameters of SAC.

    Attributes:
        hidden_sizes: widths of the hidden layers of the policy and of each critic.
        batch_size: transitions per gradient step (used by callers that sample batches).
        learning_rate: Adam step size of the actor, the critics and the temperature.
        discount: gamma.
        tau: Polyak coefficient of the target critics.
        init_alpha: initial temperature alpha.
        target_entropy: target of the policy entropy; None means -action_size (2018b, Sec. 5).
        log_std_min: lower bound of the policy's pre-tanh log-std.
        log_std_max: upper bound of the policy's pre-tanh log-std.
        reward_scale: multiplies the reward in the critic target.
        passes: how the networks are evaluated in one update (the same losses and gradients
            either way): "grouped" (two policy passes and three 2-member critic passes, none
            computing a gradient it does not need: the fewest FLOPs, best on a CPU) or "fused"
            (one policy pass over [obs; next_obs] and one 6-member critic pass: half the
            kernels, for accelerators where an update of this size is launch-bound).
        matmul_dtype: "float32", or "bfloat16" for the networks' matrix products in bfloat16
            with float32 sums, forward and backward (`mbpo_jax.precision`); parameters,
            gradients and Adam stay float32.
        critic_input: how a critic pass whose (s, a) both critics share enters their first
            layer (`TwinQ.broadcast_input`; the same values either way): "shared" (one
            [in, 2 * hidden] matmul, its output transposed to member-major) or "broadcast"
            (the input broadcast to both members and one batched matmul, whose output is
            member-major already: no transpose kernels, where they cost; the default since
            session BF measured it on an H100: 2.9% faster at 1 seed, 4.3-8.2% at 4-16 seeds).
            Only "grouped" passes have such passes.
    """

    # structure
    hidden_sizes: tuple[int, ...] = (256, 256)
    batch_size: int = 256
    passes: str = "grouped"
    matmul_dtype: str = "float32"
    critic_input: str = "broadcast"
    # numbers
    learning_rate: float = 3e-4
    discount: float = 0.99
    tau: float = 0.005
    init_alpha: float = 1.0
    target_entropy: float | None = None
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    reward_scale: float = 1.0

    def validate(self) -> SACConfig:
        """Raises ValueError naming the first invalid field; returns self."""
        if not isinstance(self.hidden_sizes, tuple) or not self.hidden_sizes:
            raise ValueError(f"hidden_sizes must be a non-empty tuple, got {self.hidden_sizes!r}")
        if any(int(h) <= 0 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be positive, got {self.hidden_sizes}")
        if self.batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")
        if self.passes not in PASSES:
            raise ValueError(f"passes must be one of {PASSES}, got {self.passes!r}")
        check_matmul_dtype(self.matmul_dtype)
        if self.critic_input not in CRITIC_INPUTS:
            raise ValueError(
                f"critic_input must be one of {CRITIC_INPUTS}, got {self.critic_input!r}"
            )
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate}")
        if not 0 <= self.discount <= 1:
            raise ValueError(f"discount must be in [0, 1], got {self.discount}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if not self.init_alpha > 0:
            raise ValueError(f"init_alpha must be positive, got {self.init_alpha}")
        if not self.log_std_min < self.log_std_max:
            raise ValueError(
                f"log_std_min must be below log_std_max, got {self.log_std_min} >= "
                f"{self.log_std_max}"
            )
        if not self.reward_scale > 0:
            raise ValueError(f"reward_scale must be positive, got {self.reward_scale}")
        return self


@struct.dataclass
class SACState:
    """Everything SAC changes while it learns.

    Attributes:
        policy_params: parameters of the TanhGaussianPolicy.
        q_params: parameters of the twin critics (leaves with a leading [2] member axis).
        target_q_params: Polyak-averaged copy of `q_params`.
        log_alpha: float32 scalar, log of the temperature.
        opt_state: Adam state over the joint tree {"policy", "q", "log_alpha"}.
        step: int32 scalar, number of gradient steps taken.
    """

    policy_params: Params
    q_params: Params
    target_q_params: Params
    log_alpha: jax.Array
    opt_state: optax.OptState
    step: jax.Array


@dataclasses.dataclass(frozen=True)
class SAC:
    """Soft Actor-Critic with a tanh-Gaussian policy, twin critics and a learned temperature.

    Hashable and static under jit; everything that changes lives in `SACState`.

    Attributes:
        config: hyperparameters (validated on construction).
        obs_size: O.
        action_size: A.
    """

    config: SACConfig
    obs_size: int
    action_size: int

    def __post_init__(self):
        self.config.validate()
        if self.obs_size <= 0:
            raise ValueError(f"obs_size must be positive, got {self.obs_size}")
        if self.action_size <= 0:
            raise ValueError(f"action_size must be positive, got {self.action_size}")

    # --- modules ------------------------------------------------------------------------
    @property
    def policy(self) -> TanhGaussianPolicy:
        c = self.config
        return TanhGaussianPolicy(
            c.hidden_sizes,
            self.action_size,
            c.log_std_min,
            c.log_std_max,
            matmul_dtype=c.matmul_dtype,
        )

    def critic(self, num_members: int = 2) -> TwinQ:
        """The twin-critic module (members on a leading axis)."""
        c = self.config
        return TwinQ(
            c.hidden_sizes,
            num_members,
            matmul_dtype=c.matmul_dtype,
            broadcast_input=c.critic_input == "broadcast",
        )

    @property
    def target_entropy(self) -> float:
        te = self.config.target_entropy
        return -float(self.action_size) if te is None else float(te)

    @property
    def optimiser(self) -> optax.GradientTransformation:
        return optax.adam(self.config.learning_rate)

    # --- API ----------------------------------------------------------------------------
    def init(self, key: PRNGKey) -> SACState:
        """Fresh parameters, targets equal to the critics, alpha = init_alpha.

        Args:
            key: PRNG key.

        Returns:
            SACState.
        """
        k_pi, k_q = jax.random.split(key)
        obs = jnp.zeros((1, self.obs_size), jnp.float32)
        act = jnp.zeros((1, self.action_size), jnp.float32)
        policy_params = self.policy.init(k_pi, obs)["params"]
        q_params = self.critic().init(k_q, obs, act)["params"]
        log_alpha = jnp.log(jnp.float32(self.config.init_alpha))
        trainable = {"policy": policy_params, "q": q_params, "log_alpha": log_alpha}
        return SACState(
            policy_params=policy_params,
            q_params=q_params,
            target_q_params=q_params,
            log_alpha=log_alpha,
            opt_state=self.optimiser.init(trainable),
            step=jnp.int32(0),
        )

    def act(
        self, policy_params: Params, obs: jax.Array, key: PRNGKey, deterministic: bool = False
    ) -> jax.Array:
        """Actions of the policy.

        Args:
            policy_params: `SACState.policy_params`.
            obs: [..., O].
            key: PRNG key (unused when deterministic).
            deterministic: static; tanh of the mean instead of a sample.

        Returns:
            [..., A] actions in [-1, 1].
        """
        mean, log_std = self.policy.apply({"params": policy_params}, obs)
        if deterministic:
            return jnp.tanh(mean)
        action, _ = tanh_gaussian_sample(mean, log_std, jax.random.normal(key, mean.shape))
        return action

    def losses(
        self,
        trainable: dict[str, Params],
        target_q_params: Params,
        batch: Transition,
        key: PRNGKey,
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Sum of the critic, actor and temperature losses, each from the current parameters.

        The policy noise is `jax.random.normal(key, (2B, A))`: rows [0, B) for a~ at obs, rows
        [B, 2B) for a' at next_obs.

        Args:
            trainable: {"policy": ..., "q": ..., "log_alpha": ...}.
            target_q_params: target critics.
            batch: Transition with leaves [B, ...].
            key: PRNG key of the policy noise.

        Returns:
            (total loss, metrics). The gradient of the total with respect to each of the three
            parameter groups is the gradient of that group's own loss.
        """
        c = self.config
        sg = jax.lax.stop_gradient
        b = batch.reward.shape[0]
        alpha = jnp.exp(trainable["log_alpha"])
        noise = jax.random.normal(key, (2 * b, self.action_size))
        passes = self._fused_passes if c.passes == "fused" else self._grouped_passes
        logp_pi, logp_next, q_data, q_pi, q_targ = passes(
            trainable["policy"], trainable["q"], target_q_params, batch, noise
        )

        # Eq. 3 and Eq. 5: soft target with the minimum of the target critics.
        v_next = jnp.min(q_targ, axis=0) - sg(alpha) * logp_next
        target = sg(c.reward_scale * batch.reward + c.discount * (1.0 - batch.terminal) * v_next)
        critic_loss = jnp.mean(jnp.sum(0.5 * jnp.square(q_data - target), axis=0))
        # Eq. 7 with the reparameterised a~ (Eq. 8), critics and alpha held fixed.
        actor_loss = jnp.mean(sg(alpha) * logp_pi - jnp.min(q_pi, axis=0))
        # Eq. 18, parameterised by log alpha.
        alpha_loss = -alpha * jnp.mean(sg(logp_pi) + self.target_entropy)

        metrics = {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "alpha_loss": alpha_loss,
            "alpha": alpha,
            "entropy": -jnp.mean(sg(logp_pi)),
            "q_mean": jnp.mean(sg(q_data)),
        }
        return critic_loss + actor_loss + alpha_loss, metrics

    def _grouped_passes(self, policy_params, q, target_q, batch: Transition, noise):
        """The networks' outputs for `losses`, each pass computing only the gradient it needs.

        Returns:
            (logp_pi [B], logp_next [B], q_data [2, B], q_pi [2, B], q_targ [2, B]); the
            gradient reaches the policy through logp_pi and q_pi's action, and q only through
            q_data.
        """
        sg = jax.lax.stop_gradient
        b = batch.reward.shape[0]
        # Policy at s (gradient to the actor) and at s' (target only, no gradient). Separate
        # calls: a joint [obs; next_obs] pass would back-propagate through B extra rows.
        mean, log_std = self.policy.apply({"params": policy_params}, batch.obs)
        a_pi, logp_pi = tanh_gaussian_sample(mean, log_std, noise[:b])
        mean_n, log_std_n = self.policy.apply({"params": sg(policy_params)}, batch.next_obs)
        a_next, logp_next = sg(tanh_gaussian_sample(mean_n, log_std_n, noise[b:]))
        # Each twin pair is one batched (2-member) MLP. Three pairs, grouped by what needs a
        # gradient so that no backward work is wasted: online at (s, a) [grad to q], online at
        # (s, a~) [grad to the action only], target at (s', a') [no grad].
        critic = self.critic()
        q_data = critic.apply({"params": q}, batch.obs, batch.action)
        q_pi = critic.apply({"params": sg(q)}, batch.obs, a_pi)
        q_targ = critic.apply({"params": sg(target_q)}, batch.next_obs, a_next)
        return logp_pi, logp_next, q_data, q_pi, q_targ

    def _fused_passes(self, policy_params, q, target_q, batch: Transition, noise):
        """`_grouped_passes` as one policy pass and one 6-member critic pass (same outputs).

        The backward pass then also runs through rows and members whose gradient is zero (the
        s' half of the policy batch, the four stop-gradient critic members): about 1.5x the
        FLOPs, in half the kernels.
        """
        sg = jax.lax.stop_gradient
        b = batch.reward.shape[0]
        obs2 = jnp.concatenate([batch.obs, batch.next_obs], axis=0)  # [2B, O]
        mean, log_std = self.policy.apply({"params": policy_params}, obs2)
        a2, logp2 = tanh_gaussian_sample(mean, log_std, noise)
        a_pi, logp_pi = a2[:b], logp2[:b]
        a_next, logp_next = sg(a2[b:]), sg(logp2[b:])
        # members [q_1, q_2 | sg q_1, sg q_2 | targ_1, targ_2], inputs (s, a) | (s, a~) | (s', a')
        params = jax.tree.map(lambda p, t: jnp.concatenate([p, sg(p), sg(t)], axis=0), q, target_q)
        obs6 = jnp.repeat(jnp.stack([batch.obs, batch.obs, batch.next_obs]), 2, axis=0)
        act6 = jnp.repeat(jnp.stack([batch.action, a_pi, a_next]), 2, axis=0)
        q6 = self.critic(6).apply({"params": params}, obs6, act6, per_member=True)  # [6, B]
        return logp_pi, logp_next, q6[0:2], q6[2:4], q6[4:6]

    def update(
        self, state: SACState, batch: Transition, key: PRNGKey
    ) -> tuple[SACState, dict[str, jax.Array]]:
        """One gradient step on critics, actor and temperature, then Polyak targets.

        Args:
            state: SACState.
            batch: Transition with leaves [B, ...] (terminal 1.0 stops bootstrapping).
            key: PRNG key.

        Returns:
            (new state, metrics: scalars critic_loss, actor_loss, alpha_loss, alpha, entropy,
            q_mean, all evaluated before the step).
        """
        trainable = {
            "policy": state.policy_params,
            "q": state.q_params,
            "log_alpha": state.log_alpha,
        }
        grads, metrics = jax.grad(self.losses, has_aux=True)(
            trainable, state.target_q_params, batch, key
        )
        updates, opt_state = self.optimiser.update(grads, state.opt_state, trainable)
        trainable = optax.apply_updates(trainable, updates)
        tau = self.config.tau
        target_q_params = jax.tree.map(
            lambda t, p: t + tau * (p - t), state.target_q_params, trainable["q"]
        )
        new_state = SACState(
            policy_params=trainable["policy"],
            q_params=trainable["q"],
            target_q_params=target_q_params,
            log_alpha=trainable["log_alpha"],
            opt_state=opt_state,
            step=state.step + 1,
        )
        return new_state, metrics

    def update_many(
        self, state: SACState, batches: Transition, key: PRNGKey
    ) -> tuple[SACState, dict[str, jax.Array]]:
        """G updates in a row as one `lax.scan`.

        Args:
            state: SACState.
            batches: Transition with leaves [G, B, ...].
            key: PRNG key, split into G.

        Returns:
            (new state, metrics averaged over the G steps).
        """
        g = batches.reward.shape[0]

        def body(s, xs):
            batch, k = xs
            return self.update(s, batch, k)

        state, metrics = jax.lax.scan(body, state, (batches, jax.random.split(key, g)))
        return state, jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)
