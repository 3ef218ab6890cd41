"""`python -m scripts.plot_curves`: learning curves from run directories' metrics.jsonl.

Each run (an `mbpo-train` or `scripts.plan` output directory, or a metrics.jsonl file) becomes
one line: the mean over seeds of `eval/return_mean` against `env_steps`, with a band of one
standard deviation across seeds. Records without an evaluation are skipped.

    python -m scripts.plot_curves runs/hopper runs/pets_ohob --out curves.png
    python -m scripts.plot_curves runs/hopper --summary        # the table only, no figure
    python -m scripts.plot_curves runs/hopper --summary --timing   # and where the time went
    python -m scripts.plot_curves runs/hopper --summary --evals    # and every evaluation
    python -m scripts.plot_curves runs/hopper --summary --fit-cost # what the fits cost
    python -m scripts.plot_curves runs/hopper --summary --metric model/train_loss

`--timing` adds a wall-clock table per run from the records' `time/*` fields: compile, the
epochs, the evaluations, their total, the mean epoch in the first and last quarter of the
epochs run (the fits grow with D_env), and the model fit's epochs in those quarters.

`--fit-cost` splits the learning epochs' wall-clock by least squares into a fixed part, a
cost per model-fit minibatch step and a cost per rollout step (the columns [1, minibatch
steps, rollout length]). An epoch's minibatch steps are its fits x the slowest seed's mean
fit epochs x ceil(num_train / batch_size), with `batch_size` from the run's config.json: the
seed-vmapped fit runs every seed until the last has stopped, and the per-fit epoch counts
are not recorded, so the slowest seed's mean stands in for each fit's slowest seed.

`--metric KEY` (repeatable) adds a row per run and key: the mean of a logged per-seed metric
(`model/train_loss`, `rollout/terminated`, ...) over the seeds and over each quarter of the
epochs that logged it, so two runs' training diagnostics compare at a glance. Null entries
(a seed's epoch without a fit, say) are left out of the means.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np


def read_records(path: str) -> list[dict]:
    """Reads one run's metrics.jsonl records.

    Args:
        path: a run directory holding metrics.jsonl, or the file itself.

    Raises:
        FileNotFoundError: no metrics.jsonl at `path`.
        ValueError: a malformed line (its number named).
    """
    file = os.path.join(path, "metrics.jsonl") if os.path.isdir(path) else path
    if not os.path.isfile(file):
        raise FileNotFoundError(f"{path}: no metrics.jsonl")
    records = []
    with open(file) as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{file}:{number}: not JSON ({e.msg})") from e
    return records


def load_curve(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Reads one run's evaluation curve.

    Args:
        path: a run directory holding metrics.jsonl, or the file itself.

    Returns:
        (steps, returns): steps [T] of the evaluated epochs, returns [T, S] per seed.

    Raises:
        FileNotFoundError: no metrics.jsonl at `path`.
        ValueError: the file holds no evaluation record or a malformed line (its number named).
    """
    evaluated = [r for r in read_records(path) if "eval/return_mean" in r]
    if not evaluated:
        raise ValueError(f"{path}: no evaluation records (eval/return_mean)")
    steps = np.asarray([r["env_steps"] for r in evaluated])
    returns = [np.atleast_1d(np.asarray(r["eval/return_mean"], float)) for r in evaluated]
    return steps, np.stack(returns)


def summary(label: str, steps: np.ndarray, returns: np.ndarray) -> str:
    """One Markdown table row: the run, its last evaluation and its best seed-mean."""
    mean = returns.mean(axis=1)
    best = int(np.argmax(mean))
    return (
        f"| {label} | {steps[-1]} | {mean[-1]:.1f} +- {returns[-1].std():.1f} "
        f"| {returns.shape[1]} | {mean[best]:.1f} at {steps[best]} |"
    )


def evaluations(
    label: str, steps: np.ndarray, returns: np.ndarray, lengths: np.ndarray
) -> list[str]:
    """Markdown rows, one per evaluation: each seed's return, the mean +- std over seeds, and
    each seed's mean episode length.

    Args:
        label: the run's name in the table.
        steps: [T] env steps of the evaluations.
        returns: [T, S] each seed's mean evaluation return.
        lengths: [T, S] each seed's mean episode length, NaN where a record has none (runs
            before `eval/length_mean` was logged; `eval_lengths`).
    """
    return [
        f"| {label} | {step} | {', '.join(f'{x:.1f}' for x in row)} "
        f"| {row.mean():.1f} +- {row.std():.1f} "
        f"| {', '.join('-' if np.isnan(x) else f'{x:.0f}' for x in length)} |"
        for step, row, length in zip(steps, returns, lengths, strict=True)
    ]


