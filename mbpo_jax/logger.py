"""Run outputs: `metrics.jsonl` (one JSON object per epoch) and a console progress bar."""

from __future__ import annotations

import json
import math
import os
from typing import Any

import numpy as np


def to_jsonable(x: Any) -> Any:
    """Arrays to (nested) lists of floats; NaN/inf to None, which JSON can represent."""
    if isinstance(x, dict):
        return {k: to_jsonable(v) for k, v in x.items()}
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


def read_jsonl(path: str) -> list[dict[str, Any]]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]
