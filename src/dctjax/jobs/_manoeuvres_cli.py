"""`dctjax manoeuvres`: the command line of `_manoeuvres` (argument parsing and the run)."""

from __future__ import annotations

from collections.abc import Callable

from .._output import OutputFolder
from .._simulate import SHIFT_SCENARIOS
from ._manoeuvres import JOB, check_names, table_markdown, write_manoeuvres

HELP = (
    "run every manoeuvre of the paper's 3/4 model (the four shift types under closed-loop "
    "control, tip-in/out, launch in 3rd) and write a metrics table and a figure each into --out"
)


def run(args, error: Callable[..., int]) -> int:
    try:
        names = check_names(args.only.split(",")) if args.only else SHIFT_SCENARIOS
        OutputFolder(args.out, JOB).discard()  # an unwritable --out is found before the solves
    except (ValueError, OSError) as e:
        return error(e)
    runs = write_manoeuvres(args.out, names)
    print(table_markdown(runs))
    failed = [n for n, (_, _, m) in runs.items() if m["status"] != "ok"]
    if failed:
        return error(f"manoeuvres that did not finish: {failed} ({args.out})", 1)
    return 0


def register(sub, error: Callable[..., int]) -> None:
    """Add the `manoeuvres` subcommand to the subparsers `sub` of `dctjax`."""
    p = sub.add_parser("manoeuvres", help=HELP, description=HELP)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--only", help="comma-separated manoeuvres (default: all)")
    p.set_defaults(func=lambda args: run(args, error))