def eval_lengths(records: list[dict], seeds: int) -> np.ndarray:
    """Each evaluation's mean episode length per seed, [T, seeds], NaN where not recorded.

    T counts the records with `eval/return_mean`, as `load_curve` does, which has already
    refused a run without any.
    """
    rows = []
    for r in records:
        if "eval/return_mean" not in r:
            continue
        length = r.get("eval/length_mean")
        rows.append(np.full(seeds, np.nan) if length is None else np.atleast_1d(length))
    return np.stack(rows).astype(float)


def timing(label: str, records: list[dict]) -> str:
    """One Markdown row of where a run's wall-clock went (seconds; see the module docstring).

    Raises:
        ValueError: no record carries `time/epoch`.
    """
    epochs = [r for r in records if "time/epoch" in r]
    if not epochs:
        raise ValueError(f"{label}: no records with time/epoch")
    compile_s = sum(r.get("time/compile", 0.0) for r in records)
    epoch_s = float(sum(r["time/epoch"] for r in epochs))
    eval_s = float(sum(r.get("time/eval", 0.0) for r in records))
    q = max(1, len(epochs) // 4)

    def quarter(rs: list[dict]) -> str:
        secs = np.mean([r["time/epoch"] for r in rs])
        # epochs without a fit (the exploration ones) hold null fit metrics
        fits = [np.mean(r["model/epochs"]) for r in rs if None not in r.get("model/epochs", [None])]
        return f"{secs:.2f}" + (f" ({np.mean(fits):.1f})" if fits else "")

    return (
        f"| {label} | {len(epochs)} | {epochs[-1].get('env_steps', '')} | {compile_s:.1f} "
        f"| {epoch_s:.1f} | {eval_s:.1f} | {compile_s + epoch_s + eval_s:.1f} "
        f"| {quarter(epochs[:q])} | {quarter(epochs[-q:])} |"
    )


def fit_steps(record: dict, batch_size: int) -> float | None:
    """Model-fit minibatch steps of one epoch record (see `--fit-cost`); None without a fit.

    Records with `model/loop_steps` (the mean over the epoch's fits of the steps each fit's
    compiled loop ran) give fits x that, exact. Older records give an estimate, fits x the
    largest seed's mean fit epochs x the minibatches of the mean rows: exact where the
    epoch's fits ran alike, short where the seeds' slowest changes between fits (each fit's
    loops run its own slowest seed's epochs), and off by up to a minibatch an epoch where
    the fits' rows straddle a minibatch boundary.
    """
    epochs = record.get("model/epochs", [None])
    if None in epochs or not any(record.get("model/fits", [0])):
        return None
    fits = max(record["model/fits"])
    loop = record.get("model/loop_steps")
    if loop is not None and None not in loop:
        return float(round(fits * max(loop)))
    rows = max(record["model/num_train"])
    return float(fits * max(epochs) * np.ceil(rows / batch_size))


def fit_cost(label: str, records: list[dict], batch_size: int) -> str:
    """One Markdown row of the least-squares split of the learning epochs' wall-clock.

    Columns: epochs used, fixed s, ms per fit minibatch step, ms per rollout step, the mean
    epoch and its fitted fit part in the last quarter of those epochs, and the mean absolute
    residual (s).

    Raises:
        ValueError: fewer than four epochs with a fit, `time/epoch` and `rollout/length`.
    """
    rows = []
    for r in records:
        steps = fit_steps(r, batch_size)
        k = r.get("rollout/length", [None])
        if steps is None or None in k or "time/epoch" not in r:
            continue
        rows.append((steps, max(k), r["time/epoch"]))
    if len(rows) < 4:
        raise ValueError(f"{label}: {len(rows)} learning epochs with fit metrics, need 4")
    a = np.asarray(rows, float)
    design = np.column_stack([np.ones(len(a)), a[:, 0], a[:, 1]])
    coef, *_ = np.linalg.lstsq(design, a[:, 2], rcond=None)
    residual = np.mean(np.abs(design @ coef - a[:, 2]))
    last = a[-max(1, len(a) // 4) :]
    return (
        f"| {label} | {len(a)} | {coef[0]:.2f} | {1e3 * coef[1]:.3f} | {1e3 * coef[2]:.1f} "
        f"| {last[:, 2].mean():.2f} | {coef[1] * last[:, 0].mean():.2f} | {residual:.2f} |"
    )


def metric_quarters(label: str, records: list[dict], key: str) -> str:
    """One Markdown row: `key`'s mean over seeds and epochs in each quarter of the epochs that
    logged it (see `--metric`).

    Raises:
        ValueError: fewer than four records carry a value of `key`.
    """
    values = []
    for r in records:
        seeds = [v for v in np.atleast_1d(r.get(key, [])).tolist() if v is not None]
        if seeds:
            values.append(np.mean(seeds))
    if len(values) < 4:
        raise ValueError(f"{label}: {len(values)} records with {key}, need 4")
    means = [float(np.mean(q)) for q in np.array_split(np.asarray(values, float), 4)]
    return f"| {label} | {key} | {len(values)} | " + " | ".join(f"{m:.4g}" for m in means) + " |"


def run_batch_size(path: str) -> int:
    """The ensemble's minibatch size from the config.json beside a run's metrics.jsonl.

    Raises:
        ValueError: config.json is missing, corrupt or not an MBPO configuration.
    """
    # read as `mbpo-train --resume` does; imported here since they load JAX
    from mbpo_jax.checkpoint import CheckpointError, read_config
    from mbpo_jax.config import MBPOConfig

    folder = path if os.path.isdir(path) else os.path.dirname(path)
    try:
        saved = read_config(folder)
    except CheckpointError as e:
        raise ValueError(f"{e} (the fit's batch size)") from e
    saved.pop("run", None)
    return MBPOConfig.from_dict(saved).ensemble.batch_size


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="plot_curves", description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run directories or metrics.jsonl files")
    p.add_argument("--labels", nargs="+", help="legend labels (default: the paths)")
    p.add_argument("--out", default="curves.png", help="figure file (png, pdf, svg)")
    p.add_argument("--title", default="")
    p.add_argument("--summary", action="store_true", help="print the table only")
    p.add_argument("--timing", action="store_true", help="add the wall-clock table")
    p.add_argument("--evals", action="store_true", help="add every evaluation, seed by seed")
    p.add_argument(
        "--fit-cost", action="store_true", help="add the least-squares split of epoch time"
    )
    p.add_argument(
        "--metric",
        action="append",
        default=[],
        metavar="KEY",
        help="add a logged metric's quarter means, e.g. model/train_loss (repeatable)",
    )
    args = p.parse_args(argv)
    labels = args.labels or args.runs
    if len(labels) != len(args.runs):
        p.error(f"{len(labels)} labels for {len(args.runs)} runs")
    try:
        curves = [load_curve(r) for r in args.runs]
    except (OSError, ValueError) as e:
        print(f"plot_curves: {e}", file=sys.stderr)
        return 2
    print("| run | env steps | last eval return (mean +- std over seeds) | seeds | best mean |")
    print("|---|---|---|---|---|")
    for label, (steps, returns) in zip(labels, curves, strict=True):
        print(summary(label, steps, returns))
    if args.evals:
        print()
        print(
            "| run | env steps | eval return per seed | mean +- std over seeds "
            "| episode length per seed |"
        )
        print("|---|---|---|---|---|")
        for label, run, (steps, returns) in zip(labels, args.runs, curves, strict=True):
            lengths = eval_lengths(read_records(run), returns.shape[1])
            print("\n".join(evaluations(label, steps, returns, lengths)))
    tables = [
        (
            args.timing,
            "run | epochs | env steps | compile s | epochs s | evals s | total s "
            "| s/epoch, first quarter (fit epochs) | last quarter (fit epochs)",
            lambda label, run: timing(label, read_records(run)),
        ),
        (
            args.fit_cost,
            "run | learning epochs | fixed s | ms per fit step | ms per rollout step "
            "| last quarter s/epoch | of it fits s | mean abs residual s",
            lambda label, run: fit_cost(label, read_records(run), run_batch_size(run)),
        ),
        (
            bool(args.metric),
            "run | metric | epochs | first quarter | second | third | last quarter",
            lambda label, run: "\n".join(
                metric_quarters(label, read_records(run), key) for key in args.metric
            ),
        ),
    ]
    for wanted, header, row in tables:
        if not wanted:
            continue
        print()
        print(f"| {header} |")
        print("|" + "---|" * (header.count("|") + 1))
        try:
            for label, run in zip(labels, args.runs, strict=True):
                print(row(label, run))
        except (OSError, ValueError) as e:
            print(f"plot_curves: {e}", file=sys.stderr)
            return 2
    if args.summary:
        return 0

    import matplotlib

    matplotlib.use("Agg")  # files only; no display on servers
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, (steps, returns) in zip(labels, curves, strict=True):
        mean, std = returns.mean(axis=1), returns.std(axis=1)
        ax.plot(steps, mean, label=f"{label} ({returns.shape[1]} seeds)")
        ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel("environment steps (per seed)")
    ax.set_ylabel("evaluation return")
    ax.set_title(args.title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"plot_curves: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
