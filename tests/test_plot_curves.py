"""scripts.plot_curves: reading metrics.jsonl, the summary figures, clear errors."""

import dataclasses
import json
import os

import numpy as np
import pytest
from scipy.stats import mannwhitneyu

from mbpo_jax.config import MBPOConfig, override, preset
from scripts import plot_curves


def _write(path, records):
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def test_curve_skips_unevaluated_records_and_keeps_seeds(tmp_path):
    _write(
        tmp_path / "metrics.jsonl",
        [
            {"epoch": 1, "env_steps": 1000},
            {"epoch": 2, "env_steps": 2000, "eval/return_mean": [1.0, 3.0]},
            {"epoch": 3, "env_steps": 3000, "eval/return_mean": [5.0, 9.0]},
        ],
    )
    steps, returns = plot_curves.load_curve(str(tmp_path))
    np.testing.assert_array_equal(steps, [2000, 3000])
    assert returns.shape == (2, 2)
    row = plot_curves.summary("run", steps, returns)
    # last: mean 7, population std over the two seeds 2; best mean 7 at 3000
    assert "| 3000 | 7.0 +- 2.0 | 2 | 7.0 at 3000 |" in row


def test_evaluations_list_every_point_seed_by_seed(tmp_path, capsys):
    _write(
        tmp_path / "metrics.jsonl",
        [
            {"env_steps": 1000, "eval/return_mean": [1.0, 3.0, 8.0]},
            {"env_steps": 1500},
            {"env_steps": 2000, "eval/return_mean": [6.0, 6.0, 0.0]},
        ],
    )
    assert plot_curves.main([str(tmp_path), "--summary", "--evals", "--labels", "r"]) == 0
    out = capsys.readouterr().out
    # means 4 and 4; population stds sqrt(26/3) = 2.944 and sqrt(8) = 2.828
    assert "| r | 1000 | 1.0, 3.0, 8.0 | 4.0 +- 2.9 |" in out
    assert "| r | 2000 | 6.0, 6.0, 0.0 | 4.0 +- 2.8 |" in out
    assert "1500" not in out


def test_evaluations_show_each_seeds_episode_length_where_recorded(tmp_path, capsys):
    _write(
        tmp_path / "metrics.jsonl",
        [
            # an older record without lengths, then one with them
            {"env_steps": 1000, "eval/return_mean": [1.0, 3.0]},
            {"env_steps": 2000, "eval/return_mean": [6.0, 2.0], "eval/length_mean": [212.4, 1e3]},
        ],
    )
    assert plot_curves.main([str(tmp_path), "--summary", "--evals", "--labels", "r"]) == 0
    out = capsys.readouterr().out
    assert "| r | 1000 | 1.0, 3.0 | 2.0 +- 1.0 | -, - |" in out
    assert "| r | 2000 | 6.0, 2.0 | 4.0 +- 2.0 | 212, 1000 |" in out


