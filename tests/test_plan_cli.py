"""The `mbpo-plan` command: a planner's run writes its config and one record per epoch, and
bad input is one clear line, with nothing already written lost."""

import json
import os

import pytest

from mbpo_jax.logger import read_jsonl
from scripts.plan import main

TINY = [
    "--algo", "random_shooting", "--env", "point_mass", "--episode-length", "20",
    "--init-episodes", "2", "--set", "horizon=5", "--set", "population=64",
    "--members", "3", "--hidden", "32", "32", "--model-epochs", "5",
]  # fmt: skip


def _text(*parts):
    with open(os.path.join(*parts)) as f:
        return f.read()


def test_a_run_writes_its_config_and_epochs_and_refuses_to_overwrite(tmp_path, capsys):
    out = str(tmp_path / "rs")
    assert main([*TINY, "--epochs", "2", "--seeds", "0", "1", "--out", out]) == 0
    cfg = json.loads(_text(out, "config.json"))
    assert cfg["planner"] == "random_shooting" and cfg["run"]["seeds"] == [0, 1]
    assert cfg["planner_config"]["horizon"] == 5 and cfg["planner_config"]["population"] == 64
    lines = read_jsonl(os.path.join(out, "metrics.jsonl"))
    assert [r["epoch"] for r in lines] == [0, 1]
    assert len(lines[-1]["eval/return_mean"]) == 2 and "time/compile" in lines[0]
    assert lines[1]["env_steps"] > lines[0]["env_steps"]
    assert "return" in capsys.readouterr().out
    before = _text(out, "metrics.jsonl")
    assert main([*TINY, "--epochs", "1", "--out", out]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert _text(out, "metrics.jsonl") == before


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--env", "nope"], "unknown environment 'nope'"),
        (["--set", "horizon=-1"], "horizon must be positive, got -1"),
        (["--set", "nosuch=1"], "unknown option(s) ['nosuch']"),
        (["--set", "horizon"], "expected NAME=VALUE, got 'horizon'"),
    ],
)
def test_bad_input_is_one_clear_line(tmp_path, capsys, extra, message):
    out = tmp_path / "bad"
    assert main([*TINY, "--epochs", "1", *extra, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mbpo-plan: error: ") and len(err.splitlines()) == 1
    assert message in err, err
    assert not out.exists()  # refused before anything was written
