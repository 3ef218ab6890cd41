"""The command-line tools (`mbpo-train`, `mbpo-eval`, `mbpo-plan`) and their shared entry."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence


def run_cli(
    prog: str,
    parser: argparse.ArgumentParser,
    run: Callable[[argparse.Namespace], int],
    argv: Sequence[str] | None,
) -> int:
    """Parses `argv` and calls `run`; bad input (a configuration error, a missing or corrupt
    checkpoint) is one clear line on stderr and exit status 2, not a traceback from inside JAX.
    """
    from mbpo_jax.checkpoint import CheckpointError

    args = parser.parse_args(argv)
    try:
        return run(args)
    except (ValueError, TypeError, CheckpointError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
