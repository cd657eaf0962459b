"""`dctjax manoeuvres`: the command line of `_manoeuvres` (argument parsing and the run)."""

from __future__ import annotations

from collections.abc import Callable

from .._output import OutputFolder
from .._simulate import SHIFT_SCENARIOS
from ..analysis._gearbox_manoeuvres import GEARBOX_SCENARIOS
from ._manoeuvres import JOB, check_names, table_markdown, write_manoeuvres

HELP = (
    "run every manoeuvre of the paper's 3/4 model (the four shift types under closed-loop "
    "control, tip-in/out, launch in 3rd), or with --gearbox those of the six-speed gearbox, and "
    "write a metrics table and a figure each into --out"
)


def run(args, error: Callable[..., int]) -> int:
    try:
        default = tuple(GEARBOX_SCENARIOS) if args.gearbox else SHIFT_SCENARIOS
        names = check_names(args.only.split(",")) if args.only else default
        OutputFolder(args.out, JOB).discard()  # an unwritable --out is found before the solves
    except (ValueError, OSError) as e:
        return error(e)
    runs = write_manoeuvres(args.out, names)
    print(table_markdown(runs))
    failed = [n for n, (_, _, m, _) in runs.items() if m["status"] != "ok"]
    if failed:
        return error(f"manoeuvres that did not finish: {failed} ({args.out})", 1)
    return 0


def register(sub, error: Callable[..., int]) -> None:
    """Add the `manoeuvres` subcommand to the subparsers `sub` of `dctjax`."""
    p = sub.add_parser("manoeuvres", help=HELP, description=HELP)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--only", help="comma-separated manoeuvres (default: all of the model)")
    p.add_argument(
        "--gearbox",
        action="store_true",
        help="run the six-speed gearbox's manoeuvres (downshifts, coast shifts, skip 6-3, "
        "launch in 1st) instead of the paper model's",
    )
    p.set_defaults(func=lambda args: run(args, error))
