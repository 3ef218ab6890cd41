"""benchmarks/: the scripts the GPU calls run keep what they measured when a time cap stops them.

A device call is capped (10 minutes, and `timeout` per part in gpu_run.sh), so each benchmark
must write its JSON as rows arrive, not only at the end.
"""

import dataclasses
import importlib.util
import json
import os
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from mbpo_jax.config import override, preset

ROOT = Path(__file__).resolve().parents[1]
GPU_RUN = ROOT / "benchmarks" / "gpu_run.sh"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_sac_vs_brax_writes_the_first_agent_before_the_second_runs(tmp_path, monkeypatch):
    bench = _load("sac_vs_brax")
    out = tmp_path / "svb.json"

    def brax_stopped_by_a_cap(a, env):
        assert list(json.loads(out.read_text())["rows"]) == ["project"]
        raise TimeoutError("cap")

    monkeypatch.setattr(bench, "run_brax", brax_stopped_by_a_cap)
    args = [
        "--env",
        "point_mass",
        "--num-timesteps",
        "400",
        "--num-envs",
        "4",
        "--epochs",
        "1",
        "--prefill",
        "100",
        "--updates-per-step",
        "1",
        "--episode-length",
        "20",
        "--eval-episodes",
        "2",
        "--hidden",
        "8",
        "8",
        "--out",
        str(out),
    ]
    with pytest.raises(TimeoutError):
        bench.main(args)
    project = json.loads(out.read_text())["rows"]["project"]
    assert project["grad_updates_per_s"] > 0 and len(project["curve"]) == 2


def test_env_throughput_writes_rows_as_they_arrive_and_runs_large_cpu_batches_in_a_child(
    tmp_path, monkeypatch
):
    # jaxlib 0.10.2's CPU runtime never completes Hopper/HalfCheetah at batch 4096 without the
    # flag, and the flag slows small batches: so only the large rows run under it, in a child
    bench = _load("env_throughput")
    monkeypatch.setattr(bench, "CPU_LARGE_BATCH", 1)  # batch 2 counts as large here
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    out = tmp_path / "env.json"
    run_with_flag = bench._run_with_flag

    def child(args, batch_sizes):
        # the parent's row is on disk before the child starts (a time cap keeps it)
        assert [r["batch"] for r in json.loads(out.read_text())["rows"]] == [1]
        assert batch_sizes == [2]
        return run_with_flag(args, batch_sizes)

    monkeypatch.setattr(bench, "_run_with_flag", child)
    # the hand-off does not depend on the env: the point mass spares a cold CI run two MJX
    # compiles (parent and child, about 50 s)
    args = ["--envs", "point_mass", "--physics", "fast", "--batch-sizes", "1", "2"]
    rows = bench.main([*args, "--steps", "2", "--repeats", "1", "--out", str(out)])
    assert [r["batch"] for r in rows] == [1, 2]
    assert bench.CPU_LARGE_BATCH_FLAG not in rows[0]["xla_flags"]
    assert bench.CPU_LARGE_BATCH_FLAG in rows[1]["xla_flags"]
    assert all(r["steps_per_s"] > 0 and r["env"] == "point_mass" for r in rows)
    assert json.loads(out.read_text())["rows"] == rows


def test_env_throughput_no_cpu_workaround_keeps_large_batches_in_process(monkeypatch):
    # the option that reproduces the hang (or probes other flags) must not hand off to a child
    bench = _load("env_throughput")
    monkeypatch.setattr(bench, "CPU_LARGE_BATCH", 1)
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setattr(
        bench, "measure", lambda *a: {"compile_s": 0.0, "run_s": 1.0, "steps_per_s": 1.0}
    )
    monkeypatch.setattr(bench, "_run_with_flag", lambda *a: pytest.fail("ran a child"))
    rows = bench.main(
        [
            "--envs",
            "ohob_cube",
            "--physics",
            "fast",
            "--batch-sizes",
            "1",
            "2",
            "--no-cpu-workaround",
        ]
    )
    assert [r["batch"] for r in rows] == [1, 2]
    assert all(r["xla_flags"] == "" for r in rows)


def test_epoch_memory_reports_state_temp_and_no_buffer_copies(tmp_path):
    bench = _load("epoch_memory")
    out = tmp_path / "mem.json"
    bench.main(["--preset", "point_mass", "--seeds", "1,2", "--out", str(out)])
    one, two = json.loads(out.read_text())["rows"]
    # the seed axis doubles every per-seed buffer (the shared step counter is a few bytes)
    assert two["state_gib"] == pytest.approx(2 * one["state_gib"], rel=1e-3)
    assert one["model_buffer_gib"] > 0 and one["temp_gib"] > 0
    assert one["total_gib"] == pytest.approx(one["state_gib"] + one["temp_gib"])
    assert one["model_buffer_copies"] == two["model_buffer_copies"] == 0


