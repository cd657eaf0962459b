"""`dctjax compare-friction`: the command line of `_compare_friction` (its arguments, their
errors and the printed table)."""

from __future__ import annotations

from collections.abc import Callable

from .._output import check_output
from .._simulate import SCENARIOS
from ..hybrid import Smoothed
from . import _compare_friction as cf

HELP = (
    "run the paper's four studies and the clutch shift under the exact and the smoothed "
    "friction law at several speed scales; write friction_bias.json, .md and .png into --out"
)


def _floats(text: str, name: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{name}: expected numbers separated by commas, got {text!r}") from None


def run(args, error: Callable[..., int]) -> int:

    try:
        scales = _floats(args.scales, "--scales")
        width = cf.STATIC_WIDTH if args.static_width is None else float(args.static_width)
        width = None if width == 0 else width
        for v in scales:
            try:
                Smoothed(v, width)
            except ValueError as e:
                raise ValueError(f"--scales/--static-width: {e}") from None
        names = tuple(args.scenarios.split(",")) if args.scenarios else cf.SCENARIO_NAMES
        for n in names:
            if n not in SCENARIOS:
                raise ValueError(f"--scenarios: allowed names {sorted(SCENARIOS)}, got {n!r}")
        check_output(args.out, cf.JOB)  # an unwritable --out is found before the solves
    except (ValueError, OSError) as e:
        return error(e)
    report = cf.friction_bias(scales, names, static_width=width)
    paths = cf.write_friction_bias(report, args.out)
    with open(paths[1]) as f:
        print(f.read())
    failed = [n for n, runs in report["runs"].items() for r in runs.values() if r["status"] != 0]
    if failed:
        return error(f"runs that did not finish: {sorted(set(failed))} ({paths[0]})", 1)
    return 0


def register(sub, error: Callable[..., int]) -> None:
    """Add the `compare-friction` subcommand to the subparsers `sub` of `dctjax`."""
    p = sub.add_parser("compare-friction", help=HELP, description=HELP)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--scales", default="0.1,0.03,0.01,0.003", help="speed scales, rad/s (comma-separated)"
    )
    p.add_argument(
        "--static-width",
        type=float,
        default=None,
        help="the smoothed law's static width (default 20; 0: none, the dynamic capacity only)",
    )
    p.add_argument("--scenarios", help="comma-separated (default: the four studies, clutch-shift)")
    p.set_defaults(func=lambda args: run(args, error))
