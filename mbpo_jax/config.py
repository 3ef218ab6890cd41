"""Frozen MBPO configuration and the per-environment presets, all in one place.

Sizes, counts and capacities are static (they shape the compiled program); rates and ratios are
plain numbers. Every field can be overridden from the CLI (`--set sac.learning_rate=1e-4`).
Values follow the original MBPO defaults (Janner et al. 2019, appendix C) unless noted.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from mbpo_jax import model_fit
from mbpo_jax.dynamics import EnsembleConfig
from mbpo_jax.exploration import MAXConfig
from mbpo_jax.sac import SACConfig

# `MBPOConfig.rollout_elites` -> the ensemble's step mode for branched rollouts
ROLLOUT_ELITES = {"stratified": "stratified_elite", "independent": "random_elite"}
# `MBPOConfig.init_exploration`: who acts before learning starts
INIT_EXPLORATION = ("random", "max")
# the nested configurations `override` reaches as PREFIX.NAME
COMPONENTS = ("ensemble", "sac", "exploration")


@dataclass(frozen=True)
class MBPOConfig:
    """Everything one MBPO run needs.

    Structure (static):
        env: registered environment name (`envs.names()`).
        env_options: extra `envs.make` options as (name, value) pairs.
        num_envs: parallel environments per seed (the paper: 1).
        episode_length: time limit of training and evaluation episodes.
        steps_per_epoch: environment transitions per epoch (per seed, all envs together).
        init_exploration_steps: transitions before learning starts, which train the model only.
        init_exploration: who acts in them: "random" (uniform actions, MBPO) or "max" (MAX's
            explorer after `exploration.random_steps` random ones; paper 001, section IV-B;
            `mbpo_jax/exploration.py`). "max" needs exploration to end on a fit boundary.
        model_train_freq: transitions between two model fits (each followed by fresh rollouts).
        rollout_batch_size: branched rollouts started per model fit.
        retain_epochs: epochs of model rollouts D_model keeps (its capacity is
            rollout_batch_size * max k * fits per epoch * retain_epochs, as in MBPO's code).
        num_sac_updates: SAC gradient updates G per environment transition.
        env_capacity: capacity of D_env (0: the total number of steps of the run).
        total_steps: transitions per seed of the whole run (the CLI's default budget).
        eval_episodes: parallel deterministic test episodes per evaluation.
        eval_every: epochs between evaluations.
        physics: MJX physics, "faithful", "fast" or "solver I:L" (`envs.base.solver_caps`).
        rollout_elites: how branched rollouts pick each sample's elite: "stratified" (every
            elite takes an equal random share of the samples, each evaluated by its own elite
            only) or "independent" (an independent uniform draw per sample, MBPO's code, which
            evaluates every elite on every sample). Both give each sample a uniformly random
            elite; "stratified" costs 1/B of the network passes and activation memory.
        compact_fits: with several seeds, each model fit narrows its seed vmap as the seeds'
            fits stop (`model_fit.fit_seeds`: widths S, S/2, ..., 1), so the slowest seed's
            last epochs do not cost every seed's; the same results, more to compile. On by
            default since the card timed it (8 seeds' fit steps 0.69x as costly on an H100,
            benchmarks/RESULTS.md, session BI); one seed's fit is one phase of width 1.
        compact_widths: the widths of those phases, "halving" (S, ceil(S/2), ..., 1, the
            one the card timed) or "every" (S, S-1, ..., 1: a phase for each seed that stops,
            S programs to compile; `model_fit.phase_widths`).
    Numbers:
        real_ratio: share of each SAC batch drawn from D_env (the rest from D_model).
        rollout_schedule: (start epoch, end epoch, min k, max k), truncated linear in the epoch.
    Components:
        ensemble: dynamics-model configuration.
        sac: SAC configuration (the task policy's, and MAX's explorers').
        exploration: MAX's configuration (read only when `init_exploration == "max"`).
    """

    env: str = "hopper"
    env_options: tuple[tuple[str, Any], ...] = ()
    num_envs: int = 1
    episode_length: int = 1000
    steps_per_epoch: int = 1000
    init_exploration_steps: int = 5000
    model_train_freq: int = 250
    rollout_batch_size: int = 100_000
    retain_epochs: int = 1
    num_sac_updates: int = 20
    env_capacity: int = 0
    total_steps: int = 125_000
    eval_episodes: int = 100
    eval_every: int = 1
    physics: str = "faithful"
    rollout_elites: str = "stratified"
    compact_fits: bool = True
    compact_widths: str = "halving"
    init_exploration: str = "random"
    real_ratio: float = 0.05
    rollout_schedule: tuple[int, int, int, int] = (20, 150, 1, 15)
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    exploration: MAXConfig = field(default_factory=MAXConfig)

    # --- derived sizes --------------------------------------------------------------------
    @property
    def max_rollout_length(self) -> int:
        return max(self.rollout_schedule[2], self.rollout_schedule[3])

    @property
    def fits_per_epoch(self) -> int:
        return max(1, self.steps_per_epoch // self.model_train_freq)

    @property
    def model_capacity(self) -> int:
        return (
            self.rollout_batch_size
            * self.max_rollout_length
            * self.fits_per_epoch
            * self.retain_epochs
        )

    @property
    def env_buffer_capacity(self) -> int:
        return self.env_capacity or self.total_steps

    @property
    def updates_per_step(self) -> int:
        """SAC updates per vectorised step: G for each of its num_envs transitions."""
        return self.num_sac_updates * self.num_envs

    @property
    def sac_real_batch(self) -> int:
        return round(self.sac.batch_size * self.real_ratio)

    def validate(self) -> MBPOConfig:
        """Checks the configuration before anything compiles; raises ValueError naming the field.

        Returns:
            self, so that `config.validate()` can be chained.
        """
        import envs  # late: importing the registry is cheap, building an env is not

        if self.env not in envs.names():
            raise ValueError(f"env: unknown environment {self.env!r}; valid: {envs.names()}")
        try:
            envs.solver_caps(self.physics)
        except ValueError as e:
            raise ValueError(f"physics: {e}") from None
        if self.compact_widths not in model_fit.PHASE_WIDTHS:
            raise ValueError(
                f"compact_widths: must be one of {list(model_fit.PHASE_WIDTHS)}, got "
                f"{self.compact_widths!r}"
            )
        if self.rollout_elites not in ROLLOUT_ELITES:
            raise ValueError(
                f"rollout_elites: must be one of {sorted(ROLLOUT_ELITES)}, got "
                f"{self.rollout_elites!r}"
            )
        positive = (
            "num_envs",
            "episode_length",
            "steps_per_epoch",
            "model_train_freq",
            "rollout_batch_size",
            "retain_epochs",
            "num_sac_updates",
            "total_steps",
            "eval_episodes",
            "eval_every",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")
        if self.init_exploration_steps < 0 or self.env_capacity < 0:
            raise ValueError("init_exploration_steps and env_capacity must be >= 0")
        for name in ("steps_per_epoch", "model_train_freq", "init_exploration_steps"):
            if getattr(self, name) % self.num_envs:
                raise ValueError(
                    f"{name}: {getattr(self, name)} is not a multiple of num_envs={self.num_envs}"
                )
        if self.steps_per_epoch % self.model_train_freq:
            raise ValueError(
                f"model_train_freq: {self.model_train_freq} does not divide "
                f"steps_per_epoch={self.steps_per_epoch}"
            )
        if not 0.0 <= self.real_ratio <= 1.0:
            raise ValueError(f"real_ratio: must be in [0, 1], got {self.real_ratio}")
        start, end, k_min, k_max = self.rollout_schedule
        if len(self.rollout_schedule) != 4 or end < start or k_min < 1 or k_max < 1:
            raise ValueError(
                "rollout_schedule: expected (start epoch, end epoch >= start, min k >= 1, "
                f"max k >= 1), got {self.rollout_schedule}"
            )
        if self.env_buffer_capacity < self.init_exploration_steps:
            raise ValueError(
                f"env_capacity: {self.env_buffer_capacity} cannot hold the "
                f"{self.init_exploration_steps} exploration steps"
            )
        if self.rollout_batch_size > self.model_capacity:
            raise ValueError("rollout_batch_size exceeds the model buffer capacity")
        if self.init_exploration not in INIT_EXPLORATION:
            raise ValueError(
                f"init_exploration: must be one of {list(INIT_EXPLORATION)}, got "
                f"{self.init_exploration!r}"
            )
        if self.init_exploration == "max":
            if self.init_exploration_steps % self.model_train_freq:
                raise ValueError(
                    f"init_exploration: 'max' re-learns its explorer at each fit, so "
                    f"init_exploration_steps={self.init_exploration_steps} must be a multiple "
                    f"of model_train_freq={self.model_train_freq}"
                )
            if not self.ensemble.probabilistic:
                raise ValueError(
                    "init_exploration: 'max' needs a probabilistic ensemble (its utility is a "
                    "divergence between the members' Gaussians)"
                )
            self.exploration.validate(
                self.model_train_freq, self.init_exploration_steps, self.model_capacity
            )
        self.ensemble.validate()
        self.sac.validate()
        return self

    # --- (de)serialisation ------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MBPOConfig:
        d = dict(d)
        ensemble = dict(d.get("ensemble", {}))
        if ensemble.get("steps_per_trip") == 0:
            # runs saved before 2026-12-14 stored 0 ("auto"); the fit is the same for every
            # value, so such a run resumes with today's default
            ensemble["steps_per_trip"] = EnsembleConfig.steps_per_trip
        if "ensemble" in d:
            # a saved ensemble without the key fitted with per-leaf Adam (the default until
            # 2026-12-16), whose optimiser state a flat Adam's template would not restore
            ensemble.setdefault("flat_adam", False)
            # nor did it write the moments behind a barrier (the default since 2026-12-22):
            # the same values up to rounding, but a rerun should compile the step it ran
            ensemble.setdefault("moments_barrier", False)
            # and a saved run without `compact_fits` fitted its seeds under the plain vmap
            # (the only way until 2026-12-22), for the same reason
            d.setdefault("compact_fits", False)
        d["ensemble"] = _build(EnsembleConfig, ensemble)
        sac = dict(d.get("sac", {}))
        if "sac" in d:
            # a saved SAC without the key ran the critics' shared first layer as one product
            # (the only layout until 2026-12-22); the parameters are the same either way
            sac.setdefault("critic_input", "shared")
        d["sac"] = _build(SACConfig, sac)
        d["exploration"] = _build(MAXConfig, dict(d.get("exploration", {})))
        d["env_options"] = tuple(tuple(p) for p in d.get("env_options", ()))
        d["rollout_schedule"] = tuple(d.get("rollout_schedule", cls.rollout_schedule))
        return _build(cls, d)


def _build(cls: type, d: dict[str, Any]) -> Any:
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown field(s) {unknown}; valid: {sorted(names)}")
    # JSON turns tuples into lists; configs must stay hashable
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _coerce(value: str, current: Any) -> Any:
    """Parses a CLI override string to the type of the field's current value."""
    if isinstance(current, bool):
        if value.lower() in ("1", "true", "yes"):
            return True
        if value.lower() in ("0", "false", "no"):
            return False
        raise ValueError(f"expected a boolean, got {value!r}")
    if isinstance(current, int):
        return int(float(value)) if "e" in value.lower() else int(value)
    if isinstance(current, float):
        return float(value)
    if isinstance(current, tuple) or current is None:
        if value.strip() in ("None", "none", "null"):
            return None  # e.g. `ensemble.weight_decays=None`: MBPO's decays for the depth
        if value.strip()[:1] in "[({":
            parsed = json.loads(value)
            if isinstance(parsed, list):
                return tuple(tuple(x) if isinstance(x, list) else x for x in parsed)
            return parsed
        if current is None:
            try:
                return json.loads(value)
            except json.JSONDecodeError:
                return value
        # a bare word where a list belongs was once kept as a string ("None" has 4 letters)
        raise ValueError(f"expected a list such as [1, 2] or None, got {value!r}")
    return value


def override(config: MBPOConfig, assignments: list[str]) -> MBPOConfig:
    """Applies `field=value` / `ensemble.field=value` / `sac.field=value` /
    `exploration.field=value` overrides.

    Raises:
        ValueError: unknown field (the message lists the valid ones) or a malformed value.
    """
    for item in assignments:
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected FIELD=VALUE")
        path, value = item.split("=", 1)
        parts = path.strip().split(".")
        if len(parts) == 1:
            config = _replace(config, parts[0], value)
        elif len(parts) == 2 and parts[0] in COMPONENTS:
            sub = _replace(getattr(config, parts[0]), parts[1], value)
            config = dataclasses.replace(config, **{parts[0]: sub})
        else:
            raise ValueError(
                f"override {item!r}: fields are NAME or one of "
                f"{', '.join(c + '.NAME' for c in COMPONENTS)}"
            )
    return config


def _replace(obj: Any, name: str, value: str) -> Any:
    names = [f.name for f in dataclasses.fields(obj)]
    if name not in names:
        raise ValueError(f"unknown {type(obj).__name__} field {name!r}; valid: {names}")
    try:
        return dataclasses.replace(obj, **{name: _coerce(value, getattr(obj, name))})
    except (ValueError, json.JSONDecodeError) as e:
        raise ValueError(f"{type(obj).__name__}.{name}: {e}") from e


# --- presets ---------------------------------------------------------------------------------
def _hopper() -> MBPOConfig:
    # MBPO Hopper: 7 members / 5 elites of 4x200, 100k rollouts every 250 steps, real ratio
    # 0.05, G = 20, schedule [20, 150, 1, 15], target entropy -1. Physics "fast": the same
    # one-step error against Gymnasium as "faithful" (tests/test_envs.py) at 3.2x the env
    # steps/s on an H100 (benchmarks/RESULTS.md).
    return MBPOConfig(
        env="hopper",
        physics="fast",
        rollout_schedule=(20, 150, 1, 15),
        num_sac_updates=20,
        sac=SACConfig(target_entropy=-1.0),
    )


def _hopper_vec() -> MBPOConfig:
    # MBPO Hopper with each seed's 1000 transitions per epoch from 10 environments in 100
    # vectorised steps, each followed by 10 x G = 200 SAC updates (still G per transition), for
    # the same 4 fits and rollouts per epoch. On the GPU the small-batch env step costs about the
    # same at 4 or 40 environments, so the epoch's env time drops about 10x: 1.52 s at 8 seeds
    # on an H100 against 10.74 s at 4 with one env each (issue 7; benchmarks/RESULTS.md,
    # session M). Its curve is not worse than the 1-env preset's: 954 +- 732 at 25k and 2503 +-
    # 1033 at 50k over 4 seeds (session P, to 64k); the 125k end point is still to be run.
    return dataclasses.replace(_hopper(), num_envs=10)


def _hopper_vec25() -> MBPOConfig:
    # `hopper-vec` with 25 environments per seed: 40 vectorised steps an epoch, 500 SAC updates
    # after each (still G = 20 per transition); 25 is the smallest count above 10 that divides
    # the 250-step fit interval. One seed on an H200 (session U): 2.93 s of an epoch outside the
    # fits, 3395.5 eval return at 125k, 718.3 s for the run with its 124.9 s compile; the small
    # CPU preset learns as with 10 (benchmarks/RESULTS.md, issue 7).
    return dataclasses.replace(_hopper(), num_envs=25)


def _hopper_vec50() -> MBPOConfig:
    # `hopper-vec` with 50 environments per seed (20 vectorised steps an epoch, 1,000 SAC
    # updates after each, still G = 20 per transition) and the Newton solver's line search cut
    # from 8 to 1 iteration ("solver 4:1": the same one-step error against Gymnasium as
    # "faithful" on Hopper, benchmarks/solver_fidelity.py). One seed on an H100 (session AF):
    # 527.5 s for 125k steps without its 113.8 s compile, against 579.8 s for `hopper-vec25`,
    # and 3,532.0 eval return at 125k. On the small CPU preset 4:1 learns as 4:8 does over
    # twelve seeds, and 50 envs at least as well as 25 over ten (benchmarks/RESULTS.md, issue 7).
    return dataclasses.replace(_hopper(), num_envs=50, physics="solver 4:1")


def _halfcheetah(env: str) -> MBPOConfig:
    # MBPO HalfCheetah: k = 1 throughout, G = 40, target entropy -3, 400 epochs; "fast"
    # physics as for Hopper.
    return MBPOConfig(
        env=env,
        physics="fast",
        rollout_schedule=(20, 100, 1, 1),
        num_sac_updates=40,
        total_steps=400_000,
        sac=SACConfig(target_entropy=-3.0),
    )


def _cpu_quick(env: str) -> MBPOConfig:
    # Minutes on a laptop CPU: tiny ensemble and rollouts, few updates; not paper quality.
    return MBPOConfig(
        env=env,
        physics="fast",
        steps_per_epoch=250,
        init_exploration_steps=500,
        model_train_freq=250,
        rollout_batch_size=2_000,
        num_sac_updates=5,
        total_steps=2_000,
        eval_episodes=5,
        eval_every=2,
        rollout_schedule=(1, 4, 1, 5),
        ensemble=EnsembleConfig(
            num_members=5, num_elites=3, hidden_sizes=(64, 64), max_epochs=20, weight_decays=None
        ),
        sac=SACConfig(hidden_sizes=(64, 64), batch_size=128),
    )


def _point_mass() -> MBPOConfig:
    # The pure-JAX toy task: a fast end-to-end check of the whole loop.
    return MBPOConfig(
        env="point_mass",
        episode_length=20,
        steps_per_epoch=100,
        init_exploration_steps=100,
        model_train_freq=50,
        rollout_batch_size=256,
        num_sac_updates=4,
        total_steps=1_000,
        eval_episodes=16,
        eval_every=1,
        real_ratio=0.1,
        rollout_schedule=(0, 2, 1, 3),
        ensemble=EnsembleConfig(
            num_members=3, num_elites=2, hidden_sizes=(32, 32), max_epochs=30, weight_decays=None
        ),
        sac=SACConfig(hidden_sizes=(32, 32), batch_size=64),
    )


PRESETS = {
    "hopper": _hopper,
    "hopper-vec": _hopper_vec,
    "hopper-vec25": _hopper_vec25,
    "hopper-vec50": _hopper_vec50,
    "halfcheetah": lambda: _halfcheetah("halfcheetah"),
    "halfcheetah_flip": lambda: _halfcheetah("halfcheetah_flip"),
    "ohob_cube": lambda: dataclasses.replace(
        _hopper(),
        env="ohob_cube",
        physics="faithful",  # "fast" is not validated on the ball's rolling contact
        episode_length=500,  # OHOBCube.episode_length: 10 s at 50 Hz
        rollout_schedule=(1, 20, 1, 5),
        total_steps=20_000,
        init_exploration_steps=2_000,
        sac=SACConfig(),
    ),
    "point_mass": _point_mass,
    "hopper-cpu-quick": lambda: _cpu_quick("hopper"),
}


def preset(name: str) -> MBPOConfig:
    """The preset configuration `name`; raises ValueError listing the valid names."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]()