def test_compile_ahead_times_each_mode_in_its_own_process(tmp_path):
    bench = _load("compile_ahead")
    out = tmp_path / "compile.json"
    bench.main(["--preset", "point_mass", "--out", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert [r["mode"] for r in rows] == ["sequential", "parallel"]
    assert all(r["seconds"] > 0 and r["preset"] == "point_mass" for r in rows)


def test_buffer_copies_counts_copies_of_capacity_sized_arrays():
    bench = _load("epoch_memory")
    hlo = (
        "  %copy.1 = f32[4,6000,11]{2,1,0} copy(%x)\n"
        "  %copy.2 = f32[4,600,11]{2,1,0} copy(%y)\n"
        "  %add.3 = f32[4,6000,11]{2,1,0} add(%x, %x)\n"
    )
    assert bench.buffer_copies(hlo, 6000) == 1 and bench.buffer_copies(hlo, 7) == 0


def test_profile_epoch_times_several_epochs_and_writes_each_seed_count(tmp_path, capsys):
    bench = _load("profile_epoch")
    out = tmp_path / "prof.json"
    args = ["--preset", "point_mass", "--seeds", "1", "--epochs", "2", "--out", str(out)]
    rows = bench.main(args)
    (row,) = json.loads(out.read_text())["rows"]
    assert row == json.loads(json.dumps(rows[0]))
    # the reported epoch is the fastest of the timed ones, not the first (whose fit starts cold)
    assert len(row["epoch_s_all"]) == 2 and row["epoch_s"] == min(row["epoch_s_all"])
    # fit epochs per timed epoch and seed, within the ensemble's cap
    cap = preset("point_mass").ensemble.max_epochs
    assert [len(e) for e in row["fit_epochs"]] == [1, 1]
    assert all(1 <= e <= cap for e in row["fit_epochs"][-1])
    assert set(row["split_s"]) == {"env", "model_fit", "rollout", "sac"}
    assert all(v > 0 for v in [*row["split_s"].values(), *row["floor_s"].values()])
    assert "1st" in capsys.readouterr().out


def test_profile_epoch_no_split_times_epochs_only_and_records_overrides(tmp_path, capsys):
    bench = _load("profile_epoch")
    out = tmp_path / "prof.json"
    args = ["--preset", "point_mass", "--seeds", "1", "--epochs", "2", "--no-split"]
    rows = bench.main([*args, "--set", "num_envs=2", "--out", str(out)])
    (row,) = json.loads(out.read_text())["rows"]
    assert row["split_s"] is None and row["floor_s"] is None
    assert row["overrides"] == ["num_envs=2"] and row == json.loads(json.dumps(rows[0]))
    assert len(row["epoch_s_all"]) == 2 and all(t > 0 for t in row["epoch_s_all"])
    table = capsys.readouterr().out.strip().splitlines()[-1].split()
    assert table[0] == "1" and table[3] == "nan"  # S, epoch, 1st, then the env part: not run
    # the fit schedule that --combine falls back on gives the recorded training rows, and the
    # recorded minibatch steps, the fits' loops' own, are fits x epochs x ceil(rows / batch)
    # for one seed (here under one minibatch a fit epoch)
    cfg = bench.override(preset("point_mass"), ["num_envs=2"])
    for j, (rows_j, epochs_j, steps_j) in enumerate(
        zip(row["num_train"], row["fit_epochs"], row["fit_steps"], strict=True)
    ):
        fits, mean_rows = bench.schedule_num_train(cfg, j)
        assert rows_j == [mean_rows] and fits == 2
        assert steps_j == fits * max(epochs_j) * np.ceil(mean_rows / cfg.ensemble.batch_size)


def test_profile_epoch_combine_recovers_fixed_parts_and_a_shared_step_cost(tmp_path, capsys):
    bench = _load("profile_epoch")
    fixed, cost = {"num_envs=1": 3.0, "num_envs=2": 2.5}, 2e-4
    paths = []
    for i, (ov, f) in enumerate(fixed.items()):
        row = {"seeds": 1, "overrides": [ov], "fit_epochs": [[10.0], [30.0], [20.0 + i]]}
        if i == 0:  # a file of the new form: its steps as recorded
            row["fit_steps"] = [400.0, 3000.0, 1500.0]
        else:  # an old one: the steps come from the point-mass schedule: 2 fits an epoch, on
            # 100 and 150, 200 and 250, 300 and 350 rows less 20% holdout, so a mean of 100,
            # 180 and 260 training rows: 1, 1 and 2 minibatches of 256
            row["fit_steps_expected"] = [2 * 10 * 1, 2 * 30 * 1, 2 * 21 * 2]
        steps = row.get("fit_steps") or row.pop("fit_steps_expected")
        row["epoch_s_all"] = [f + cost * s for s in steps]
        path = tmp_path / f"e{i}.json"
        path.write_text(json.dumps({"meta": {"args": {"preset": "point_mass"}}, "rows": [row]}))
        paths.append(str(path))
    (split,) = bench.main(["--combine", *paths])
    assert [r["fixed_s"] for r in split["rows"]] == pytest.approx(list(fixed.values()))
    assert split["ms_per_fit_step"] == {"XLA_FLAGS='' S=1": pytest.approx(1e3 * cost)}
    assert split["mean_abs_residual_s"] < 1e-9 and "S=1: 0.200 ms" in capsys.readouterr().out
    # rows of another fit program (other XLA_FLAGS, another ensemble) get a cost of their own
    other = json.loads(Path(paths[0]).read_text())
    other["meta"]["xla_flags"] = "--xla_flag=1"
    other["rows"][0]["epoch_s_all"] = [2.0 + 3e-4 * s for s in other["rows"][0]["fit_steps"]]
    flat = json.loads(Path(paths[0]).read_text())
    flat["rows"][0]["overrides"] = ["num_envs=1", "ensemble.flat_adam=true"]
    flat["rows"][0]["epoch_s_all"] = [1.0 + 1e-4 * s for s in flat["rows"][0]["fit_steps"]]
    for name, results in (("other", other), ("flat", flat)):
        (tmp_path / f"{name}.json").write_text(json.dumps(results))
    split = bench.combine([*paths, str(tmp_path / "other.json"), str(tmp_path / "flat.json")])
    assert [r["fixed_s"] for r in split["rows"][2:]] == pytest.approx([2.0, 1.0])
    assert split["ms_per_fit_step"] == {
        "XLA_FLAGS='' S=1": pytest.approx(0.2),
        "XLA_FLAGS='--xla_flag=1' S=1": pytest.approx(0.3),
        "XLA_FLAGS='' S=1 ensemble.flat_adam=true": pytest.approx(0.1),
    }
    short = json.loads(Path(paths[0]).read_text())
    short["rows"][0]["epoch_s_all"] = short["rows"][0]["epoch_s_all"][:2]
    short["rows"][0]["fit_steps"] = short["rows"][0]["fit_steps"][:2]
    (tmp_path / "short.json").write_text(json.dumps(short))
    with pytest.raises(
        ValueError, match="2 epochs with a fit for 1 rows and 1 fit programs: need at least 3"
    ):
        bench.combine([str(tmp_path / "short.json")])
    (tmp_path / "empty.json").write_text(json.dumps({"rows": []}))
    with pytest.raises(ValueError, match="no profile_epoch result rows"):
        bench.combine([str(tmp_path / "empty.json")])
    (tmp_path / "broken.json").write_text("{broken")
    with pytest.raises(SystemExit):  # the CLI names the file and exits
        bench.main(["--combine", str(tmp_path / "broken.json")])
    assert "broken.json: not valid JSON" in capsys.readouterr().err


def test_profile_epoch_combine_keys_the_fits_by_how_the_seeds_fits_ran(tmp_path):
    """Rows written before `compact_fits` was the default (no recorded field) ran the plain
    seed vmap: they share a step cost with a row that set `compact_fits=false`, while rows
    that recorded compact fits, halving or one phase for every stop, get costs of their own."""
    bench = _load("profile_epoch")
    steps = [400.0, 3000.0, 1500.0]
    rows = [  # (overrides, recorded fields, fixed s, ms a step)
        ([], {}, 3.0, 0.5),  # session BH's files: the plain vmap, no field
        (["compact_fits=false"], {}, 2.0, 0.5),  # session BI's step 1
        ([], {"compact_fits": True, "compact_widths": "halving"}, 1.0, 0.3),
        (["compact_widths=every"], {"compact_fits": True, "compact_widths": "every"}, 1.5, 0.2),
    ]
    paths = []
    for i, (overrides, recorded, fixed, ms) in enumerate(rows):
        row = {"seeds": 2, "overrides": overrides, "fit_steps": steps, **recorded}
        row["epoch_s_all"] = [fixed + ms * 1e-3 * n for n in steps]
        path = tmp_path / f"r{i}.json"
        path.write_text(json.dumps({"meta": {"args": {"preset": "point_mass"}}, "rows": [row]}))
        paths.append(str(path))
    split = bench.combine(paths)
    assert [r["fixed_s"] for r in split["rows"]] == pytest.approx([3.0, 2.0, 1.0, 1.5])
    # the first two rows are one program, named as such whatever their overrides say
    assert split["ms_per_fit_step"] == {
        "XLA_FLAGS='' S=2": pytest.approx(0.5),
        "XLA_FLAGS='' S=2 compact_fits=true": pytest.approx(0.3),
        "XLA_FLAGS='' S=2 compact_fits=true compact_widths=every": pytest.approx(0.2),
    }
    assert split["rows"][0]["fit"] == split["rows"][1]["fit"] == "XLA_FLAGS='' S=2"
    assert split["mean_abs_residual_s"] < 1e-9


def test_kernel_count_counts_launches_not_fused_or_control_ops():
    import jax
    import jax.numpy as jnp

    bench = _load("sac_update")
    x = jnp.ones((64, 64))

    def count(fn):
        return bench.kernel_count(jax.jit(fn).lower(x).compile().as_text())

    # one elementwise chain is one fusion, however many ops it fuses
    assert count(lambda a: jnp.sin(a) * 2.0 + jnp.cos(a)) == 1
    # a loop launches its body's work on every trip; the while itself launches nothing
    loop = count(lambda a: jax.lax.fori_loop(0, 3, lambda i, b: jnp.tanh(b @ b), a))
    once = count(lambda a: jnp.tanh(a @ a))
    assert loop >= once >= 1
    hlo = (
        "HloModule m\n\n"
        "%fused_computation (p: f32[4]) -> f32[4] {\n"
        "  %p = f32[4]{0} parameter(0)\n"
        "  ROOT %s = f32[4]{0} sine(%p)\n"
        "}\n\n"
        "ENTRY %main (x: f32[4]) -> f32[4] {\n"
        "  %x = f32[4]{0} parameter(0)\n"
        "  %f = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_computation\n"
        '  ROOT %c = f32[4]{0} custom-call(%f), custom_call_target="x"\n'
        "}\n"
    )
    assert bench.kernel_count(hlo) == 2
    # a multi-output fusion (a tuple shape) is one kernel too; a loop nest's innermost body
    nested = (
        "HloModule m\n\n"
        "%inner (p: f32[4]) -> f32[4] {\n"
        "  %p = f32[4]{0} parameter(0)\n"
        "  %a = f32[4]{0} sine(%p)\n"
        "  ROOT %b = f32[4]{0} cosine(%a)\n"
        "}\n\n"
        "%outer (q: f32[4]) -> f32[4] {\n"
        "  %q = f32[4]{0} parameter(0)\n"
        "  %t = (f32[4]{0}, /*index=1*/s32[]) fusion(%q), kind=kLoop, calls=%fused_computation\n"
        "  %g = f32[4]{0} get-tuple-element(%t), index=0\n"
        "  ROOT %w = (f32[4]{0}, s32[]) while(%g), condition=%c, body=%inner\n"
        "}\n\n"
        "%fused_computation (p: f32[4]) -> (f32[4], s32[]) {\n"
        "  %p = f32[4]{0} parameter(0)\n"
        "  ROOT %s = f32[4]{0} sine(%p)\n"
        "}\n\n"
        "ENTRY %main (x: f32[4]) -> f32[4] {\n"
        "  %x = f32[4]{0} parameter(0)\n"
        "  ROOT %w = (f32[4]{0}, s32[]) while(%x), condition=%c, body=%outer\n"
        "}\n"
    )
    by = bench.kernels_by_computation(nested)
    assert by == {"inner": {"sine": 1, "cosine": 1}, "outer": {"fusion": 1}}
    assert bench.kernel_count(nested) == 3
    assert bench.innermost_loop_kernels(nested) == ("inner", {"sine": 1, "cosine": 1})


def test_sac_update_times_rows_and_traces_each(tmp_path):
    bench = _load("sac_update")
    out = tmp_path / "sac.json"
    args = "--updates 3 --repeats 1 --seeds 1 2 --impls project floor --hidden 16 16 --batch 16"
    rows = bench.main([*args.split(), "--trace", str(tmp_path / "tr"), "--out", str(out)])
    assert [(r["impl"], r["seeds"]) for r in rows] == [
        ("project", 1),
        ("floor", 1),
        ("project", 2),
        ("floor", 2),
    ]
    assert all(r["us_per_update"] > 0 for r in rows)
    assert rows[2]["us_per_seed_update"] == pytest.approx(rows[2]["us_per_update"] / 2)
    # a CPU trace has no device process, so no kernel rows; each row has its own trace
    assert all(r["traced_kernels_per_update"] == [] for r in rows)
    assert all(any(n.startswith("/host:") for n in r["trace_processes"]) for r in rows)
    assert _load("trace_summary").find_trace(str(tmp_path / "tr" / "floor_s2"))
    assert json.loads(out.read_text())["rows"] == rows


def test_sac_update_interleaves_the_implementations_round_by_round(tmp_path, monkeypatch):
    bench = _load("sac_update")
    order = []

    def fake_prepare(name, *args):
        return (lambda: order.append(name)), 0.5

    monkeypatch.setattr(bench, "prepare_impl", fake_prepare)
    rows = bench.time_interleaved(["a", "b", "c"], None, 11, 3, 8, 10, 3)
    # every round times each once, each round starting one implementation later
    assert order == ["a", "b", "c", "b", "c", "a", "c", "a", "b"]
    assert [(r["impl"], r["seeds"], len(r["times_s"]), r["compile_s"]) for r in rows] == [
        ("a", 8, 3, 0.5),
        ("b", 8, 3, 0.5),
        ("c", 8, 3, 0.5),
    ]
    monkeypatch.undo()
    out = tmp_path / "sac.json"
    args = "--updates 2 --repeats 2 --seeds 1 --impls project project_shared --hidden 8 --batch 8"
    rows = bench.main([*args.split(), "--interleave", "--out", str(out)])
    assert [(r["impl"], len(r["times_s"])) for r in rows] == [("project", 2), ("project_shared", 2)]
    assert json.loads(out.read_text())["rows"] == rows
    with pytest.raises(SystemExit):
        bench.main([*args.split(), "--interleave", "--trace", str(tmp_path / "tr")])


def test_update_stats_see_the_fused_passes_extra_flops_in_fewer_kernels():
    from mbpo_jax.sac import SACConfig

    bench = _load("sac_update")
    cfg = SACConfig(hidden_sizes=(64, 64), batch_size=64)
    grouped = bench.compiled_update_stats("project", cfg, 11, 3)
    fused = bench.compiled_update_stats("project_fused", cfg, 11, 3)
    # the fused backward also runs through the zero-gradient rows and members: ~1.5x the
    # arithmetic (0.861 against 0.572 GFLOP at 2x256, batch 256), in fewer kernels
    assert 1.2 < fused["flops"] / grouped["flops"] < 1.8
    assert 0 < fused["kernels"] < grouped["kernels"]


def test_fit_loop_with_early_stopping_runs_compact_fits_as_the_shared_ones(tmp_path, monkeypatch):
    """`fit_loop.py --patience P --data system --trips shared compact compact_every`: the seeds
    stop on their own (their epochs recorded), and `model_fit.fit_seeds` fits them as the seed
    vmap does, in the phases each names."""
    from mbpo_jax import model_fit

    bench = _load("fit_loop")
    schedules = []
    real = model_fit.fit_seeds

    def recording(*args, schedule="halving"):
        schedules.append(schedule)
        return real(*args, schedule=schedule)

    monkeypatch.setattr(model_fit, "fit_seeds", recording)
    args = ["--rows", "600", "--epochs", "6", "--steps-per-trip", "1", "--repeats", "1"]
    args += ["--seeds", "2", "--adam", "flat_barrier", "--patience", "1", "--data", "system"]
    rows = bench.main([*args, "--trips", "shared", "compact", "compact_every"])
    assert [r["trips"] for r in rows] == ["shared", "compact", "compact_every"]
    assert set(schedules) == {"halving", "every"} and schedules[-1] == "every"
    shared = rows[0]
    assert all(r["seed_epochs"] == shared["seed_epochs"] for r in rows)
    assert all(1 <= e <= 6 for e in shared["seed_epochs"])
    # the loops' own steps: the slowest seed's epochs at 2 minibatches an epoch
    assert {r["minibatch_steps"] for r in rows} == {2 * max(shared["seed_epochs"])}
    assert (shared["patience"], shared["data"]) == (1, "system")


def test_fit_loop_times_each_steps_per_trip_and_counts_minibatch_steps(tmp_path):
    bench = _load("fit_loop")
    out = tmp_path / "fit.json"
    args = ["--rows", "600", "--epochs", "1", "--steps-per-trip", "1", "3", "--repeats", "1"]
    bench.main([*args, "--capacity", "2000", "--out", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert [r["steps_per_trip"] for r in rows] == [1, 3]
    # 600 valid rows of 2,000, 20% holdout: 480 training rows in minibatches of 256 -> 2 steps
    # an epoch; the empty capacity adds none
    assert all(r["minibatch_steps"] == 2 and r["epochs"] == 1 for r in rows)
    assert all(r["capacity"] == 2000 for r in rows)
    assert all(r["ms_per_step"] > 0 for r in rows)
    # the kernels of one minibatch step: the same step whatever the trip length (the CPU's loop
    # emitters, mbpo_jax/xla_cpu.py, may leave an elementwise op of one outside a fusion: one
    # fusion traded for one lone op, in the same count)
    assert rows[0]["trip_kernels"] == sum(rows[0]["trip_kernels_by_op"].values()) > 10
    by_op = [rows[0]["trip_kernels_by_op"], rows[1]["trip_kernels_by_op"]]
    assert rows[0]["trip_kernels"] == rows[1]["trip_kernels"]
    assert sum(abs(by_op[0].get(op, 0) - by_op[1].get(op, 0)) for op in by_op[0] | by_op[1]) <= 2
    # Adam over one flat vector: the same steps, fewer loop-carried buffers to copy
    # at the first call's capacity, so that its tree row is the first call's first (one compile)
    flat_args = ["--rows", "600", "--epochs", "1", "--repeats", "1", "--steps-per-trip", "1"]
    flat_args += ["--capacity", "2000"]
    adams = ["tree", "flat", "tree_barrier", "flat_barrier"]
    # shared trips, as MBPO's fits run: a batched predicate's select of every carried buffer
    # would read the old moments again and bring the copies back
    got = bench.main([*flat_args, "--adam", *adams, "--trips", "shared"])
    assert [r["adam"] for r in got] == adams
    assert len({r["minibatch_steps"] for r in got}) == 1
    tree, flat, tree_barrier, flat_barrier = (r["trip_kernels_by_op"].get("copy", 0) for r in got)
    assert flat < tree
    # the moments written once before the step reads them: no copy of each loop-carried moment
    # (on this CPU 35 -> 9 per leaf, 8 -> 5 flat)
    assert tree_barrier < tree and flat_barrier < flat
    assert [r["trip_kernels"] for r in got[2:]] < [r["trip_kernels"] for r in got[:2]]
    # --trace: one more fit under the profiler, its trace under DIR/<row>; a CPU trace has no
    # device process, so no kernel rows
    (traced,) = bench.main([*flat_args, "--adam", "flat", "--trace", str(tmp_path / "tr")])
    assert traced["traced_kernels_per_step"] == [] and traced["matmul"] == "float32"
    assert any(name.startswith("/host:") for name in traced["trace_processes"])
    found = _load("trace_summary").find_trace(
        str(tmp_path / "tr" / "r600_s1_t1_flat_batched_h1024_float32")
    )
    assert found.endswith("perfetto_trace.json.gz")
    # --trips shared: the seeds' minibatch loop counts its trips once over the seed axis; the
    # same steps and the same kernels
    two = ["--rows", "600", "--epochs", "1", "--repeats", "1", "--steps-per-trip", "1"]
    batched, shared = bench.main([*two, "--seeds", "2", "--trips", "batched", "shared"])
    assert (batched["trips"], shared["trips"]) == ("batched", "shared")
    assert shared["minibatch_steps"] == batched["minibatch_steps"] == 2


def test_trace_summary_sums_device_kernels_by_name(tmp_path, capsys):
    import gzip

    summary = _load("trace_summary")
    events = [
        {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
        {"ph": "M", "pid": 7, "name": "process_name", "args": {"name": "/device:GPU:0 H100"}},
        {"ph": "X", "pid": 1, "name": "host_op", "dur": 500.0},  # host: not counted
        {"ph": "X", "pid": 7, "name": "gemm", "dur": 3.0},
        {"ph": "X", "pid": 7, "name": "fusion", "dur": 1.5},
        {"ph": "X", "pid": 7, "name": "gemm", "dur": 4.0},
        {"ph": "i", "pid": 7, "name": "marker"},  # an instant event has no duration
    ]
    rows = summary.device_time_by_name(events)
    assert rows == [
        {"name": "gemm", "count": 2, "total_us": 7.0},
        {"name": "fusion", "count": 1, "total_us": 1.5},
    ]
    run = tmp_path / "plugins" / "profile" / "t"
    run.mkdir(parents=True)
    with gzip.open(run / "perfetto_trace.json.gz", "wt") as f:
        json.dump({"displayTimeUnit": "ns", "traceEvents": events}, f)
    assert summary.summarise(str(tmp_path)) == rows
    assert summary.process_names(summary.load_events(str(tmp_path))) == [
        "/device:GPU:0 H100",
        "/host:CPU",
    ]
    assert summary.main([str(tmp_path), "--per", "2"]) == 0
    out = capsys.readouterr().out
    assert "3.50     1.00  gemm" in out and "4.25     1.50  all 2 names" in out
    (run / "perfetto_trace.json.gz").write_bytes(b"not gzip")
    with pytest.raises(ValueError, match="not a readable trace"):
        summary.summarise(str(tmp_path))
    with pytest.raises(FileNotFoundError, match="no perfetto_trace"):
        summary.find_trace(str(tmp_path / "absent"))


def test_sac_inloop_reports_the_difference_per_extra_update_and_writes_it(tmp_path):
    bench = _load("sac_inloop")
    out = tmp_path / "inloop.json"
    args = "--updates 4 --hidden 16 16 --batch 16 --num-envs 2 --steps 3 --repeats 1 --capacity 64"
    r = bench.main([*args.split(), "--out", str(out)])
    assert r["in_loop_update_ms"] == pytest.approx(
        (r["step_ms_at_updates"] - r["step_ms_at_1"]) / 3
    )
    for name in ("step_ms_at_updates", "step_ms_at_1", "alone_update_ms_metrics_dropped"):
        assert 0 < r[name] < 1e4, name
    (row,) = json.loads(out.read_text())["rows"]
    assert row == r
    with pytest.raises(SystemExit):
        bench.main(["--updates", "1"])


def test_critic_layout_compares_the_same_critics_and_writes_rows(tmp_path):
    bench = _load("critic_layout")
    key = jax.random.PRNGKey(3)
    p_sep, q_sep = bench.critic_fns("separate", (8, 8), 3, 2, key)
    p_bat, q_bat = bench.critic_fns("batched", (8, 8), 3, 2, key)
    # the separate critics' parameters stacked on a member axis are a TwinQ's parameters
    stacked = {"mlp": jax.tree.map(lambda x, y: np.stack([x, y]), *p_sep)}
    assert jax.tree.map(np.shape, stacked) == jax.tree.map(np.shape, p_bat)
    obs = jax.random.normal(jax.random.PRNGKey(4), (5, 3))
    act = jax.random.uniform(jax.random.PRNGKey(5), (5, 2), minval=-1.0, maxval=1.0)
    q_s, q_b = np.asarray(q_sep(p_sep, obs, act)), np.asarray(q_bat(stacked, obs, act))
    assert q_s.shape == (2, 5) and np.abs(q_s[0] - q_s[1]).max() > 1e-3  # two distinct critics
    np.testing.assert_allclose(q_b, q_s, rtol=1e-5, atol=1e-6)
    out = tmp_path / "layout.json"
    args = "--batch 8 --hidden 8 8 --steps 2 --repeats 1"
    rows = bench.main([*args.split(), "--out", str(out)])
    assert [r["layout"] for r in rows] == ["batched", "separate"]
    assert all(0 < r["us_per_step"] < 1e7 for r in rows)
    assert json.loads(out.read_text())["rows"] == rows


def _gpu_env(tmp_path, **env) -> dict[str, str]:
    """gpu_run.sh's environment for a CPU dry run: no wheels, $OUT and $RES under tmp_path."""
    return {
        **os.environ,
        "SKIP_WHEELS": "1",
        "OUT": str(tmp_path / "out"),
        "RES": str(tmp_path / "res"),
        **env,
    }


def _gpu_run(tmp_path, command, **env):
    """Starts `gpu_run.sh COMMAND` as its own process group, as a device call runs it."""
    return subprocess.Popen(
        ["bash", str(GPU_RUN), command],
        cwd=ROOT,
        env=_gpu_env(tmp_path, **env),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def _packed(out: Path) -> set[str]:
    try:
        with tarfile.open(out / "results.tgz") as tar:
            return {Path(n).name for n in tar.getnames()}
    except (FileNotFoundError, tarfile.ReadError, EOFError):
        return set()


def test_gpu_run_packs_results_while_a_part_runs_so_a_killed_call_keeps_them(tmp_path):
    # A call stopped at its limit is killed outright: no EXIT trap runs, so only the periodic
    # pack can save what the part has written so far.
    proc = _gpu_run(tmp_path, "echo 1 > $RES/row.json; sleep 120", PACK_EVERY="1")
    try:
        deadline = time.monotonic() + 60
        while "row.json" not in _packed(tmp_path / "out") and time.monotonic() < deadline:
            time.sleep(0.5)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert "row.json" in _packed(tmp_path / "out")


def test_gpu_run_packs_on_exit_and_leaves_no_temporaries(tmp_path):
    proc = _gpu_run(tmp_path, "echo 1 > $RES/last.json", PACK_EVERY="600")
    assert proc.wait(timeout=120) == 0
    out = tmp_path / "out"
    assert "last.json" in _packed(out)
    assert sorted(p.name for p in out.iterdir()) == ["results.tgz"]


def test_gpu_run_closes_its_output_when_the_part_ends(tmp_path):
    # A caller that reads the call's output (as the device tool does) waits for end-of-file.
    # The periodic packer's `sleep` once outlived the script holding stdout, so the caller
    # waited up to PACK_EVERY s more; at 600 s this would hit the 120 s timeout.
    done = subprocess.run(
        ["bash", str(GPU_RUN), "echo part-done"],
        cwd=ROOT,
        env=_gpu_env(tmp_path, PACK_EVERY="600"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0 and "part-done" in done.stdout


def _tar_names(path: Path) -> set[str]:
    with tarfile.open(path) as tar:
        return {Path(n).name for n in tar.getnames() if n not in (".", "./")}


def test_gpu_run_compile_cache_is_seeded_from_the_carry_and_packed_when_it_grows(tmp_path):
    # COMPILE_CACHE=1 points XLA's persistent cache at $JAX_CACHE, unpacks a carried seed into it
    # and brings the cache back in $OUT only once it holds entries the seed did not.
    seed_dir = tmp_path / "seed"
    seed_dir.mkdir()
    (seed_dir / "jit__train_epoch-old-cache").write_text("x")
    seed = tmp_path / "jax_cache.tgz"
    with tarfile.open(seed, "w:gz") as tar:
        tar.add(seed_dir, arcname=".")
    env = {"COMPILE_CACHE": "1", "JAX_CACHE": str(tmp_path / "cache"), "CACHE_SEED": str(seed)}
    proc = _gpu_run(tmp_path, "ls $JAX_COMPILATION_CACHE_DIR > $RES/seen.txt", **env)
    assert proc.wait(timeout=120) == 0
    out = tmp_path / "out"
    assert (tmp_path / "res" / "seen.txt").read_text().split() == ["jit__train_epoch-old-cache"]
    assert not (out / "jax_cache.tgz").exists()  # nothing new: nothing to bring back
    proc = _gpu_run(tmp_path, "touch $JAX_COMPILATION_CACHE_DIR/jit__evaluate-new-cache", **env)
    assert proc.wait(timeout=120) == 0
    assert _tar_names(out / "jax_cache.tgz") == {
        "jit__train_epoch-old-cache",
        "jit__evaluate-new-cache",
    }
    assert sorted(p.name for p in out.iterdir()) == ["jax_cache.tgz", "results.tgz"]


def test_gpu_run_train_bg_passes_an_argument_with_a_space_as_one_word(tmp_path):
    # `--set 'physics=solver 4:1'` once went through `$*` into the background shell, where it
    # split in two and the run would have died on its first line, after a machine's start.
    echo = tmp_path / "echo_args.py"
    echo.write_text(
        "import json, sys\n"
        "print('mbpo-train: hopper (solver 4:1 physics), args', json.dumps(sys.argv[1:]))\n"
    )
    run_dir = tmp_path / "run dir"  # a space in the path too
    run_dir.mkdir()
    env = _gpu_env(
        tmp_path,
        TRAIN=f"{sys.executable} {echo}",
        RUN_DIR=str(run_dir),
        POLL_EVERY="0.2",
        EXPECT_PHYSICS="solver 4:1",
    )
    args = ["--preset", "hopper-vec", "--set", "physics=solver 4:1", "--set", "a=it's"]
    done = subprocess.run(
        ["bash", str(GPU_RUN), "train_bg", "60", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "run finished, rc 0" in done.stdout
    log = (tmp_path / "res" / "hopper_train.log").read_text()
    passed = json.loads(log.split("args", 1)[1])
    assert passed == ["--no-progress", "--out", str(run_dir / "hopper_run"), *args]


def test_gpu_run_wheels_check_names_a_missing_wheel_before_any_device_call(tmp_path):
    # WHEELS_CHECK=1 runs on the CPU machine: it reads .whl in the working directory, installs
    # nothing and runs no part, and fails on the wheel the card would have stopped for
    whl = tmp_path / ".whl"
    whl.mkdir()
    for name in ("mujoco-4.1.0-py3-none-any", "mujoco_mjx-4.1.0-py3-none-any"):
        (whl / f"{name}.whl").touch()
    (whl / "brax-0.14.2-py3-none-any.whl").touch()
    (whl / "gymnasium-1.4.0-py3-none-any.whl").touch()
    env = {**_gpu_env(tmp_path, WHEELS_CHECK="1"), "SKIP_WHEELS": ""}

    def check():
        return subprocess.run(
            ["bash", str(GPU_RUN), "sac"],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )

    missing = check()
    assert missing.returncode == 2 and missing.stdout == "gpu_run.sh: no trimesh wheel in .whl/\n"
    (whl / "trimesh-5.2.5-py3-none-any.whl").touch()
    ok = check()
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert ok.stdout.split("card needs: ", 1)[1].split() == [
        "brax-0.14.2",
        "gymnasium-1.4.0",
        "mujoco-4.1.0",
        "mujoco_mjx-4.1.0",
        "trimesh-5.2.5",
    ]
    assert not (tmp_path / "out").exists() and not (tmp_path / "site").exists()


def test_gpu_run_tagged_runs_side_by_side_keep_their_own_files(tmp_path):
    # Two background runs in one call (RUN_TAG=a, RUN_TAG=b): each has its own run directory,
    # log, results and archive, and a run stopped by its physics guard leaves the other running.
    fake = tmp_path / "fake_train.py"
    fake.write_text(
        "import os, sys, time\n"
        "out, physics, wait = sys.argv[3], sys.argv[4], float(sys.argv[5])\n"
        "print(f'mbpo-train: hopper ({physics} physics)', flush=True)\n"
        "time.sleep(wait)\n"
        "os.makedirs(out, exist_ok=True)\n"
        "open(os.path.join(out, 'metrics.jsonl'), 'w').write(physics + '\\n')\n"
        "print('mbpo-train: done in 1.0s', flush=True)\n"
    )
    base = {"TRAIN": f"{sys.executable} {fake}", "POLL_EVERY": "0.2", "EXPECT_PHYSICS": "fast"}

    def call(tag, *args, **env):
        return subprocess.run(
            ["bash", str(GPU_RUN), *args],
            cwd=ROOT,
            env=_gpu_env(tmp_path, RUN_TAG=tag, RUN_DIR=str(tmp_path / tag), **base, **env),
            capture_output=True,
            text=True,
            timeout=120,
        )

    for tag in ("a", "b"):
        (tmp_path / tag).mkdir()
    assert call("a", "train_bg", "0", "fast", "3").returncode == 0  # started, not followed
    stopped = call("b", "train_bg", "0", "faithful", "60")
    assert stopped.returncode == 3 and "not fast physics; stopped" in stopped.stdout
    done = call("a", "monitor", "60", KEEP_RES="1")
    assert "run finished, rc 0" in done.stdout, done.stdout + done.stderr
    assert (tmp_path / "res" / "a" / "metrics.jsonl").read_text() == "fast\n"
    assert "done in" in (tmp_path / "res" / "a" / "hopper_train.log").read_text()
    assert "faithful" in (tmp_path / "b" / "hopper_train.log").read_text()
    assert not (tmp_path / "b" / "hopper_run.rc").exists()  # killed before it could finish
    assert "metrics.jsonl" in _packed(tmp_path / "out" / "a")
    assert not (tmp_path / "out" / "results.tgz").exists()


PROFILES_V = ROOT / "benchmarks" / "runs" / "h100_profiles_session_v"


def test_committed_h100_profiles_give_the_quoted_figures():
    """RESULTS.md (session V) quotes these result files; recompute its figures from them."""
    bench = _load("profile_epoch")
    paths = [str(PROFILES_V / f"epochs_e{n}.json") for n in (10, 25, 50)]
    split = bench.combine(paths)
    assert [round(r["fixed_s"], 2) for r in split["rows"]] == [3.73, 3.05, 2.84]
    assert {k: round(v, 3) for k, v in split["ms_per_fit_step"].items()} == {
        "XLA_FLAGS='' S=1": 0.226
    }
    assert round(split["mean_abs_residual_s"], 3) == 0.007
    # the fit loop (benchmarks/fit_loop.py) under three settings of XLA's command buffers
    quoted = {
        "": [0.188, 0.182],
        "--xla_gpu_enable_command_buffer=": [0.356, 0.343],
        "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL": [0.182, 0.175],
    }
    for i, (flags, ms) in enumerate(quoted.items(), start=1):
        results = json.loads((PROFILES_V / f"fit_flags{i}.json").read_text())
        assert results["meta"]["xla_flags"] == flags
        assert [r["rows"] for r in results["rows"]] == [20_000, 100_000]
        assert [round(r["ms_per_step"], 3) for r in results["rows"]] == ms
    compiles = json.loads((PROFILES_V / "compile_ahead.json").read_text())["rows"]
    assert {r["mode"]: round(r["seconds"], 1) for r in compiles} == {
        "sequential": 151.6,
        "parallel": 117.0,
    }
    assert "H100" in (PROFILES_V / "gpu.txt").read_text()


PROFILES_W = ROOT / "benchmarks" / "runs" / "h100_profiles_session_w"


def _rows(path: Path) -> list[dict]:
    return json.loads(path.read_text())["rows"]


def test_committed_h100_profiles_of_session_w_give_the_quoted_figures():
    """RESULTS.md (session W) quotes these result files; recompute its figures from them."""
    assert "H100" in (PROFILES_W / "gpu.txt").read_text()
    # the fit loop with per-leaf and flat Adam: ms a step, kernels and copies of a step
    fit = _rows(PROFILES_W / "fit_adam.json")
    assert [(r["rows"], r["adam"]) for r in fit] == [
        (20_000, "tree"),
        (20_000, "flat"),
        (100_000, "tree"),
        (100_000, "flat"),
    ]
    assert [round(r["ms_per_step"], 3) for r in fit] == [0.189, 0.160, 0.182, 0.152]
    assert [r["trip_kernels"] for r in fit] == [64, 53, 64, 53]
    assert [r["trip_kernels_by_op"].get("copy", 0) for r in fit] == [12, 1, 12, 1]
    bench = _load("profile_epoch")
    # the whole epoch under XLA's command buffers for loops, its baseline in the same call
    split = bench.combine([str(PROFILES_W / f"flags{i}.json") for i in (1, 2)])
    assert [round(r["fixed_s"], 2) for r in split["rows"]] == [3.03, 3.05]
    loops = "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
    assert {k: round(v, 3) for k, v in split["ms_per_fit_step"].items()} == {
        "XLA_FLAGS='' S=1 ensemble.flat_adam=true": 0.181,
        f"XLA_FLAGS='{loops}' S=1 ensemble.flat_adam=true": 0.192,
    }
    assert round(split["mean_abs_residual_s"], 3) == 0.016
    # 8 seeds against 1 at 25 envs per seed
    one, eight = (_rows(PROFILES_W / f"seeds{s}.json")[0] for s in (1, 8))
    assert [round(e, 2) for e in one["epoch_s_all"]] == [3.12, 3.50, 4.09]
    assert [round(e, 2) for e in eight["epoch_s_all"]] == [6.33, 7.39, 10.08]
    ratios = [b / a for a, b in zip(one["epoch_s_all"], eight["epoch_s_all"], strict=True)]
    assert [round(r, 2) for r in ratios] == [2.03, 2.11, 2.46]
    assert (round(one["peak_gib"], 2), round(eight["peak_gib"], 2)) == (1.02, 7.43)
    assert (one["fit_steps"], eight["fit_steps"]) == ([370, 2248, 5423], [1400, 2328, 5808])
    split = bench.combine([str(PROFILES_W / f"seeds{s}.json") for s in (1, 8)])
    assert [round(r["fixed_s"], 2) for r in split["rows"]] == [3.06, 5.29]
    assert [round(v, 3) for v in split["ms_per_fit_step"].values()] == [0.192, 0.831]
    assert round(split["mean_abs_residual_s"], 3) == 0.058


PROFILES_X = ROOT / "benchmarks" / "runs" / "h100_profiles_session_x"


def test_committed_h100_profiles_of_session_x_give_the_quoted_figures():
    """RESULTS.md (session X) quotes these result files; recompute its figures from them."""
    assert "H100" in (PROFILES_X / "gpu.txt").read_text()

    def step(row):
        return round(row["ms_per_step"], 3)

    def traced(row):
        return round(sum(k["total_us"] for k in row["traced_kernels_per_step"]), 1)

    # the fit step at 1 and 8 seeds, batched and shared trip counts, traced by kernel
    fit = _rows(PROFILES_X / "fit_seeds.json")
    assert [(r["rows"], r["seeds"], r["trips"]) for r in fit] == [
        (n, s, t) for n in (2000, 20000) for s in (1, 8) for t in ("batched", "shared")
    ]
    assert [step(r) for r in fit] == [0.200, 0.199, 0.603, 0.599, 0.162, 0.162, 0.538, 0.539]
    assert [traced(r) for r in fit] == [183.6, 183.6, 583.5, 581.2, 163.5, 163.5, 546.5, 547.1]
    assert all(abs(traced(r) / (1e3 * r["ms_per_step"]) - 1) < 0.1 for r in fit)
    assert all("/device:GPU:0" in r["trace_processes"] for r in fit)
    top = {k["name"]: round(k["total_us"], 1) for k in fit[3]["traced_kernels_per_step"][:8]}
    assert top["loop_concatenate_fusion"] == 73.6 and top["memcpy32_post"] == 71.3
    assert top["input_add_reduce_fusion_3"] == 58.4 and top["loop_select_fusion"] == 47.1
    gemms = sorted((v for k, v in top.items() if "gemm" in k), reverse=True)
    assert gemms == [63.5, 58.9, 53.3]
    one = fit[0]["traced_kernels_per_step"]
    assert round(max(k["total_us"] for k in one), 1) == 21.6
    # at D_env's run capacity the 5,000-row holdout is evaluated after every epoch
    cap = _rows(PROFILES_X / "fit_seeds_cap.json")
    assert [(r["capacity"], r["seeds"], step(r), traced(r)) for r in cap] == [
        (125_000, 1, 0.234, 213.2),
        (125_000, 8, 0.816, 799.4),
    ]
    hold = {k["name"]: k for k in cap[1]["traced_kernels_per_step"]}
    big = max(hold.values(), key=lambda k: k["total_us"])
    assert big["name"].startswith("sm90_xmma_gemm")
    assert round(big["total_us"], 1) == 87.8 and round(big["count"] * 35) == 18
    assert round(hold["loop_multiply_fusion_7"]["total_us"], 1) == 63.6
    assert round(hold["loop_multiply_fusion_13"]["total_us"], 1) == 26.3
    # per-leaf against flat Adam at that capacity
    adam = _rows(PROFILES_X / "fit_adam_cap.json")
    assert [(r["rows"], r["seeds"], r["adam"]) for r in adam] == [
        (n, s, a) for n in (2000, 20000) for s in (1, 8) for a in ("tree", "flat")
    ]
    assert [step(r) for r in adam] == [0.269, 0.230, 0.726, 0.822, 0.189, 0.163, 0.438, 0.544]
    assert [r["trip_kernels"] for r in adam] == [64, 53, 41, 44, 64, 53, 41, 44]
    assert [r["trip_kernels_by_op"].get("copy", 0) for r in adam] == [12, 1, 0, 2] * 2
    # the SAC update traced by kernel
    sac = _rows(PROFILES_X / "sac_trace.json")
    assert [(r["impl"], r["seeds"], round(r["us_per_update"], 1)) for r in sac] == [
        ("project", 1, 93.3),
        ("floor", 1, 116.7),
        ("project", 8, 192.8),
        ("floor", 8, 227.8),
    ]

    def sac_split(r):
        k = r["traced_kernels_per_update"]
        products = sum(x["total_us"] for x in k if "gemm" in x["name"] or "dot" in x["name"])
        total, kernels = sum(x["total_us"] for x in k), sum(x["count"] for x in k)
        return round(total, 1), round(products, 1), round(kernels, 1)

    assert [sac_split(r) for r in sac] == [
        (106.1, 42.5, 59.0),
        (134.4, 52.2, 77.0),
        (209.7, 100.7, 54.1),
        (244.8, 126.6, 64.0),
    ]
    assert round(sac[2]["us_per_update"] / sac[0]["us_per_update"], 2) == 2.07
    # the 50-env epochs: 1 and 8 seeds, the line search 4:1, per-leaf Adam at 8 seeds
    names = ["e50_seeds1", "e50_seeds1_ls1", "e50_seeds8", "e50_seeds8_ls1"]
    names += ["e50_seeds8_tree", "e50_seeds8_ls1_tree"]
    ep = {n: _rows(PROFILES_X / f"{n}.json")[0] for n in names}
    assert {n: [round(e, 2) for e in r["epoch_s_all"]] for n, r in ep.items()} == {
        "e50_seeds1": [3.02, 3.64, 3.53],
        "e50_seeds1_ls1": [2.86, 3.58, 3.30],
        "e50_seeds8": [5.81, 8.32, 9.10],
        "e50_seeds8_ls1": [6.24, 8.39, 8.92],
        "e50_seeds8_tree": [6.15, 7.76, 8.34],
        "e50_seeds8_ls1_tree": [5.63, 7.85, 8.55],
    }
    assert {n: r["fit_steps"] for n, r in ep.items()} == {
        "e50_seeds1": [705, 4016, 3696],
        "e50_seeds1_ls1": [770, 4216, 3234],
        "e50_seeds8": [1265, 3992, 5346],
        "e50_seeds8_ls1": [1550, 5320, 6193],
        "e50_seeds8_tree": [1770, 3664, 5720],
        "e50_seeds8_ls1_tree": [1210, 3672, 5940],
    }
    assert sorted({round(r["compile_s"], 1) for r in ep.values()}) == [
        119.9,
        124.9,
        130.3,
        131.8,
        133.6,
    ]
    assert {round(r["peak_gib"], 2) for r in ep.values()} == {1.03, 7.43}
    bench = _load("profile_epoch")
    for group, fixed, ms, residual in [
        (["e50_seeds1", "e50_seeds1_ls1"], [2.86, 2.72], 0.192, 0.028),
        (["e50_seeds8", "e50_seeds8_ls1"], [5.35, 4.91], 0.676, 0.229),
        (["e50_seeds8_tree", "e50_seeds8_ls1_tree"], [5.22, 5.21], 0.592, 0.281),
    ]:
        split = bench.combine([str(PROFILES_X / f"{n}.json") for n in group])
        assert [round(r["fixed_s"], 2) for r in split["rows"]] == fixed
        assert [round(v, 3) for v in split["ms_per_fit_step"].values()] == [ms]
        assert round(split["mean_abs_residual_s"], 3) == residual
    ratios = {
        ("e50_seeds1", "e50_seeds8"): [1.93, 2.29, 2.58],
        ("e50_seeds1", "e50_seeds8_tree"): [2.04, 2.13, 2.36],
        ("e50_seeds1_ls1", "e50_seeds8_ls1"): [2.18, 2.34, 2.70],
        ("e50_seeds1_ls1", "e50_seeds8_ls1_tree"): [1.97, 2.19, 2.59],
    }
    for (a, b), want in ratios.items():
        got = [y / x for x, y in zip(ep[a]["epoch_s_all"], ep[b]["epoch_s_all"], strict=True)]
        assert [round(r, 2) for r in got] == want
    # the chunked holdout on this CPU
    cpu = _rows(ROOT / "benchmarks" / "runs" / "cpu_session_x" / "fit_holdout.json")
    assert [(r["holdout_chunk"], r["capacity"]) for r in cpu] == [(1024, 125_000), (0, 125_000)]
    assert [(round(r["fit_s"], 3), round(r["ms_per_step"], 1)) for r in cpu] == [
        (0.752, 35.8),
        (0.797, 38.0),
    ]


PROFILES_AF = ROOT / "benchmarks" / "runs" / "h100_profiles_session_af"


def test_committed_h100_profiles_of_session_af_give_the_quoted_figures():
    """RESULTS.md (session AF) quotes these result files; recompute its figures from them."""
    assert "H100" in (PROFILES_AF / "gpu.txt").read_text()
    # the SAC update with float32 and bfloat16 products, 1 and 8 seeds
    sac = _rows(PROFILES_AF / "sac_bf16.json")
    assert [(r["impl"], r["seeds"], round(r["us_per_update"], 1)) for r in sac] == [
        ("project", 1, 96.1),
        ("project_bf16", 1, 94.3),
        ("project", 8, 196.6),
        ("project_bf16", 8, 175.4),
    ]
    us = [r["us_per_update"] for r in sac]
    assert (round(us[2] / us[0], 2), round(us[3] / us[1], 2), round(us[3] / us[0], 2)) == (
        2.05,
        1.86,
        1.83,
    )

    def fit(rows):
        return {
            (r["seeds"], r["adam"], r["holdout_chunk"], r["matmul"]): (
                round(r["ms_per_step"], 3),
                r["trip_kernels"],
                r["trip_kernels_by_op"].get("copy", 0),
            )
            for r in rows
        }

    # the chunked holdout at 2,000 rows of the run's 125k capacity, flat Adam
    rows2k, rows20k = (_rows(PROFILES_AF / f"{n}.json") for n in ("fit_chunk_bf16", "fit_bf16_20k"))
    assert all(r["minibatch_steps"] == 35 for r in rows2k)
    assert fit(rows2k) == {
        (1, "flat", 1024, "float32"): (0.227, 53, 1),
        (1, "flat", 1024, "bfloat16"): (0.205, 58, 6),
        (1, "flat", 0, "float32"): (0.243, 53, 1),
        (1, "flat", 0, "bfloat16"): (0.234, 58, 6),
        (8, "flat", 1024, "float32"): (0.678, 44, 2),
        (8, "flat", 1024, "bfloat16"): (0.570, 49, 2),
        (8, "flat", 0, "float32"): (0.821, 44, 2),
        (8, "flat", 0, "bfloat16"): (0.694, 49, 2),
    }
    # 20,000 rows: per-leaf and flat Adam under each product type
    assert fit(rows20k) == {
        (8, "tree", 1024, "float32"): (0.444, 41, 0),
        (8, "tree", 1024, "bfloat16"): (0.354, 46, 0),
        (8, "flat", 1024, "float32"): (0.549, 44, 2),
        (8, "flat", 1024, "bfloat16"): (0.456, 49, 2),
        (1, "tree", 1024, "float32"): (0.193, 64, 12),
        (1, "tree", 1024, "bfloat16"): (0.134, 51, 0),
        (1, "flat", 1024, "float32"): (0.169, 53, 1),
        (1, "flat", 1024, "bfloat16"): (0.157, 58, 6),
    }
    # the best 8-seed step over the best 1-seed step, in each product type: 2.6x in both
    for matmul in ("float32", "bfloat16"):
        best = {
            s: min(r["ms_per_step"] for r in rows20k if r["seeds"] == s and r["matmul"] == matmul)
            for s in (1, 8)
        }
        assert round(best[8] / best[1], 1) == 2.6
    # the 50-env epochs at 4 seeds (line search 4:1, per-leaf Adam), split beside session X's
    # 1- and 8-seed files of the same settings
    four = _rows(PROFILES_AF / "e50_ls1_s4.json")[0]
    assert four["seeds"] == 4 and "physics=solver 4:1" in four["overrides"]
    assert [round(e, 2) for e in four["epoch_s_all"]] == [3.81, 5.04, 6.02]
    assert four["fit_steps"] == [1015.0, 3904.0, 5841.0]
    assert (round(four["compile_s"], 1), round(four["peak_gib"], 2)) == (117.6, 3.77)
    one = _rows(PROFILES_X / "e50_seeds1_ls1.json")[0]
    ratios = [b / a for a, b in zip(one["epoch_s_all"], four["epoch_s_all"], strict=True)]
    assert [round(r, 2) for r in ratios] == [1.33, 1.41, 1.82]
    names = [PROFILES_X / "e50_seeds1_ls1.json", PROFILES_AF / "e50_ls1_s4.json"]
    names += [PROFILES_X / "e50_seeds8_ls1_tree.json"]
    split = _load("profile_epoch").combine([str(n) for n in names])
    assert [round(r["fixed_s"], 2) for r in split["rows"]] == [2.69, 3.32, 5.10]
    assert [round(v, 3) for v in split["ms_per_fit_step"].values()] == [0.202, 0.456, 0.622]
    assert round(split["mean_abs_residual_s"], 3) == 0.127


def test_committed_cpu_hopper_fidelity_rerun_gives_the_quoted_figures():
    """RESULTS.md's fidelity rows quote this rerun (session AF) before `hopper-vec50` took 4:1."""
    rows = _rows(ROOT / "benchmarks" / "runs" / "cpu_session_af" / "solver_fidelity_hopper.json")
    assert [(r["env"], r["solver"]) for r in rows] == [
        ("hopper", "faithful"),
        ("hopper", "4:8"),
        ("hopper", "4:1"),
    ]
    assert {f"{r['one_step_max_err']:.2e}" for r in rows} == {"6.15e-06"}
    assert all(r["contact_states"] == 20 and r["traj_first_exceed_worst"] is None for r in rows)
    assert all(r["traj_first_exceed_median"] is None for r in rows)


def test_committed_cpu_flat_adam_probe_gives_the_quoted_figures():
    """RESULTS.md's flat Adam row quotes this CPU probe (session W): alternated, 5 repeats."""
    rows = _rows(ROOT / "benchmarks" / "runs" / "cpu_session_w" / "fit_adam.json")
    assert [r["adam"] for r in rows] == ["tree", "flat", "flat", "tree"]
    assert [round(r["ms_per_step"], 1) for r in rows] == [24.7, 20.5, 20.2, 20.0]
    assert [r["trip_kernels"] for r in rows] == [130, 90, 90, 130]


def test_committed_cpu_init_compile_logs_give_the_quoted_figures():
    """RESULTS.md's row on compiling init ahead quotes these two CPU runs (session W)."""
    runs = ROOT / "benchmarks" / "runs" / "cpu_session_w"
    before = (runs / "train_before.log").read_text()
    after = (runs / "train_after.log").read_text()
    assert "; init 17.5s" in before and "compiled the epoch and the evaluation in 147.2s" in before
    assert "in 148.0s (with init); init 0.1s" in after
    assert "done in 171.5s" in before and "done in 154.4s" in after


def test_xla_level_rejects_unknown_levels_and_writes_each_row(tmp_path, monkeypatch):
    bench = _load("xla_level")
    with pytest.raises(SystemExit, match="unknown level 'fast'"):
        bench.main(["--levels", "0", "fast"])
    seen = []
    monkeypatch.setattr(bench, "epoch_compile_s", lambda level: seen.append(level) or 2.0)
    monkeypatch.setattr(bench, "hopper_step_s", lambda level, steps: (3.0, 0.1 * steps))
    out = tmp_path / "level.json"
    rows = bench.main(["--levels", "flags", "1", "--steps", "4", "--out", str(out)])
    assert seen == ["flags", "1"] and bench._options("flags") is None
    assert bench._options("1") == {"xla_backend_optimization_level": 1}
    assert json.loads(out.read_text())["rows"] == rows
    assert rows[1] == {
        "level": "1",
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "epoch_compile_s": 2.0,
        "hopper_first_step_s": 3.0,
        "hopper_steps": 4,
        "hopper_s": pytest.approx(0.4),
    }


def test_committed_cpu_xla_levels_give_the_quoted_figures():
    # tests/conftest.py, DEVELOPING.md and RESULTS.md quote these (session AG, this CPU)
    flags0, one = _rows(ROOT / "benchmarks" / "runs" / "cpu_session_ag" / "xla_level_flags0.json")
    assert "--xla_backend_optimization_level=0" in flags0["xla_flags"]
    assert (flags0["level"], one["level"]) == ("flags", "1")
    assert round(flags0["epoch_compile_s"], 1) == 9.8 and round(one["epoch_compile_s"], 1) == 14.8
    assert round(flags0["hopper_first_step_s"], 1) == 35.2
    assert round(one["hopper_first_step_s"], 1) == 42.3
    assert one["hopper_steps"] == flags0["hopper_steps"] == 5
    assert round(flags0["hopper_s"], 2) == 12.02 and round(one["hopper_s"], 2) == 0.06


def test_committed_cpu_mujoco_42_pairs_give_the_quoted_figures():
    # RESULTS.md, "MuJoCo 4.2.0 against 4.1.0" (session AS), and pyproject.toml's bound quote
    # these: Hopper at batch 64 under each release, three interleaved pairs on this CPU
    runs = ROOT / "benchmarks" / "runs" / "cpu_session_as"
    rate = {
        (pair, v): {
            r["physics"]: round(r["steps_per_s"])
            for r in _rows(runs / f"pair{pair}_mujoco{v}.json")
        }
        for pair in (1, 2, 3)
        for v in (41, 42)
    }
    assert [rate[p, 41]["solver 4:1"] for p in (1, 2, 3)] == [775, 791, 684]
    assert [rate[p, 42]["solver 4:1"] for p in (1, 2, 3)] == [690, 807, 745]
    assert [rate[p, 41]["faithful"] for p in (1, 2, 3)] == [122, 150, 140]
    assert [rate[p, 42]["faithful"] for p in (1, 2, 3)] == [159, 171, 157]
    assert [rate[p, v]["fast"] for p in (1, 3) for v in (41, 42)] == [526, 531, 470, 509]
    # the third pair ran after the results began to record the library versions
    for v, version in ((41, "4.1.0"), (42, "4.2.0")):
        meta = json.loads((runs / f"pair3_mujoco{v}.json").read_text())["meta"]
        assert meta["versions"]["mujoco"] == meta["versions"]["mujoco-mjx"] == version
        assert all(
            r["batch"] == 64 and r["newton_loop"] == "while"
            for r in _rows(runs / f"pair3_mujoco{v}.json")
        )


@pytest.mark.parametrize(
    "session, suffix, batch, physics, rates, means",
    [
        # session BA: `hopper-vec50`'s physics at its batch (4 seeds x 50 envs)
        ("ba", "", 200, "solver 4:1", ([18404, 17764], [18111, 18213]), (18084, 18162)),
        # session BB: `hopper-vec`'s (4 seeds x 10 envs)
        ("bb", "_fast", 40, "fast", ([3234, 3259], [3235, 3287]), (3247, 3261)),
    ],
)
def test_committed_h100_mujoco_42_runs_give_the_quoted_figures(
    session, suffix, batch, physics, rates, means
):
    # RESULTS.md (sessions BA and BB) and pyproject.toml's bound quote these: Hopper under
    # each release on one H100, in the order 4.1, 4.2, 4.1, 4.2
    runs = ROOT / "benchmarks" / "runs" / f"h100_profiles_session_{session}"
    assert "H100" in (runs / "gpu.txt").read_text()
    rate = {}
    for n, v in ((1, 41), (2, 42), (3, 41), (4, 42)):
        data = json.loads((runs / f"run{n}_mujoco{v}{suffix}.json").read_text())
        version = f"{v // 10}.{v % 10}.0"
        assert (
            data["meta"]["versions"]["mujoco"] == data["meta"]["versions"]["mujoco-mjx"] == version
        )
        (row,) = data["rows"]
        assert (row["batch"], row["physics"], row["newton_loop"]) == (batch, physics, "while")
        rate.setdefault(v, []).append(row["steps_per_s"])
    assert ([round(r) for r in rate[41]], [round(r) for r in rate[42]]) == rates
    mean = {v: sum(r) / len(r) for v, r in rate.items()}
    assert (round(mean[41]), round(mean[42]), round(mean[42] / mean[41], 3)) == (*means, 1.004)


PROFILES_BB = ROOT / "benchmarks" / "runs" / "h100_profiles_session_bb"
BB_FILES = {
    # name: (seeds, bfloat16 products?); "_b" the second bfloat16 set, run 8, 1, 16 seeds
    "e50_bf16_s1": (1, True),
    "e50_bf16_s8": (8, True),
    "e50_f32_s1": (1, False),
    "e50_f32_s8": (8, False),
    "e50_ls1_s16": (16, False),
    "e50_bf16_s8_b": (8, True),
    "e50_bf16_s1_b": (1, True),
    "e50_bf16_s16_b": (16, True),
}


def test_committed_cpu_broadcast_files_of_session_be_give_the_quoted_figures():
    """RESULTS.md's section "The critics' shared input broadcast, CPU": the trace it starts
    from, the transposes the broadcast removes, and its CPU timings."""
    import re
    from collections import defaultdict

    from mbpo_jax.sac import SACConfig

    runs = ROOT / "benchmarks" / "runs"
    trace = json.loads((runs / "h100_profiles_session_x" / "sac_trace.json").read_text())
    by_kind = {}
    for r in trace["rows"]:
        if r["impl"] == "project":
            kinds = defaultdict(float)
            for k in r["traced_kernels_per_update"]:
                kinds[re.sub(r"(_\d+)+$", "", k["name"])] += k["total_us"]
            by_kind[r["seeds"]] = kinds
    transposes = {s: sum(v for k, v in by_kind[s].items() if "transpose" in k) for s in (1, 8)}
    assert [round(transposes[s], 1) for s in (1, 8)] == [4.3, 17.7]
    assert [round(by_kind[s]["gemm_fusion_dot"], 1) for s in (1, 8)] == [40.8, 91.5]

    # the lowered 8-seed update: all transposes, and those of [8, 2, 256, 256] activations
    bench = _load("sac_update")
    cfg = SACConfig(hidden_sizes=(256, 256), batch_size=256)
    counts = []
    # the shared layer was `project` and the broadcast `project_bcast` when these files ran
    for name in ("project_shared", "project"):
        init, update_many = bench.IMPLS[name](cfg, 11, 3)
        keys = jax.random.split(jax.random.PRNGKey(0), 8)
        batches = jax.vmap(lambda k: bench.make_batches(k, 1, 256, 11, 3))(keys)
        fn = jax.jit(jax.vmap(lambda s, b, k, u=update_many: u(s, b, k)[0]))
        text = fn.lower(jax.eval_shape(jax.vmap(init), keys), batches, keys).as_text()
        lines = [x for x in text.splitlines() if "stablehlo.transpose" in x]
        counts.append((len(lines), sum("(tensor<8x2x256x256xf32>)" in x for x in lines)))
    assert counts == [(17, 6), (12, 1)]

    def rows(name):
        data = json.loads((runs / "cpu_session_be" / name).read_text())
        return {(r["impl"], r["seeds"]): r for r in data["rows"]}

    ratios = []
    for name, order in (
        ("sac_bcast_1.json", (1, 8)),
        ("sac_bcast_2.json", (8, 1)),
        ("sac_bcast_interleaved_1.json", (1, 8)),
        ("sac_bcast_interleaved_2.json", (8, 1)),
    ):
        r = rows(name)
        for s in order:
            us = [r[(impl, s)]["us_per_update"] for impl in ("project", "project_bcast")]
            ratios.append((round(us[0], 1), round(us[1], 1), round(us[1] / us[0], 3)))
    assert ratios == [
        (5683.2, 5422.2, 0.954),
        (46165.6, 36923.7, 0.8),
        (39573.9, 36648.8, 0.926),
        (6076.3, 4626.4, 0.761),
        (4683.8, 4566.6, 0.975),
        (40459.6, 39103.0, 0.966),
        (41345.8, 38798.9, 0.938),
        (4755.8, 4548.0, 0.956),
    ]
    assert (
        "--interleave"
        in json.loads((runs / "cpu_session_be" / "sac_bcast_interleaved_2.json").read_text())[
            "meta"
        ]["command"]
    )
    first = rows("sac_bcast_1.json")
    assert [first[(i, 1)]["kernels_per_update"] for i in ("project", "project_bcast")] == [176, 174]
    flops = [first[(i, 1)]["flops_per_update"] for i in ("project", "project_bcast")]
    assert [round(f / 1e9, 3) for f in flops] == [0.572, 0.572]

    def epochs(name):
        (r,) = json.loads((runs / "cpu_session_be" / name).read_text())["rows"]
        assert r["fit_steps"] == [40.0, 60.0, 80.0]  # the same fit work in every file
        return [round(e, 2) for e in r["epoch_s_all"]], r["epoch_s_all"][1] + r["epoch_s_all"][2]

    table = []
    for seeds, pair in ((8, "_a"), (8, "_b"), (8, "_c"), (1, "")):
        (shared, s_learn), (bcast, b_learn) = (
            epochs(f"e_s{seeds}_{m}{pair}.json") for m in ("shared", "broadcast")
        )
        table.append(
            (shared, bcast, round(b_learn, 2), round(s_learn, 2), round(b_learn / s_learn, 3))
        )
    assert table == [
        ([10.18, 6.0, 6.29], [9.02, 5.5, 5.87], 11.37, 12.29, 0.925),
        ([8.95, 5.96, 6.28], [8.6, 6.19, 7.06], 13.25, 12.24, 1.083),
        ([9.12, 6.46, 6.91], [9.01, 5.52, 5.98], 11.5, 13.37, 0.86),
        ([2.07, 1.37, 1.57], [2.03, 1.18, 1.3], 2.48, 2.93, 0.845),
    ]


PROFILES_BF = ROOT / "benchmarks" / "runs" / "h100_profiles_session_bf"


def test_committed_h100_broadcast_files_of_session_bf_give_the_quoted_figures():
    """RESULTS.md (session BF): step 1 of "Still to run" and the seed sweep after it. In these
    files `project` is the shared first layer and `project_bcast` the broadcast (the default
    since)."""
    import re
    from collections import defaultdict

    assert "H100" in (PROFILES_BF / "gpu.txt").read_text()

    def table(name):
        data = json.loads((PROFILES_BF / name).read_text())
        assert "--interleave" in data["meta"]["command"] and data["meta"]["jax"] == "0.11.2"
        return data["meta"]["xla_flags"], {
            (r["impl"], r["seeds"]): round(r["us_per_update"], 1) for r in data["rows"]
        }

    flags, triton = table("sac_xla1.json")
    assert flags == "" and triton == {
        ("project", 1): 93.7,
        ("project_bcast", 1): 91.0,
        ("project", 8): 193.6,
        ("project_bcast", 8): 184.2,
    }
    flags, cublas = table("sac_xla2.json")
    assert flags == "--xla_gpu_enable_triton_gemm=false" and cublas == {
        ("project", 1): 141.9,
        ("project_bcast", 1): 134.9,
        ("project", 8): 233.3,
        ("project_bcast", 8): 220.3,
    }
    _, sweep = table("sac_seeds.json")
    ratios = {
        s: round(sweep[("project_bcast", s)] / sweep[("project", s)], 3) for s in (1, 4, 8, 16)
    }
    assert ratios == {1: 0.971, 4: 0.918, 8: 0.93, 16: 0.957}
    assert [round(triton[("project_bcast", s)] / triton[("project", s)], 3) for s in (1, 8)] == [
        0.971,
        0.951,
    ]
    # 8 seeds against 1: the target compares one configuration with itself
    eight = [
        round(t[(i, 8)] / t[(i, 1)], 2)
        for t in (triton, sweep)
        for i in ("project", "project_bcast")
    ]
    assert eight == [2.07, 2.02, 2.1, 2.01]
    # cuBLAS for XLA's products is slower than the Triton GEMMs the autotuner picks
    assert [round(cublas[k] / triton[k], 2) for k in sorted(triton)] == [1.51, 1.21, 1.48, 1.2]

    trace = json.loads((PROFILES_BF / "sac_trace8.json").read_text())
    kinds = {}
    for r in trace["rows"]:
        by = defaultdict(float)
        for k in r["traced_kernels_per_update"]:
            by[re.sub(r"(_\d+)+$", "", k["name"])] += k["total_us"]
        kinds[r["impl"]] = (round(r["us_per_update"], 1), by)
    (shared_us, shared), (bcast_us, bcast) = kinds["project"], kinds["project_bcast"]
    assert (shared_us, bcast_us) == (189.1, 183.5)
    assert [round(sum(k.values()), 1) for k in (shared, bcast)] == [209.0, 201.3]
    transposes = [
        round(sum(v for n, v in k.items() if "transpose" in n), 1) for k in (shared, bcast)
    ]
    assert transposes == [19.4, 0.2]
    assert [round(k["input_concatenate_fusion"], 1) for k in (shared, bcast)] == [7.5, 1.7]
    # part of the saving moves to elementwise and reduction kernels
    assert [round(k["loop_add_fusion"], 1) for k in (shared, bcast)] == [41.4, 47.6]
    assert [round(k["gemm_fusion_dot"], 1) for k in (shared, bcast)] == [90.3, 92.0]


def test_committed_cpu_barrier_files_of_session_bf_give_the_quoted_figures():
    """RESULTS.md's section "The Adam moments behind a barrier, CPU"."""
    runs = ROOT / "benchmarks" / "runs" / "cpu_session_bf"
    data = json.loads((runs / "fit_barrier.json").read_text())
    assert "--trips shared" in data["meta"]["command"]
    table = [
        (r["seeds"], r["adam"], r["trip_kernels"], r["trip_kernels_by_op"].get("copy", 0))
        for r in data["rows"]
    ]
    assert table == [
        (1, "tree", 130, 35),
        (1, "tree_barrier", 104, 9),
        (1, "flat", 90, 8),
        (1, "flat_barrier", 87, 5),
        (8, "tree", 128, 35),
        (8, "tree_barrier", 102, 9),
        (8, "flat", 88, 8),
        (8, "flat_barrier", 85, 5),
    ]
    ms = {(r["seeds"], r["adam"]): r["ms_per_step"] for r in data["rows"]}
    ratios = [
        round(ms[(s, f"{a}_barrier")] / ms[(s, a)] - 1, 3) for s in (1, 8) for a in ("tree", "flat")
    ]
    assert ratios == [0.122, 0.007, -0.062, -0.024]
    epochs = {}
    for m in ("false", "true"):
        (r,) = json.loads((runs / f"e_s1_barrier_{m}.json").read_text())["rows"]
        assert r["overrides"] == [f"ensemble.moments_barrier={m}"]
        assert r["fit_steps"] == [40.0, 60.0, 80.0]
        epochs[m] = [round(e, 2) for e in r["epoch_s_all"]]
    assert epochs == {"false": [1.99, 1.1, 1.1], "true": [1.87, 1.08, 1.13]}


PROFILES_BG = ROOT / "benchmarks" / "runs" / "h100_profiles_session_bg"


def _e50_rows(folder: Path, stem: str) -> dict[int, dict]:
    """The 1- and 8-seed rows of a card session's whole 50-env epochs (`STEM_s1.json`,
    `STEM_s8.json`), each checked to be `hopper-vec50` with the profiles' one override."""
    rows = {}
    for s in (1, 8):
        (r,) = _rows(folder / f"{stem}_s{s}.json")
        assert (r["preset"], r["seeds"], r["overrides"]) == (
            "hopper-vec50",
            s,
            ["init_exploration_steps=1000"],
        )
        rows[s] = r
    return rows


def test_committed_h100_barrier_files_of_session_bg_give_the_quoted_figures():
    """RESULTS.md (session BG): steps 4 and 5 of "Still to run", the fit step with and without
    the Adam moments' barrier, and whole 50-env epochs of the defaults at 1 and 8 seeds."""
    assert "H100" in (PROFILES_BG / "gpu.txt").read_text()
    data = json.loads((PROFILES_BG / "fit_barrier.json").read_text())
    assert "--trips shared" in data["meta"]["command"] and data["meta"]["jax"] == "0.11.2"
    assert data["meta"]["args"]["capacity"] == 125_000
    table = {
        (r["rows"], r["seeds"], r["adam"]): (
            round(r["ms_per_step"], 3),
            r["trip_kernels"],
            r["trip_kernels_by_op"].get("copy", 0),
        )
        for r in data["rows"]
    }
    assert {k: v for k, v in table.items() if k[0] == 20_000} == {
        (20_000, 1, "tree"): (0.195, 64, 12),
        (20_000, 1, "flat"): (0.167, 53, 1),
        (20_000, 1, "tree_barrier"): (0.182, 62, 4),
        (20_000, 1, "flat_barrier"): (0.157, 53, 0),
        (20_000, 8, "tree"): (0.446, 41, 0),
        (20_000, 8, "flat"): (0.55, 44, 2),
        (20_000, 8, "tree_barrier"): (0.483, 48, 0),
        (20_000, 8, "flat_barrier"): (0.478, 43, 0),
    }
    ms = {(r["rows"], r["seeds"], r["adam"]): r["ms_per_step"] for r in data["rows"]}
    ratios = {
        (n, s, a): round(ms[(n, s, f"{a}_barrier")] / ms[(n, s, a)], 3)
        for n in (2_000, 20_000)
        for s in (1, 8)
        for a in ("tree", "flat")
    }
    # the decision: flat Adam's barrier form is the faster at both seed counts and both sizes,
    # per-leaf Adam's only at 1 seed
    assert ratios == {
        (2_000, 1, "tree"): 0.955,
        (2_000, 1, "flat"): 0.961,
        (2_000, 8, "tree"): 1.071,
        (2_000, 8, "flat"): 0.891,
        (20_000, 1, "tree"): 0.934,
        (20_000, 1, "flat"): 0.942,
        (20_000, 8, "tree"): 1.083,
        (20_000, 8, "flat"): 0.869,
    }
    # at 8 seeds per-leaf Adam without the barrier stays the fastest step of the four
    assert min((v[0], k[2]) for k, v in table.items() if k[:2] == (20_000, 8))[1] == "tree"

    rows = _e50_rows(PROFILES_BG, "e50_default")
    epochs = {s: [round(e, 2) for e in r["epoch_s_all"]] for s, r in rows.items()}
    assert epochs == {1: [2.85, 3.3, 3.31], 8: [5.66, 7.21, 9.26]}
    assert {s: r["fit_steps"] for s, r in rows.items()} == {
        1: [690.0, 3144.0, 3498.0],
        8: [1700.0, 4160.0, 5049.0],
    }
    one, eight = (np.asarray(rows[s]["epoch_s_all"]) for s in (1, 8))
    assert [round(float(x), 2) for x in eight / one] == [1.99, 2.19, 2.8]
    assert round(float(eight.sum() / one.sum()), 2) == 2.34
    assert [round(rows[s]["peak_gib"], 2) for s in (1, 8)] == [1.03, 7.43]
    assert [round(rows[s]["compile_s"], 1) for s in (1, 8)] == [135.7, 151.8]
    # outside the fits, by estimate: each epoch less its fit steps at the fit-loop's cost of
    # the same card at 2,000 rows (the epochs fit 1,100-2,700 rows), flat Adam
    cost = {s: table[(2_000, s, "flat")][0] * 1e-3 for s in (1, 8)}
    fixed = {
        s: np.asarray(rows[s]["epoch_s_all"]) - cost[s] * np.asarray(rows[s]["fit_steps"])
        for s in (1, 8)
    }
    assert {s: [round(float(x), 2) for x in f] for s, f in fixed.items()} == {
        1: [2.71, 2.64, 2.58],
        8: [4.55, 4.49, 5.96],
    }
    # 1.69x over the first two epochs, 1.89x over all three: the third 8-seed epoch leaves
    # 1.4 s more outside its fits, which this estimate does not explain
    assert [round(float(fixed[8][:k].mean() / fixed[1][:k].mean()), 2) for k in (2, 3)] == [
        1.69,
        1.89,
    ]


PROFILES_BH = ROOT / "benchmarks" / "runs" / "h100_profiles_session_bh"


def test_committed_h100_files_of_session_bh_give_the_quoted_figures():
    """RESULTS.md (session BH): steps 3 and 4 of "Still to run", whole 50-env epochs of today's
    defaults (the moments' barrier on) at 1 and 8 seeds, split with the fits' exact step counts,
    and the flat fit step traced by kernel with and without the barrier."""
    assert "H100" in (PROFILES_BH / "gpu.txt").read_text()
    rows = _e50_rows(PROFILES_BH, "e50_barrier")
    assert preset("hopper-vec50").ensemble.moments_barrier  # the default the files ran
    epochs = {s: [round(e, 2) for e in r["epoch_s_all"]] for s, r in rows.items()}
    assert epochs == {1: [2.84, 3.37, 3.2], 8: [5.72, 7.18, 8.72]}
    # the steps the fits' loops ran (`model/loop_steps`), no longer an estimate
    steps = {s: r["fit_steps"] for s, r in rows.items()}
    assert steps == {1: [625.0, 3698.0, 2973.0], 8: [2395.0, 5400.0, 8730.0]}
    one, eight = (np.asarray(rows[s]["epoch_s_all"]) for s in (1, 8))
    assert [round(float(x), 2) for x in eight / one] == [2.01, 2.13, 2.73]
    assert round(float(eight.sum() / one.sum()), 2) == 2.3  # session BG's, without it: 2.34
    assert [round(rows[s]["peak_gib"], 2) for s in (1, 8)] == [1.03, 7.43]
    assert [round(rows[s]["compile_s"], 1) for s in (1, 8)] == [110.6, 118.8]
    split = _load("profile_epoch").combine(
        [str(PROFILES_BH / f"e50_barrier_s{s}.json") for s in (1, 8)]
    )
    fixed = [r["fixed_s"] for r in split["rows"]]
    cost = [split["ms_per_fit_step"][f"XLA_FLAGS='' S={s}"] for s in (1, 8)]
    assert ([round(f, 2) for f in fixed], [round(c, 3) for c in cost]) == (
        [2.73, 4.6],
        [0.167, 0.474],
    )
    assert round(split["mean_abs_residual_s"], 3) == 0.02
    # over the three epochs: outside the fits 1.68x; the fits 6.41x, from 2.26x the steps (the
    # slowest seed's epochs) at 2.83x the step cost
    outside = [3 * f for f in fixed]
    fits = [sum(steps[s]) * c * 1e-3 for s, c in zip((1, 8), cost, strict=True)]
    assert [round(x, 2) for x in outside + fits] == [8.19, 13.79, 1.22, 7.83]
    assert round(outside[1] / outside[0], 2) == 1.68 and round(fits[1] / fits[0], 2) == 6.41
    assert round(sum(steps[8]) / sum(steps[1]), 2) == 2.26 and round(cost[1] / cost[0], 2) == 2.83
    # if the 8 seeds' fits had run the one seed's steps: 1.83x (an estimate, not a run)
    assert round((outside[1] + sum(steps[1]) * cost[1] * 1e-3) / one.sum(), 2) == 1.83

    data = json.loads((PROFILES_BH / "fit_trace_barrier.json").read_text())
    assert "--trace" in data["meta"]["command"] and data["meta"]["args"]["capacity"] == 125_000
    table = {
        (r["seeds"], r["adam"]): (
            round(r["ms_per_step"], 3),
            r["trip_kernels"],
            r["trip_kernels_by_op"].get("copy", 0),
        )
        for r in data["rows"]
    }
    assert table == {
        (1, "flat"): (0.164, 53, 1),
        (1, "flat_barrier"): (0.158, 53, 0),
        (8, "flat"): (0.552, 44, 2),
        (8, "flat_barrier"): (0.479, 43, 0),
    }
    kernels = {
        (r["seeds"], r["adam"]): {k["name"]: k["total_us"] for k in r["traced_kernels_per_step"]}
        for r in data["rows"]
    }
    traced = {k: round(sum(v.values()), 1) for k, v in kernels.items()}
    assert traced == {
        (1, "flat"): 165.6,
        (1, "flat_barrier"): 162.7,
        (8, "flat"): 558.6,
        (8, "flat_barrier"): 485.0,
    }
    plain, barrier = kernels[(8, "flat")], kernels[(8, "flat_barrier")]
    named = ["loop_concatenate_fusion", "loop_select_fusion", "memcpy32_post"]
    assert [round(plain[n], 1) for n in named] == [75.0, 47.9, 55.8]
    assert [round(barrier[n], 1) for n in named] == [66.4, 38.2, 2.0]
    # the products: every gemm kernel at 8 seeds with the barrier, 47% of the step
    gemms = sum(v for n, v in barrier.items() if "gemm" in n)
    assert (round(gemms, 1), round(gemms / traced[(8, "flat_barrier")], 2)) == (225.6, 0.47)
    # by bytes (56 members x 128,448 float32 parameters = 28.8 MB an array): the select fusion
    # that writes the parameters (reads moments and parameters, 4 arrays) runs at 3.0 TB/s; the
    # "concatenation" moves 2 arrays if it only joins the gradient's leaves (0.87 TB/s) or 5 if
    # it also writes both moments (2.17 TB/s): it is the moments' update, not a copy of its own
    from mbpo_jax.dynamics import DynamicsEnsemble

    shapes = jax.eval_shape(
        DynamicsEnsemble(preset("hopper-vec50").ensemble, 11, 3).init, jax.random.key(0)
    )
    assert sum(x.size for x in jax.tree.leaves(shapes.params)) == 7 * 128_448
    mb = 8 * 7 * 128_448 * 4 / 1e6
    assert round(mb, 1) == 28.8
    rate = {  # MB per us is TB/s
        k: round(n * mb / barrier[name], 2)
        for k, n, name in [
            ("select", 4, "loop_select_fusion"),
            ("concat alone", 2, "loop_concatenate_fusion"),
            ("moments", 5, "loop_concatenate_fusion"),
        ]
    }
    assert rate == {"select": 3.01, "concat alone": 0.87, "moments": 2.17}


CPU_BH = ROOT / "benchmarks" / "runs" / "cpu_session_bh"


def test_compact_fits_files_of_session_bh_give_the_quoted_figures():
    """RESULTS.md ("Fits that narrow as the seeds stop", session BH): 8 point-mass seeds on
    this CPU with and without `compact_fits`, and the estimate for the card's 8-seed epochs."""
    rows = {}
    for c in ("false", "true"):
        (r,) = _rows(CPU_BH / f"pm_s8_compact_{c}.json")
        assert (r["preset"], r["seeds"]) == ("point_mass", 8)
        assert r["overrides"] == [
            "ensemble.patience=2",
            "ensemble.max_epochs=200",
            f"compact_fits={c}",
        ]
        rows[c] = r
    plain, compact = rows["false"], rows["true"]
    # the same fits: every seed's mean epochs and the loops' steps alike
    assert plain["fit_epochs"] == compact["fit_epochs"]
    assert plain["fit_steps"] == compact["fit_steps"] == [400.0, 284.0, 218.0]
    epochs = {c: [round(e, 3) for e in r["epoch_s_all"]] for c, r in rows.items()}
    assert epochs == {"false": [1.345, 0.911, 0.743], "true": [1.03, 0.477, 0.484]}
    pairs = zip(plain["epoch_s_all"], compact["epoch_s_all"], strict=True)
    ratio = [round(b / a, 2) for a, b in pairs]
    assert ratio == [0.77, 0.52, 0.65]
    assert [round(r["compile_s"], 1) for r in (plain, compact)] == [18.4, 33.1]

    # the fit alone (`fit_loop.py --data system --patience 5`), 8 seeds stopping after 89-108
    # epochs: 0.91x the shared fit's time, where seed-steps (this CPU's cost, linear in the
    # width) give 0.90x: widths 8, 4, 2, 1 over 93, 4, 9 and 2 epochs against 108 at 8
    fit = {r["trips"]: r for r in _rows(CPU_BH / "fit_compact.json")}
    assert fit["shared"]["seed_epochs"] == fit["compact"]["seed_epochs"]
    d = sorted(fit["shared"]["seed_epochs"], reverse=True)
    assert d == [108, 106, 97, 94, 93, 93, 89, 89]
    assert fit["shared"]["minibatch_steps"] == fit["compact"]["minibatch_steps"] == 108 * 7
    seed_steps = d[4] * 8 + (d[2] - d[4]) * 4 + (d[1] - d[2]) * 2 + (d[0] - d[1])
    assert round(seed_steps / (d[0] * 8), 2) == 0.9
    assert round(fit["compact"]["fit_s"] / fit["shared"]["fit_s"], 2) == 0.91

    # the card (an estimate): session BH's 8-seed epochs, each fit taken to last its seeds'
    # mean epochs, a step at width w costing the fit loop's 0.158 ms (1 seed) to 0.479 ms
    # (8) linearly; the phases of widths 8, 4, 2, 1 end as the 5th, 3rd, 2nd and 1st longest
    # seed stops
    (r8,) = _rows(PROFILES_BH / "e50_barrier_s8.json")
    (r1,) = _rows(PROFILES_BH / "e50_barrier_s1.json")

    def cost(w):
        return 0.158 + (0.479 - 0.158) * (w - 1) / 7

    shares = []
    for per_seed in r8["fit_epochs"]:
        d = sorted(per_seed, reverse=True)
        done, phased = 0.0, 0.0
        for w, after in [(8, 4), (4, 2), (2, 1), (1, 0)]:
            phased += (d[after] - done) * cost(w)
            done = d[after]
        shares.append((phased, d[0] * cost(8)))
    assert [round(a / b, 2) for a, b in shares] == [0.78, 0.8, 0.74]
    share = sum(a for a, _ in shares) / sum(b for _, b in shares)
    # the split of the same files: 13.79 s outside the fits, 7.83 s in them
    estimate = (13.79 + 7.83 * share) / sum(r1["epoch_s_all"])
    assert (round(share, 2), round(estimate, 2)) == (0.77, 2.11)


PROFILES_BI = ROOT / "benchmarks" / "runs" / "h100_profiles_session_bi"


def test_committed_h100_files_of_session_bi_give_the_quoted_figures():
    """RESULTS.md (session BI): step 1 of "Still to run", whole 50-env epochs at 8 seeds without
    and with `compact_fits`, split against session BH's and session BI's one seed, the fit
    step at 2 and 4 seeds, and the rule that made `compact_fits` the default."""
    assert "H100" in (PROFILES_BI / "gpu.txt").read_text()
    rows = {}
    for name in ("false", "true", "s1"):
        (r,) = _rows(PROFILES_BI / f"e50_compact_{name}.json")
        c = "true" if name == "s1" else name
        assert (r["preset"], r["seeds"]) == ("hopper-vec50", 1 if name == "s1" else 8)
        assert r["overrides"] == ["init_exploration_steps=1000", f"compact_fits={c}"]
        rows[name] = r
    epochs = {n: [round(e, 2) for e in r["epoch_s_all"]] for n, r in rows.items()}
    assert epochs == {
        "false": [5.55, 7.06, 8.29],
        "true": [5.1, 6.62, 7.31],
        "s1": [2.87, 3.24, 3.15],
    }
    steps = {n: r["fit_steps"] for n, r in rows.items()}
    assert steps == {
        "false": [2037.0, 5025.0, 7685.0],
        "true": [1623.0, 5355.0, 8296.0],
        "s1": [694.0, 2808.0, 2472.0],
    }
    assert [round(rows[n]["compile_s"], 1) for n in rows] == [166.3, 191.9, 149.4]
    # this machine compiled the plain 8-seed process 1.4x slower than session BH's did
    (bh8,) = _rows(PROFILES_BH / "e50_barrier_s8.json")
    assert round(rows["false"]["compile_s"] / bh8["compile_s"], 2) == 1.4
    assert [round(rows[n]["peak_gib"], 2) for n in rows] == [7.43, 7.43, 1.03]
    sums = {n: sum(r["epoch_s_all"]) for n, r in rows.items()}
    # over the sums, against this session's one seed and session BH's (9.41 s)
    (bh1,) = _rows(PROFILES_BH / "e50_barrier_s1.json")
    assert [round(sums[n] / sums["s1"], 2) for n in ("false", "true")] == [2.26, 2.06]
    assert [round(sums[n] / sum(bh1["epoch_s_all"]), 2) for n in ("false", "true")] == [2.22, 2.02]
    split = {}
    for base in ("e50_barrier_s1.json", "e50_compact_s1.json"):
        folder = PROFILES_BH if base.startswith("e50_barrier") else PROFILES_BI
        for c in ("false", "true"):
            got = _load("profile_epoch").combine(
                [str(folder / base), str(PROFILES_BI / f"e50_compact_{c}.json")]
            )
            costs = list(got["ms_per_fit_step"].values())
            split[base[:11], c] = (
                [round(r["fixed_s"], 2) for r in got["rows"]],
                [round(x, 3) for x in costs],
                round(got["mean_abs_residual_s"], 3),
            )
    assert split == {
        ("e50_barrier", "false"): ([2.73, 4.58], [0.167, 0.486], 0.026),
        ("e50_barrier", "true"): ([2.73, 4.64], [0.167, 0.335], 0.074),
        ("e50_compact", "false"): ([2.75, 4.58], [0.168, 0.486], 0.021),
        ("e50_compact", "true"): ([2.75, 4.64], [0.168, 0.335], 0.069),
    }
    # the rule of step 1: the fits 0.9x as costly or less for the same steps -> the default
    assert round(0.335 / 0.486, 2) == 0.69
    assert (
        preset("hopper-vec50").compact_fits and preset("hopper-vec50").compact_widths == "halving"
    )

    data = json.loads((PROFILES_BI / "fit_widths.json").read_text())
    assert data["meta"]["args"]["capacity"] == 125_000 and data["meta"]["device"].endswith("HBM3")
    widths = {
        (r["rows"], r["seeds"]): (round(r["ms_per_step"], 3), r["trip_kernels"])
        for r in data["rows"]
    }
    assert widths == {
        (2000, 2): (0.271, 43),
        (2000, 4): (0.402, 43),
        (20000, 2): (0.216, 43),
        (20000, 4): (0.326, 43),
    }
    assert all(r["trip_kernels_by_op"].get("copy", 0) == 0 for r in data["rows"])
    # against the line through session BH's 0.158 (1 seed) and 0.479 ms (8) at 20,000 rows
    line = {w: 0.158 + (0.479 - 0.158) * (w - 1) / 7 for w in (2, 4)}
    assert [round(widths[20000, w][0] / line[w], 2) for w in (2, 4)] == [1.06, 1.1]
    # session BH's estimate redone with the measured widths, on this session's compact
    # epochs: each fit taken to last its seeds' mean epochs, the phases 0.78x the plain
    # vmap's (measured by the split: 0.69x; a fit's seeds spread wider than their means)
    cost = dict(zip((1, 2, 4, 8), (0.158, 0.216, 0.326, 0.479), strict=True))
    phased = plain = 0.0
    for per_seed in rows["true"]["fit_epochs"]:
        d, done = sorted(per_seed, reverse=True), 0.0
        for w, after in [(8, 4), (4, 2), (2, 1), (1, 0)]:
            phased += (d[after] - done) * cost[w]
            done = d[after]
        plain += d[0] * cost[8]
    assert round(phased / plain, 2) == 0.78

    # what is left, by estimate: Adam's update in one pass over 7 arrays of 28.8 MB at the
    # parameter update's 3.0 TB/s, against session BH's two fusions at 8 seeds
    trace = json.loads((PROFILES_BH / "fit_trace_barrier.json").read_text())["rows"]
    (bh8,) = [r for r in trace if (r["seeds"], r["adam"]) == (8, "flat_barrier")]
    kernels = {k["name"]: k["total_us"] for k in bh8["traced_kernels_per_step"]}
    now = kernels["loop_concatenate_fusion"] + kernels["loop_select_fusion"]
    one_pass = 7 * 8 * 7 * 128_448 * 4 / 1e6 / 3.0
    saved = (now - one_pass) / (1e3 * bh8["ms_per_step"])
    assert (round(now, 1), round(one_pass, 1), round(saved, 3)) == (104.6, 67.1, 0.078)
    # on session BI's last-quarter epochs (fits 3.11 of 8.15 s at 8 seeds), and 2% of one
    # seed's step on its fits (1.07 of 3.68 s)
    eight, one = saved * 3.11 / 8.15, 0.02 * 1.07 / 3.68
    assert (round(eight, 2), round(one, 3), round(1 - (1 - eight) / (1 - one), 3)) == (
        0.03,
        0.006,
        0.024,
    )
    # revised (session BJ): the parameters are a tree, so the one pass also reads and writes
    # them flat, 2 more passes of 28.8 MB; the one seed's saving scaled alike
    slices = 2 * 8 * 7 * 128_448 * 4 / 1e6 / 3.0
    revised = (now - one_pass - slices) / (1e3 * bh8["ms_per_step"])
    eight = revised * 3.11 / 8.15
    one *= (now - one_pass - slices) / (now - one_pass)
    assert (round(slices), round(revised, 3), round(eight, 3)) == (19, 0.038, 0.015)
    assert round(1 - (1 - eight) / (1 - one), 3) == 0.012


CPU_BI = ROOT / "benchmarks" / "runs" / "cpu_session_bi"


def test_every_widths_files_of_session_bi_give_the_quoted_figures():
    """RESULTS.md ("A phase for every stop, CPU", session BI): the 8-seed fit with a phase
    for every stop against the halving phases, on this CPU, and the seed-steps that predict
    the ratio."""
    every = {r["trips"]: r for r in _rows(CPU_BI / "fit_every.json")}
    (quiet,) = _rows(CPU_BI / "fit_halving_quiet.json")
    assert quiet["trips"] == "compact" and set(every) == {"compact", "compact_every"}
    rows = [quiet, every["compact_every"], every["compact"]]
    assert {tuple(r["seed_epochs"]) for r in rows} == {(97, 94, 93, 106, 93, 89, 108, 89)}
    assert {r["minibatch_steps"] for r in rows} == {108 * 7}
    assert [round(r["fit_s"], 1) for r in rows] == [102.5, 101.3, 144.7]  # the last contended
    assert [round(r["compile_s"], 1) for r in rows[:2]] == [131.1, 144.9]
    assert round(rows[1]["fit_s"] / rows[0]["fit_s"], 2) == 0.99
    compile_only = [r["compile_s"] - r["fit_s"] for r in rows[:2]]
    assert round(compile_only[1] - compile_only[0]) == 15
    d = sorted(quiet["seed_epochs"], reverse=True)
    halving = d[4] * 8 + (d[2] - d[4]) * 4 + (d[1] - d[2]) * 2 + (d[0] - d[1])
    every_steps = sum((d[w - 1] - (d[w] if w < 8 else 0)) * w for w in range(1, 9))
    assert (halving, every_steps, round(every_steps / halving, 3)) == (780, 769, 0.986)


def test_committed_h100_profiles_of_session_bb_give_the_quoted_figures():
    """RESULTS.md (session BB) quotes these result files; recompute its figures from them."""
    assert "H100" in (PROFILES_BB / "gpu.txt").read_text()
    bf16 = ["sac.matmul_dtype=bfloat16", "ensemble.matmul_dtype=bfloat16"]
    rows = {}
    for name, (seeds, low) in BB_FILES.items():
        (row,) = _rows(PROFILES_BB / f"{name}.json")
        assert row["seeds"] == seeds and "ensemble.flat_adam=false" in row["overrides"]
        assert all(o in row["overrides"] for o in bf16) == low
        assert low or not any(o in row["overrides"] for o in bf16)  # neither, in float32
        rows[name] = row
    # the 16-seed float32 file names hopper-vec's overrides; they make hopper-vec50
    assert {"num_envs=50", "physics=solver 4:1"} <= set(rows["e50_ls1_s16"]["overrides"])

    def epochs(name):
        return [round(e, 2) for e in rows[name]["epoch_s_all"]]

    assert {n: epochs(n) for n in rows} == {
        "e50_bf16_s1": [2.51, 3.18, 2.94],
        "e50_bf16_s8": [5.23, 6.31, 7.51],
        "e50_f32_s1": [2.86, 3.15, 3.27],
        "e50_f32_s8": [5.56, 7.06, 8.79],
        "e50_ls1_s16": [7.89, 11.54, 13.15],
        "e50_bf16_s8_b": [5.16, 6.44, 7.25],
        "e50_bf16_s1_b": [2.49, 2.91, 3.14],
        "e50_bf16_s16_b": [7.64, 9.77, 11.09],
    }
    assert {n: [int(s) for s in r["fit_steps"]] for n, r in rows.items()} == {
        "e50_bf16_s1": [745, 4952, 3619],
        "e50_bf16_s8": [1695, 4088, 4829],
        "e50_f32_s1": [735, 2208, 2849],
        "e50_f32_s8": [1505, 4640, 8305],
        "e50_ls1_s16": [1280, 5232, 5522],
        "e50_bf16_s8_b": [1705, 4056, 6116],
        "e50_bf16_s1_b": [655, 3328, 4829],
        "e50_bf16_s16_b": [1705, 5144, 5742],
    }
    assert {n: (round(r["compile_s"], 1), round(r["peak_gib"], 2)) for n, r in rows.items()} == {
        "e50_bf16_s1": (101.4, 0.95),
        "e50_bf16_s8": (113.0, 7.02),
        "e50_f32_s1": (108.1, 1.03),
        "e50_f32_s8": (120.4, 7.43),
        "e50_ls1_s16": (115.4, 14.76),
        "e50_bf16_s8_b": (119.1, 7.02),
        "e50_bf16_s1_b": (118.5, 0.95),
        "e50_bf16_s16_b": (116.5, 13.96),
    }

    def ratios(many, one):
        pairs = zip(rows[one]["epoch_s_all"], rows[many]["epoch_s_all"], strict=True)
        return [round(b / a, 2) for a, b in pairs]

    assert ratios("e50_f32_s8", "e50_f32_s1") == [1.95, 2.24, 2.69]
    assert ratios("e50_bf16_s8", "e50_bf16_s1") == [2.09, 1.98, 2.55]
    assert ratios("e50_bf16_s8_b", "e50_bf16_s1_b") == [2.07, 2.21, 2.31]
    assert ratios("e50_ls1_s16", "e50_f32_s1") == [2.76, 3.67, 4.02]
    assert ratios("e50_bf16_s16_b", "e50_bf16_s1_b") == [3.07, 3.35, 3.54]
    assert ratios("e50_bf16_s8", "e50_f32_s1") == [1.83, 2.01, 2.30]
    assert ratios("e50_bf16_s1", "e50_f32_s1") == [0.88, 1.01, 0.90]
    assert ratios("e50_bf16_s8", "e50_f32_s8") == [0.94, 0.89, 0.86]
    assert ratios("e50_bf16_s8_b", "e50_f32_s8") == [0.93, 0.91, 0.83]
    assert ratios("e50_bf16_s1_b", "e50_f32_s1") == [0.87, 0.93, 0.96]

    def total(*names):
        return sum(sum(rows[n]["epoch_s_all"]) for n in names)

    # the three epochs' sums: 8 seeds over 1, each product type
    assert round(total("e50_f32_s8") / total("e50_f32_s1"), 2) == 2.31
    both = total("e50_bf16_s8", "e50_bf16_s8_b") / total("e50_bf16_s1", "e50_bf16_s1_b")
    assert round(both, 2) == 2.21
    # seed-epochs a second, many seeds against one
    gain = {
        "f32 8": 8 * total("e50_f32_s1") / total("e50_f32_s8"),
        "f32 16": 16 * total("e50_f32_s1") / total("e50_ls1_s16"),
        "bf16 16": 16 * total("e50_bf16_s1_b") / total("e50_bf16_s16_b"),
    }
    assert {k: round(v, 2) for k, v in gain.items()} == {
        "f32 8": 3.46,
        "f32 16": 4.55,
        "bf16 16": 4.79,
    }
    # least squares over all eight files: a fixed part per file, a step cost per fit program
    combine = _load("profile_epoch").combine
    split = combine([str(PROFILES_BB / f"{n}.json") for n in BB_FILES])
    assert [round(r["fixed_s"], 2) for r in split["rows"]] == [
        2.39,
        4.43,
        2.71,
        4.85,
        6.44,
        4.14,
        2.38,
        6.24,
    ]
    cost = {
        (k.split(" S=")[1].split()[0], "bfloat16" in k): round(v, 3)
        for k, v in split["ms_per_fit_step"].items()
    }
    assert cost == {
        ("1", False): 0.195,
        ("1", True): 0.158,
        ("8", False): 0.474,
        ("8", True): 0.542,
        ("16", False): 1.103,
        ("16", True): 0.775,
    }
    assert round(split["mean_abs_residual_s"], 3) == 0.152
    # the first pair alone moves the 8-seed bfloat16 step: the split does not resolve it
    first = combine([str(PROFILES_BB / f"{n}.json") for n in list(BB_FILES)[:4]])
    assert [round(r["fixed_s"], 2) for r in first["rows"]] == [2.38, 4.01, 2.71, 4.85]
    assert [round(v, 3) for v in first["ms_per_fit_step"].values()] == [0.195, 0.16, 0.474, 0.662]
    assert round(first["mean_abs_residual_s"], 3) == 0.072


def test_committed_cpu_emitter_pairs_give_the_quoted_figures():
    # mbpo_jax/xla_cpu.py, DEVELOPING.md and RESULTS.md quote these (session AT, this CPU): two
    # pairs, fusion emitters first in the first and last in the second
    runs = ROOT / "benchmarks" / "runs" / "cpu_session_at"
    figures = {}
    for name in ("on", "off", "off2", "on2"):
        rows = _rows(runs / f"xla_level_emitters_{name}.json")
        loop = all("--xla_cpu_use_fusion_emitters=false" in r["xla_flags"] for r in rows)
        assert loop == name.startswith("off")
        assert loop or not any("fusion_emitters" in r["xla_flags"] for r in rows)
        assert [r["level"] for r in rows] == ["flags", "1"]
        assert all(r["hopper_steps"] == 5 for r in rows)
        figures[name] = [
            (
                round(r["epoch_compile_s"], 1),
                round(r["hopper_first_step_s"], 1),
                round(r["hopper_s"], 2),
            )
            for r in rows
        ]
    assert figures == {
        "on": [(18.7, 61.5, 18.5), (20.4, 57.9, 0.1)],
        "off": [(7.8, 39.8, 0.35), (13.2, 55.4, 0.1)],
        "off2": [(8.6, 37.8, 0.34), (12.4, 46.8, 0.09)],
        "on2": [(13.1, 45.7, 17.24), (21.6, 65.8, 0.11)],
    }


def _still_to_run_spans() -> list[str]:
    """The code spans of RESULTS.md's "Still to run on the card" list, each on one line (the
    Markdown may wrap a span over several)."""
    import re

    text = (ROOT / "benchmarks" / "RESULTS.md").read_text()
    section = text.split("## Still to run on the card", 1)[1].split("\n## ", 1)[0]
    listed = section.split("In this order", 1)[1].split("Done since the list", 1)[0]
    return [" ".join(s.split()) for s in re.findall(r"`([^`]*)`", listed)]


def _still_to_run_commands() -> list[str]:
    """The list's `gpu_run.sh train_bg` commands."""
    return [s for s in _still_to_run_spans() if "gpu_run.sh train_bg" in s]


def _still_to_run_command_line(script: str) -> tuple[str, list[str], list[int]]:
    """The list's one `SKIP_WHEELS=1 bash benchmarks/gpu_run.sh "..."` step that runs
    `benchmarks/SCRIPT`: (the command line as bash gets it, the script's arguments up to the
    first `;`, the `timeout`s it runs under)."""
    import re
    import shlex

    (span,) = [s for s in _still_to_run_spans() if "gpu_run.sh" in s and script in s]
    words = shlex.split(span)
    assert words[:3] == ["SKIP_WHEELS=1", "bash", "benchmarks/gpu_run.sh"], span
    inner = words[3].replace("\\$", "$")  # bash unescapes \$ in double quotes; shlex does not
    caps = [int(t) for t in re.findall(rf"timeout (\d+) python3 benchmarks/{script}", inner)]
    args = shlex.split(inner.split(f"benchmarks/{script}", 1)[1].split(";", 1)[0])
    return inner, args, caps


def test_still_to_run_train_commands_resolve_to_valid_configs():
    """Each run the list asks of the card parses as `mbpo-train` arguments into a valid config
    with the physics its guard expects, and follows the run for less than a call's 600 s, so a
    typo cannot cost a device call."""
    import shlex

    from scripts import train

    commands = _still_to_run_commands()
    assert len(commands) == 3, commands
    configs = []
    for command in commands:
        words = shlex.split(command)
        env = dict(w.split("=", 1) for w in words[: words.index("bash")])
        seconds, *args = words[words.index("train_bg") + 1 :]
        assert int(seconds) <= 570, command
        config, _, seeds, _ = train._resolve_config(train.build_parser().parse_args(args))
        assert config.physics == env["EXPECT_PHYSICS"], command
        configs.append((seeds, config))
    (eight_seeds, eight_125k), (bf16_seeds, bf16_125k), (flip_seeds, flip) = configs
    # step 5: the flip preset at its own model size, with 50 envs and a shorter run
    assert flip_seeds == [0] and flip.env == "halfcheetah_flip" and flip.num_envs == 50
    assert flip.total_steps == 60_000 and flip.ensemble == preset("halfcheetah_flip").ensemble
    assert flip.num_sac_updates == 40 and flip.rollout_schedule == (20, 100, 1, 1)
    # step 1: session BI's 8-seed run to 50k (seeds 0-7, today's defaults) at full length
    assert eight_seeds == list(range(8)) and eight_125k.total_steps == 125_000
    raw, bi = _committed_config("hopper_vec50_8seeds_50k_compact_h100_session_bi")
    assert raw["run"]["seeds"] == eight_seeds and raw["compact_fits"] is True
    assert dataclasses.replace(eight_125k, total_steps=50_000) == bi
    assert eight_125k.compact_fits and eight_125k.ensemble.moments_barrier
    # step 3: session BH's float32 run of seeds 4-7 to 125k with session BC's bfloat16
    # settings, its per-leaf Adam without the barrier or the compact fits included (the
    # program session BC ran)
    assert bf16_seeds == [4, 5, 6, 7]
    _, bh = _committed_config("hopper_vec50_seeds4to7_125k_h100_session_bh")
    assert (
        dataclasses.replace(
            bf16_125k,
            sac=dataclasses.replace(bf16_125k.sac, matmul_dtype="float32"),
            ensemble=dataclasses.replace(
                bf16_125k.ensemble, matmul_dtype="float32", flat_adam=True, moments_barrier=True
            ),
        )
        == bh
    )
    assert bf16_125k.sac.matmul_dtype == bf16_125k.ensemble.matmul_dtype == "bfloat16"
    assert not (bf16_125k.ensemble.flat_adam or bf16_125k.ensemble.moments_barrier)
    raw, bc = _committed_config("hopper_vec50_4seeds_bf16_125k_h100_session_bc")
    assert raw["ensemble"]["flat_adam"] is False and "moments_barrier" not in raw["ensemble"]
    assert not (bf16_125k.compact_fits or bc.compact_fits)


def test_still_to_run_every_widths_step_names_a_preset_and_settings_that_resolve():
    """The list's step 2 (8-seed epochs with a phase for every stop) passes `profile_epoch.py`
    a preset and settings that make a valid config, differing from session BI's
    `e50_compact_true.json` in the phases' widths alone, and its process's cap fits a call;
    its estimate comes from that file's epochs and the card's step costs by width."""
    from mbpo_jax.config import override, preset

    _, args, (cap,) = _still_to_run_command_line("profile_epoch.py")
    assert cap <= 340
    assert "--no-split" in args and args[args.index("--out") + 1] == "$RES/e50_every.json"
    assert args[args.index("--seeds") + 1] == "8"
    name = args[args.index("--preset") + 1]
    sets = [args[i + 1] for i, a in enumerate(args) if a == "--set"]
    assert sets[-1] == "compact_widths=every"
    (bi,) = _rows(PROFILES_BI / "e50_compact_true.json")
    assert bi["preset"] == name and bi["overrides"][:-1] == sets[:-1]
    assert bi["overrides"][-1] == "compact_fits=true"
    cfg = override(preset(name), sets).validate()
    assert dataclasses.replace(cfg, compact_widths="halving") == override(
        preset(name), bi["overrides"]
    )

    # the estimate: each fit taken to last its seeds' mean epochs, a step at width w costing
    # the card's 0.158, 0.216, 0.326 and 0.479 ms at 1, 2, 4 and 8 seeds (between them, the
    # line through the neighbours); a phase for every stop against the halving widths
    def cost(w):
        return np.interp(w, [1, 2, 4, 8], [0.158, 0.216, 0.326, 0.479])

    shares = []
    for per_seed in bi["fit_epochs"]:
        d = sorted(per_seed, reverse=True)
        halving = every = done = 0.0
        for w, after in [(8, 4), (4, 2), (2, 1), (1, 0)]:
            halving += (d[after] - done) * cost(w)
            done = d[after]
        done = 0.0
        for w in range(8, 0, -1):
            every += (d[w - 1] - done) * cost(w)
            done = d[w - 1]
        shares.append(round(float(every / halving), 2))
    assert shares == [0.96, 0.91, 0.94]


def _committed_config(name: str) -> tuple[dict, object]:
    """(config.json, the MBPOConfig it loads as) of a run under benchmarks/runs/."""
    from mbpo_jax.config import MBPOConfig

    raw = json.loads((ROOT / "benchmarks" / "runs" / name / "config.json").read_text())
    return raw, MBPOConfig.from_dict({k: v for k, v in raw.items() if k != "run"})


def test_precision_fit_collects_the_environments_transitions():
    bench = _load("precision_fit")
    from envs.toy import PointMass

    data = bench.collect(jax.random.PRNGKey(0), 10, 4, PointMass(dim=2))
    assert data.obs.shape == data.next_obs.shape == data.action.shape == (10, 2)
    assert data.reward.shape == data.terminal.shape == (10,)
    obs, action, next_obs = (np.asarray(x) for x in (data.obs, data.action, data.next_obs))
    # the point mass moves by 0.1 x the action and pays -|x'|_1; rows 4-7 continue rows 0-3
    np.testing.assert_allclose(next_obs, obs + 0.1 * action, atol=1e-6)
    np.testing.assert_allclose(np.asarray(data.reward), -np.abs(next_obs).sum(-1), atol=1e-6)
    np.testing.assert_array_equal(obs[4:8], next_obs[:4])
    assert np.abs(action).max() <= 1.0 and not np.asarray(data.terminal).any()


def test_precision_fit_scores_the_elites_in_normalised_target_space(tmp_path, capsys):
    bench = _load("precision_fit")
    from envs.toy import PointMass
    from mbpo_jax.config import override

    out = tmp_path / "pf.json"
    args = ["--preset", "point_mass", "--rows", "300", "--test-rows", "50", "--num-envs", "10"]
    assert bench.main([*args, "--max-epochs", "2", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["matmul"] for r in rows] == ["float32", "bfloat16"]
    capsys.readouterr()
    with pytest.raises(SystemExit):
        bench.main(["--preset", "hoper"])
    assert "unknown preset 'hoper'; valid:" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench.main(["--rows", "10"])
    assert "--rows must be at least 100" in capsys.readouterr().err
    for r in rows:
        # one position delta and the reward; every member trained the capped 2 epochs
        assert len(r["test_mse_per_output"]) == len(r["test_logvar_per_output"]) == 2
        assert r["epochs"] == 2 and np.isfinite(r["train_loss"])
        assert r["test_mse"] == pytest.approx(np.mean(r["test_mse_per_output"]))
    # per_output against numpy, on a fitted ensemble
    config = override(preset("point_mass"), ["ensemble.max_epochs=2"]).ensemble
    data = bench.collect(jax.random.PRNGKey(1), 200, 10, PointMass())
    test = bench.collect(jax.random.PRNGKey(2), 30, 10, PointMass())
    model, state, metrics, _ = bench.fit(config, data, jax.random.PRNGKey(3))
    assert int(metrics["epochs"]) == 2
    # swap the fit's worst elite for the member it left out, so "the elites" is a set the fit
    # did not pick
    left_out = sorted(set(range(config.num_members)) - set(np.asarray(state.elites).tolist()))
    state = state.replace(elites=state.elites.at[-1].set(left_out[0]))
    mse, logvar = bench.per_output(model, state, test)
    mean, raw_logvar = (np.asarray(x) for x in model.predict(state, test.obs, test.action))
    mu, sd = np.asarray(state.target_stats.mean), np.asarray(state.target_stats.std)
    target = np.concatenate(
        [np.asarray(test.next_obs - test.obs), np.asarray(test.reward)[:, None]], axis=-1
    )
    elites = np.asarray(state.elites)
    want_mse = (((mean[elites] - mu) / sd - (target - mu) / sd) ** 2).mean(axis=(0, 1))
    np.testing.assert_allclose(mse, want_mse, rtol=1e-5)
    np.testing.assert_allclose(logvar, (raw_logvar[elites] - 2 * np.log(sd)).mean((0, 1)), 1e-5)


# session BC's CPU probe, `precision_fit.py --rows R --seed S`: (float32, bfloat16) epochs, the
# bfloat16 training loss minus float32's, the unseen MSE's ratio, and of the 12 outputs how
# many have a higher MSE and a higher mean log-variance in bfloat16
PRECISION_FITS = {
    "20k_seed0": ((92, 84), 0.063, 1.020, 8, 10),
    "20k_seed1": ((82, 94), -0.003, 0.984, 1, 4),
    "20k_seed2": ((90, 84), 0.005, 0.994, 6, 4),
    "100k_seed0": ((83, 73), 0.148, 1.326, 11, 12),
    "100k_seed1": ((67, 82), -0.015, 0.615, 0, 0),
}


@pytest.mark.parametrize("name", sorted(PRECISION_FITS))
def test_committed_precision_fits_give_the_quoted_figures(name):
    """RESULTS.md (session BC, "What bfloat16 does to the fit") quotes these CPU probes."""
    epochs, dloss, ratio, worse, higher = PRECISION_FITS[name]
    payload = json.loads(
        (ROOT / "benchmarks/runs/cpu_session_bc" / f"precision_fit_{name}.json").read_text()
    )
    rows_arg, seed = name.split("_seed")
    assert payload["meta"]["args"]["rows"] == int(rows_arg[:-1]) * 1000
    assert payload["meta"]["args"]["seed"] == int(seed)
    assert payload["meta"]["args"]["preset"] == "hopper-vec50"
    f32, bf16 = payload["rows"]
    assert (f32["matmul"], bf16["matmul"]) == ("float32", "bfloat16")
    assert (f32["epochs"], bf16["epochs"]) == epochs
    assert round(bf16["train_loss"] - f32["train_loss"], 3) == dloss
    assert round(bf16["test_mse"] / f32["test_mse"], 3) == ratio
    mse = [np.asarray(r["test_mse_per_output"]) for r in (f32, bf16)]
    logvar = [np.asarray(r["test_logvar_per_output"]) for r in (f32, bf16)]
    assert (int((mse[1] > mse[0]).sum()), int((logvar[1] > logvar[0]).sum())) == (worse, higher)


def test_committed_precision_fits_mostly_favour_the_longer_fit():
    """RESULTS.md: in four of the five pairs the fit with more epochs has the lower unseen MSE."""
    longer_wins = 0
    for name in PRECISION_FITS:
        path = ROOT / "benchmarks/runs/cpu_session_bc" / f"precision_fit_{name}.json"
        f32, bf16 = json.loads(path.read_text())["rows"]
        longer, shorter = sorted((f32, bf16), key=lambda r: -r["epochs"])
        longer_wins += longer["test_mse"] < shorter["test_mse"]
    assert (len(PRECISION_FITS), longer_wins) == (5, 4)


def test_exploration_spread_counts_std_extent_and_grid_cells_of_the_rows():
    spread = _load("exploration_spread").spread
    obs = np.array([[0.05, 0.05], [0.09, 0.01], [0.15, -0.05], [-0.3, 0.2]])
    got = spread(obs, cell=0.1)
    # cells (0, 0) twice, (1, -1), (-3, 2): three distinct
    assert got["cells"] == 3
    assert got["abs_max"] == pytest.approx(0.3)
    want_std = np.mean([np.std([0.05, 0.09, 0.15, -0.3]), np.std([0.05, 0.01, -0.05, 0.2])])
    assert got["std"] == pytest.approx(want_std)
    # floor, not truncation, for negative values: (0, 0) twice, (0, -1), (-1, 0)
    assert spread(obs, cell=1.0)["cells"] == 3


def test_exploration_spread_reads_the_exploration_rows_from_a_run_checkpoint(tmp_path):
    """A run directory as mbpo-train writes it: config.json and a checkpoint of the state.
    By default the rows start where MAX's own policy takes over (exploration.random_steps)."""
    from mbpo_jax import checkpoint
    from mbpo_jax.config import override
    from mbpo_jax.mbpo import MBPO
    from scripts.train import write_run_config

    module = _load("exploration_spread")
    cfg = override(
        preset("point_mass"),
        [
            "init_exploration_steps=100",
            "init_exploration=max",
            "exploration.random_steps=50",
            "exploration.rollout_batch_size=256",
        ],
    ).validate()
    state = MBPO(cfg).init(seeds=[3, 4])
    obs = np.asarray(state.seeds.env_buffer.data.obs)
    filled = np.random.default_rng(0).normal(size=obs.shape).astype(obs.dtype)
    buf = state.seeds.env_buffer
    buf = buf.replace(data=buf.data._replace(obs=filled))
    state = state.replace(seeds=state.seeds.replace(env_buffer=buf))
    write_run_config(str(tmp_path), cfg, [3, 4])
    checkpoint.save(str(tmp_path / "checkpoints"), 2, state)

    got = module.run_spread(str(tmp_path), None, 0.5)
    assert (got["rows"], got["seeds"], got["checkpoint_epoch"]) == ([50, 100], [3, 4], 2)
    assert got["init_exploration"] == "max"
    for i in range(2):
        assert got["per_seed"][i] == module.spread(filled[i, 50:100], 0.5)
    assert got["mean"]["std"] == pytest.approx(
        np.mean([module.spread(filled[i, 50:100], 0.5)["std"] for i in range(2)])
    )
    with pytest.raises(ValueError, match="--start 100 is not in"):
        module.run_spread(str(tmp_path), 100, 0.5)


def test_committed_cpu_max_comparison_of_session_bk_gives_the_quoted_figures():
    """RESULTS.md's "MAX as MBPO's initial data" section quotes these two point-mass runs."""
    runs = ROOT / "benchmarks" / "runs" / "cpu_session_bk"
    spread = json.loads((runs / "exploration_spread.json").read_text())
    assert spread["cell"] == 0.1
    (rand, mx) = spread["runs"]
    assert (rand["init_exploration"], mx["init_exploration"]) == ("random", "max")
    assert rand["rows"] == mx["rows"] == [100, 300] and len(rand["seeds"]) == 8
    assert [round(r["mean"]["std"], 3) for r in (rand, mx)] == [0.556, 0.661]
    assert [round(r["mean"]["abs_max"], 3) for r in (rand, mx)] == [1.135, 1.640]
    assert [r["mean"]["cells"] for r in (rand, mx)] == [20.25, 29.0]

    def wins(key):
        return sum(m[key] > r[key] for r, m in zip(rand["per_seed"], mx["per_seed"], strict=True))

    assert (wins("std"), wins("abs_max"), wins("cells")) == (6, 8, 8)

    def final(name):
        rows = [json.loads(line) for line in (runs / f"{name}" / "metrics.jsonl").open()]
        returns = np.asarray(rows[-1]["eval/return_mean"])
        return (
            rows[-1]["env_steps"],
            round(float(returns.mean()), 2),
            round(float(returns.std()), 2),
        )

    assert final("point_mass_init_random") == (1000, -3.3, 0.57)
    assert final("point_mass_init_max") == (1000, -3.36, 0.66)
    rows = [json.loads(line) for line in (runs / "point_mass_init_max" / "metrics.jsonl").open()]
    utility = np.asarray([r["max/utility"] for r in rows[1:3]], dtype=float)
    assert (round(utility.min(), 3), round(utility.max(), 3)) == (0.002, 0.013)
    random_log = (runs / "point_mass_init_random.log").read_text()
    max_log = (runs / "point_mass_init_max.log").read_text()
    assert "evaluation in 81.4s" in random_log and "done in 96.9s" in random_log
    assert "evaluation in 109.7s" in max_log and "done in 136.5s" in max_log


def test_checkpoint_read_reads_the_same_policies_whole_and_in_part(tmp_path, capsys):
    out = tmp_path / "read.json"
    module = _load("checkpoint_read")
    assert module.main(["--preset", "point_mass", "--seeds", "2", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["mode"] for r in rows] == ["whole", "part"]
    whole, part = rows
    assert whole["policy_sum"] == part["policy_sum"] and whole["policy_sum"] != 0
    assert whole["policy_mib"] == part["policy_mib"] < whole["state_mib"]
    assert all(r["seeds"] == 2 and r["checkpoint_epoch"] == 0 for r in rows)
    assert all(r["seconds"] > 0 and r["peak_rss_increase_mib"] >= 0 for r in rows)
    assert " part: state" in capsys.readouterr().out


def test_committed_cpu_checkpoint_read_of_session_bl_gives_the_quoted_figures():
    """RESULTS.md's "Reading a run's policies" section quotes this CPU run."""
    rows = json.loads(
        (
            ROOT / "benchmarks" / "runs" / "cpu_session_bl" / "checkpoint_read_hopper.json"
        ).read_text()
    )
    whole, part = rows
    assert (whole["mode"], part["mode"], whole["seeds"]) == ("whole", "part", 2)
    assert round(whole["state_mib"], 1) == 1288.2 and round(part["policy_mib"], 3) == 0.537
    assert [round(r["seconds"], 2) for r in rows] == [4.09, 0.07]
    assert [round(r["peak_rss_increase_mib"]) for r in rows] == [2351, 6]
    assert whole["policy_sum"] == part["policy_sum"]


def test_committed_cpu_quickstart_eval_of_session_bl_gives_the_quoted_figures():
    """RESULTS.md quotes `mbpo-eval` on the README's quick start run (session BL)."""
    runs = ROOT / "benchmarks" / "runs" / "cpu_session_bl"
    got = json.loads((runs / "quickstart_eval.json").read_text())
    assert (got["env"], got["episodes"], got["checkpoint_epoch"], got["env_steps"]) == (
        "hopper",
        100,
        8,
        2000,
    )
    (seed,) = got["per_seed"]
    assert seed["lengths"] == [1000] * 100
    assert round(got["return_mean"], 1) == 1043.5 and round(seed["return_std"], 1) == 0.4
    assert (round(got["html"]["return"], 1), got["html"]["length"]) == (1043.7, 1000)
    assert round(seed["returns"][0], 1) == 1043.7
    log = (runs / "quickstart_eval.log").read_text()
    assert "(48.8s with the compile)" in log and "real\t1m7.916s" in log
    assert (
        json.loads((runs / "quickstart_config.json").read_text())["run"]["versions"]["mujoco"]
        == "4.2.0"
    )


def test_committed_cpu_quickstart_model_errors_of_session_bl_give_the_quoted_figures():
    """RESULTS.md's "The model's open-loop error on the quick start run" table."""
    runs = ROOT / "benchmarks" / "runs" / "cpu_session_bl"

    def table(name):
        m = json.loads((runs / f"{name}.json").read_text())["model_error"]
        pick = [0, 1, 2, 4, 9]
        return (
            m["segments_per_seed"],
            m["rows"],
            [round(m["model_mean"][h], 3) for h in pick],
            [round(m["no_change_mean"][h], 3) for h in pick],
        )

    assert table("quickstart_model_error") == (
        1000,
        None,
        [0.031, 0.083, 0.142, 0.265, 0.586],
        [0.08, 0.168, 0.274, 0.508, 1.066],
    )
    seen, rows, model, still = table("quickstart_model_error_last250")
    assert (seen, rows) == (232, 250)
    assert model == [0.031, 0.088, 0.156, 0.304, 0.738]
    assert still == [0.071, 0.095, 0.121, 0.157, 0.192]
    assert round(model[-1] / still[-1], 1) == 3.8


def test_still_to_run_evaluation_reads_the_background_runs_directory():
    """Step 1's follow-up evaluates the run that `gpu_run.sh train_bg` leaves on the machine:
    its arguments parse as `mbpo-eval`'s, and the directory is the one train_bg writes."""
    import re
    import shlex

    from scripts import evaluate

    (span,) = [s for s in _still_to_run_spans() if "scripts.evaluate" in s]
    words = shlex.split(span)
    assert words[:4] == ["SKIP_WHEELS=1", "KEEP_RES=1", "bash", "benchmarks/gpu_run.sh"], span
    inner = words[4].replace("\\$", "$")
    (cap,) = [int(t) for t in re.findall(r"timeout (\d+) python3 -m scripts.evaluate", inner)]
    assert cap < 600
    args = evaluate.build_parser().parse_args(shlex.split(inner.split("scripts.evaluate", 1)[1]))
    assert (args.episodes, args.model_horizon, args.out) == (100, 10, "$RES/eval_125k.json")
    script = GPU_RUN.read_text()
    assert "RUN=${RUN_DIR:-/tmp$TAG}/hopper_run" in script and args.run == "/tmp/hopper_run"


def test_cube_mbpo_vs_sac_tests_both_learners_at_the_same_env_steps(tmp_path):
    out = tmp_path / "cube.json"
    module = _load("cube_mbpo_vs_sac")
    argv = ["--seeds", "0", "1", "--steps", "1500", "--eval-episodes", "3", "--sac-updates", "1"]
    # MBPO at 2 updates a step, not the CPU settings' 10: its learning epoch took 43.5 s of the
    # test's 120 at 10 and takes 7.4 s at 2 (warm cache, 2-core CPU); SAC ignores the count
    small = ["rollout_batch_size=500", "num_sac_updates=2"]
    sets = [a for kv in small for a in ("--set", kv)]
    assert module.main([*argv, *sets, "--out", str(out)]) == 0
    got = json.loads(out.read_text())
    rows = got["rows"]
    # the first 1,000 steps explore at random; each learner is tested once, after 1,500
    assert [(r["algo"], r["env_steps"]) for r in rows] == [("mbpo", 1500), ("sac_1", 1500)]
    for r in rows:
        assert len(r["return_mean"]) == 2 and all(0 <= c <= 1 for c in r["capture_rate"])
        for c, n in zip(r["capture_rate"], r["steps_to_capture"], strict=True):
            assert (c == 0) == (n is None)  # no capture, no time to it
            assert n is None or 1 <= n < 500
    assert got["settings"]["set"] == small
    # --no-mbpo (the card's second call): the same SAC run, test for test
    again = tmp_path / "sac.json"
    assert module.main([*argv, "--no-mbpo", "--out", str(again)]) == 0
    (sac,) = json.loads(again.read_text())["rows"]
    assert {k: v for k, v in sac.items() if k != "seconds"} == {
        k: v for k, v in rows[1].items() if k != "seconds"
    }
    cfg = module.mbpo_config(1500, 3, ["rollout_batch_size=500"])
    assert cfg.env == "ohob_cube" and cfg.rollout_batch_size == 500 and cfg.num_sac_updates == 10


def test_committed_cpu_cube_comparison_of_session_bl_gives_the_quoted_figures():
    """RESULTS.md's "MBPO against SAC on the OHOB cube, CPU" table, from the run's rows."""
    got = json.loads(
        (ROOT / "benchmarks" / "runs" / "cpu_session_bl" / "cube_mbpo_vs_sac.json").read_text()
    )
    assert got["settings"]["seeds"] == [0, 1, 2, 3] and got["settings"]["eval_episodes"] == 20
    rows = {(r["algo"], r["env_steps"]): r for r in got["rows"]}

    def cell(algo, steps):
        r = rows[(algo, steps)]
        return round(float(np.mean(r["capture_rate"])), 2), round(
            float(np.mean(r["return_mean"])), 1
        )

    table = {
        3000: [(0.78, -51.4), (0.34, -272.8), (0.59, -162.0)],
        3500: [(0.89, -5.0), (0.23, -312.4), (0.7, -38.1)],
        5000: [(0.84, -5.9), (0.64, -116.8), (0.96, 60.9)],
        10000: [(0.45, -150.4), (0.81, -29.2), (1.0, 92.5)],
        14500: [(0.99, 59.5), (0.97, 60.0), (1.0, 96.2)],
    }
    algos = ("mbpo", "sac_1", "sac_10")
    for steps, want in table.items():
        assert [cell(a, steps) for a in algos] == want, steps
    last = [[r for r in got["rows"] if r["algo"] == a][-5:] for a in algos]
    assert [[r["env_steps"] for r in rr] for rr in last] == [list(range(13000, 15001, 500))] * 3
    summary = [
        (
            round(float(np.mean([np.mean(r["capture_rate"]) for r in rr])), 2),
            round(float(np.mean([np.mean(r["return_mean"]) for r in rr])), 1),
        )
        for rr in last
    ]
    assert summary == [(0.86, 12.9), (0.93, 44.9), (1.0, 96.1)]
    first = [
        min(
            s
            for (a2, s), r in rows.items()
            if a2 == a and round(np.mean(r["capture_rate"]), 3) >= 0.95
        )
        for a in algos
    ]
    assert first == [7000, 7500, 4000]
    assert [round(rows[(a, 15000)]["seconds"], 1) for a in algos] == [524.9, 143.2, 424.6]
    assert rows[("mbpo", 10000)]["capture_rate"] == [0.7, 0.2, 0.7, 0.2]


def test_still_to_run_cube_comparison_parses_and_runs_the_presets_sizes():
    """Step 4's two calls: valid arguments of `cube_mbpo_vs_sac.py`, the preset as it is,
    the same seeds and steps in both, each under a call's 600 s."""
    import re
    import shlex

    module = _load("cube_mbpo_vs_sac")
    spans = [s for s in _still_to_run_spans() if "cube_mbpo_vs_sac.py" in s]
    assert len(spans) == 2, spans
    parsed = []
    for span in spans:
        inner = shlex.split(span)[4].replace("\\$", "$")
        (cap,) = [int(t) for t in re.findall(r"timeout (\d+) python3", inner)]
        assert cap < 600
        parsed.append(shlex.split(inner.split("benchmarks/cube_mbpo_vs_sac.py", 1)[1]))
    first, second = (module.build_parser().parse_args(words) for words in parsed)
    assert first.full and second.full and second.no_mbpo and not first.no_mbpo
    assert first.seeds == second.seeds == [0, 1, 2, 3] and first.steps == second.steps == 20000
    assert (first.sac_updates, second.sac_updates) == ([20], [1])
    cfg = module.mbpo_config(first.steps, first.eval_episodes, first.set, first.full)
    assert cfg.num_sac_updates == 20
    assert cfg.ensemble.hidden_sizes == (200, 200, 200, 200) and cfg.rollout_batch_size == 100_000


def test_committed_cpu_cube_env_reward_run_of_session_bl_gives_the_quoted_figures():
    """RESULTS.md's table of MBPO with the cube's own reward (`ensemble.learn_reward=false`),
    in captured test episodes of the 80 at each test, beside the learnt-reward run's."""
    runs = ROOT / "benchmarks" / "runs" / "cpu_session_bl"
    got = json.loads((runs / "cube_mbpo_env_reward.json").read_text())
    assert got["settings"]["set"] == ["ensemble.learn_reward=false"]
    assert got["settings"]["no_sac"] and got["settings"]["seeds"] == [0, 1, 2, 3]
    env = got["rows"]
    assert {r["algo"] for r in env} == {"mbpo"} and len(env) == 28
    other = json.loads((runs / "cube_mbpo_vs_sac.json").read_text())["rows"]
    learnt = [r for r in other if r["algo"] == "mbpo"]
    sac10 = [r for r in other if r["algo"] == "sac_10"]

    def captured(r):  # 20 episodes per seed
        return round(sum(c * 20 for c in r["capture_rate"]))

    def ret(rows):
        return round(float(np.mean([np.mean(r["return_mean"]) for r in rows])), 1)

    def at(rows, steps):
        (r,) = [r for r in rows if r["env_steps"] == steps]
        return captured(r), ret([r])

    table = {
        2000: [(59, -50.5), (13, -323.5), (37, -169.8)],
        3000: [(78, 31.8), (62, -51.4), (47, -162.0)],
        5000: [(80, 69.6), (67, -5.9), (77, 60.9)],
        10000: [(80, 93.1), (36, -150.4), (80, 92.5)],
    }
    for steps, want in table.items():
        assert [at(rows, steps) for rows in (env, learnt, sac10)] == want, steps
    last = [(sum(captured(r) for r in rows[-5:]), ret(rows[-5:])) for rows in (env, learnt, sac10)]
    assert last == [(400, 95.3), (344, 12.9), (400, 96.1)]
    first = [
        min(r["env_steps"] for r in rows if captured(r) >= 76) for rows in (env, learnt, sac10)
    ]
    assert first == [3000, 7000, 4000]
    assert [at(env, 3500)[0], at(env, 7000)[0]] == [53, 57]
    assert all(captured(r) == 80 for r in env if r["env_steps"] >= 7500)
    assert round(env[-1]["seconds"], 1) == 549.9


def test_flip_episodes_reads_the_rotation_off_the_recorded_angles(tmp_path, capsys):
    from tests.test_evaluate_cli import SEEDS, _save_run

    module = _load("flip_episodes")
    cfg = override(preset("hopper-cpu-quick"), ["env=halfcheetah_flip", "episode_length=12"])
    run = tmp_path / "flip"
    _save_run(run, cfg.validate(), (2,))
    out = tmp_path / "eps.json"
    assert module.main([str(run), "--episodes", "2", "--seed", "7", "--out", str(out)]) == 0
    got = json.loads(out.read_text())
    assert (got["seed"], got["checkpoint_epoch"], len(got["episodes"])) == (7, 2, 2)
    for r in got["episodes"]:
        assert r["length"] == 12 and r["rooty_min"] <= r["rooty_max"]
        # -sign * rotation / dt with sign -1 and dt 0.05, and the rest of the return is the
        # control cost, never positive
        assert r["rotation_return"] == pytest.approx(-r["net_rotation"] / 0.05, rel=1e-6)
        assert r["backflips"] == pytest.approx(-r["net_rotation"] / (2 * np.pi), rel=1e-6)
        assert r["return"] <= r["rotation_return"] + 1e-4
    assert got["episodes"][0] != got["episodes"][1]  # the episodes' own keys
    # a run of another env, and a seed the run lacks, are refused by name
    other = tmp_path / "pm"
    _save_run(other, preset("point_mass").validate(), (1,))
    assert module.main([str(other)]) == 2
    assert "a run of point_mass, not halfcheetah_flip" in capsys.readouterr().err
    assert module.main([str(run), "--seed", "3"]) == 2
    assert f"--seed 3 is not one of the run's seeds {SEEDS}" in capsys.readouterr().err


def test_session_bm_flip_policy_at_40k_turns_nowhere():
    """RESULTS.md, "The backflip HalfCheetah at CPU scale": the 40k policy's three episodes."""
    got = json.loads(
        (
            ROOT
            / "benchmarks"
            / "runs"
            / "cpu_session_bm"
            / "flip_fd_mid_s0_40k"
            / "episodes_40k.json"
        ).read_text()
    )
    eps = got["episodes"]
    assert got["env_steps"] == 40000 and [round(r["return"], 1) for r in eps] == [-4.2, -8.0, -8.0]
    assert round(min(r["rooty_min"] for r in eps), 2) == -0.11
    assert round(max(r["rooty_max"] for r in eps), 2) == 0.09
    assert [round(r["net_rotation"], 2) for r in eps] == [-0.08, 0.11, 0.11]
    assert [round(r["rotation_return"], 1) for r in eps] == [1.7, -2.2, -2.1]
