"""mbpo_jax.logger: JSONL metrics and benchmark result files."""

import argparse
import json

import numpy as np

from mbpo_jax import logger


def test_jsonl_round_trip_turns_nan_into_null(tmp_path):
    path = tmp_path / "m.jsonl"
    with logger.JsonlWriter(str(path)) as w:
        w.write({"a": np.float32(1.5), "b": np.array([np.nan, 2.0])})
    assert logger.read_jsonl(str(path)) == [{"a": 1.5, "b": [None, 2.0]}]


def test_write_results_records_where_and_how(tmp_path):
    path = tmp_path / "sub" / "r.json"
    rows = [{"impl": "project", "us": np.float64(93.7), "nan": float("nan"), "n": 8}]
    logger.write_results(str(path), rows, argparse.Namespace(seeds=[1, 8]))
    out = json.loads(path.read_text())
    assert out["rows"] == [{"impl": "project", "us": 93.7, "nan": None, "n": 8}]
    meta = out["meta"]
    assert meta["args"] == {"seeds": [1, 8]}
    assert meta["device"].startswith("cpu") and meta["jax"] and len(meta["date"]) == 10


def test_results_record_the_library_versions_the_figures_depend_on(tmp_path, monkeypatch):
    import jaxlib
    import mujoco

    path = tmp_path / "r.json"
    logger.write_results(str(path), [])
    versions = json.loads(path.read_text())["meta"]["versions"]
    # the modules' own version strings, not the installer's metadata that the logger reads
    assert versions["mujoco"] == mujoco.__version__
    assert versions["jaxlib"] == jaxlib.__version__
    assert set(versions) == set(logger.VERSIONED)
    monkeypatch.setattr(logger, "VERSIONED", ("mujoco", "no-such-package-mbpo"))
    assert logger.library_versions() == {
        "mujoco": mujoco.__version__,
        "no-such-package-mbpo": None,
    }
