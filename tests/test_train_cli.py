"""The `mbpo-train` command: outputs, resume, and clear errors on bad input."""

import importlib.metadata
import json
import os

import pytest

from mbpo_jax.logger import read_jsonl
from scripts.train import main, parse_seeds


def _text(*parts):
    with open(os.path.join(*parts)) as f:
        return f.read()


QUICK = ["--preset", "point_mass", "--no-progress", "--set", "eval_episodes=4"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("run"))
    argv = [*QUICK, "--total-steps", "200", "--out", out, "--checkpoint-every", "1"]
    assert main([*argv, "--tensorboard"]) == 0
    return out


def test_outputs(run_dir):
    cfg = json.loads(_text(run_dir, "config.json"))
    assert cfg["env"] == "point_mass" and cfg["run"]["seeds"] == [0]
    assert cfg["run"]["versions"]["mujoco-mjx"] == importlib.metadata.version("mujoco-mjx")
    assert cfg["eval_episodes"] == 4 and cfg["total_steps"] == 200
    lines = read_jsonl(os.path.join(run_dir, "metrics.jsonl"))
    assert [r["epoch"] for r in lines] == [1, 2]
    assert [r["env_steps"] for r in lines] == [100, 200]
    last = lines[-1]
    for key in ("eval/return_mean", "eval/return_std", "sac/critic_loss", "model/holdout_mse",
                "rollout/length", "time/epoch", "buffer/env_size"):  # fmt: skip
        assert key in last, key
    assert len(last["eval/return_mean"]) == 1 and lines[0]["time/compile"] > 0
    # the point mass never terminates: every test episode runs to the time limit
    assert last["eval/length_mean"] == [cfg["episode_length"]]
    assert "time/compile" not in lines[1]  # compiled once, before the first epoch
    # --tensorboard: the same figures as scalars, by env steps
    from tests.test_logger import read_scalars

    board = read_scalars(os.path.join(run_dir, "tensorboard"))
    want = [(r["env_steps"], pytest.approx(r["eval/return_mean"][0], rel=1e-6)) for r in lines]
    assert board["eval/return_mean/seed_0"] == want
    # epoch 1 only explores: its SAC losses are NaN in the JSONL and absent from TensorBoard
    assert lines[0]["sac/critic_loss"] == [None]
    assert [step for step, _ in board["sac/critic_loss/mean"]] == [200]


