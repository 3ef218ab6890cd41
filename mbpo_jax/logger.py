"""Run outputs: `metrics.jsonl` (one JSON object per epoch) and benchmark result files."""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import math
import os
import platform
import sys
import time
from typing import Any

import numpy as np


def to_jsonable(x: Any) -> Any:
    """Arrays to (nested) lists of floats; NaN/inf to None, which JSON can represent. Walks
    dicts, lists and tuples of mixed values; strings, ints, bools and None stay as they are."""
    if isinstance(x, dict):
        return {k: to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, (str, bool, int)) or x is None:
        return x
    arr = np.asarray(x)
    if arr.dtype.kind in "fc":
        arr = arr.astype(np.float64)
        out = arr.tolist()
        return _clean(out)
    return arr.tolist()


def _clean(v: Any) -> Any:
    if isinstance(v, list):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


class JsonlWriter:
    """Appends one JSON line per record; flushed every line so a crash loses nothing written."""

    def __init__(self, path: str, append: bool = False):
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self._f = open(path, "a" if append else "w")  # noqa: SIM115 - closed in close()

    def write(self, record: dict[str, Any]) -> None:
        self._f.write(json.dumps(to_jsonable(record), sort_keys=True) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> JsonlWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class TensorBoardWriter:
    """The same records as TensorBoard scalars (tensorboardX, which Brax already needs), to
    watch a run while it trains: `tensorboard --logdir RUN/tensorboard`.

    Each numeric field becomes a scalar at step `record["env_steps"]`. A per-seed field (one
    value per seed) becomes `FIELD/seed_N` for each seed N and `FIELD/mean` over the finite
    ones; wider arrays (per member) and non-finite values are left out.
    """

    def __init__(self, logdir: str, seeds: list[int]):
        from tensorboardX import SummaryWriter

        self.seeds = list(seeds)
        self._w = SummaryWriter(logdir=logdir, flush_secs=10)

    def write(self, record: dict[str, Any]) -> None:
        step = int(record["env_steps"])
        for key, value in record.items():
            if key in ("epoch", "env_steps") or isinstance(value, (str, bool)) or value is None:
                continue
            arr = np.asarray(value, dtype=np.float64)
            if arr.ndim == 0:
                if math.isfinite(arr):
                    self._w.add_scalar(key, float(arr), step)
            elif arr.shape == (len(self.seeds),):
                for seed, v in zip(self.seeds, arr, strict=True):
                    if math.isfinite(v):
                        self._w.add_scalar(f"{key}/seed_{seed}", float(v), step)
                if np.isfinite(arr).any():
                    self._w.add_scalar(f"{key}/mean", float(np.nanmean(arr)), step)
        self._w.flush()

    def close(self) -> None:
        self._w.close()


def read_jsonl(path: str) -> list[dict[str, Any]]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


# the libraries whose releases change a benchmark's figures (MuJoCo 4.2.0 rewrote MJX's solver)
VERSIONED = ("jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "brax")


def library_versions() -> dict[str, str | None]:
    """The installed version of each of `VERSIONED`, None where a package is absent."""
    out: dict[str, str | None] = {}
    for name in VERSIONED:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def run_metadata(args: argparse.Namespace | None = None) -> dict[str, Any]:
    """Where and how a benchmark ran: date, device, host, jax and library versions, command
    line, arguments."""
    import jax  # late: reading metrics files must not need a backend

    device = jax.devices()[0]
    meta = {
        "date": time.strftime("%Y-%m-%d"),
        "device": f"{device.platform} {getattr(device, 'device_kind', '')}",
        "host": platform.node(),
        "jax": jax.__version__,
        "versions": library_versions(),
        "command": " ".join(sys.argv),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    if args is not None:
        meta["args"] = vars(args)
    return meta


def write_results(path: str, rows: Any, args: argparse.Namespace | None = None) -> None:
    """Writes a benchmark's rows as `{"meta": run_metadata(args), "rows": rows}` JSON."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    payload = {"meta": run_metadata(args), "rows": to_jsonable(rows)}
    with open(path, "w") as f:
        json.dump(payload, f, indent=2, default=str)


def peak_memory_gib() -> float | None:
    """The device allocator's peak so far (GiB), where the backend reports it (GPU, not CPU)."""
    import jax

    stats = jax.local_devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**30
