"""MBPO as one compiled training epoch, vmapped over seeds (Janner et al. 2019, Algorithm 2).

One epoch is a `lax.scan` over environment steps. Each step:

1. every `model_train_freq` transitions (after the random exploration phase): fit the ensemble
   to convergence on D_env and refill D_model with branched rollouts (`rollout.py`);
2. act in the environment with the policy (uniform random during exploration), insert into D_env;
3. G SAC updates on batches mixing `real_ratio` of D_env with D_model.

When exploration ends on a fit boundary (the presets), the scan runs over fit intervals
("chunks") instead, each one exploring or learning throughout, so the fit/learn decisions are
two `lax.cond`s per chunk (fit? explore or learn?) rather than two per step
(`MBPO.chunk_steps`). Both loops compute the same run: bitwise on the point mass (tested); on
MJX envs up to float rounding, because XLA fuses the physics differently in the two programs
(3e-6 after one Hopper epoch).

Seeds: every per-seed leaf of `TrainState.seeds` has a leading [S] axis and the per-seed work is
`vmap`ped, while the step counter is shared. Keeping the counter unbatched keeps the `lax.cond`s
on it real branches under vmap (a batched predicate would turn them into selects that run both
sides), so S seeds cost one program and one model fit per fit step, not S x both branches.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from flax import struct

import envs
from mbpo_jax import exploration, model_fit, replay
from mbpo_jax.config import ROLLOUT_ELITES, MBPOConfig
from mbpo_jax.dynamics import DynamicsEnsemble, EnsembleState
from mbpo_jax.evaluation import Episodes, run_episodes
from mbpo_jax.replay import ReplayBuffer
from mbpo_jax.rollout import branched_rollout, rollout_length
from mbpo_jax.sac import SAC, SACState
from mbpo_jax.types import SEED_AXIS, Transition

Metrics = dict[str, jax.Array]


@struct.dataclass
class SeedState:
    """Everything one seed carries between steps (leaves get a leading [S] axis in TrainState).

    Attributes:
        env_state: batched brax State of the `num_envs` training environments.
        env_buffer: D_env, real transitions.
        model_buffer: D_model, branched-rollout transitions.
        model: ensemble parameters, optimiser, normaliser and elites.
        sac: SAC parameters, targets, temperature and optimisers.
        key: this seed's PRNG key.
        episode_return: [num_envs] return of the running training episodes.
    """

    env_state: State
    env_buffer: ReplayBuffer
    model_buffer: ReplayBuffer
    model: EnsembleState
    sac: SACState
    key: jax.Array
    episode_return: jax.Array


@struct.dataclass
class TrainState:
    """The whole run: per-seed states plus counters shared by all seeds.

    Attributes:
        seeds: SeedState with a leading [S] axis on every leaf.
        step: int32 scalar, vectorised environment steps taken (transitions = step * num_envs).
        epoch: int32 scalar, epochs completed.
    """

    seeds: SeedState
    step: jax.Array
    epoch: jax.Array

    @property
    def num_seeds(self) -> int:
        return int(self.seeds.key.shape[0])


@dataclasses.dataclass(frozen=True)
class MBPO:
    """The MBPO algorithm for one configuration; hashable, so its methods jit with it static.

    Usage:
        algo = MBPO(preset("hopper").validate())
        state = algo.init(seeds=[0, 1, 2, 3])
        state, metrics = algo.train_epoch(state)      # one compiled call per epoch
        returns = algo.evaluate(state, key).returns   # [S, eval_episodes]
    """

    config: MBPOConfig

    def __post_init__(self) -> None:
        # Build the components now, outside any trace: an environment first constructed inside
        # a jitted method would keep tracers (MJX model arrays) as attributes.
        for name in ("env", "train_env", "model", "sac"):
            getattr(self, name)

    # --- components (built once, cached on the instance) -------------------------------
    @functools.cached_property
    def env(self) -> Env:
        options = dict(self.config.env_options)
        options.setdefault("physics", self.config.physics)
        return envs.make(self.config.env, **options)

    @functools.cached_property
    def train_env(self) -> Env:
        return envs.wrap_for_training(self.env, self.config.episode_length)

    @functools.cached_property
    def model(self) -> DynamicsEnsemble:
        return DynamicsEnsemble(
            self.config.ensemble, self.env.observation_size, self.env.action_size
        )

    @functools.cached_property
    def sac(self) -> SAC:
        return SAC(self.config.sac, self.env.observation_size, self.env.action_size)

    @property
    def steps_per_call(self) -> int:
        return self.config.steps_per_epoch // self.config.num_envs

    # --- init ----------------------------------------------------------------------------
    def init(self, seeds: int | Sequence[int] = 1) -> TrainState:
        """Builds the train state for the given seeds (an int S means seeds 0..S-1).

        Seed s uses `jax.random.PRNGKey(s)`, so seed 0 of a vmapped run equals a single-seed run.
        """
        keys = _seed_keys(seeds)
        program = self._executables.get(_signature("init", keys), self._init_seeds)
        state = TrainState(seeds=program(keys), step=jnp.int32(0), epoch=jnp.int32(0))
        return commit(state)

    @functools.partial(jax.jit, static_argnums=0)
    def _init_seeds(self, keys: jax.Array) -> SeedState:
        return jax.vmap(self._init_seed)(keys)

    def _init_seed(self, key: jax.Array) -> SeedState:
        cfg = self.config
        key, key_env, key_model, key_sac = jax.random.split(key, 4)
        env_state = self.train_env.reset(jax.random.split(key_env, cfg.num_envs))
        obs_size, act_size = self.env.observation_size, self.env.action_size
        example = Transition(
            obs=jnp.zeros(obs_size),
            action=jnp.zeros(act_size),
            reward=jnp.float32(0),
            next_obs=jnp.zeros(obs_size),
            terminal=jnp.float32(0),
        )
        return SeedState(
            env_state=env_state,
            env_buffer=replay.init(example, cfg.env_buffer_capacity),
            model_buffer=replay.init(example, cfg.model_capacity),
            model=self.model.init(key_model),
            sac=self.sac.init(key_sac),
            key=key,
            episode_return=jnp.zeros(cfg.num_envs),
        )

    # --- the three phases of a step (per seed) ---------------------------------------------
    def _model_phase(self, s: SeedState, k: jax.Array) -> tuple[SeedState, Metrics]:
        """Algorithm 2 lines 3 and 6-9: fit the ensemble, refill D_model with k-step rollouts."""
        key, key_fit, key_roll = jax.random.split(s.key, 3)
        s, fit_metrics = self._fit(s, key_fit)
        s, roll_metrics = self._rollout(s, k, key_roll)
        return s.replace(key=key), {**fit_metrics, **roll_metrics}

    def _model_phase_seeds(self, seeds: SeedState, k: jax.Array) -> tuple[SeedState, Metrics]:
        """`_model_phase` for every seed ([S, ...]): vmapped, or with `compact_fits` the fits
        of all seeds in one `model_fit.fit_seeds` (the keys split as `_model_phase` splits
        them, so both give the same results)."""
        if not self.config.compact_fits:
            return jax.vmap(self._model_phase, in_axes=(0, None), axis_name=SEED_AXIS)(seeds, k)
        keys = jax.vmap(lambda key: jax.random.split(key, 3))(seeds.key)
        model_states, fit_metrics = model_fit.fit_seeds(
            self.model, seeds.model, seeds.env_buffer, keys[:, 1], self.config.compact_widths
        )
        seeds = seeds.replace(model=model_states)
        seeds, roll_metrics = jax.vmap(self._rollout, in_axes=(0, None, 0))(seeds, k, keys[:, 2])
        fit_metrics = jax.vmap(_model_metrics)(fit_metrics)
        return seeds.replace(key=keys[:, 0]), {**fit_metrics, **roll_metrics}

    def _fit(self, s: SeedState, key: jax.Array) -> tuple[SeedState, Metrics]:
        model_state, fit_metrics = self.model.fit(s.model, s.env_buffer, key, SEED_AXIS)
        return s.replace(model=model_state), _model_metrics(fit_metrics)

    def _rollout(self, s: SeedState, k: jax.Array, key: jax.Array) -> tuple[SeedState, Metrics]:
        model_buffer, roll = branched_rollout(
            self.model,
            s.model,
            self.sac,
            s.sac.policy_params,
            s.env_buffer,
            s.model_buffer,
            self.env.termination_fn,
            key,
            batch_size=self.config.rollout_batch_size,
            length=k,
            mode=ROLLOUT_ELITES[self.config.rollout_elites],
            # the exact reward where the ensemble learns none (`ensemble.learn_reward=false`)
            reward_fn=None if self.config.ensemble.learn_reward else self.env.reward_fn,
        )
        metrics = {f"rollout/{n}": _scalar(v) for n, v in roll._asdict().items()}
        return s.replace(model_buffer=model_buffer), metrics

    def _max_phase_seeds(self, seeds: SeedState) -> tuple[SeedState, tuple[Any, Metrics]]:
        """MAX's re-learning (`init_exploration="max"`): fit every seed's ensemble to D_env,
        then train a fresh explorer in its exploration MDP (`exploration.learn_explorer`).

        Takes and returns the seed-batched states [S, ...]; D_model serves as the imagined
        transitions' buffer and comes back empty.

        Returns:
            (seeds, (the explorers' policy parameters [S, ...], metrics "max/..." [S])).
        """
        cfg = self.config
        keys = jax.vmap(lambda key: jax.random.split(key, 3))(seeds.key)
        if cfg.compact_fits:
            model_states, fit_m = model_fit.fit_seeds(
                self.model, seeds.model, seeds.env_buffer, keys[:, 1], cfg.compact_widths
            )
            seeds, fit_m = seeds.replace(model=model_states), jax.vmap(_model_metrics)(fit_m)
        else:
            seeds, fit_m = jax.vmap(self._fit, axis_name=SEED_AXIS)(seeds, keys[:, 1])

        def learn(s: SeedState, key: jax.Array):
            return exploration.learn_explorer(
                self.model,
                s.model,
                self.sac,
                s.env_buffer,
                s.model_buffer,
                self.env.termination_fn,
                key,
                cfg.exploration,
            )

        agents, buffers, explorer_m = jax.vmap(learn)(seeds, keys[:, 2])
        metrics = {f"max/fit_{n}": fit_m[f"model/{n}"] for n in ("holdout_mse", "epochs")}
        metrics.update({f"max/{n}": v for n, v in explorer_m._asdict().items()})
        seeds = seeds.replace(model_buffer=buffers, key=keys[:, 0])
        return seeds, (agents.policy_params, metrics)

    def _env_phase(
        self, seeds: SeedState, explore: jax.Array, explorer: tuple[Any, jax.Array] | None = None
    ) -> tuple[SeedState, Metrics]:
        """Algorithm 2 lines 4-5: one step of every training environment of every seed.

        Exploring steps act uniformly at random or, given `explorer` = (MAX explorers' policy
        parameters [S, ...], bool scalar "use them"), with those explorers' stochastic actions.

        Takes the seed-batched states [S, ...]. The S * num_envs environments are stepped as one
        flat batch rather than under a vmap over seeds: the auto-reset's `lax.cond` ("did any
        episode end?") then sees one unbatched predicate and stays a real branch, so the reset's
        physics runs only on the steps where an episode ended.
        """
        num_seeds = seeds.key.shape[0]
        keys = jax.vmap(lambda k: jax.random.split(k, 3))(seeds.key)
        obs = seeds.env_state.obs
        policy_action = jax.vmap(lambda p, o, k: self.sac.act(p, o, k, False))(
            seeds.sac.policy_params, obs, keys[:, 1]
        )
        random_action = jax.vmap(
            lambda k: jax.random.uniform(k, policy_action.shape[1:], minval=-1, maxval=1)
        )(keys[:, 2])
        if explorer is not None:
            explorer_params, use = explorer
            explorer_action = jax.vmap(lambda p, o, k: self.sac.act(p, o, k, False))(
                explorer_params, obs, keys[:, 1]
            )
            random_action = jnp.where(use, explorer_action, random_action)
        action = jnp.where(explore, random_action, policy_action)
        n = self.config.num_envs
        # explicit sizes: some MJX leaves are empty ([.., 0, ..]), which -1 cannot resolve
        flat = lambda x: x.reshape(num_seeds * n, *x.shape[2:])
        nstate = self.train_env.step(jax.tree.map(flat, seeds.env_state), flat(action))
        nstate = jax.tree.map(lambda x: x.reshape(num_seeds, n, *x.shape[1:]), nstate)
        done = nstate.done
        terminal = done * (1.0 - nstate.info["truncation"])
        transition = Transition(obs, action, nstate.reward, nstate.info["final_obs"], terminal)
        ep_return = seeds.episode_return + nstate.reward
        metrics = {
            "train/return_sum": jnp.sum(jnp.where(done > 0, ep_return, 0.0), axis=1),
            "train/episodes": jnp.sum(done, axis=1),
        }
        seeds = seeds.replace(
            env_state=nstate,
            env_buffer=jax.vmap(replay.insert)(seeds.env_buffer, transition),
            episode_return=jnp.where(done > 0, 0.0, ep_return),
            key=keys[:, 0],
        )
        return seeds, metrics

    def sac_batches(self, s: SeedState, key: jax.Array) -> Transition:
        """Mixed real/model SAC batches [G * num_envs, B, ...] for one vectorised step.

        Each batch is `real_ratio` from D_env and the rest from D_model. G updates per
        transition (Algorithm 2 line 10), and one vectorised step adds num_envs transitions.
        """
        cfg = self.config
        g, b, n_real = cfg.updates_per_step, cfg.sac.batch_size, cfg.sac_real_batch
        key_real, key_model = jax.random.split(key)
        real = replay.sample(s.env_buffer, key_real, g * n_real)
        fake = replay.sample(s.model_buffer, key_model, g * (b - n_real))
        return jax.tree.map(
            lambda r, f: jnp.concatenate(
                [r.reshape(g, n_real, *r.shape[1:]), f.reshape(g, b - n_real, *f.shape[1:])],
                axis=1,
            ),
            real,
            fake,
        )

    def _sac_phase(self, s: SeedState) -> tuple[SeedState, Metrics]:
        """Algorithm 2 lines 10-12: G SAC updates per transition on mixed real/model batches."""
        key, key_batch, key_update = jax.random.split(s.key, 3)
        batches = self.sac_batches(s, key_batch)
        sac_state, sac_metrics = self.sac.update_many(s.sac, batches, key_update)
        metrics = {f"sac/{n}": _scalar(v) for n, v in _as_dict(sac_metrics).items()}
        return s.replace(sac=sac_state, key=key), metrics

    # --- the compiled epoch --------------------------------------------------------------------
    def train_epoch(self, state: TrainState) -> tuple[TrainState, Metrics]:
        """Runs one epoch (`steps_per_epoch` transitions per seed) as a single compiled call.

        The input state's buffers are donated (they are large); use the returned state.

        Returns:
            The new state and per-seed epoch metrics, each of shape [S].
        """
        program = self._executables.get(_signature("epoch", state), self._train_epoch_jit)
        return program(state)

    @functools.cached_property
    def _train_epoch_jit(self):
        return jax.jit(self._train_epoch, donate_argnums=0)

    def compile(
        self,
        state: TrainState | None = None,
        *,
        seeds: int | Sequence[int] | None = None,
        parallel: bool = True,
    ) -> float:
        """Compiles the epoch and the evaluation for `state`'s shapes, the two side by side.

        XLA compiles a program mostly on one thread and releases the GIL while it does, so the
        two programs compile in parallel threads (`hopper-cpu-quick`, 1 seed, 2 CPU cores:
        0.73-0.87x the time of one after the other over three probes, e.g. 144 against 105 s;
        benchmarks/RESULTS.md, `benchmarks/compile_ahead.py`). Later `train_epoch`
        and `evaluate` calls whose arguments have these shapes run the executables built here
        (the same programs jit would build); calls with other shapes still go through jit.

        Given `seeds` instead of a state, `init`'s program for those seeds compiles beside the
        other two, before any state exists, and a later `init(seeds)` runs it: the state's
        shapes come from the lowered init. Compiling init is most of what init costs (CPU,
        `hopper-cpu-quick`: init took 17.5 s through jit, 0.1 s as a compiled program), so
        this takes it off the run's critical path and counts it as compile time.

        Args:
            state: a train state, or its `jax.eval_shape` (only shapes and dtypes are used).
            seeds: the seeds of a later `init` call (an int S means 0..S-1), instead of `state`.
            parallel: False compiles the programs one after the other (the benchmark's
                baseline).

        Returns:
            Seconds spent tracing and compiling.
        """
        if (state is None) == (seeds is None):
            raise ValueError("compile takes a state or seeds, not both or neither")
        t0 = time.perf_counter()
        # tracing holds the GIL, so the programs are lowered one after the other
        lowered = {}
        if seeds is not None:
            keys = _seed_keys(seeds)
            lowered[_signature("init", keys)] = init = type(self)._init_seeds.lower(self, keys)
            scalar = jax.ShapeDtypeStruct((), jnp.int32)
            state = TrainState(seeds=init.out_info, step=scalar, epoch=scalar)
        params, key = state.seeds.sac.policy_params, jax.random.PRNGKey(0)
        lowered[_signature("epoch", state)] = self._train_epoch_jit.lower(state)
        lowered[_signature("evaluate", params, key)] = self._evaluate_jit.lower(params, key)
        with ThreadPoolExecutor(len(lowered) if parallel else 1) as pool:
            compiled = list(pool.map(lambda program: program.compile(), lowered.values()))
        self._executables.update(zip(lowered, compiled, strict=True))
        return time.perf_counter() - t0

    @functools.cached_property
    def _executables(self) -> dict[tuple, Any]:
        # ahead-of-time compiled programs from `compile`, keyed by `_signature`
        return {}

    @property
    def chunk_steps(self) -> int | None:
        """Vectorised steps between two model fits when the epoch can run them as chunks.

        A chunk is `model_train_freq` transitions that either all explore or all learn, and
        learning chunks begin with the fit (Algorithm 2 line 3). That holds when the
        exploration phase ends on a fit boundary (`init_exploration_steps` a multiple of
        `model_train_freq`; the config already makes `steps_per_epoch` one). Otherwise None,
        and the epoch decides per step.
        """
        cfg = self.config
        if cfg.init_exploration_steps % cfg.model_train_freq:
            return None
        return cfg.model_train_freq // cfg.num_envs

    def _train_epoch(self, state: TrainState) -> tuple[TrainState, Metrics]:
        if self.chunk_steps is None:
            seeds, step, per_step = self._epoch_per_step(state)
        else:
            seeds, step, per_step = self._epoch_chunked(state)
        return self._epoch_metrics(state, seeds, step, *per_step)

    def _epoch_per_step(self, state: TrainState):
        """The epoch as one scan over steps, each deciding with `lax.cond`s whether to fit/learn.

        On a GPU every `lax.cond` makes the host wait for the predicate, which drains the
        launch queue; the H100's exploration epochs ran 1.4 ms a step above their env work
        (RESULTS.md), so this is only the fallback for configs whose fits do not align with
        the epoch's chunks.
        """
        cfg = self.config
        if cfg.init_exploration != "random":  # `MBPOConfig.validate` keeps MAX chunked
            raise ValueError("init_exploration='max' needs the chunked epoch")

        def step_fn(carry, _):
            seeds, step = carry
            transitions = step * cfg.num_envs
            explore = transitions < cfg.init_exploration_steps
            learned = transitions - cfg.init_exploration_steps
            fit_now = (~explore) & (learned % cfg.model_train_freq == 0)
            k = rollout_length(cfg.rollout_schedule, learned // cfg.steps_per_epoch)
            seeds, model_m = _cond(fit_now, self._model_phase_seeds, seeds, k)
            seeds, env_m = self._env_phase(seeds, explore)
            seeds, sac_m = _cond(~explore, jax.vmap(self._sac_phase), seeds)
            flags = {"fit": fit_now.astype(jnp.float32), "learn": (~explore).astype(jnp.float32)}
            return (seeds, step + 1), (model_m, env_m, sac_m, flags)

        (seeds, step), per_step = jax.lax.scan(
            step_fn, (state.seeds, state.step), None, length=self.steps_per_call
        )
        return seeds, step, per_step

    def _epoch_chunked(self, state: TrainState):
        """The epoch as a scan over fit intervals: two `lax.cond`s per chunk, not two per step.

        Each chunk either explores (env steps with random actions only) or learns (fit and
        rollouts, then env steps each followed by G SAC updates), which is the per-step
        epoch's order exactly, with the keys split in the same sequence. Env and SAC metrics
        are returned per step ([T, ...]), the model's per chunk. Exploration chunks skip the
        policy's forward pass, and the program holds two step loops, so it compiles for longer.
        """
        cfg = self.config
        chunk = self.chunk_steps
        num_chunks = self.steps_per_call // chunk

        # D_model and the ensemble are read-only between fits, so the step loops get them as
        # operands and do not return them: a branch that returned D_model would make XLA copy it
        def run_steps(phase, light, fixed):
            def step_fn(s, _):
                s, m = phase(s.replace(**fixed))
                return s.replace(model_buffer=None, model=None), m

            return jax.lax.scan(step_fn, light, None, length=chunk)

        def explore_steps(light, fixed, explorer=None):
            phase = lambda s: self._env_phase(s, jnp.bool_(True), explorer)
            light, env_m = run_steps(phase, light, fixed)
            return light, (env_m, sac_zeros)

        def learn_step(s):
            s, env_m = self._env_phase(s, jnp.bool_(False))
            s, sac_m = jax.vmap(self._sac_phase)(s)
            return s, (env_m, sac_m)

        def learn_steps(light, fixed, explorer=None):
            del explorer
            return run_steps(learn_step, light, fixed)

        _, (_, sac_shape) = jax.eval_shape(
            lambda s: jax.lax.scan(lambda s, _: learn_step(s), s, None, length=1), state.seeds
        )
        sac_zeros = jax.tree.map(lambda x: jnp.zeros((chunk, *x.shape[1:]), x.dtype), sac_shape)

        def chunk_fn(carry, _):
            seeds, step = carry
            transitions = step * cfg.num_envs
            explore = transitions < cfg.init_exploration_steps
            learned = transitions - cfg.init_exploration_steps
            k = rollout_length(cfg.rollout_schedule, learned // cfg.steps_per_epoch)
            # learning chunks start on a fit (Algorithm 2 line 3), as the per-step loop does
            seeds, model_m = _cond(~explore, self._model_phase_seeds, seeds, k)
            explorer, max_m = (), {}
            if use_max:  # MAX's exploring chunks start on a fit and a new explorer
                max_now = explore & (transitions >= cfg.exploration.random_steps)
                seeds, (params, max_m) = _cond(max_now, self._max_phase_seeds, seeds)
                explorer = ((params, max_now),)
                max_m = {**max_m, "max/fits": jnp.broadcast_to(max_now, (num_seeds,))}
            fixed = {"model_buffer": seeds.model_buffer, "model": seeds.model}
            light = seeds.replace(model_buffer=None, model=None)
            light, (env_m, sac_m) = jax.lax.cond(
                explore, explore_steps, learn_steps, light, fixed, *explorer
            )
            learn = (~explore).astype(jnp.float32)
            return (light.replace(**fixed), step + chunk), (model_m, env_m, sac_m, learn, max_m)

        use_max = cfg.init_exploration == "max"
        num_seeds = state.num_seeds
        (seeds, step), (model_m, env_m, sac_m, learn, max_m) = jax.lax.scan(
            chunk_fn, (state.seeds, state.step), None, length=num_chunks
        )
        # env and SAC metrics back to the per-step layout [T, ...]; the model's stay per chunk
        # ([C, ...], one fit per learning chunk), which is all their masked mean needs
        steps = lambda x: x.reshape(num_chunks * chunk, *x.shape[2:])
        flags = {"fit": learn, "learn": jnp.repeat(learn, chunk)}
        if use_max:
            # the MAX metrics per chunk ([C, S]), averaged over the chunks that re-learnt
            flags["max"] = max_m.pop("max/fits")[:, 0].astype(jnp.float32)
            model_m = {**model_m, **max_m}
        per_step = (jax.tree.map(steps, env_m), jax.tree.map(steps, sac_m))
        return seeds, step, (model_m, *per_step, flags)

    def _epoch_metrics(self, state, seeds, step, model_m, env_m, sac_m, flags):
        """Epoch metrics ([S] each) from either loop's outputs.

        env_m and sac_m are per step ([T, S, ...]) with `flags["learn"]` [T]; model_m has one
        row per possible fit ([T, ...] or [C, ...]) matching `flags["fit"]`.
        """
        max_m = {n: model_m.pop(n) for n in list(model_m) if n.startswith("max/")}
        metrics = _masked_mean(model_m, flags["fit"])
        if max_m:
            metrics.update(_masked_mean(max_m, flags["max"]))
        metrics.update(_masked_mean(sac_m, flags["learn"]))
        episodes = env_m["train/episodes"].sum(0)
        metrics["train/episodes"] = episodes
        metrics["train/return"] = jnp.where(
            episodes > 0, env_m["train/return_sum"].sum(0) / jnp.maximum(episodes, 1), jnp.nan
        )
        metrics["buffer/env_size"] = seeds.env_buffer.size.astype(jnp.float32)
        metrics["buffer/model_size"] = seeds.model_buffer.size.astype(jnp.float32)
        metrics["model/fits"] = jnp.broadcast_to(flags["fit"].sum(), episodes.shape)
        if "max" in flags:
            metrics["max/fits"] = jnp.broadcast_to(flags["max"].sum(), episodes.shape)
        new_state = TrainState(seeds=seeds, step=step, epoch=state.epoch + 1)
        return new_state, metrics

    # --- evaluation ----------------------------------------------------------------------
    def evaluate(self, state: TrainState, key: jax.Array) -> Episodes:
        """`eval_episodes` parallel deterministic test episodes per seed: [S, N] returns and
        lengths (`evaluation.run_episodes`)."""
        return self.evaluate_policy(state.seeds.sac.policy_params, key)

    def evaluate_policy(self, policy_params: Any, key: jax.Array) -> Episodes:
        """`evaluate` for the seeds' policy parameters alone ([S, ...] leaves), as
        `checkpoint.restore_part` reads them from a run (`mbpo-eval`)."""
        sig = _signature("evaluate", policy_params, key)
        return self._executables.get(sig, self._evaluate_jit)(policy_params, key)

    @functools.cached_property
    def _evaluate_jit(self):
        return jax.jit(self._evaluate)

    def _evaluate(self, policy_params: Any, key: jax.Array) -> Episodes:
        cfg = self.config
        num_seeds = jax.tree.leaves(policy_params)[0].shape[0]
        keys = jax.random.split(key, num_seeds * cfg.eval_episodes)
        keys = keys.reshape(num_seeds, cfg.eval_episodes, -1)

        def policy(obs, k):  # obs [S, N, O], each seed's episodes with its own parameters
            return jax.vmap(lambda p, o: self.sac.act(p, o, k, True))(policy_params, obs)

        return run_episodes(self.env, policy, keys, key, cfg.episode_length)

    # --- component timing (for the epoch's time split; host-side, between epochs) -------------
    def profile_components(self, state: TrainState, repeats: int = 3) -> dict[str, float]:
        """Seconds of each phase, compiled separately, on a copy of `state`.

        "env" and "sac" are a whole epoch's worth of steps (scanned); "model_fit" and "rollout"
        are one fit and one rollout generation at the current data size and k.

        The fused epoch cannot be timed from inside; this measures the same per-seed functions
        (vmapped over the same seeds) so an epoch's wall-clock can be split into environment,
        model fitting, rollouts and SAC updates. The input state is not modified.
        """
        cfg = self.config
        seeds = jax.tree.map(jnp.copy, state.seeds)
        learned = jnp.maximum(state.step * cfg.num_envs - cfg.init_exploration_steps, 0)
        k = rollout_length(cfg.rollout_schedule, learned // cfg.steps_per_epoch)

        def fit_only(s):
            return self._fit(s, s.key)[0]

        def fits(seeds):  # as the epoch fits them (`compact_fits`)
            if not cfg.compact_fits:
                return jax.vmap(fit_only, axis_name=SEED_AXIS)(seeds)
            states, _ = model_fit.fit_seeds(
                self.model, seeds.model, seeds.env_buffer, seeds.key, cfg.compact_widths
            )
            return seeds.replace(model=states)

        def rollout_only(s, k):
            return self._rollout(s, k, s.key)[0]

        def per_step(phase):
            # scanned like in the epoch, so per-call dispatch does not inflate the figure
            def run(s):
                return jax.lax.scan(lambda s, _: (phase(s), None), s, None, self.steps_per_call)[0]

            return run

        env_step = per_step(lambda s: self._env_phase(s, jnp.bool_(False))[0])
        sac_step = per_step(lambda s: self._sac_phase(s)[0])
        fns = {
            "env": (jax.jit(env_step), ()),
            "model_fit": (jax.jit(fits), ()),
            "rollout": (jax.jit(jax.vmap(rollout_only, in_axes=(0, None))), (k,)),
            "sac": (jax.jit(jax.vmap(sac_step)), ()),
        }
        out = {}
        for name, (fn, extra) in fns.items():
            jax.block_until_ready(fn(seeds, *extra))
            t0 = time.perf_counter()
            for _ in range(repeats):
                jax.block_until_ready(fn(seeds, *extra))
            out[name] = (time.perf_counter() - t0) / repeats
        return out

    def epoch_time_split(self, per_call: dict[str, float]) -> dict[str, float]:
        """Seconds an epoch spends in each phase, from `profile_components` per-call times."""
        fits = self.config.fits_per_epoch
        return {
            "env": per_call["env"],
            "model_fit": per_call["model_fit"] * fits,
            "rollout": per_call["rollout"] * fits,
            "sac": per_call["sac"],
        }


# --- helpers --------------------------------------------------------------------------------------
def commit(state: TrainState) -> TrainState:
    """Places every leaf on the default device as a committed array.

    A jitted epoch's outputs are committed; a fresh or restored state may not be, and jit keys
    its cache on that, so without this the second epoch (or the first after a resume) compiles
    the whole program again.
    """
    return jax.device_put(state, jax.devices()[0])


def _seed_keys(seeds: int | Sequence[int]) -> jax.Array:
    """PRNG keys [S, 2] of the seeds (an int S means seeds 0..S-1)."""
    seeds = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    if not seeds:
        raise ValueError("at least one seed is needed")
    return jnp.stack([jax.random.PRNGKey(s) for s in seeds])


def _signature(name: str, *args: Any) -> tuple:
    """What an ahead-of-time executable is specific to: tree structure, shapes and dtypes."""
    leaves, treedef = jax.tree.flatten(args)
    avals = tuple((x.shape, x.dtype, getattr(x, "weak_type", False)) for x in leaves)
    return name, treedef, avals


def _as_dict(metrics: Any) -> dict[str, jax.Array]:
    if isinstance(metrics, dict):
        return metrics
    if hasattr(metrics, "_asdict"):
        return metrics._asdict()
    if dataclasses.is_dataclass(metrics):
        return {f.name: getattr(metrics, f.name) for f in dataclasses.fields(metrics)}
    raise TypeError(f"cannot read metrics of type {type(metrics).__name__}")


def _model_metrics(fit_metrics: Any) -> Metrics:
    """One seed's fit metrics as the epoch logs them: "model/NAME", one float each."""
    return {f"model/{n}": _scalar(v) for n, v in _as_dict(fit_metrics).items()}


def _scalar(x: jax.Array) -> jax.Array:
    """Reduces a per-member / per-update metric to one float per seed."""
    return jnp.mean(jnp.asarray(x, jnp.float32))


def _cond(pred: jax.Array, fn, seeds: SeedState, *args):
    """`lax.cond(pred, fn, skip)`, the skip branch returning zero metrics of fn's structure."""
    _, metrics_shape = jax.eval_shape(fn, seeds, *args)
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), metrics_shape)
    return jax.lax.cond(pred, fn, lambda s, *_: (s, zeros), seeds, *args)


def _masked_mean(metrics: Metrics, mask: jax.Array) -> Metrics:
    """Mean over the leading (scanned) axis [T, S] where mask [T] is set; NaN where it never was."""
    n = mask.sum()
    return {
        k: jnp.where(n > 0, jnp.einsum("t,t...->...", mask, v) / jnp.maximum(n, 1), jnp.nan)
        for k, v in metrics.items()
    }
