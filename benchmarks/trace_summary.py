"""Device time per kernel from a `jax.profiler` trace: which kernels a compiled loop spends on.

`jax.profiler.trace(DIR, create_perfetto_trace=True)` writes
`DIR/plugins/profile/<time>/perfetto_trace.json.gz`, Chrome trace events whose processes are
named after the host threads and, on a GPU, after the device ("/device:GPU:0 ..."), whose
complete events ("ph": "X") are its kernels and copies. This sums those events' durations by
name, so a probe that traces N minibatch steps can say which kernels the step's time goes to
(e.g. why 8 seeds' fit step costs 4.3x one seed's, benchmarks/RESULTS.md, session W).

Caveat: XLA turns its command buffers (CUDA graphs) off while profiling unless
`--xla_enable_command_buffers_during_profiling` is set, so the traced loop launches its kernels
one by one and runs slower than untraced; the kernels' own durations are what it measures.

    python benchmarks/trace_summary.py DIR [--top 12] [--per 1860]
"""

from __future__ import annotations

import argparse
import glob
import gzip
import json
import os
from collections import defaultdict
from collections.abc import Callable

import jax


def find_trace(directory: str) -> str:
    """The newest perfetto trace under `directory`.

    Raises:
        FileNotFoundError: none there.
    """
    pattern = os.path.join(directory, "**", "perfetto_trace.json.gz")
    found = sorted(glob.glob(pattern, recursive=True), key=os.path.getmtime)
    if not found:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {directory!r}")
    return found[-1]


def device_time_by_name(events: list[dict], device_prefix: str = "/device:") -> list[dict]:
    """Complete events of the device processes, summed by name, largest total first.

    Args:
        events: Chrome trace events (the trace's "traceEvents").
        device_prefix: how a device process's name begins.

    Returns:
        Rows {"name", "count", "total_us"}; empty when no process is a device (a CPU run).
    """
    devices = {
        e["pid"]
        for e in events
        if e.get("ph") == "M"
        and e.get("name") == "process_name"
        and str(e.get("args", {}).get("name", "")).startswith(device_prefix)
    }
    count: dict[str, int] = defaultdict(int)
    total: dict[str, float] = defaultdict(float)
    for e in events:
        if e.get("ph") == "X" and e.get("pid") in devices:
            count[e["name"]] += 1
            total[e["name"]] += float(e.get("dur", 0.0))
    rows = [{"name": n, "count": count[n], "total_us": total[n]} for n in total]
    return sorted(rows, key=lambda r: (-r["total_us"], r["name"]))


def process_names(events: list[dict]) -> list[str]:
    """The names of the trace's processes, sorted (to see which are devices)."""
    return sorted(
        {
            str(e.get("args", {}).get("name", ""))
            for e in events
            if e.get("ph") == "M" and e.get("name") == "process_name"
        }
    )


def summarise(directory: str) -> list[dict]:
    """`device_time_by_name` of the newest trace under `directory`.

    Raises:
        FileNotFoundError: no trace there.
        ValueError: the trace is not readable JSON.
    """
    return device_time_by_name(load_events(directory))


def load_events(directory: str) -> list[dict]:
    """The events of the newest trace under `directory`.

    Raises:
        FileNotFoundError: no trace there.
        ValueError: the trace is not readable JSON.
    """
    path = find_trace(directory)
    try:
        with gzip.open(path, "rt") as f:
            trace = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path} is not a readable trace: {e}") from e
    return trace["traceEvents"] if isinstance(trace, dict) else trace


def trace_per_step(directory: str, run: Callable[[], object], steps: int) -> tuple[list, list]:
    """Runs `run()` under the profiler (trace under `directory`), its device time per step.

    Args:
        directory: where the trace goes (keep it out of what a GPU call brings back).
        run: the call to trace; it should block until its work is done.
        steps: how many loop steps the call runs, to divide the counts and times by.

    Returns:
        (`device_time_by_name` rows divided by `steps`, `process_names` of the trace), so a
        trace whose devices are named otherwise still says what it holds.
    """
    with jax.profiler.trace(directory, create_perfetto_trace=True):
        run()
    events = load_events(directory)
    rows = [
        {**r, "count": r["count"] / steps, "total_us": r["total_us"] / steps}
        for r in device_time_by_name(events)
    ]
    return rows, process_names(events)


def format_rows(
    rows: list[dict], top: int, per: int | None = None, unit: str | None = None
) -> list[str]:
    """Text lines: the `top` names by total device time, and all of them together.

    Args:
        rows: `device_time_by_name` rows.
        top: how many names to list.
        per: divide counts and times by this (e.g. the traced minibatch steps), or None.
        unit: what a row's figures are per, for the header (default: from `per`).
    """
    if not rows:
        return ["no device events (a CPU trace has none)"]
    div = per or 1
    unit = unit or (f"per {per}" if per else "in all")
    lines = [f"{'us ' + unit:>14s} {'count':>8s}  kernel"]
    for r in rows[:top]:
        lines.append(f"{r['total_us'] / div:14.2f} {r['count'] / div:8.2f}  {r['name'][:90]}")
    total = sum(r["total_us"] for r in rows)
    n = sum(r["count"] for r in rows)
    lines.append(f"{total / div:14.2f} {n / div:8.2f}  all {len(rows)} names")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("directory", help="a jax.profiler.trace log directory")
    p.add_argument("--top", type=int, default=12)
    p.add_argument("--per", type=int, default=None, help="divide by this many loop steps")
    a = p.parse_args(argv)
    try:
        rows = summarise(a.directory)
    except (FileNotFoundError, ValueError) as e:
        p.error(str(e))
    print("\n".join(format_rows(rows, a.top, a.per)))
    return 0


if __name__ == "__main__":
    main()
