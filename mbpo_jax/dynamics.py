"""Probabilistic deep-ensemble dynamics model (PETS / MBPO), trained to convergence inside jit.

An ensemble of M MLPs predicts a Gaussian over the normalised targets [next_obs - obs, reward]
from the normalised inputs [obs, action] (papers/001, section II-A "Dynamics model" and
"Deep Ensembles"; Chua et al. 2018, PETS, section 4; Janner et al. 2019, MBPO, appendix C).
Member parameters are stacked on a leading [M] axis: init, apply, gradients and optimiser
updates are `vmap`ped over members, never a Python loop.

Loss (per member, on normalised targets y with prediction mean mu and log-variance s), MBPO's
form of the Gaussian negative log-likelihood:

    L = mean_{n,d} [(mu - y)^2 exp(-s) + s]                      (= 2 NLL - log 2 pi)
        + 0.01 * (sum max_logvar - sum min_logvar)                 (PETS appendix A.1)
        + sum_l wd_l * ||W_l||^2 / 2                               (MBPO per-layer decay)

with the log-variance soft-bounded by learnable limits (PETS appendix A.1):

    s = max_logvar - softplus(max_logvar - s_raw);  s = min_logvar + softplus(s - min_logvar).

The deterministic variant (`probabilistic=False`; Nagabandi et al. 2018, eq. 3, the OHOB paper)
regresses the normalised targets by mean-squared error and has no log-variance head.

`fit` trains every member to convergence on D_env in one program (`mbpo_jax/model_fit.py`:
holdout split, normalisers, shuffled minibatch epochs, per-member early stopping with best
snapshots). Elites are the `num_elites` members with the lowest holdout MSE (papers/001,
section II-A "Elite selection").

`step` samples one transition per row; its modes (`STEP_MODES`, PETS section 5 propagation):
"random_elite" (an independent uniform elite per row: MBPO's code, TS-1; all B elites evaluated
on every row), "stratified_elite" (TS-1 with the rows split evenly over the elites by a random
permutation: same uniform elite per row, each row evaluated by its own elite only, B times
fewer network passes; the planners' TS-1 and MBPO's default rollouts), "member" (a given member
per row: TS-inf) and "mean" (the elites' mean, no noise).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from mbpo_jax import model_fit, normalizer
from mbpo_jax.normalizer import NormalizerState
from mbpo_jax.precision import check_matmul_dtype, dense_dot_general
from mbpo_jax.replay import ReplayBuffer

PRNGKey = jax.Array
Params = Any

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "silu": nn.silu,
    "swish": nn.swish,
    "relu": nn.relu,
    "tanh": nn.tanh,
    "elu": nn.elu,
    "gelu": nn.gelu,
    "leaky_relu": nn.leaky_relu,
}

STEP_MODES = ("random_elite", "stratified_elite", "member", "mean")

# Initial log-variance bounds in normalised target space (PETS/MBPO: max 0.5, min -10).
MAX_LOGVAR_INIT = 0.5
MIN_LOGVAR_INIT = -10.0


# Adam's constants (optax's defaults), named once: `DynamicsEnsemble.adam_updates` recomputes
# the step from the state that `optimizer` builds with them.
ADAM_B1, ADAM_B2, ADAM_EPS = 0.9, 0.999, 1e-8


def mbpo_weight_decays(num_hidden: int) -> tuple[float, ...]:
    """MBPO's per-layer L2 coefficients, extended to any depth.

    Hidden layer i gets min(2.5e-5 * (i + 1), 7.5e-5), the output layer 1e-4; for 4 hidden layers
    this is MBPO's (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4).

    Args:
        num_hidden: number of hidden layers.

    Returns:
        num_hidden + 1 coefficients (hidden layers, then output).
    """
    return (*(min(2.5e-5 * (i + 1), 7.5e-5) for i in range(num_hidden)), 1e-4)


@dataclasses.dataclass(frozen=True)
class EnsembleConfig:
    """Dynamics-ensemble hyper-parameters (defaults: MBPO's MuJoCo model).

    Attributes:
        num_members: ensemble size M.
        num_elites: B <= M members used for prediction (B = M: whole ensemble).
        hidden_sizes: widths of the hidden layers.
        activation: one of `ACTIVATIONS` (SiLU = swish, as MBPO/PETS).
        probabilistic: Gaussian NLL with a log-variance head; False: deterministic MSE model.
        learn_reward: predict the reward as an extra output; False: callers use env.reward_fn.
        bootstrap: each member trains on its own bootstrap resample of the training split.
        batch_size: minibatch rows per member per gradient step.
        max_epochs: cap on training epochs per `fit`.
        max_holdout: cap on holdout rows (MBPO: 5000).
        patience: a member stops after this many epochs without relative holdout-MSE
            improvement above `improvement_threshold` (MBPO: 5).
        learning_rate: Adam step size.
        weight_decays: L2 coefficient per layer (hidden layers, then output), len(hidden_sizes)
            + 1 values; None: `mbpo_weight_decays`.
        holdout_ratio: fraction of the data held out for early stopping and elites (MBPO: 0.2).
        improvement_threshold: minimum relative holdout-MSE improvement (MBPO: 0.01).
        logvar_bound_penalty: weight of sum(max_logvar) - sum(min_logvar) (PETS: 0.01).
        steps_per_trip: minibatch steps per trip of `fit`'s minibatch `while_loop`, as a
            fixed-length inner scan whose steps past the epoch's end change nothing. A GPU reads
            a while loop's predicate back to the host on every trip, so more steps per trip
            mean fewer round trips, at the price of up to steps_per_trip - 1 idle steps an
            epoch (structure; the result is the same for every value). Default 1: on the H100
            8 steps a trip were 3-4% slower than 1 (benchmarks/RESULTS.md, session I), so the
            round trips cost less than the idle steps.
        flat_adam: Adam over each member's parameters as one flat vector (`optax.flatten`):
            the same elementwise arithmetic on 1 buffer instead of 12 per moment. Freezing
            stopped members' optimiser state (a select of new and old) makes XLA copy the
            loop-carried moments in the minibatch loop when they are 12 leaves: on the H100 a
            minibatch step had 64 kernels with 12 copies per leaf against 53 with 1 flat, and
            took 0.182 against 0.152 ms at 100k rows (`benchmarks/fit_loop.py --adam tree
            flat`, benchmarks/RESULTS.md, session W); the CPU's step is as fast either way.
            Default True; False is the per-leaf Adam of runs saved before the default changed
            (structure; the result is the same up to float rounding).
        moments_barrier: in each minibatch step, write the new Adam moments once (freeze
            applied, behind `jax.lax.optimization_barrier`) and compute the parameter step
            from them (`DynamicsEnsemble.adam_updates`), instead of letting XLA recompute the
            moments inside the parameter update's fusion as well. Both fusions then read the
            old moments while one overwrites them, so XLA copies every loop-carried moment
            first: on this CPU the per-leaf step's 35 copies drop to 9 and the flat step's 8 to
            5 (`benchmarks/fit_loop.py --adam tree tree_barrier --trips shared`;
            benchmarks/RESULTS.md, session BF). It needs the seeds' shared minibatch trip
            count (`fit`'s `axis_name`, as MBPO runs its fits): a batched loop predicate
            selects every carried buffer against its old value and brings the copies back.
            On the H100 (session BG, 20,000 rows) flat Adam's step took 0.157 against 0.167
            ms at 1 seed and 0.478 against 0.550 at 8, its copies 1 -> 0 and 2 -> 0; per-leaf
            Adam's 0.182 against 0.195 at 1 seed but 0.483 against 0.446 at 8, where it had
            no copies to lose and XLA fused it into 48 kernels instead of 41. Default True
            (with the default flat Adam, faster at both seed counts); 8-seed runs with
            `flat_adam=False` are faster without it. False is the step of runs saved before
            the default changed (structure; the same values up to float rounding).
        holdout_chunk: holdout rows evaluated per trip of the holdout loop, which runs only
            ceil(holdout rows / holdout_chunk) trips: early in a run the holdout holds a few
            hundred rows, but its static size is set by the buffer's capacity (max_holdout =
            5,000 rows for a capacity of 25,000 or more), and evaluating every member on all
            of them after each epoch cost 0.03 ms a minibatch step at 1 seed and 0.2 ms at 8
            seeds on the H100 when an epoch was 7 steps (`benchmarks/fit_loop.py --capacity`,
            benchmarks/RESULTS.md, session X). 0: the whole padded holdout in one pass
            (structure; the result is the same up to float rounding).
        matmul_dtype: "float32", or "bfloat16" for the members' matrix products in bfloat16
            with float32 sums, in training and in prediction (`mbpo_jax.precision`);
            parameters, gradients and Adam stay float32.
    """

    num_members: int = 7
    num_elites: int = 5
    hidden_sizes: tuple[int, ...] = (200, 200, 200, 200)
    activation: str = "silu"
    probabilistic: bool = True
    learn_reward: bool = True
    bootstrap: bool = False
    batch_size: int = 256
    max_epochs: int = 200
    max_holdout: int = 5000
    patience: int = 5
    learning_rate: float = 1e-3
    weight_decays: tuple[float, ...] | None = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
    holdout_ratio: float = 0.2
    improvement_threshold: float = 0.01
    logvar_bound_penalty: float = 0.01
    steps_per_trip: int = 1
    flat_adam: bool = True
    moments_barrier: bool = True
    holdout_chunk: int = 1024
    matmul_dtype: str = "float32"

    def validate(self) -> None:
        """Raises ValueError naming the first invalid field."""
        if self.num_members < 1:
            raise ValueError(f"num_members must be >= 1, got {self.num_members}")
        if not 1 <= self.num_elites <= self.num_members:
            raise ValueError(
                f"num_elites must be in [1, num_members={self.num_members}], got {self.num_elites}"
            )
        if len(self.hidden_sizes) == 0 or any(int(h) < 1 for h in self.hidden_sizes):
            raise ValueError(
                f"hidden_sizes must be non-empty positive ints, got {self.hidden_sizes}"
            )
        if self.activation not in ACTIVATIONS:
            raise ValueError(
                f"activation {self.activation!r} unknown; valid: {sorted(ACTIVATIONS)}"
            )
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.steps_per_trip < 1:
            raise ValueError(f"steps_per_trip must be >= 1, got {self.steps_per_trip}")
        if self.holdout_chunk < 0:
            raise ValueError(f"holdout_chunk must be >= 0, got {self.holdout_chunk}")
        check_matmul_dtype(self.matmul_dtype)
        if self.max_epochs < 1:
            raise ValueError(f"max_epochs must be >= 1, got {self.max_epochs}")
        if self.max_holdout < 0:
            raise ValueError(f"max_holdout must be >= 0, got {self.max_holdout}")
        if self.patience < 1:
            raise ValueError(f"patience must be >= 1, got {self.patience}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.weight_decays is not None:
            if len(self.weight_decays) != len(self.hidden_sizes) + 1:
                raise ValueError(
                    f"weight_decays needs len(hidden_sizes) + 1 = {len(self.hidden_sizes) + 1} "
                    f"values (hidden layers, then output), got {len(self.weight_decays)}"
                )
            if any(w < 0 for w in self.weight_decays):
                raise ValueError(f"weight_decays must be >= 0, got {self.weight_decays}")
        if not 0.0 <= self.holdout_ratio < 1.0:
            raise ValueError(f"holdout_ratio must be in [0, 1), got {self.holdout_ratio}")
        if self.improvement_threshold < 0:
            raise ValueError(
                f"improvement_threshold must be >= 0, got {self.improvement_threshold}"
            )
        if self.logvar_bound_penalty < 0:
            raise ValueError(f"logvar_bound_penalty must be >= 0, got {self.logvar_bound_penalty}")

    @property
    def layer_weight_decays(self) -> tuple[float, ...]:
        """The effective per-layer L2 coefficients (hidden layers, then output)."""
        if self.weight_decays is None:
            return mbpo_weight_decays(len(self.hidden_sizes))
        return tuple(self.weight_decays)


@struct.dataclass
class EnsembleState:
    """Everything of the ensemble that changes; carried through jit.

    Attributes:
        params: flax params of one member, every leaf stacked on a leading [M] axis. Layers are
            `hidden_{i}` and `out` (kernel, bias); probabilistic models add `max_logvar` and
            `min_logvar` [T] (per member, normalised target space).
        opt_state: Adam state, stacked per member (each member is optimised independently).
        input_stats: NormalizerState of [obs, action], D = O + A.
        target_stats: NormalizerState of [next_obs - obs, reward], D = T (T = O + 1, or O
            without a reward output).
        elites: int32 [B] member indices, best holdout MSE first.
        holdout_mse: float32 [M] holdout MSE (normalised targets) of the kept snapshot of each
            member at the last fit (+inf before any fit).
    """

    params: Params
    opt_state: optax.OptState
    input_stats: NormalizerState
    target_stats: NormalizerState
    elites: jax.Array
    holdout_mse: jax.Array


class _MemberMLP(nn.Module):
    """One ensemble member: MLP -> (mean [..., T], log-variance [..., T] or None)."""

    hidden_sizes: tuple[int, ...]
    out_size: int
    activation: str
    probabilistic: bool
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array | None]:
        # Truncated normal with std 1 / (2 sqrt(fan_in)), MBPO's and MBRL-Lib's initialiser.
        init = nn.initializers.variance_scaling(0.25, "fan_in", "truncated_normal")
        act = ACTIVATIONS[self.activation]
        dot = dense_dot_general(self.matmul_dtype)
        for i, width in enumerate(self.hidden_sizes):
            x = act(nn.Dense(width, kernel_init=init, dot_general=dot, name=f"hidden_{i}")(x))
        heads = 2 if self.probabilistic else 1
        out = nn.Dense(heads * self.out_size, kernel_init=init, dot_general=dot, name="out")(x)
        if not self.probabilistic:
            return out, None
        mean, raw_logvar = jnp.split(out, 2, axis=-1)
        max_lv = self.param(
            "max_logvar", nn.initializers.constant(MAX_LOGVAR_INIT), (self.out_size,)
        )
        min_lv = self.param(
            "min_logvar", nn.initializers.constant(MIN_LOGVAR_INIT), (self.out_size,)
        )
        # PETS appendix A.1: smooth clamp into [min_logvar, max_logvar].
        logvar = max_lv - nn.softplus(max_lv - raw_logvar)
        logvar = min_lv + nn.softplus(logvar - min_lv)
        return mean, logvar


def gaussian_nll(mean: jax.Array, logvar: jax.Array, target: jax.Array) -> jax.Array:
    """Exact Gaussian negative log-likelihood, averaged over all elements.

    0.5 * mean[(target - mean)^2 exp(-logvar) + logvar + log(2 pi)]. The training objective is
    MBPO's `2 * gaussian_nll - log(2 pi)` (same minimiser; keeps MBPO's decay/penalty scales).

    Args:
        mean, logvar, target: arrays of one shape [..., T].

    Returns:
        float32 scalar.
    """
    return 0.5 * jnp.mean(
        jnp.square(target - mean) * jnp.exp(-logvar) + logvar + jnp.log(2.0 * jnp.pi)
    )


@dataclasses.dataclass(frozen=True)
class DynamicsEnsemble:
    """The ensemble: config plus pure methods; hashable and static under jit.

    Attributes:
        config: EnsembleConfig (validated on construction).
        obs_size: O.
        action_size: A.
    """

    config: EnsembleConfig
    obs_size: int
    action_size: int

    def __post_init__(self) -> None:
        self.config.validate()
        if self.obs_size < 1:
            raise ValueError(f"obs_size must be >= 1, got {self.obs_size}")
        if self.action_size < 1:
            raise ValueError(f"action_size must be >= 1, got {self.action_size}")

    # ----------------------------------------------------------------- structure

    @property
    def input_size(self) -> int:
        """O + A."""
        return self.obs_size + self.action_size

    @property
    def target_size(self) -> int:
        """T = O + 1 (delta obs, reward), or O when the reward is not learned."""
        return self.obs_size + int(self.config.learn_reward)

    @property
    def net(self) -> _MemberMLP:
        """The flax module of one member."""
        c = self.config
        return _MemberMLP(
            hidden_sizes=tuple(c.hidden_sizes),
            out_size=self.target_size,
            activation=c.activation,
            probabilistic=c.probabilistic,
            matmul_dtype=c.matmul_dtype,
        )

    @property
    def optimizer(self) -> optax.GradientTransformation:
        """Adam; L2 decay is part of the loss (MBPO), not decoupled."""
        adam = optax.adam(self.config.learning_rate, b1=ADAM_B1, b2=ADAM_B2, eps=ADAM_EPS)
        return optax.flatten(adam) if self.config.flat_adam else adam

    def adam_updates(self, opt_state: optax.OptState, params: Params) -> Params:
        """The step that `optimizer.update` returned along with `opt_state`, from that state.

        Adam's step (Kingma & Ba 2015, Algorithm 1) needs only the updated moments and count:
        -lr * mu_hat / (sqrt(nu_hat) + eps), mu_hat = mu / (1 - b1^t), nu_hat = nu / (1 -
        b2^t), in optax's order of operations, so the values are the same.

        Args:
            opt_state: one member's `optimizer` state after its update.
            params: that member's parameters (only their structure is read, to unflatten a
                flat Adam's step).

        Returns:
            The step, shaped like `params`.
        """
        adam = opt_state[0]  # optax.adam = chain(scale_by_adam, scale_by_learning_rate)
        mu_hat = jax.tree.map(lambda m: m / (1 - ADAM_B1**adam.count).astype(m.dtype), adam.mu)
        nu_hat = jax.tree.map(lambda v: v / (1 - ADAM_B2**adam.count).astype(v.dtype), adam.nu)
        step_size = -self.config.learning_rate
        steps = jax.tree.map(lambda m, v: m / (jnp.sqrt(v) + ADAM_EPS) * step_size, mu_hat, nu_hat)
        if self.config.flat_adam:
            steps = ravel_pytree(params)[1](steps)
        return steps

    # ----------------------------------------------------------------- init

    def init(self, key: PRNGKey) -> EnsembleState:
        """Fresh ensemble: M independently initialised members, identity normalisers.

        Args:
            key: PRNG key.

        Returns:
            EnsembleState; elites are members 0..B-1 until the first fit.
        """
        c = self.config
        keys = jax.random.split(key, c.num_members)
        dummy = jnp.zeros((1, self.input_size), jnp.float32)
        params = jax.vmap(lambda k: self.net.init(k, dummy))(keys)
        opt_state = jax.vmap(self.optimizer.init)(params)
        return EnsembleState(
            params=params,
            opt_state=opt_state,
            input_stats=normalizer.init(self.input_size),
            target_stats=normalizer.init(self.target_size),
            elites=jnp.arange(c.num_elites, dtype=jnp.int32),
            holdout_mse=jnp.full((c.num_members,), jnp.inf, jnp.float32),
        )

    # ----------------------------------------------------------------- data

    def inputs(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        """Raw model inputs [..., O + A] = [obs, action]."""
        return jnp.concatenate([obs, action], axis=-1).astype(jnp.float32)

    def targets(self, obs: jax.Array, reward: jax.Array, next_obs: jax.Array) -> jax.Array:
        """Raw model targets [..., T] = [next_obs - obs, reward] (reward only if learnt)."""
        delta = (next_obs - obs).astype(jnp.float32)
        if not self.config.learn_reward:
            return delta
        return jnp.concatenate([delta, reward[..., None].astype(jnp.float32)], axis=-1)

    # ----------------------------------------------------------------- loss

    def weight_decay(self, params: Params) -> jax.Array:
        """sum_l wd_l * ||W_l||^2 / 2 over the kernels of one member (MBPO's L2 terms)."""
        p = params["params"]
        decays = self.config.layer_weight_decays
        names = [f"hidden_{i}" for i in range(len(self.config.hidden_sizes))] + ["out"]
        return sum(
            wd * 0.5 * jnp.sum(jnp.square(p[name]["kernel"]))
            for wd, name in zip(decays, names, strict=True)
        )

    def member_loss(
        self, params: Params, x: jax.Array, y: jax.Array, weights: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """Training objective of one member on a (masked) minibatch of normalised data.

        Args:
            params: one member's params (no member axis).
            x: [N, O + A] normalised inputs.
            y: [N, T] normalised targets.
            weights: [N] row weights (1 valid, 0 padding).

        Returns:
            (total loss, data term) scalars; the data term is MBPO's NLL form
            mean[(mu - y)^2 exp(-s) + s] (probabilistic) or the MSE (deterministic), and the
            total adds the log-variance bound penalty and the weight decay.
        """
        c = self.config
        mean, logvar = self.net.apply(params, x)
        n = jnp.maximum(jnp.sum(weights), 1.0)
        sq = jnp.square(mean - y)
        if c.probabilistic:
            per_row = jnp.mean(sq * jnp.exp(-logvar) + logvar, axis=-1)
            p = params["params"]
            bound = c.logvar_bound_penalty * (jnp.sum(p["max_logvar"]) - jnp.sum(p["min_logvar"]))
        else:
            per_row = jnp.mean(sq, axis=-1)
            bound = 0.0
        data = jnp.sum(weights * per_row) / n
        return data + bound + self.weight_decay(params), data

    # ----------------------------------------------------------------- training

    def fit(
        self,
        state: EnsembleState,
        buffer: ReplayBuffer,
        key: PRNGKey,
        axis_name: str | None = None,
    ) -> tuple[EnsembleState, dict[str, jax.Array]]:
        """Trains every member to convergence on `buffer`'s valid rows: `model_fit.fit`."""
        return model_fit.fit(self, state, buffer, key, axis_name)

    # ----------------------------------------------------------------- prediction

    def _predict_rows(
        self,
        state: EnsembleState,
        obs: jax.Array,
        action: jax.Array,
        apply_fn: Callable[[jax.Array], tuple[jax.Array, jax.Array | None]],
    ) -> tuple[jax.Array, jax.Array]:
        """De-normalised (mean, logvar) [K, ..., T] of `apply_fn` on the normalised input rows.

        The one place where inputs are normalised and outputs de-normalised. `apply_fn` maps the
        normalised rows x [R, I] (R = prod of obs's leading axes) to (mean [K, R, T], logvar
        [K, R, T] or None for the deterministic model) in normalised target space.
        """
        batch_shape = obs.shape[:-1]
        x = normalizer.normalize(state.input_stats, self.inputs(obs, action))
        x = x.reshape((-1, self.input_size))
        mean, logvar = apply_fn(x)
        std = state.target_stats.std
        mean = mean * std + state.target_stats.mean
        # Raw-unit variance is var * std^2; the deterministic model has zero variance.
        logvar = jnp.full_like(mean, -jnp.inf) if logvar is None else logvar + 2.0 * jnp.log(std)
        k = mean.shape[0]
        shape = (k, *batch_shape, self.target_size)
        return mean.reshape(shape), logvar.reshape(shape)

    def _predict_params(
        self, state: EnsembleState, params: Params, obs: jax.Array, action: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """De-normalised (mean, logvar) [K, ..., T] of the K members stacked in `params`."""
        return self._predict_rows(
            state, obs, action, lambda x: jax.vmap(lambda p: self.net.apply(p, x))(params)
        )

    def _predict_stratified(
        self, state: EnsembleState, obs: jax.Array, action: jax.Array, key: PRNGKey
    ) -> tuple[jax.Array, jax.Array]:
        """(mean, logvar) [..., T] of each row under one elite, stratified over the rows.

        The R rows are padded to R' = B * ceil(R / B) slots, a uniform random permutation of the
        slots is split into B groups of R' / B, and group j is evaluated by elite j only; padded
        slots are dropped afterwards. Each elite thus sees exactly R' / B slots (the real rows
        per elite differ by at most R' - R < B), and each row's slot, hence its elite, is
        uniform: the same marginal as "random_elite" with B times fewer network evaluations.
        """
        params = self.elite_params(state)
        b = self.config.num_elites

        def apply_fn(x):
            rows = x.shape[0]
            group = -(-rows // b)  # ceil(R / B)
            slots = b * group
            perm = jax.random.permutation(key, slots).astype(jnp.int32)  # slot s holds row perm[s]
            x = jnp.pad(x, ((0, slots - rows), (0, 0)))  # rows >= R are padding
            groups = x[perm].reshape(b, group, self.input_size)
            mean, logvar = jax.vmap(self.net.apply)(params, groups)  # [B, R'/B, T] each
            # Inverse permutation: row r sits in slot inv[r]; only the R real rows are gathered.
            inv = jnp.zeros((slots,), jnp.int32).at[perm].set(jnp.arange(slots, dtype=jnp.int32))
            inv = inv[:rows]

            def unpermute(y):
                return y.reshape(slots, -1)[inv][None]

            return unpermute(mean), None if logvar is None else unpermute(logvar)

        mean, logvar = self._predict_rows(state, obs, action, apply_fn)
        return mean[0], logvar[0]

    def predict(
        self, state: EnsembleState, obs: jax.Array, action: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """Every member's Gaussian over [next_obs - obs, reward], de-normalised.

        This is also the helper for uncertainty measures over the whole ensemble (MAX's
        Jensen-Shannon utility, disagreement): all M members' means and log-variances at once.

        Args:
            state: EnsembleState.
            obs: [N, O] (any leading axes [...] work).
            action: [N, A].

        Returns:
            (mean, logvar), each float32 [M, N, T] with T = O + 1 ([delta_obs, reward]) or O if
            `learn_reward=False`. The deterministic model returns logvar = -inf (zero variance).
        """
        return self._predict_params(state, state.params, obs, action)

    def elite_params(self, state: EnsembleState) -> Params:
        """The elites' params, stacked on a leading [B] axis (best holdout MSE first)."""
        return jax.tree.map(lambda p: p[state.elites], state.params)

    def disagreement(self, state: EnsembleState, obs: jax.Array, action: jax.Array) -> jax.Array:
        """Epistemic spread: variance across all members of the predicted means, summed over T.

        Args:
            state: EnsembleState.
            obs: [N, O]; action: [N, A].

        Returns:
            float32 [N].
        """
        mean, _ = self.predict(state, obs, action)
        return jnp.sum(jnp.var(mean, axis=0), axis=-1)

    def step(
        self,
        state: EnsembleState,
        obs: jax.Array,
        action: jax.Array,
        key: PRNGKey,
        mode: str = "random_elite",
        member_idx: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        """Samples one model transition per row.

        Modes (PETS section 5 propagation; MBPO appendix C):
          "random_elite": each row draws a uniformly random elite and samples its Gaussian
              (MBPO; PETS TS-1). Rows draw independently; every row is evaluated by all B
              elites and one prediction is kept (B network passes per row).
          "stratified_elite": PETS TS-1 (section 5, where rows draw independently) with the
              elites drawn without replacement over the rows instead: a random permutation of
              the N rows is split into B equal groups (rows padded to B * ceil(N / B), padding
              dropped), one group per elite, each row then samples its elite's Gaussian.
              Each row's elite is still uniform over the elites (as in "random_elite"), but
              the rows are no longer independent: every elite gets exactly ceil(N / B) slots
              (stratified sampling, lower variance of the per-elite share). Each group is
              evaluated only by its own elite: one network pass per row, B times fewer than
              "random_elite". Used by the planners' TS-1 and, by default
              (`MBPOConfig.rollout_elites`), MBPO's branched rollouts.
          "member": row i samples the Gaussian of member `member_idx[i]` (an index into all M
              members, in [0, M); pass `state.elites[j]` to address elites) - PETS TS-inf.
          "mean": mean over the elites of their means, no noise.

        Args:
            state: EnsembleState.
            obs: [N, O] (any leading axes [...] work).
            action: [N, A].
            key: PRNG key (unused by "mean").
            mode: static, one of `STEP_MODES`.
            member_idx: int [N], required by "member".

        Returns:
            (next_obs [N, O], reward [N]). With `learn_reward=False` the reward is zeros:
            callers use env.reward_fn(obs, action, next_obs) instead.
        """
        if mode not in STEP_MODES:
            raise ValueError(f"mode {mode!r} unknown; valid: {STEP_MODES}")
        key_member, key_noise = jax.random.split(key)
        if mode == "mean":
            mean, _ = self._predict_params(state, self.elite_params(state), obs, action)
            sample = jnp.mean(mean, axis=0)
        else:
            if mode == "stratified_elite":
                mean, logvar = self._predict_stratified(state, obs, action, key_member)
            else:
                if mode == "random_elite":
                    params = self.elite_params(state)
                    mean, logvar = self._predict_params(state, params, obs, action)
                    idx = jax.random.randint(key_member, obs.shape[:-1], 0, self.config.num_elites)
                else:
                    if member_idx is None:
                        raise ValueError('mode="member" needs member_idx [N]')
                    chex.assert_shape(member_idx, obs.shape[:-1])
                    mean, logvar = self.predict(state, obs, action)
                    idx = member_idx.astype(jnp.int32)
                pick = idx[None, ..., None]
                mean = jnp.take_along_axis(mean, pick, axis=0)[0]
                logvar = jnp.take_along_axis(logvar, pick, axis=0)[0]
            noise = jax.random.normal(key_noise, mean.shape, mean.dtype)
            sample = mean + jnp.exp(0.5 * logvar) * noise
        next_obs = obs + sample[..., : self.obs_size]
        if self.config.learn_reward:
            reward = sample[..., self.obs_size]
        else:
            reward = jnp.zeros(obs.shape[:-1], sample.dtype)
        return next_obs, reward
