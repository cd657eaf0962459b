"""What the benchmark scripts share: the best-of time of a call that has already compiled, and
the results file written atomically (an interrupted run leaves the previous one intact)."""

from __future__ import annotations

import json
import time

import jax

from dctjax._output import replace_file


def best_time(f, *args, repeat: int = 3) -> float:
    """Best of `repeat` calls (s) of `f(*args)`, each waited for (`jax.block_until_ready`);
    `f` has already run once (its compile run)."""
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t)
    return best


def write_results(path: str, res, indent: int = 1, **dump) -> None:
    """Write `res` as JSON (`json.dump` with `indent` and the options `dump`) to `path`,
    atomically."""

    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(res, f, indent=indent, **dump)

    replace_file(path, write)
