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


def read_scalars(logdir) -> dict[str, list[tuple[int, float]]]:
    """Every scalar in a TensorBoard log directory, by tag: [(step, value), ...] in order.
    Event files are TFRecords (length, its CRC, the event, its CRC); read here without
    TensorBoard itself, which is not installed."""
    import pathlib
    import struct

    from tensorboardX.proto import event_pb2

    out: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(pathlib.Path(logdir).glob("events.out.tfevents.*")):
        data, i = path.read_bytes(), 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])
            event = event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
            i += 12 + n + 4
            for v in event.summary.value:
                out.setdefault(v.tag, []).append((event.step, v.simple_value))
    return out


def test_tensorboard_writer_logs_scalars_per_seed_and_their_mean(tmp_path):
    board = logger.TensorBoardWriter(str(tmp_path), seeds=[3, 8])
    board.write({"epoch": 1, "env_steps": 100, "sac/alpha": 0.5, "note": "x", "eval/x": None})
    board.write(
        {
            "epoch": 2,
            "env_steps": 200,
            "sac/alpha": np.float32(0.25),
            "eval/return_mean": np.array([1.0, np.nan]),
            "model/train_loss_per_member": np.ones((2, 7)),  # per member: left out
            "time/epoch": float("nan"),
        }
    )
    board.close()
    got = read_scalars(tmp_path)
    assert got["sac/alpha"] == [(100, 0.5), (200, 0.25)]
    assert got["eval/return_mean/seed_3"] == [(200, 1.0)]
    assert got["eval/return_mean/mean"] == [(200, 1.0)]  # over the finite seeds
    assert "eval/return_mean/seed_8" not in got
    assert not any(t.startswith(("model/", "time/", "note", "epoch", "eval/x")) for t in got)