def test_resume_extends_and_refuses_overwrite(run_dir, capsys):
    before = _text(run_dir, "metrics.jsonl")
    # same --out without --resume: refused, nothing overwritten
    assert main([*QUICK, "--total-steps", "200", "--out", run_dir]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert _text(run_dir, "metrics.jsonl") == before
    assert main(["--resume", run_dir, "--total-steps", "300", "--no-progress"]) == 0
    lines = read_jsonl(os.path.join(run_dir, "metrics.jsonl"))
    assert [r["epoch"] for r in lines] == [1, 2, 3]
    assert main(["--resume", run_dir, "--set", "num_sac_updates=1"]) == 2
    assert "only --total-steps may change" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--env", "nope"], "unknown environment 'nope'"),
        (["--preset", "nope"], "unknown preset 'nope'"),
        (["--set", "sac.nope=1"], "unknown SACConfig field 'nope'"),
        (["--set", "real_ratio=2"], "real_ratio"),
    ],
)
def test_bad_input_is_one_clear_line(argv, message, tmp_path, capsys):
    assert main([*argv, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


@pytest.mark.parametrize(
    "text, seeds", [("4", [0, 1, 2, 3]), ("1", [0]), ("5,", [5]), ("3, 7", [3, 7]), ("0,", [0])]
)
def test_seeds_are_a_count_or_a_list(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize(
    "text, message",
    [
        ("0", "for seed 0 alone write --seeds 1 or --seeds 0,"),
        ("3,3,5", "seed(s) [3] given more than once"),
        ("-1,2", "seeds are non-negative, got -1"),
        (",", "no seed in ','"),
        ("two", "expected N or a,b,c, got 'two'"),
    ],
)
def test_bad_seeds_are_one_usage_error(text, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([f"--seeds={text}", "--out", str(tmp_path / "x")])
    assert exit_.value.code == 2 and not (tmp_path / "x").exists()
    assert message in capsys.readouterr().err


def test_missing_and_corrupt_checkpoints(tmp_path, capsys):
    from mbpo_jax.config import preset
    from scripts.train import write_run_config

    assert main(["--resume", str(tmp_path / "absent")]) == 2
    assert "config.json not found" in capsys.readouterr().err
    # a run directory whose checkpoint files were damaged; its config.json is written as a run
    # writes it (`write_run_config`), without the run (the module's run would compile again on
    # a second xdist worker)
    broken = tmp_path / "broken"
    broken.mkdir()
    write_run_config(str(broken), preset("point_mass").validate(), [0])
    ckpt = broken / "checkpoints" / "1"
    ckpt.mkdir(parents=True)
    (ckpt / "_CHECKPOINT_METADATA").write_text("{not json")
    assert main(["--resume", str(broken), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "checkpoint" in err and "Traceback" not in err
    (broken / "config.json").write_text("{")
    assert main(["--resume", str(broken)]) == 2
    assert "not valid JSON" in capsys.readouterr().err


def test_warns_of_the_cpu_large_batch_hang_only_above_2048(capsys, monkeypatch):
    import dataclasses

    from mbpo_jax.config import preset
    from scripts.train import warn_cpu_large_batch

    monkeypatch.delenv("XLA_FLAGS", raising=False)
    cfg = dataclasses.replace(preset("hopper"), eval_episodes=100)
    warn_cpu_large_batch(cfg, 20)  # 2,000 environments: no warning
    assert capsys.readouterr().err == ""
    warn_cpu_large_batch(cfg, 21)  # 2,100
    assert "2100 environments" in capsys.readouterr().err
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")
    warn_cpu_large_batch(cfg, 21)
    assert capsys.readouterr().err == ""


def test_first_line_names_the_physics_before_the_compile(tmp_path, monkeypatch, capsys):
    # benchmarks/gpu_run.sh reads the physics from that line to stop a mistaken run early, so
    # it must not wait for the compile (minutes)
    from mbpo_jax.mbpo import MBPO

    def compile_reached(self, *args, **kwargs):
        raise RuntimeError("compile reached")

    monkeypatch.setattr(MBPO, "compile", compile_reached)
    with pytest.raises(RuntimeError, match="compile reached"):
        main([*QUICK, "--total-steps", "100", "--out", str(tmp_path / "run")])
    assert "mbpo-train: point_mass (faithful physics), 1 seed(s)" in capsys.readouterr().out


def test_readme_ablation_commands_build_the_configurations_they_name():
    """README.md's "The papers' ablations": each command parses and validates, and differs
    from its preset in exactly the fields the ablation varies."""
    import dataclasses
    import shlex

    from mbpo_jax.config import preset
    from scripts.train import _resolve_config, build_parser

    readme = _text(os.path.dirname(__file__), os.pardir, "README.md")
    section = readme.split("\n## The papers' ablations\n")[1].split("\n## ")[0]
    commands = section.replace("\\\n", " ").splitlines()
    commands = [shlex.split(c)[1:] for c in commands if c.strip().startswith("mbpo-train")]
    configs = [_resolve_config(build_parser().parse_args(c))[0] for c in commands]
    base = dataclasses.asdict(preset("hopper"))

    def changed(config):
        got = dataclasses.asdict(config)
        flat = {k: v for k, v in got.items() if k not in ("ensemble", "sac") and v != base[k]}
        flat.update(
            {f"ensemble.{k}": v for k, v in got["ensemble"].items() if v != base["ensemble"][k]}
        )
        assert got["sac"] == base["sac"]
        return flat

    assert [changed(c) for c in configs] == [
        {"ensemble.hidden_sizes": (512, 512, 512, 512)},
        {"ensemble.num_members": 16},
        {"ensemble.num_members": 16, "ensemble.num_elites": 16},
        {"init_exploration": "max", "init_exploration_steps": 10_000},
    ]
