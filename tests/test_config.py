import dataclasses
import json
import pathlib

import pytest

from mbpo_jax.config import PRESETS, MBPOConfig, override, preset

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_validate(name):
    cfg = preset(name).validate()
    assert cfg.model_capacity >= cfg.rollout_batch_size


def test_hopper_preset_is_mbpo_defaults():
    cfg = preset("hopper")
    assert (cfg.ensemble.num_members, cfg.ensemble.num_elites) == (7, 5)
    assert cfg.ensemble.hidden_sizes == (200, 200, 200, 200)
    assert (cfg.rollout_batch_size, cfg.model_train_freq, cfg.num_sac_updates) == (100_000, 250, 20)
    assert cfg.real_ratio == 0.05 and cfg.rollout_schedule == (20, 150, 1, 15)
    assert cfg.sac.hidden_sizes == (256, 256) and cfg.sac.batch_size == 256
    assert cfg.sac.learning_rate == 3e-4 and cfg.sac.target_entropy == -1.0
    # D_model holds one epoch of rollouts at the longest k: 100k * 15 * 4 fits
    assert cfg.model_capacity == 100_000 * 15 * 4
    assert cfg.sac_real_batch == 13


@pytest.mark.parametrize(
    "name, physics",
    [
        ("hopper", "fast"),
        ("hopper-vec", "fast"),
        ("hopper-vec25", "fast"),
        ("hopper-vec50", "solver 4:1"),
        ("halfcheetah", "fast"),
        ("halfcheetah_flip", "fast"),
        ("ohob_cube", "faithful"),
        ("hopper-cpu-quick", "fast"),
    ],
)
def test_preset_physics(name, physics):
    # The paper presets train on "fast" physics, `hopper-vec50` on its cheaper line search (the
    # same one-step fidelity, see test_env_parity); a preset silently left on "faithful" costs
    # 3x the GPU epoch time.
    assert preset(name).physics == physics