def test_plot_is_written(tmp_path):
    _write(tmp_path / "metrics.jsonl", [{"env_steps": s, "eval/return_mean": [s]} for s in (1, 2)])
    out = tmp_path / "c.png"
    assert plot_curves.main([str(tmp_path), "--out", str(out)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_errors_name_the_problem(tmp_path, capsys):
    assert plot_curves.main([str(tmp_path / "missing")]) == 2
    assert "no metrics.jsonl" in capsys.readouterr().err
    (tmp_path / "metrics.jsonl").write_text('{"env_steps": 1}\n{broken\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl:2: not JSON"):
        plot_curves.load_curve(str(tmp_path))


def test_timing_sums_the_run_and_its_quarters(tmp_path, capsys):
    records = [
        {"epoch": e, "env_steps": 1000 * e, "time/epoch": float(e), "model/epochs": [e, 3 * e]}
        for e in range(1, 9)
    ]
    records[0]["time/compile"] = 100.0
    records[0]["model/epochs"] = [None, None]  # an exploration epoch: no fit, null metrics
    records[3]["time/eval"] = 2.5
    records[7]["time/eval"] = 1.5
    records[7]["eval/return_mean"] = [10.0, 20.0]
    _write(tmp_path / "metrics.jsonl", records)
    row = plot_curves.timing("run", plot_curves.read_records(str(tmp_path)))
    # epochs 1..8 sum to 36; total 100 + 36 + 4; quarters of 2 epochs: mean of 1, 2 and of
    # 7, 8; fit epochs the mean over seeds (2e), then over the epochs that fitted (only 2 in
    # the first quarter)
    assert row == "| run | 8 | 8000 | 100.0 | 36.0 | 4.0 | 140.0 | 1.50 (4.0) | 7.50 (15.0) |"
    assert plot_curves.main([str(tmp_path), "--labels", "run", "--summary", "--timing"]) == 0
    assert row in capsys.readouterr().out
    _write(tmp_path / "metrics.jsonl", [{"env_steps": 1, "eval/return_mean": [1.0]}])
    assert plot_curves.main([str(tmp_path), "--summary", "--timing"]) == 2
    assert "no records with time/epoch" in capsys.readouterr().err


def test_metric_quarters_average_seeds_then_epochs_and_skip_nulls(tmp_path, capsys):
    records = [{"epoch": 1, "model/train_loss": [None, None]}]  # exploration: no fit
    records += [{"epoch": e, "model/train_loss": [float(e), 3.0 * e]} for e in range(2, 10)]
    records[4]["model/train_loss"] = [None, 11.0]  # epoch 5: one seed's value missing
    records.append({"epoch": 10})  # no value at all
    _write(tmp_path / "metrics.jsonl", [*records, {"env_steps": 1, "eval/return_mean": [0.0]}])
    # epochs 2-9 give seed means 2e but 11 for epoch 5; quarters of 8 values: (4, 6), (8, 11),
    # (12, 14), (16, 18)
    row = plot_curves.metric_quarters("run", records, "model/train_loss")
    assert row == "| run | model/train_loss | 8 | 5 | 9.5 | 13 | 17 |"
    args = [str(tmp_path), "--labels", "run", "--summary", "--metric", "model/train_loss"]
    assert plot_curves.main([*args, "--metric", "model/train_loss"]) == 0
    assert capsys.readouterr().out.count(row) == 2
    assert plot_curves.main([*args, "--metric", "sac/alpha"]) == 2
    assert "0 records with sac/alpha, need 4" in capsys.readouterr().err


PROOF_RUN = "benchmarks/runs/hopper_vec_4seeds_125k_session_s"
# one seed of `hopper-vec50` to 125k on an H100: float32 (session AF), bfloat16 (session BA)
FLOAT32_50_ENV_RUN = "benchmarks/runs/hopper_vec_1seed_50envs_ls41_125k_h100_session_af"
BFLOAT16_RUN = "benchmarks/runs/hopper_vec50_1seed_bf16_125k_h100_session_ba"


def _write_config(folder, config: MBPOConfig) -> None:
    """config.json as `mbpo-train` writes it, with the run's seeds."""
    (folder / "config.json").write_text(json.dumps({**config.to_dict(), "run": {"seeds": [0]}}))


def _assert_ran(
    config: dict,
    quoted: MBPOConfig,
    critic_input: str = "shared",
    moments_barrier: bool = False,
    compact_fits: bool = False,
) -> None:
    """A committed run's config.json (less its "run" record) is `quoted` as it ran. Every run
    committed before session BI fitted its seeds under the plain vmap, the default until
    session BH; all before session BH without the Adam moments' barrier, the default until
    session BG; and all before session BG ran the critics' shared first layer, the default
    until session BF (a config either names such a field or, older than it, loads as it)."""
    ran = MBPOConfig.from_dict({k: v for k, v in config.items() if k != "run"})
    assert ran == dataclasses.replace(
        quoted,
        compact_fits=compact_fits,
        sac=dataclasses.replace(quoted.sac, critic_input=critic_input),
        ensemble=dataclasses.replace(quoted.ensemble, moments_barrier=moments_barrier),
    )


def _committed_run(path: str) -> tuple[str, dict]:
    """(directory, config.json) of a run committed under benchmarks/runs/."""
    run = os.path.join(os.path.dirname(__file__), os.pardir, path)
    with open(os.path.join(run, "config.json")) as f:
        return run, json.load(f)


def _tables(run: str, capsys) -> str:
    """What `plot_curves RUN --summary --evals --timing --fit-cost --labels r` prints."""
    args = [run, "--summary", "--evals", "--timing", "--fit-cost", "--labels", "r"]
    assert plot_curves.main(args) == 0
    return capsys.readouterr().out


def _card_run(path: str, compiled: float, done: float, peak: float, epochs: int = 75) -> list[dict]:
    """The records of a committed H100 run of `epochs` epochs on MuJoCo 4.1.0, after checking
    its log's compile and last line and its peak memory in every record."""
    run, config = _committed_run(path)
    assert (config["run"]["versions"]["mujoco"], config["run"]["versions"]["mujoco-mjx"]) == (
        "4.1.0",
        "4.1.0",
    )
    with open(os.path.join(run, "gpu.txt")) as f:
        assert "H100" in f.read()
    with open(os.path.join(run, "hopper_train.log")) as f:
        log = f.read()
    assert f"compiled the epoch and the evaluation in {compiled}s" in log
    assert f"done in {done}s" in log
    records = plot_curves.read_records(os.path.join(run, "metrics.jsonl"))
    assert [r["epoch"] for r in records] == list(range(1, epochs + 1))
    assert {round(r["memory/peak_gib"], 2) for r in records} == {peak}
    return records


def test_committed_proof_run_gives_the_quoted_figures(capsys):
    """README.md and RESULTS.md quote this run; recompute its figures from the raw records."""
    run, config = _committed_run(PROOF_RUN)
    assert (config["total_steps"], config["num_envs"], config["run"]["seeds"]) == (
        125_000,
        10,
        [0, 1, 2, 3],
    )
    with open(os.path.join(run, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f]
    assert [r["epoch"] for r in records] == list(range(1, 126))
    last = np.asarray(records[-1]["eval/return_mean"])
    assert records[-1]["env_steps"] == 125_000
    # population std over the 4 seeds' means, as the tables print it
    assert f"{last.mean():.1f} +- {last.std():.1f}" == "2773.3 +- 917.6"
    assert plot_curves.main([run, "--summary"]) == 0
    assert "| 125000 | 2773.3 +- 917.6 | 4 | 3208.3 at 100000 |" in capsys.readouterr().out


def test_committed_4_seed_50_env_proof_run_gives_the_quoted_figures(capsys):
    """README.md and RESULTS.md (session AZ) quote this `hopper-vec50` run; recompute them."""
    run, config = _committed_run("benchmarks/runs/hopper_vec50_4seeds_125k_h100_session_az")
    assert config["run"]["seeds"] == [0, 1, 2, 3]
    quoted = override(preset("hopper-vec50"), ["eval_every=25", "eval_episodes=10"])
    _assert_ran(config, quoted)
    with open(os.path.join(run, "gpu.txt")) as f:
        assert "H100" in f.read()
    with open(os.path.join(run, "hopper_train.log")) as f:
        log = f.read()
    assert "compiled the epoch and the evaluation in 126.7s" in log
    assert "mbpo-train: done in 1092.2s" in log
    records = plot_curves.read_records(os.path.join(run, "metrics.jsonl"))
    assert [r["epoch"] for r in records] == list(range(1, 126))
    evals = {
        r["env_steps"]: np.asarray(r["eval/return_mean"])
        for r in records
        if "eval/return_mean" in r
    }
    assert sorted(evals) == [25_000, 50_000, 75_000, 100_000, 125_000]
    # population std over the 4 seeds' 10-episode means, as the tables print it
    spread = {n: f"{e.mean():.1f} +- {e.std():.1f}" for n, e in evals.items()}
    assert (spread[100_000], spread[125_000]) == ("3351.6 +- 147.6", "3379.5 +- 133.7")
    assert [round(float(x), 1) for x in evals[125_000]] == [3472.3, 3545.2, 3218.4, 3282.0]
    assert records[-1]["eval/length_mean"] == [1000.0, 1000.0, 1000.0, 933.0]
    assert {round(r["memory/peak_gib"], 2) for r in records} == {3.33}
    out = _tables(run, capsys)
    for row in [
        "| r | 25000 | 253.2, 328.5, 303.3, 163.2 | 262.0 +- 63.2 |",
        "| r | 50000 | 1876.9, 2245.2, 997.2, 1391.8 | 1627.8 +- 473.4 |",
        "| r | 75000 | 3440.3, 3103.5, 2903.6, 3401.4 | 3212.2 +- 220.7 |",
        "| r | 100000 | 3496.1, 3326.9, 3120.7, 3462.8 | 3351.6 +- 147.6 |",
    ]:
        assert row in out
    assert "| r | 125 | 125000 | 126.7 | 925.4 | 32.9 | 1085.0 | 4.38 (19.8) | 10.17 (8.8) |" in out
    assert "| r | 120 | 3.73 | 0.327 | 77.2 | 10.24 | 5.80 | 0.22 |" in out
    # its epochs against those of session AF's one seed of the same preset
    az = "benchmarks/runs/hopper_vec50_4seeds_125k_h100_session_az"
    assert round(_epoch_seconds(az) / _epoch_seconds(FLOAT32_50_ENV_RUN), 2) == 1.86
    # the first 50 epochs alone (session BC compares an 8-seed run's with them)
    first = [_epoch_seconds(p, 50) for p in (az, FLOAT32_50_ENV_RUN)]
    one = plot_curves.read_records(
        os.path.join(_committed_run(FLOAT32_50_ENV_RUN)[0], "metrics.jsonl")
    )
    assert [r["epoch"] for r in one[:50]] == list(range(1, 51))
    assert ([round(t, 1) for t in first], round(first[0] / first[1], 2)) == ([255.0, 155.2], 1.64)


BF16_4_SEED_RUN = "benchmarks/runs/hopper_vec50_4seeds_bf16_125k_h100_session_bc"
EIGHT_SEED_RUN = "benchmarks/runs/hopper_vec50_8seeds_50k_h100_session_bc"
BFLOAT16 = ["sac.matmul_dtype=bfloat16", "ensemble.matmul_dtype=bfloat16"]
# session BC's two `hopper-vec50` runs: the overrides, seeds, the log's compile and last line,
# the peak memory, the per-seed evaluation rows, then the timing and fit-cost rows
SESSION_BC_RUNS = {
    BF16_4_SEED_RUN: (
        ["eval_every=25", "eval_episodes=10", *BFLOAT16, "ensemble.flat_adam=false"],
        4,
        "compiled the epoch and the evaluation in 130.6s",
        "mbpo-train: done in 920.4s",
        3.04,
        [
            "| r | 25000 | 310.0, 379.9, 176.6, 341.4 | 302.0 +- 76.5 |",
            "| r | 50000 | 2623.7, 2719.8, 352.6, 2328.7 | 2006.2 +- 965.5 |",
            "| r | 75000 | 3035.1, 1866.8, 593.5, 1160.7 | 1664.0 +- 911.1 | 906, 566, 220, 360 |",
            "| r | 100000 | 3351.5, 3458.3, 2859.2, 3188.8 | 3214.5 +- 226.4 |",
            "| r | 125000 | 3520.1, 3523.1, 3243.5, 3208.9 | 3373.9 +- 148.2 |",
            "| r | 125 | 125000 | 130.6 | 749.8 | 33.6 | 914.0 | 3.83 (19.7) | 7.87 (9.0) |",
            "| r | 120 | 3.44 | 0.235 | 32.6 | 7.89 | 4.21 | 0.18 |",
        ],
    ),
    EIGHT_SEED_RUN: (
        ["eval_every=25", "eval_episodes=10", "total_steps=50000"],
        8,
        "compiled the epoch and the evaluation in 114.6s",
        "mbpo-train: done in 523.9s",
        6.6,
        [
            "| r | 50000 | 2117.2, 1922.1, 288.9, 2793.0, 84.3, 1295.2, 1156.1, 2453.4 "
            "| 1513.8 +- 919.9 |",
            "| r | 50 | 50000 | 114.6 | 382.0 | 16.0 | 512.7 | 4.80 (37.1) | 9.99 (11.2) |",
            "| r | 45 | 4.73 | 0.597 | 153.5 | 10.07 | 5.04 | 0.29 |",
        ],
    ),
}


@pytest.mark.parametrize("path", sorted(SESSION_BC_RUNS))
def test_committed_multi_seed_runs_of_session_bc_give_the_quoted_figures(path, capsys):
    """RESULTS.md (session BC) quotes these runs; recompute their figures from the raw records."""
    overrides, seeds, compiled, done, peak, rows = SESSION_BC_RUNS[path]
    run, config = _committed_run(path)
    assert config["run"]["seeds"] == list(range(seeds))
    quoted = override(preset("hopper-vec50"), overrides)
    _assert_ran(config, quoted)
    with open(os.path.join(run, "gpu.txt")) as f:
        assert "H100" in f.read()
    with open(os.path.join(run, "hopper_train.log")) as f:
        log = f.read()
    assert compiled in log and done in log
    records = plot_curves.read_records(os.path.join(run, "metrics.jsonl"))
    assert [r["epoch"] for r in records] == list(range(1, quoted.total_steps // 1000 + 1))
    assert {round(r["memory/peak_gib"], 2) for r in records} == {peak}
    out = _tables(run, capsys)
    assert all(row in out for row in rows)


def _epoch_times(path: str) -> np.ndarray:
    """time/epoch of each epoch of a committed run, in seconds."""
    records = plot_curves.read_records(os.path.join(_committed_run(path)[0], "metrics.jsonl"))
    return np.asarray([r["time/epoch"] for r in records])


def _epoch_seconds(path: str, epochs: int | None = None) -> float:
    return float(_epoch_times(path)[:epochs].sum())


def _returns_at(paths: list[str], env_steps: int) -> list[float]:
    """Every seed's evaluation return at env_steps, over the runs in paths."""
    out = []
    for path in paths:
        records = plot_curves.read_records(os.path.join(_committed_run(path)[0], "metrics.jsonl"))
        out += next(r["eval/return_mean"] for r in records if r["env_steps"] == env_steps)
    return out


def test_session_bc_runs_against_their_float32_and_one_seed_counterparts():
    """RESULTS.md's session BC figures that compare runs: bfloat16 against float32 epochs and
    returns, 8 seeds' first 50 epochs against one seed's and four seeds'."""
    az = "benchmarks/runs/hopper_vec50_4seeds_125k_h100_session_az"
    assert round(_epoch_seconds(BF16_4_SEED_RUN) / _epoch_seconds(az), 2) == 0.81
    assert round(_epoch_seconds(BF16_4_SEED_RUN) / _epoch_seconds(BFLOAT16_RUN), 2) == 1.72
    first_50 = [_epoch_seconds(p, 50) for p in (EIGHT_SEED_RUN, FLOAT32_50_ENV_RUN, az)]
    assert [round(t, 1) for t in first_50] == [382.0, 155.2, 255.0]
    assert (round(first_50[0] / first_50[1], 2), round(first_50[0] / first_50[2], 2)) == (
        2.46,
        1.50,
    )
    # the 8-seed epochs over the 1-seed ones by stretches of the run, and the bfloat16 4-seed
    # epochs over the float32 ones by quarters of 25 epochs
    eight, one = (_epoch_times(p)[:50] for p in (EIGHT_SEED_RUN, FLOAT32_50_ENV_RUN))
    stretches = [(0, 5), (5, 15), (15, 25), (25, 35), (35, 50)]
    got = [round(float(eight[a:b].sum() / one[a:b].sum()), 2) for a, b in stretches]
    assert got == [1.10, 2.42, 2.36, 2.31, 2.67]
    learning = eight[5:] / one[5:]
    assert [round(float(f(learning)), 2) for f in (np.min, np.median, np.max)] == [1.79, 2.44, 3.45]
    bf16, f32 = _epoch_times(BF16_4_SEED_RUN), _epoch_times(az)
    quarters = [bf16[i : i + 25].sum() / f32[i : i + 25].sum() for i in range(0, 125, 25)]
    assert [round(float(q), 2) for q in quarters] == [0.88, 0.81, 0.82, 0.81, 0.77]
    # five seeds a side: session AZ's four and AF's one (float32) against BC's four and BA's one
    pvalues = {}
    for n in (25_000, 50_000, 75_000, 100_000, 125_000):
        f32 = _returns_at([az, FLOAT32_50_ENV_RUN], n)
        bf16 = _returns_at([BF16_4_SEED_RUN, BFLOAT16_RUN], n)
        assert len(f32) == len(bf16) == 5
        test = mannwhitneyu(f32, bf16, alternative="two-sided")
        pvalues[n] = round(float(test.pvalue), 3)
        if n == 75_000:
            # float32 ahead in 24 of the 25 pairs of seeds
            assert float(test.statistic) == 24.0
            assert (round(float(np.mean(f32)), 1), round(float(np.mean(bf16)), 1)) == (
                3251.8,
                1846.1,
            )
    assert pvalues == {25_000: 0.548, 50_000: 0.222, 75_000: 0.016, 100_000: 0.421, 125_000: 0.69}
    # the training diagnostics RESULTS.md compares: the ensemble's training loss, its holdout
    # error and the share of model rollouts that terminate, by quarters of the learning epochs
    rows = {
        az: [
            "-6.15 | -6.909 | -7.514 | -7.91",
            "0.0177 | 0.007869 | 0.003653 | 0.00212",
            "0.01415 | 0.01474 | 0.0177 | 0.0179",
        ],
        BF16_4_SEED_RUN: [
            "-6.083 | -6.92 | -7.422 | -7.697",
            "0.0192 | 0.006929 | 0.003397 | 0.002105",
            "0.01458 | 0.01479 | 0.01917 | 0.0217",
        ],
        FLOAT32_50_ENV_RUN: [
            "-6.258 | -7.1 | -7.634 | -8.02",
            "0.01681 | 0.006714 | 0.003166 | 0.00175",
            "0.0135 | 0.0124 | 0.01304 | 0.0131",
        ],
        BFLOAT16_RUN: [
            "-6.106 | -6.857 | -7.351 | -7.666",
            "0.01681 | 0.007751 | 0.003538 | 0.002043",
            "0.01348 | 0.01602 | 0.02062 | 0.022",
        ],
    }
    keys = ["model/train_loss", "model/holdout_mse", "rollout/terminated"]
    for path, quarters in rows.items():
        records = plot_curves.read_records(os.path.join(_committed_run(path)[0], "metrics.jsonl"))
        for key, want in zip(keys, quarters, strict=True):
            assert plot_curves.metric_quarters("r", records, key) == f"| r | {key} | 120 | {want} |"


def test_runs_the_bfloat16_rank_test_pools_ran_mujoco_4_1():
    """RESULTS.md's "Still to run" asks for MuJoCo 4.1.0 wheels, the version of the runs that
    the rank test pools the new seeds with (session AF's run predates `run.versions`)."""
    az = "benchmarks/runs/hopper_vec50_4seeds_125k_h100_session_az"
    for path in (az, BF16_4_SEED_RUN, BFLOAT16_RUN):
        versions = _committed_run(path)[1]["run"]["versions"]
        assert (versions["mujoco"], versions["mujoco-mjx"]) == ("4.1.0", "4.1.0"), path
    assert "versions" not in _committed_run(FLOAT32_50_ENV_RUN)[1]["run"]


BF16_SEEDS_4_TO_7_RUN = "benchmarks/runs/hopper_vec50_seeds4to7_bf16_75k_h100_session_be"


def test_session_be_bfloat16_seeds_4_to_7_give_the_quoted_figures():
    """RESULTS.md (session BE): step 4 of "Still to run", bfloat16 alone on seeds 4-7 to 75k,
    and the rank test with its seeds pooled, nine bfloat16 seeds against float32's five."""
    _, config = _committed_run(BF16_SEEDS_4_TO_7_RUN)
    assert config["run"]["seeds"] == [4, 5, 6, 7]
    bf16 = [
        "sac.matmul_dtype=bfloat16",
        "ensemble.matmul_dtype=bfloat16",
        "ensemble.flat_adam=false",
    ]
    quoted = override(
        preset("hopper-vec50"),
        ["total_steps=75000", "env_capacity=125000", "eval_every=25", "eval_episodes=10", *bf16],
    )
    _assert_ran(config, quoted)
    # D_env has the 125k runs' shape, so the programs are theirs and only the run is shorter
    assert quoted.env_buffer_capacity == 125_000
    records = _card_run(BF16_SEEDS_4_TO_7_RUN, 112.0, 503.5, 3.04)
    # against the estimate of step 1 (370.5 s of epochs from session BC's first 75 epochs)
    assert round(_epoch_seconds(BF16_SEEDS_4_TO_7_RUN), 1) == 361.3
    evals = sum(r["time/eval"] for r in records if "eval/return_mean" in r)
    assert round(evals, 1) == 24.6
    new = {n: _returns_at([BF16_SEEDS_4_TO_7_RUN], n) for n in (25_000, 50_000, 75_000)}
    assert [round(x, 1) for x in new[75_000]] == [1667.1, 3272.4, 1106.4, 1028.2]
    assert (round(float(np.mean(new[75_000])), 1), round(float(np.std(new[75_000])), 1)) == (
        1768.5,
        902.6,
    )
    # three of the four seeds' evaluation episodes end early at 75k (1,000 steps is the cap)
    lengths = next(r["eval/length_mean"] for r in records if r["env_steps"] == 75_000)
    assert sum(length < 1000 for length in lengths) == 3
    az = "benchmarks/runs/hopper_vec50_4seeds_125k_h100_session_az"
    got = {}
    for n in new:
        f32 = _returns_at([az, FLOAT32_50_ENV_RUN], n)
        bf = _returns_at([BF16_4_SEED_RUN, BFLOAT16_RUN, BF16_SEEDS_4_TO_7_RUN], n)
        assert (len(f32), len(bf)) == (5, 9)
        test = mannwhitneyu(f32, bf, alternative="two-sided")
        got[n] = (float(test.statistic), round(float(test.pvalue), 3), round(float(np.mean(bf)), 1))
    # at 75k float32 is ahead in 42 of the 45 pairs of seeds (3,251.8 on average)
    assert got == {
        25_000: (13.0, 0.24, 375.7),
        50_000: (23.0, 1.0, 1714.1),
        75_000: (42.0, 0.007, 1811.6),
    }
    # every float32 seed beats the seven lowest bfloat16 seeds, and two bfloat16 seeds reach
    # float32's range
    assert max(sorted(bf)[:7]) < min(f32) < min(sorted(bf)[7:])
    assert [round(x, 1) for x in (min(f32), max(f32), *sorted(bf)[6:])] == [
        2903.6,
        3440.3,
        2574.5,
        3035.1,
        3272.4,
    ]
    # after a Bonferroni correction over the three evaluations pooled here, and over five
    p75 = float(mannwhitneyu(f32, bf, alternative="two-sided").pvalue)
    assert (round(3 * p75, 3), round(5 * p75, 3)) == (0.021, 0.035)


SAC_BF16_SEEDS_0_TO_3_RUN = "benchmarks/runs/hopper_vec50_4seeds_sac_bf16_75k_h100_session_bf"
FLOAT32_SEEDS_4_TO_7_RUN = "benchmarks/runs/hopper_vec50_seeds4to7_75k_h100_session_bf"
AZ_RUN = "benchmarks/runs/hopper_vec50_4seeds_125k_h100_session_az"


@pytest.mark.parametrize(
    "run,seeds,extra,compiled,done,epochs,evals,peak,returns",
    [
        (  # step 2: bfloat16 in SAC only, seeds 0-3
            SAC_BF16_SEEDS_0_TO_3_RUN,
            [0, 1, 2, 3],
            ["sac.matmul_dtype=bfloat16"],
            135.5,
            612.9,
            452.5,
            17.5,
            3.2,
            [3407.1, 1642.1, 980.7, 3152.1],
        ),
        (  # step 3: float32 on seeds 4-7
            FLOAT32_SEEDS_4_TO_7_RUN,
            [4, 5, 6, 7],
            [],
            135.0,
            613.0,
            447.8,
            23.4,
            3.33,
            [3326.3, 3380.1, 3241.0, 3046.0],
        ),
    ],
)
def test_session_bf_75k_runs_give_the_quoted_figures(
    run, seeds, extra, compiled, done, epochs, evals, peak, returns
):
    """RESULTS.md (session BF): steps 2 and 3 of "Still to run", each 4 seeds to 75k."""
    _, config = _committed_run(run)
    assert config["run"]["seeds"] == seeds
    common = ["total_steps=75000", "env_capacity=125000", *EVALS]
    quoted = override(preset("hopper-vec50"), [*common, *extra])
    assert config["sac"]["critic_input"] == "shared"  # named, since the field existed
    _assert_ran(config, quoted)
    assert quoted.ensemble.matmul_dtype == "float32" and quoted.ensemble.flat_adam
    records = _card_run(run, compiled, done, peak)
    assert round(_epoch_seconds(run), 1) == epochs
    assert round(sum(r["time/eval"] for r in records if "eval/return_mean" in r), 1) == evals
    assert [round(x, 1) for x in _returns_at([run], 75_000)] == returns
    # session AZ's run, which these are set against, spent 443.8 s on its first 75 epochs
    assert round(_epoch_seconds(AZ_RUN, 75), 1) == 443.8


def test_session_bf_pools_nine_float32_seeds_against_nine_bfloat16_ones():
    """RESULTS.md (session BF): the rank tests with steps 2 and 3 pooled in."""
    f32_runs = [AZ_RUN, FLOAT32_50_ENV_RUN, FLOAT32_SEEDS_4_TO_7_RUN]
    bf_runs = [BF16_4_SEED_RUN, BFLOAT16_RUN, BF16_SEEDS_4_TO_7_RUN]
    new = _returns_at([FLOAT32_SEEDS_4_TO_7_RUN], 75_000)
    assert (round(float(np.mean(new)), 1), round(float(np.std(new)), 1)) == (3248.3, 126.9)
    records = plot_curves.read_records(os.path.join(FLOAT32_SEEDS_4_TO_7_RUN, "metrics.jsonl"))
    lengths = next(r["eval/length_mean"] for r in records if r["env_steps"] == 75_000)
    assert lengths == [1000.0] * 4  # no episode ends early, unlike bfloat16's at 75k
    got = {}
    for n in (25_000, 50_000, 75_000):
        f32, bf = _returns_at(f32_runs, n), _returns_at(bf_runs, n)
        assert (len(f32), len(bf)) == (9, 9)
        test = mannwhitneyu(f32, bf, alternative="two-sided")
        got[n] = (
            float(test.statistic),
            round(float(test.pvalue), 3),
            round(float(np.mean(f32)), 1),
        )
    assert got == {
        25_000: (44.0, 0.791, 537.0),
        50_000: (37.0, 0.791, 1542.0),
        75_000: (76.0, 0.002, 3250.2),
    }
    f32, bf = _returns_at(f32_runs, 75_000), _returns_at(bf_runs, 75_000)
    p75 = float(mannwhitneyu(f32, bf, alternative="two-sided").pvalue)
    assert (round(3 * p75, 3), round(5 * p75, 3)) == (0.006, 0.01)
    # every float32 seed at 75k is above 2,900; seven of the nine bfloat16 ones are below 2,600
    assert round(min(f32), 1) == 2903.6 and sum(x < 2600 for x in bf) == 7
    # the new float32 seeds alone against the five before them: no difference at 75k
    old = _returns_at([AZ_RUN, FLOAT32_50_ENV_RUN], 75_000)
    assert round(float(mannwhitneyu(old, new, alternative="two-sided").pvalue), 3) == 0.556

    # bfloat16 in SAC only (step 2), seeds 0-3: between the two, resolved by neither
    sac_bf = _returns_at([SAC_BF16_SEEDS_0_TO_3_RUN], 75_000)
    assert (round(float(np.mean(sac_bf)), 1), round(float(np.std(sac_bf)), 1)) == (2295.5, 1015.5)
    tests = {
        name: (float(t.statistic), round(float(t.pvalue), 3))
        for name, t in (
            ("nine float32", mannwhitneyu(f32, sac_bf, alternative="two-sided")),
            ("float32, same seeds", mannwhitneyu(_returns_at([AZ_RUN], 75_000), sac_bf)),
            ("bfloat16 throughout", mannwhitneyu(sac_bf, bf, alternative="two-sided")),
        )
    }
    assert tests == {
        "nine float32": (26.0, 0.26),
        "float32, same seeds": (11.0, 0.486),
        "bfloat16 throughout": (22.0, 0.604),
    }
    records = plot_curves.read_records(os.path.join(SAC_BF16_SEEDS_0_TO_3_RUN, "metrics.jsonl"))
    lengths = next(r["eval/length_mean"] for r in records if r["env_steps"] == 75_000)
    assert sum(length < 1000 for length in lengths) == 2  # the two seeds below float32's range
    # the same seeds with bfloat16 throughout (session BC) at 75k
    assert [round(x, 1) for x in _returns_at([BF16_4_SEED_RUN], 75_000)] == [
        3035.1,
        1866.8,
        593.5,
        1160.7,
    ]


SAC_BF16_SEEDS_4_TO_7_RUN = "benchmarks/runs/hopper_vec50_seeds4to7_sac_bf16_75k_h100_session_bg"


def test_session_bg_sac_bfloat16_seeds_4_to_7_give_the_quoted_figures():
    """RESULTS.md (session BG): step 1 of "Still to run", bfloat16 in SAC only on seeds 4-7 to
    75k, and the rank tests with its eight seeds against float32's nine and bfloat16's nine."""
    _, config = _committed_run(SAC_BF16_SEEDS_4_TO_7_RUN)
    assert config["run"]["seeds"] == [4, 5, 6, 7]
    quoted = override(
        preset("hopper-vec50"),
        ["total_steps=75000", "env_capacity=125000", *EVALS, "sac.matmul_dtype=bfloat16"],
    )
    # the broadcast first layer, the default since session BF; the fit without the barrier
    assert config["sac"]["critic_input"] == "broadcast"
    assert config["ensemble"]["moments_barrier"] is False
    _assert_ran(config, quoted, critic_input="broadcast")
    assert quoted.ensemble.matmul_dtype == "float32" and quoted.ensemble.flat_adam
    records = _card_run(SAC_BF16_SEEDS_4_TO_7_RUN, 116.5, 577.0, 3.2)
    assert round(_epoch_seconds(SAC_BF16_SEEDS_4_TO_7_RUN), 1) == 435.7
    assert round(sum(r["time/eval"] for r in records if "eval/return_mean" in r), 1) == 18.7
    # the same seeds' float32 run (session BF, the shared first layer) spent 447.8 s
    assert round(_epoch_seconds(FLOAT32_SEEDS_4_TO_7_RUN), 1) == 447.8
    new = _returns_at([SAC_BF16_SEEDS_4_TO_7_RUN], 75_000)
    assert [round(x, 1) for x in new] == [2885.8, 3166.7, 3402.4, 1155.1]
    assert (round(float(np.mean(new)), 1), round(float(np.std(new)), 1)) == (2652.5, 883.6)
    lengths = next(r["eval/length_mean"] for r in records if r["env_steps"] == 75_000)
    assert sum(length < 1000 for length in lengths) == 2
    # the same seeds in float32: three of four ahead, unresolved
    same = mannwhitneyu(_returns_at([FLOAT32_SEEDS_4_TO_7_RUN], 75_000), new)
    assert (float(same.statistic), round(float(same.pvalue), 3)) == (11.0, 0.486)

    f32_runs = [AZ_RUN, FLOAT32_50_ENV_RUN, FLOAT32_SEEDS_4_TO_7_RUN]
    bf_runs = [BF16_4_SEED_RUN, BFLOAT16_RUN, BF16_SEEDS_4_TO_7_RUN]
    sac_runs = [SAC_BF16_SEEDS_0_TO_3_RUN, SAC_BF16_SEEDS_4_TO_7_RUN]
    got = {}
    for n in (25_000, 50_000, 75_000):
        f32, bf, sac = (_returns_at(r, n) for r in (f32_runs, bf_runs, sac_runs))
        assert (len(f32), len(sac), len(bf)) == (9, 8, 9)
        a = mannwhitneyu(f32, sac, alternative="two-sided")
        b = mannwhitneyu(sac, bf, alternative="two-sided")
        got[n] = (
            round(float(np.mean(sac)), 1),
            (float(a.statistic), round(float(a.pvalue), 3)),
            (float(b.statistic), round(float(b.pvalue), 3)),
        )
    assert got == {
        25_000: (360.5, (37.0, 0.963), (39.0, 0.815)),
        50_000: (1433.8, (41.0, 0.673), (33.0, 0.815)),
        75_000: (2474.0, (52.0, 0.139), (49.0, 0.236)),
    }
    f32, bf, sac = (_returns_at(r, 75_000) for r in (f32_runs, bf_runs, sac_runs))
    assert round(float(np.std(sac)), 1) == 968.5
    # below every float32 seed at 75k (2,903.6): four of the eight, and seven of bfloat16's nine
    assert [sum(x < min(f32) for x in r) for r in (sac, bf)] == [4, 7]
    assert [round(x, 1) for x in sorted(sac)[:4]] == [980.7, 1155.1, 1642.1, 2885.8]


FLOAT32_SEEDS_4_TO_7_125K_RUN = "benchmarks/runs/hopper_vec50_seeds4to7_125k_h100_session_bh"


def test_session_bh_float32_seeds_4_to_7_to_125k_give_the_quoted_figures(capsys):
    """RESULTS.md (session BH): step 1 of "Still to run", seeds 4-7 of today's defaults (the
    broadcast first layer, the moments' barrier) to 125k, set against session AZ's seeds 0-3."""
    run, config = _committed_run(FLOAT32_SEEDS_4_TO_7_125K_RUN)
    assert config["run"]["seeds"] == [4, 5, 6, 7]
    quoted = override(preset("hopper-vec50"), EVALS)
    assert config["ensemble"]["moments_barrier"] is True
    assert config["sac"]["critic_input"] == "broadcast"
    _assert_ran(config, quoted, critic_input="broadcast", moments_barrier=True)
    assert quoted.ensemble.matmul_dtype == "float32" and quoted.ensemble.flat_adam
    assert config["run"]["versions"]["jaxlib"] == "0.11.2"
    _card_run(FLOAT32_SEEDS_4_TO_7_125K_RUN, 130.5, 1012.2, 3.33, epochs=125)
    out = _tables(run, capsys)
    for row in [
        "| r | 75000 | 3261.9, 1832.7, 3257.5, 2366.3 | 2679.6 +- 610.0 | 1000, 555, 1000, 731 |",
        "| r | 100000 | 3304.9, 3285.3, 3228.8, 1851.0 | 2917.5 +- 616.4 | 1000, 1000, 1000, 532 |",
        "| r | 125000 | 3223.9, 3372.7, 3311.7, 3437.0 | 3336.3 +- 78.6 | 1000, 1000, 1000, 1000 |",
        "| r | 125 | 125000 | 130.5 | 840.8 | 34.7 | 1006.0 | 4.00 (18.4) | 9.02 (9.1) |",
        "| r | 120 | 3.32 | 0.295 | 2.4 | 9.03 | 5.68 | 0.01 |",
    ]:
        assert row in out
    # against session AZ's seeds 0-3 (the shared first layer, no barrier): 0.91x the epochs
    assert round(_epoch_seconds(run) / _epoch_seconds(AZ_RUN), 3) == 0.909
    # the first 75 epochs against session BF's run of the same seeds to 75k (shared, no barrier)
    assert [round(_epoch_seconds(p, 75), 1) for p in (run, FLOAT32_SEEDS_4_TO_7_RUN)] == [
        409.5,
        447.8,
    ]
    # eight float32 seeds of 4-seed runs at 125k
    eight = np.asarray(_returns_at([AZ_RUN, run], 125_000))
    assert f"{eight.mean():.1f} +- {eight.std():.1f}" == "3357.9 +- 111.8"


def test_session_bh_seeds_at_75k_and_the_rank_tests_with_them():
    """RESULTS.md (session BH): the same seeds 4-7 under rounding-level changes, and the rank
    tests of float32 against bfloat16 with session BH's seeds in place of session BF's."""
    bh = _returns_at([FLOAT32_SEEDS_4_TO_7_125K_RUN], 75_000)
    bf = _returns_at([FLOAT32_SEEDS_4_TO_7_RUN], 75_000)
    # seeds 5 and 7 fall by 1,547 and 680 between the two runs, unresolved with four a side
    assert [round(a - b, 1) for a, b in zip(bh, bf, strict=True)] == [-64.4, -1547.4, 16.5, -679.7]
    assert round(float(mannwhitneyu(bh, bf, alternative="two-sided").pvalue), 3) == 0.343
    base = [AZ_RUN, FLOAT32_50_ENV_RUN]
    bf16 = {
        75_000: [BF16_4_SEED_RUN, BFLOAT16_RUN, BF16_SEEDS_4_TO_7_RUN],
        100_000: [BF16_4_SEED_RUN, BFLOAT16_RUN],
        125_000: [BF16_4_SEED_RUN, BFLOAT16_RUN],
    }
    got = {}
    for n, bf_runs in bf16.items():
        f32, low = _returns_at([*base, FLOAT32_SEEDS_4_TO_7_125K_RUN], n), _returns_at(bf_runs, n)
        test = mannwhitneyu(f32, low, alternative="two-sided")
        got[n] = (len(f32), len(low), float(test.statistic), round(float(test.pvalue), 3))
        got[n] += (round(float(np.mean(f32)), 1), round(float(np.mean(low)), 1))
    assert got == {
        75_000: (9, 9, 69.0, 0.013, 2997.5, 1811.6),
        100_000: (9, 5, 23.0, 1.0, 3180.6, 3264.8),
        125_000: (9, 5, 22.0, 1.0, 3377.2, 3395.0),
    }
    # both float32 runs of seeds 4-7 pooled: 13 float32 trajectories against bfloat16's nine
    f32 = _returns_at([*base, FLOAT32_SEEDS_4_TO_7_RUN, FLOAT32_SEEDS_4_TO_7_125K_RUN], 75_000)
    low = _returns_at(bf16[75_000], 75_000)
    pooled = mannwhitneyu(f32, low, alternative="two-sided")
    assert (float(pooled.statistic), round(float(pooled.pvalue), 3)) == (103.0, 0.003)
    # no longer every float32 seed above 2,900 at 75k: two of thirteen below 2,600
    assert sum(x < 2600 for x in f32) == 2


COMPACT_8_SEED_RUN = "benchmarks/runs/hopper_vec50_8seeds_50k_compact_h100_session_bi"
COMPACT_1_SEED_RUN = "benchmarks/runs/hopper_vec50_1seed_50k_compact_h100_session_bi"


def test_session_bi_runs_of_8_seeds_and_1_to_50k_give_the_quoted_figures(capsys):
    """RESULTS.md (session BI): step 2 of "Still to run" with `compact_fits` on (8 seeds to
    50k, session BC's seeds) and one seed of the same settings, the whole-run 8-seed ratio."""
    tables = {}
    for path, seeds, compiled, done, peak in [
        (COMPACT_8_SEED_RUN, list(range(8)), 189.5, 530.1, 6.6),
        (COMPACT_1_SEED_RUN, [0], 143.8, 308.0, 0.86),
    ]:
        run, config = _committed_run(path)
        assert config["run"]["seeds"] == seeds and config["compact_fits"] is True
        quoted = override(preset("hopper-vec50"), [*EVALS, "total_steps=50000"])
        assert quoted.compact_fits  # the default since session BI
        _assert_ran(config, quoted, "broadcast", moments_barrier=True, compact_fits=True)
        _card_run(path, compiled, done, peak, epochs=50)
        tables[path] = _tables(run, capsys)
    for path, rows in {
        COMPACT_8_SEED_RUN: [
            "| r | 50000 | 2699.4, 685.6, 1784.3, 713.4, 616.7, 2437.8, 833.5, 2889.8 "
            "| 1582.6 +- 920.8 |",
            "| r | 50 | 50000 | 189.5 | 313.9 | 11.9 | 515.3 | 3.86 (36.4) | 8.09 (11.0) |",
            "| r | 45 | 4.48 | 0.293 | 220.2 | 8.15 | 3.11 | 0.13 |",
        ],
        COMPACT_1_SEED_RUN: [
            "| r | 50000 | 2375.9 | 2375.9 +- 0.0 | 855 |",
            "| r | 50 | 50000 | 143.8 | 152.7 | 8.9 | 305.5 | 1.99 (37.7) | 3.69 (10.4) |",
            "| r | 45 | 2.67 | 0.169 | -19.4 | 3.68 | 1.07 | 0.01 |",
        ],
    }.items():
        assert all(row in tables[path] for row in rows), path
    # the missed target over a whole run's first 50 epochs: 2.06x one seed's (session BC's
    # plain vmap, the same seeds: 2.46x session AF's one seed)
    eight, one, bc, af = (
        _epoch_times(p)[:50]
        for p in (COMPACT_8_SEED_RUN, COMPACT_1_SEED_RUN, EIGHT_SEED_RUN, FLOAT32_50_ENV_RUN)
    )
    assert [round(float(x.sum()), 1) for x in (eight, one, bc, af)] == [313.9, 152.7, 382.0, 155.2]
    ratios = [eight.sum() / one.sum(), eight.sum() / af.sum(), eight.sum() / bc.sum()]
    assert [round(float(x), 2) for x in ratios] == [2.06, 2.02, 0.82]
    assert round(float(one.sum() / af.sum()), 2) == 0.98
    # by stretches of the run: under 2x until epoch 25, then growing with the fits' share
    stretches = [(0, 5), (5, 15), (15, 25), (25, 35), (35, 50)]
    got = [round(float(eight[a:b].sum() / one[a:b].sum()), 2) for a, b in stretches]
    assert got == [1.09, 1.96, 1.98, 2.03, 2.19]
    learning = eight[5:] / one[5:]
    assert [round(float(f(learning)), 2) for f in (np.min, np.median, np.max)] == [1.8, 2.04, 2.37]
    # the last quarter's split: outside the fits 1.93x one seed's, the fits 2.91x
    assert round((8.15 - 3.11) / (3.68 - 1.07), 2) == 1.93 and round(3.11 / 1.07, 2) == 2.91
    # the same seeds as session BC's run, a program that rounds differently: no shift
    bi, bc_returns = (_returns_at([p], 50_000) for p in (COMPACT_8_SEED_RUN, EIGHT_SEED_RUN))
    assert round(float(mannwhitneyu(bi, bc_returns, alternative="two-sided").pvalue), 2) == 0.96
    diffs = [a - b for a, b in zip(bi, bc_returns, strict=True)]
    assert (round(min(diffs), 1), round(max(diffs), 1)) == (-2079.7, 1495.4)
    # the one seed at 50k, beside session AF's seed 0
    assert [round(x, 1) for x in _returns_at([COMPACT_1_SEED_RUN, FLOAT32_50_ENV_RUN], 50_000)] == [
        2375.9,
        2420.0,
    ]


def test_still_to_run_8_seeds_to_125k_estimate_comes_from_the_committed_runs():
    """RESULTS.md's step 1 of "Still to run" (8 seeds to 125k): its estimate, session BI's
    first 50 epochs plus session AF's one seed over epochs 51-125 at 2.2-2.3x."""
    first_50 = _epoch_seconds(COMPACT_8_SEED_RUN)
    af = _epoch_times(FLOAT32_50_ENV_RUN)
    assert len(af) == 125 and round(float(af[50:].sum()), 1) == 341.7
    low, high = (first_50 + r * float(af[50:].sum()) for r in (2.2, 2.3))
    assert (round(low), round(high)) == (1066, 1100)
    assert [round(x / float(af.sum()), 2) for x in (low, high)] == [2.14, 2.21]


def test_fit_steps_take_the_loops_own_count_where_recorded():
    """Two seeds, two fits an epoch, the slowest seed a different one in each: seed 0 ran 10
    and 4 epochs, seed 1 4 and 10, 8 minibatches an epoch. The shared loops ran 10 + 10 epochs
    (`model/loop_steps` 80 a fit), where the seeds' mean epochs (7 each) give 7 x 2 x 8."""
    record = {
        "model/fits": [2, 2],
        "model/epochs": [7.0, 7.0],
        "model/num_train": [2048.0, 2048.0],
    }
    assert plot_curves.fit_steps(record, 256) == 2 * 7 * 8  # older records: an underestimate
    assert plot_curves.fit_steps({**record, "model/loop_steps": [80.0, 80.0]}, 256) == 160
    # a record from an epoch without a fit has none, whatever its loop count says
    assert plot_curves.fit_steps({**record, "model/fits": [0, 0]}, 256) is None


def test_fit_cost_recovers_known_costs_by_least_squares(tmp_path, capsys):
    """Epoch times built from known costs: 2 s fixed, 0.5 ms a fit step, 30 ms a rollout step."""
    records = [{"epoch": 1, "time/epoch": 1.0, "model/fits": [0, 0], "model/epochs": [None, None]}]
    for e in range(2, 10):
        num_train, mean_epochs, k = 1000 * e, [10.0 + e, 12.0], 1 + e // 3
        steps = 4 * max(mean_epochs) * np.ceil(num_train / 256)  # 4 fits, slowest seed
        records.append(
            {
                "epoch": e,
                "time/epoch": 2.0 + 5e-4 * steps + 0.03 * k,
                "model/fits": [4, 4],
                "model/epochs": mean_epochs,
                "model/num_train": [num_train, num_train],
                "rollout/length": [k, k],
            }
        )
    records[-1].update({"env_steps": 9000, "eval/return_mean": [5.0, 6.0]})  # main() needs a curve
    _write(tmp_path / "metrics.jsonl", records)
    _write_config(tmp_path, override(preset("point_mass"), ["ensemble.batch_size=256"]))
    assert plot_curves.fit_steps(records[0], 256) is None  # exploration: no fit
    assert plot_curves.fit_steps(records[1], 256) == 4 * 12.0 * 8
    row = plot_curves.fit_cost("run", records, plot_curves.run_batch_size(str(tmp_path)))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:5] == ["run", "8", "2.00", "0.500", "30.0"]
    last = records[-2:]
    assert cells[5] == f"{np.mean([r['time/epoch'] for r in last]):.2f}"
    assert float(cells[7]) < 0.005
    assert plot_curves.main([str(tmp_path), "--labels", "run", "--summary", "--fit-cost"]) == 0
    assert row in capsys.readouterr().out
    (tmp_path / "config.json").unlink()
    assert plot_curves.main([str(tmp_path), "--summary", "--fit-cost"]) == 2
    assert "config.json not found" in capsys.readouterr().err
    (tmp_path / "config.json").write_text("{broken")
    with pytest.raises(ValueError, match="not valid JSON"):
        plot_curves.run_batch_size(str(tmp_path))
    with pytest.raises(ValueError, match="need 4"):
        plot_curves.fit_cost("run", records[:4], 256)


# the preset and its overrides, the card, the log's last line, then the summary, timing and
# fit-cost rows; U and V fitted with per-leaf Adam, the default until session W. U ran
# `--preset hopper-vec --set num_envs=25`, the same config as `hopper-vec25`; AF ran
# `--preset hopper-vec --set num_envs=50 --set 'physics=solver 4:1'`, now `hopper-vec50`.
EVALS = ["eval_every=25", "eval_episodes=10"]
LEAFWISE = [*EVALS, "ensemble.flat_adam=false"]
ONE_SEED_RUNS = {
    "benchmarks/runs/hopper_vec_1seed_25envs_125k_h200_session_u": (
        "hopper-vec25",
        LEAFWISE,
        "H200",
        "mbpo-train: done in 718.3s",
        "| r | 125000 | 3395.5 +- 0.0 | 1 | 3395.5 at 125000 |",
        "| r | 125 | 125000 | 124.9 | 552.9 | 25.8 | 703.5 | 3.14 (21.3) | 5.54 (8.6) |",
        "| r | 120 | 2.93 | 0.189 | -4.1 | 5.54 | 2.66 | 0.02 |",
    ),
    "benchmarks/runs/hopper_vec25_1seed_125k_h100_session_v": (
        "hopper-vec25",
        LEAFWISE,
        "H100",
        "mbpo-train: done in 736.8s",
        "| r | 125000 | 1017.5 +- 0.0 | 1 | 1811.3 at 100000 |",
        "| r | 125 | 125000 | 109.9 | 588.0 | 24.1 | 722.0 | 3.25 (22.3) | 5.85 (8.5) |",
        "| r | 120 | 2.99 | 0.211 | -6.8 | 5.87 | 2.94 | 0.02 |",
    ),
    "benchmarks/runs/hopper_vec25_1seed_125k_flat_adam_h100_session_w": (
        "hopper-vec25",
        EVALS,
        "H100",
        "mbpo-train: done in 703.7s",
        "| r | 125000 | 3638.7 +- 0.0 | 1 | 3638.7 at 125000 |",
        "| r | 125 | 125000 | 123.9 | 534.5 | 43.0 | 701.4 | 3.17 (23.2) | 5.15 (8.0) |",
        "| r | 120 | 3.03 | 0.165 | -2.6 | 5.15 | 2.14 | 0.01 |",
    ),
    FLOAT32_50_ENV_RUN: (
        "hopper-vec50",
        EVALS,
        "H100",
        "mbpo-train: done in 641.3s",
        "| r | 125000 | 3532.0 +- 0.0 | 1 | 3549.3 at 100000 |",
        "| r | 125 | 125000 | 113.8 | 496.8 | 28.4 | 639.0 | 2.73 (18.8) | 4.90 (8.4) |",
        "| r | 120 | 2.66 | 0.165 | -0.4 | 4.91 | 2.26 | 0.01 |",
    ),
    BFLOAT16_RUN: (
        "hopper-vec50",
        [*LEAFWISE, "sac.matmul_dtype=bfloat16", "ensemble.matmul_dtype=bfloat16"],
        "H100",
        "mbpo-train: done in 612.7s",
        "| r | 125000 | 3479.7 +- 0.0 | 1 | 3479.7 at 125000 |",
        "| r | 125 | 125000 | 144.5 | 436.3 | 28.8 | 609.6 | 2.43 (20.3) | 4.29 (8.5) |",
        "| r | 120 | 2.37 | 0.141 | -2.7 | 4.30 | 1.95 | 0.01 |",
    ),
}


@pytest.mark.parametrize("path", sorted(ONE_SEED_RUNS))
def test_committed_one_seed_runs_give_the_quoted_figures(path, capsys):
    """README.md and RESULTS.md quote these runs (sessions U, V, W, AF, BA); recompute them."""
    name, overrides, card, done, *rows = ONE_SEED_RUNS[path]
    run, config = _committed_run(path)
    assert (config["total_steps"], config["run"]["seeds"]) == (125_000, [0])
    quoted = override(preset(name), overrides)
    _assert_ran(config, quoted)
    with open(os.path.join(run, "gpu.txt")) as f:
        assert card in f.read()
    with open(os.path.join(run, "hopper_train.log")) as f:
        assert done in f.read()
    args = [run, "--summary", "--timing", "--fit-cost", "--labels", "r"]
    assert plot_curves.main(args) == 0
    out = capsys.readouterr().out
    assert all(row in out for row in rows)


@pytest.mark.parametrize(
    "physics, last, means",
    [
        ("ls8", "| r | 15000 | 305.9 +- 24.7 | 2 |", (217.0, 417.3)),
        ("ls1", "| r | 15000 | 1001.3 +- 3.3 | 2 |", (295.9, 751.9)),
    ],
)
def test_committed_cpu_line_search_checks_give_the_quoted_figures(physics, last, means, capsys):
    """RESULTS.md's line-search row quotes these CPU runs (session X, seeds 2 and 3)."""
    run, config = _committed_run(f"benchmarks/runs/cpu_session_x/ne25_seeds23_{physics}")
    sets = ["num_envs=25", "total_steps=15000"]
    sets += ["physics=solver 4:1"] if physics == "ls1" else []
    quoted = override(preset("hopper-cpu-quick"), sets)
    _assert_ran(config, quoted)
    assert config["run"]["seeds"] == [2, 3]
    assert plot_curves.main([run, "--summary", "--labels", "r"]) == 0
    assert last in capsys.readouterr().out
    records = plot_curves.read_records(os.path.join(run, "metrics.jsonl"))
    evals = [r["eval/return_mean"] for r in records if "eval/return_mean" in r]
    assert len(evals) == 30
    means_of_seeds = [float(np.mean(e)) for e in evals]
    got = (round(float(np.mean(means_of_seeds)), 1), round(float(np.mean(means_of_seeds[-4:])), 1))
    assert got == means
    if physics == "ls8":
        # today's code repeats session W's run of the same command exactly
        before_run, _ = _committed_run("benchmarks/runs/cpu_session_w/ne25_seeds23")
        before = plot_curves.read_records(os.path.join(before_run, "metrics.jsonl"))
        assert [r["eval/return_mean"] for r in before if "eval/return_mean" in r] == evals


@pytest.mark.parametrize(
    "run, seeds, matmul, last, means",
    [
        (
            "cpu_session_y/ne25_seeds23_bfloat16",
            [2, 3],
            "bfloat16",
            "212.8 +- 42.5",
            (255.7, 269.6),
        ),
        ("cpu_session_x/ne25_seeds23_ls8", [2, 3], "float32", "305.9 +- 24.7", (217.0, 417.3)),
        (
            "cpu_session_y/ne25_seeds45_bfloat16",
            [4, 5],
            "bfloat16",
            "305.0 +- 71.7",
            (219.7, 281.8),
        ),
        ("cpu_session_y/ne25_seeds45_float32", [4, 5], "float32", "321.4 +- 139.8", (251.8, 446.4)),
        (
            "cpu_session_y/ne25_seeds6789_bfloat16",
            [6, 7, 8, 9],
            "bfloat16",
            "325.6 +- 77.5",
            (289.0, 343.9),
        ),
        (
            "cpu_session_y/ne25_seeds6789_float32",
            [6, 7, 8, 9],
            "float32",
            "257.2 +- 47.7",
            (268.5, 271.4),
        ),
        (
            "cpu_session_z/ne25_seeds10111213_bfloat16",
            [10, 11, 12, 13],
            "bfloat16",
            "450.9 +- 320.4",
            (265.9, 371.1),
        ),
        (
            "cpu_session_z/ne25_seeds10111213_float32",
            [10, 11, 12, 13],
            "float32",
            "661.0 +- 348.8",
            (319.3, 488.6),
        ),
    ],
)
def test_committed_cpu_bfloat16_checks_give_the_quoted_figures(
    run, seeds, matmul, last, means, capsys
):
    """RESULTS.md's bfloat16 row quotes these CPU runs (sessions Y, Z): the return at 15k, and the
    mean over the seeds of all 30 evaluations and of the last four."""
    run, config = _committed_run(f"benchmarks/runs/{run}")
    sets = ["num_envs=25", "total_steps=15000"]
    sets += [f"sac.matmul_dtype={matmul}", f"ensemble.matmul_dtype={matmul}"]
    quoted = override(preset("hopper-cpu-quick"), sets)
    _assert_ran(config, quoted)
    assert config["run"]["seeds"] == seeds
    assert plot_curves.main([run, "--summary", "--labels", "r"]) == 0
    assert f"| r | 15000 | {last} | {len(seeds)} |" in capsys.readouterr().out
    records = plot_curves.read_records(os.path.join(run, "metrics.jsonl"))
    means_of_seeds = [
        float(np.mean(r["eval/return_mean"])) for r in records if "eval/return_mean" in r
    ]
    assert len(means_of_seeds) == 30
    got = (round(float(np.mean(means_of_seeds)), 1), round(float(np.mean(means_of_seeds[-4:])), 1))
    assert got == means


@pytest.mark.parametrize(
    "envs, last, means",
    [
        (25, "| r | 15000 | 305.9 +- 24.7 | 2 |", (217.0, 417.3)),
        (50, "| r | 15000 | 666.6 +- 365.5 | 2 |", (374.2, 530.8)),
    ],
)
def test_committed_cpu_env_count_checks_give_the_quoted_figures(envs, last, means, capsys):
    """RESULTS.md's 50-env row quotes these CPU runs (session W, seeds 2 and 3)."""
    run, config = _committed_run(f"benchmarks/runs/cpu_session_w/ne{envs}_seeds23")
    quoted = override(preset("hopper-cpu-quick"), [f"num_envs={envs}", "total_steps=15000"])
    _assert_ran(config, quoted)
    assert config["run"]["seeds"] == [2, 3]
    assert plot_curves.main([run, "--summary", "--labels", "r"]) == 0
    assert last in capsys.readouterr().out
    records = plot_curves.read_records(os.path.join(run, "metrics.jsonl"))
    evals = [np.mean(r["eval/return_mean"]) for r in records if "eval/return_mean" in r]
    assert len(evals) == 30
    assert (round(float(np.mean(evals)), 1), round(float(np.mean(evals[-4:])), 1)) == means


def _per_seed_evals(paths: list[str]) -> np.ndarray:
    """Evaluation returns [seeds, evaluations] of committed runs, their seeds in order."""
    per_seed = []
    for path in paths:
        run, _ = _committed_run(f"benchmarks/runs/{path}")
        records = plot_curves.read_records(os.path.join(run, "metrics.jsonl"))
        evals = np.array([r["eval/return_mean"] for r in records if "eval/return_mean" in r])
        per_seed.extend(evals.T)
    return np.array(per_seed)


def _pooled_means(a: np.ndarray) -> tuple[float, float, float]:
    """Means over seeds [S, 30] of all evaluations, of the last four and of the last one."""
    return tuple(round(float(x), 1) for x in (a.mean(), a[:, -4:].mean(), a[:, -1].mean()))


def _differences(a: np.ndarray, b: np.ndarray) -> list[tuple[float, float]]:
    """Mean of a minus mean of b, and its standard error over the seeds (independent samples),
    for the mean of all evaluations, of the last four and the last one."""
    out = []
    for x, y in (
        (a.mean(1), b.mean(1)),
        (a[:, -4:].mean(1), b[:, -4:].mean(1)),
        (a[:, -1], b[:, -1]),
    ):
        se = np.sqrt(x.var(ddof=1) / len(x) + y.var(ddof=1) / len(y))
        out.append((round(float(x.mean() - y.mean()), 1), round(float(se), 1)))
    return out


def test_committed_cpu_bfloat16_checks_pooled_over_eight_and_twelve_seeds():
    """RESULTS.md's bfloat16 row pools the pairs (seeds 2-3, 4-5, 6-9, then 10-13): per-seed
    means of all 30 evaluations, of the last four, and at 15k, and over twelve seeds the
    differences of those means with their standard errors."""
    runs = {
        "bfloat16": ["cpu_session_y/ne25_seeds23_bfloat16", "cpu_session_y/ne25_seeds45_bfloat16"],
        "float32": ["cpu_session_x/ne25_seeds23_ls8", "cpu_session_y/ne25_seeds45_float32"],
    }
    pooled, evals = {}, {}
    for matmul, paths in runs.items():
        per_seed = _per_seed_evals(
            [
                *paths,
                f"cpu_session_y/ne25_seeds6789_{matmul}",
                f"cpu_session_z/ne25_seeds10111213_{matmul}",
            ]
        )
        assert per_seed.shape == (12, 30)
        for n in (8, 12):
            pooled[matmul, n] = _pooled_means(per_seed[:n])
        evals[matmul] = per_seed
    # twelve seeds: bfloat16 minus float32, and the standard error of that difference
    assert _differences(evals["bfloat16"], evals["float32"]) == [
        (-9.9, 24.7),
        (-67.1, 61.0),
        (-65.5, 104.9),
    ]
    assert pooled == {
        ("bfloat16", 8): (263.3, 309.8, 292.3),
        ("float32", 8): (251.4, 351.6, 285.4),
        ("bfloat16", 12): (264.2, 330.2, 345.2),
        ("float32", 12): (274.1, 397.3, 410.6),
    }


def _check_seeds4to13_run(path: str, envs: int, last: str, capsys) -> None:
    """A committed CPU run of seeds 4-13 with line search 4:1: its config and last evaluation."""
    run, config = _committed_run(f"benchmarks/runs/{path}")
    sets = [f"num_envs={envs}", "total_steps=15000", "physics=solver 4:1"]
    quoted = override(preset("hopper-cpu-quick"), sets)
    _assert_ran(config, quoted)
    assert config["run"]["seeds"] == list(range(4, 14))
    assert plot_curves.main([run, "--summary", "--labels", "r"]) == 0
    assert f"| r | 15000 | {last} | 10 |" in capsys.readouterr().out


def test_committed_cpu_line_search_check_pooled_over_twelve_seeds(capsys):
    """RESULTS.md's line-search row: seeds 4-13 with 4:1 in one run (session Z), pooled with
    session X's seeds 2-3, against the same twelve seeds with 4:8 (the float32 runs above)."""
    _check_seeds4to13_run("cpu_session_z/ne25_seeds4to13_ls1", 25, "284.4 +- 60.6", capsys)
    ls1 = _per_seed_evals(["cpu_session_x/ne25_seeds23_ls1", "cpu_session_z/ne25_seeds4to13_ls1"])
    ls8 = _per_seed_evals(
        [
            "cpu_session_x/ne25_seeds23_ls8",
            "cpu_session_y/ne25_seeds45_float32",
            "cpu_session_y/ne25_seeds6789_float32",
            "cpu_session_z/ne25_seeds10111213_float32",
        ]
    )
    assert ls1.shape == ls8.shape == (12, 30)
    assert [_pooled_means(a) for a in (ls1, ls8)] == [(282.2, 396.7, 403.9), (274.1, 397.3, 410.6)]
    assert _differences(ls1, ls8) == [(8.1, 31.2), (-0.6, 85.7), (-6.7, 117.2)]


def test_committed_cpu_env_count_check_pooled_over_ten_and_twelve_seeds(capsys):
    """RESULTS.md's 50-env row: seeds 4-13 with 50 envs and 4:1 in one run (session AA) against
    the same seeds with 25 envs and 4:1 (session Z), then with session W's seeds 2-3 (4:8)."""
    _check_seeds4to13_run("cpu_session_aa/ne50_seeds4to13_ls1", 50, "452.5 +- 319.8", capsys)
    ne50 = _per_seed_evals(["cpu_session_w/ne50_seeds23", "cpu_session_aa/ne50_seeds4to13_ls1"])
    ne25 = _per_seed_evals(["cpu_session_w/ne25_seeds23", "cpu_session_z/ne25_seeds4to13_ls1"])
    assert ne50.shape == ne25.shape == (12, 30)
    assert [_pooled_means(a[2:]) for a in (ne50, ne25)] == [
        (317.0, 394.9, 452.5),
        (279.4, 325.6, 284.4),
    ]
    assert _differences(ne50[2:], ne25[2:]) == [(37.6, 42.5), (69.3, 74.7), (168.1, 108.5)]
    assert [_pooled_means(a) for a in (ne50, ne25)] == [
        (326.6, 417.5, 488.2),
        (269.0, 340.9, 288.0),
    ]
    assert _differences(ne50, ne25) == [(57.6, 37.3), (76.6, 71.9), (200.2, 103.2)]


def test_committed_bfloat16_run_against_float32_gives_the_quoted_figures():
    """README.md and RESULTS.md (session BA) set one bfloat16 seed against AF's float32 run."""
    runs = {}
    for path in (FLOAT32_50_ENV_RUN, BFLOAT16_RUN):
        run, config = _committed_run(path)
        with open(os.path.join(run, "hopper_train.log")) as f:
            log = f.read()
        done = float(log.split("mbpo-train: done in ")[1].split("s")[0])
        compiled = float(log.split("evaluation in ")[1].split("s")[0])
        records = plot_curves.read_records(os.path.join(run, "metrics.jsonl"))
        evals = [round(r["eval/return_mean"][0], 1) for r in records if "eval/return_mean" in r]
        runs[path] = (config, round(done - compiled, 1), records, evals)
    f32, bf16 = runs[FLOAT32_50_ENV_RUN], runs[BFLOAT16_RUN]
    assert f32[0]["run"]["seeds"] == bf16[0]["run"]["seeds"] == [0]
    assert (f32[1], bf16[1]) == (527.5, 468.2)  # the run without its compile, s
    assert f32[3] == [285.9, 2420.0, 3410.2, 3549.3, 3532.0]
    assert bf16[3] == [251.0, 3114.5, 2574.5, 3466.3, 3479.7]
    lengths = [
        [round(r["eval/length_mean"][0]) for r in run[2] if "eval/length_mean" in r]
        for run in (f32, bf16)
    ]  # mean episode lengths over the 10 episodes, as `--evals` prints them
    assert lengths == [
        [115.0, 754.0, 1000.0, 1000.0, 1000.0],
        [111.0, 1000.0, 758.0, 1000.0, 1000.0],
    ]
    epochs = [sum(r["time/epoch"] for r in run[2]) for run in (f32, bf16)]
    assert round(epochs[1] / epochs[0], 3) == 0.878
    peaks = [{round(r["memory/peak_gib"], 2) for r in run[2]} for run in (f32, bf16)]
    assert peaks == [{0.86}, {0.78}]


def test_committed_50_env_run_gives_the_quoted_epoch_times():
    """RESULTS.md (session AF) quotes the 50-env run's learning-epoch times; recompute them."""
    run, config = _committed_run(FLOAT32_50_ENV_RUN)
    records = plot_curves.read_records(os.path.join(run, "metrics.jsonl"))
    exploring = config["init_exploration_steps"] // config["steps_per_epoch"]
    learning = {r["epoch"]: r["time/epoch"] for r in records if r["epoch"] > exploring}
    epochs = list(learning.values())
    assert len(epochs) == 120 and round(learning[6], 2) == 3.70  # the first learning epoch
    up_to_20 = {n: round(t, 2) for n, t in learning.items() if 7 <= n <= 20}
    assert up_to_20[15] == 2.91 == min(up_to_20.values())
    assert min(t for n, t in up_to_20.items() if n != 15) == 3.01 and max(up_to_20.values()) == 3.24
    assert sum(e <= 3.0 for e in epochs) == 1
    blocks = [round(float(np.mean(epochs[i : i + 25])), 2) for i in range(0, 120, 25)]
    assert blocks == [3.21, 3.73, 4.23, 4.61, 5.07]
    evals = [r for r in records if "eval/length_mean" in r]
    assert [r["eval/length_mean"][0] for r in evals][2:] == [1000.0] * 3
    assert round(evals[-1]["eval/return_std"][0], 1) == 3.4


def _readme_section(title: str) -> str:
    """The text of README.md's section `## title`, up to the next section."""
    path = os.path.join(os.path.dirname(__file__), os.pardir, "README.md")
    with open(path) as f:
        return f.read().split(f"\n## {title}\n")[1].split("\n## ")[0]


def test_readme_results_table_matches_its_committed_runs():
    """Each row of README.md's results table: its preset, seed count, wall-clock, compile and
    eval return at 125k recomputed from the run directory it names."""
    rows = [
        [c.strip() for c in line.strip().strip("|").split("|")]
        for line in _readme_section("Results on one H100").splitlines()
        if line.startswith("| `hopper")
    ]
    assert len(rows) == 5
    finals = {}
    for name, seeds, clock, returns, directory in rows:
        run, config = _committed_run("benchmarks/runs/" + directory.strip("`"))
        quoted = preset(name.split("`")[1])
        assert (config["num_envs"], config["physics"]) == (quoted.num_envs, quoted.physics)
        assert config["total_steps"] == 125_000 and len(config["run"]["seeds"]) == int(seeds)
        (log,) = [n for n in os.listdir(run) if n.endswith(".log")]
        with open(os.path.join(run, log)) as f:
            text = f.read()
        done = float(text.split("mbpo-train: done in ")[1].split("s;")[0])
        compiled = text.split("compiled the epoch and the evaluation in ")[1].split("s")[0]
        total, _, compile_part = clock.partition(" (")
        if total.endswith(" min"):
            assert f"{done / 60:.1f} min" == total
        else:
            assert f"{done:.1f} s" == total
        assert compile_part == f"{compiled} s)"
        records = plot_curves.read_records(os.path.join(run, "metrics.jsonl"))
        assert records[-1]["env_steps"] == 125_000
        last = np.asarray(records[-1]["eval/return_mean"])
        finals[directory] = last
        # the population std over the seeds, as the tables print it; session S's figure is
        # quoted to whole numbers
        decimals = 0 if returns.split(" ")[0].count(".") == 0 else 1
        figure = f"{last.mean():,.{decimals}f}"
        if len(last) > 1:
            figure += f" +- {last.std():,.{decimals}f}"
        assert returns.startswith(figure), (directory, figure, returns)
    pooled = np.concatenate(
        [finals["`hopper_vec50_4seeds_125k_h100_session_az`"], finals[rows[1][-1]]]
    )
    assert f"with the four above, {pooled.mean():,.1f} +- {pooled.std():,.1f}" in rows[1][3]


def test_readme_options_table_names_real_fields_with_their_defaults():
    """README.md's speed options: every field it names exists, with the default it states, and
    `--set` takes the alternative it describes."""
    rows = [
        [c.strip() for c in line.strip().strip("|").split("|")]
        for line in _readme_section("Speed and precision options").splitlines()
        if line.startswith("| `")
    ]
    assert len(rows) == 8
    config = MBPOConfig()
    for names, default, *_ in rows:
        for name in names.split(" alone")[0].split(", "):
            field = name.strip("`")
            value = config
            for part in field.split("."):
                value = getattr(value, part)
            stated = default.strip("`")
            assert str(value).lower() == stated, (field, value, stated)
    changed = override(config, ["compact_widths=every", "sac.critic_input=shared"])
    assert (changed.compact_widths, changed.sac.critic_input) == ("every", "shared")


BM_RUNS = "benchmarks/runs/cpu_session_bm"


def _evals(path: str) -> dict[int, list[float]]:
    run, _ = _committed_run(path)
    with open(os.path.join(run, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f]
    return {
        r["env_steps"]: [round(x, 1) for x in r["eval/return_mean"]]
        for r in records
        if r.get("eval/return_mean") and r["eval/return_mean"][0] is not None
    }


def test_session_bm_halfcheetah_runs_give_the_quoted_figures():
    """RESULTS.md, "The backflip HalfCheetah at CPU scale" (session BM): the mid-size flip runs
    (the first with the end-of-step velocity reward, to 40k; the second with the rotation over
    the step, to 20k and again to 40k) and the small preset on HalfCheetah's running task."""
    mid = ["num_sac_updates=20", "ensemble.hidden_sizes=[200,200,200]", "sac.batch_size=256"]
    for name, steps, extra in [
        ("flip_mid_s0_40k", 40_000, mid),
        ("flip_fd_mid_s0_20k", 20_000, mid),
        ("flip_fd_mid_s0_40k", 40_000, mid),
        ("run_ne25_s01", 15_000, []),
    ]:
        _, config = _committed_run(f"{BM_RUNS}/{name}")
        env = "halfcheetah" if name.startswith("run") else "halfcheetah_flip"
        quoted = override(
            preset("hopper-cpu-quick"),
            [
                f"env={env}",
                "num_envs=25",
                "sac.target_entropy=-3",
                "rollout_schedule=[1,4,1,1]",
                f"total_steps={steps}",
                *extra,
                *(["sac.hidden_sizes=[256,256]", "rollout_batch_size=10000"] if extra else []),
                *(["ensemble.max_epochs=50"] if extra else []),
            ],
        )
        for field in ("env", "num_envs", "num_sac_updates", "rollout_batch_size", "total_steps"):
            assert config[field] == getattr(quoted, field), (name, field)
        assert tuple(config["rollout_schedule"]) == quoted.rollout_schedule
        assert tuple(config["ensemble"]["hidden_sizes"]) == quoted.ensemble.hidden_sizes
    old, new, run = (
        _evals(f"{BM_RUNS}/{n}") for n in ("flip_mid_s0_40k", "flip_fd_mid_s0_20k", "run_ne25_s01")
    )
    at = (500, 5000, 10000, 15000, 20000)
    assert [old[s][0] for s in (*at, 30000, 40000)] == [
        -454.5,
        -163.7,
        -142.3,
        3.1,
        -25.8,
        7.9,
        40.4,
    ]
    assert max(v[0] for v in old.values()) == 57.3
    assert [new[s][0] for s in at] == [-460.0, -260.0, -281.0, -41.3, -29.1]
    assert max(v[0] for v in new.values()) == -5.5
    # the rerun to 40k repeats the 20k run's 40 evaluations exactly (D_env twice the capacity)
    exact = []
    for name in ("flip_fd_mid_s0_20k", "flip_fd_mid_s0_40k"):
        with open(os.path.join(_committed_run(f"{BM_RUNS}/{name}")[0], "metrics.jsonl")) as f:
            rows = [json.loads(line) for line in f]
        exact.append(
            {r["env_steps"]: r["eval/return_mean"] for r in rows if "eval/return_mean" in r}
        )
    assert len(exact[0]) == 40 and all(exact[1][s] == v for s, v in exact[0].items())
    longer = _evals(f"{BM_RUNS}/flip_fd_mid_s0_40k")
    assert [longer[s][0] for s in (25000, 30000, 35000, 40000)] == [-25.9, -4.4, -5.1, -5.9]
    assert max(v[0] for v in longer.values()) == -3.2 and longer[27000] == [-3.2]
    assert run[15000] == [831.5, -423.6] and run[500] == [-150.9, -42.9]