@pytest.mark.parametrize(
    "name, num_envs, physics",
    [("hopper-vec", 10, "fast"), ("hopper-vec25", 25, "fast"), ("hopper-vec50", 50, "solver 4:1")],
)
def test_hopper_vec_differs_from_hopper_only_in_num_envs_and_solver(name, num_envs, physics):
    vec, one = preset(name).validate(), preset("hopper")
    assert vec == dataclasses.replace(one, num_envs=num_envs, physics=physics)
    # the same work per epoch: transitions, fits, and G updates per transition
    assert vec.steps_per_epoch == 1000 and vec.fits_per_epoch == 4
    assert vec.updates_per_step * (vec.steps_per_epoch // vec.num_envs) == 20 * 1000


def test_unknown_preset_lists_valid():
    with pytest.raises(ValueError, match=r"valid: .*hopper"):
        preset("hoper")


def test_override_types_and_nested():
    cfg = override(
        preset("hopper"),
        ["num_sac_updates=10", "real_ratio=0.1", "ensemble.hidden_sizes=[64,64]",
         "sac.learning_rate=1e-3", "rollout_schedule=[1,2,1,3]", "total_steps=1e4"],
    )  # fmt: skip
    assert cfg.num_sac_updates == 10 and cfg.real_ratio == 0.1
    assert cfg.ensemble.hidden_sizes == (64, 64) and cfg.sac.learning_rate == 1e-3
    assert cfg.rollout_schedule == (1, 2, 1, 3) and cfg.total_steps == 10_000
    hash(cfg)  # still usable as a static jit argument
    # None for an optional list; the shallower net then gets MBPO's decays for its depth
    cfg = override(
        preset("hopper"), ["ensemble.hidden_sizes=[64,64]", "ensemble.weight_decays=None"]
    )
    assert cfg.ensemble.weight_decays is None and cfg.validate()
    assert len(cfg.ensemble.layer_weight_decays) == 3


@pytest.mark.parametrize(
    "item, message",
    [
        ("bogus=1", "unknown MBPOConfig field 'bogus'"),
        ("sac.bogus=1", "unknown SACConfig field 'bogus'"),
        ("num_sac_updates=ten", "num_sac_updates"),
        ("noequals", "expected FIELD=VALUE"),
        ("a.b.c=1", "fields are NAME"),
        # a bare word is no list (it was once kept as the string, "None" a list of 4 letters)
        ("ensemble.hidden_sizes=wide", r"hidden_sizes: expected a list such as \[1, 2\]"),
        ("rollout_schedule=(1,2)", "rollout_schedule"),
    ],
)
def test_bad_overrides(item, message):
    with pytest.raises(ValueError, match=message):
        override(preset("hopper"), [item])


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"env": "nope"}, "unknown environment"),
        ({"real_ratio": 1.5}, "real_ratio"),
        ({"num_envs": 3}, "not a multiple of num_envs"),
        ({"model_train_freq": 300}, "does not divide"),
        ({"rollout_schedule": (5, 1, 1, 3)}, "rollout_schedule"),
        ({"steps_per_epoch": 0}, "steps_per_epoch"),
        ({"env_capacity": 10}, "env_capacity"),
        ({"rollout_elites": "some"}, "rollout_elites"),
        ({"physics": "exact"}, "physics"),
        ({"physics": "solver 0:2"}, "physics: unknown physics"),
    ],
)
def test_validate_names_the_field(changes, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(preset("hopper"), **changes).validate()


def test_json_round_trip():
    cfg = override(preset("hopper"), ['env_options=[["reset_noise_scale", 0.01]]'])
    back = MBPOConfig.from_dict(json.loads(cfg.to_json()))
    assert back == cfg and hash(back) == hash(cfg)
    with pytest.raises(ValueError, match="unknown field"):
        MBPOConfig.from_dict({**cfg.to_dict(), "nonsense": 1})


def test_config_saved_with_the_old_auto_steps_per_trip_loads():
    saved = preset("hopper").to_dict()
    saved["ensemble"]["steps_per_trip"] = 0  # the "auto" default of runs before 2026-12-14
    cfg = MBPOConfig.from_dict(json.loads(json.dumps(saved)))
    assert cfg.ensemble.steps_per_trip == 1
    assert cfg == preset("hopper")
    cfg.validate()


def test_config_saved_before_flat_adam_loads_with_per_leaf_adam():
    saved = preset("hopper").to_dict()
    assert saved["ensemble"].pop("flat_adam") is True  # today's default
    cfg = MBPOConfig.from_dict(json.loads(json.dumps(saved)))
    # its checkpoints hold per-leaf Adam moments, which only a per-leaf template restores
    assert cfg == override(preset("hopper"), ["ensemble.flat_adam=false"])
    assert MBPOConfig.from_dict(preset("hopper").to_dict()) == preset("hopper")


def test_config_saved_before_critic_input_loads_with_the_shared_layer():
    saved = preset("hopper").to_dict()
    assert saved["sac"].pop("critic_input") == "broadcast"  # today's default
    cfg = MBPOConfig.from_dict(json.loads(json.dumps(saved)))
    # the run it describes ran the only layout there was then
    assert cfg == override(preset("hopper"), ["sac.critic_input=shared"])
    assert MBPOConfig.from_dict(preset("hopper").to_dict()) == preset("hopper")
    # a file without a SAC section at all takes today's defaults throughout
    assert MBPOConfig.from_dict({}).sac.critic_input == "broadcast"


def test_config_saved_before_moments_barrier_loads_without_it():
    saved = preset("hopper").to_dict()
    assert saved["ensemble"].pop("moments_barrier") is True  # today's default
    cfg = MBPOConfig.from_dict(json.loads(json.dumps(saved)))
    # the run it describes compiled its fit's step without the barrier
    assert cfg == override(preset("hopper"), ["ensemble.moments_barrier=false"])
    assert cfg.ensemble.flat_adam  # the other saved fields keep what was saved
    assert MBPOConfig.from_dict(preset("hopper").to_dict()) == preset("hopper")
    assert MBPOConfig.from_dict({}).ensemble.moments_barrier


def test_config_saved_before_compact_fits_loads_with_the_plain_seed_vmap():
    saved = preset("hopper").to_dict()
    assert saved.pop("compact_fits") is True  # today's default
    cfg = MBPOConfig.from_dict(json.loads(json.dumps(saved)))
    # the run it describes fitted its seeds under the plain vmap, and a rerun compiles that
    assert cfg == override(preset("hopper"), ["compact_fits=false"])
    assert cfg.ensemble.moments_barrier and cfg.sac.critic_input == "broadcast"
    assert MBPOConfig.from_dict(preset("hopper").to_dict()) == preset("hopper")
    assert MBPOConfig.from_dict({}).compact_fits
    assert MBPOConfig.from_dict(saved).compact_widths == "halving"  # the only widths then
    with pytest.raises(ValueError, match=r"compact_widths.*'every'.*'thirds'"):
        override(preset("hopper"), ["compact_widths=thirds"]).validate()
    # a committed run of session BC, saved before the field existed
    bc = json.loads(
        (ROOT / "benchmarks/runs/hopper_vec50_8seeds_50k_h100_session_bc/config.json").read_text()
    )
    bc.pop("run")  # the seeds and versions `mbpo-train` saves beside the config
    assert not MBPOConfig.from_dict(bc).compact_fits


def test_solver_physics_validates():
    cfg = dataclasses.replace(preset("hopper"), physics="solver 4:1").validate()
    assert cfg.physics == "solver 4:1"


MAX = ["init_exploration=max", "init_exploration_steps=5000", "exploration.random_steps=1000"]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["init_exploration=curious"], r"init_exploration: must be one of \['random', 'max'\]"),
        (["exploration.random_steps=300"], "random_steps: 300 is not a multiple of model_train"),
        (["exploration.random_steps=5000"], "random_steps: 5000 leaves no MAX steps"),
        (["init_exploration_steps=5100"], "must be a multiple of model_train_freq=250"),
        (["ensemble.probabilistic=false"], "needs a probabilistic ensemble"),
        (["exploration.horizon=0"], "exploration.horizon: must be positive"),
        (["exploration.rollout_batch_size=9000000"], "exceeds the model buffer's capacity"),
    ],
)
def test_max_exploration_validates_with_a_clear_error(extra, message):
    assert override(preset("hopper"), MAX).validate().exploration.random_steps == 1000
    with pytest.raises(ValueError, match=message):
        override(preset("hopper"), [*MAX, *extra]).validate()


def test_max_settings_round_trip_and_old_configs_explore_at_random():
    cfg = override(preset("hopper"), [*MAX, "exploration.horizon=5"]).validate()
    assert MBPOConfig.from_dict(json.loads(cfg.to_json())) == cfg
    saved = preset("hopper").to_dict()
    del saved["init_exploration"], saved["exploration"]  # a run saved before MAX existed
    old = MBPOConfig.from_dict(json.loads(json.dumps(saved)))
    assert old == preset("hopper") and old.init_exploration == "random"
    with pytest.raises(ValueError, match="unknown MAXConfig field 'bogus'"):
        override(preset("hopper"), ["exploration.bogus=1"])
