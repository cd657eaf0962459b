"""`dctjax montecarlo`: the command line of `_montecarlo` (its arguments, their errors and the
printed summary)."""

from __future__ import annotations

import json
from collections.abc import Callable

from .._output import OutputError
from ..dct._params import parameter_set
from . import _montecarlo as mc
from ._montecarlo_manoeuvre import MANOEUVRE_SCENARIOS, manoeuvre_monte_carlo

HELP = (
    "Monte-Carlo of a synchroniser study over the chamfer alignment: per-sample table, "
    "summary.json, figures"
)


def _manoeuvre_brief(s: dict) -> dict:
    """The printed part of a manoeuvre Monte-Carlo's summary `s`."""
    brief = {k: s[k] for k in ("n", "solver_ok", "stalled", "clash")}
    brief["metrics"] = {
        k: {q: v.get(q) for q in ("mean", "q05", "q95", "max")} for k, v in s["metrics"].items()
    }
    return brief


def _study_brief(s: dict) -> dict:
    """The printed part of a synchroniser study Monte-Carlo's summary `s`."""
    return {
        "n": s["n"],
        "solver_ok": s["solver_ok"],
        "non_finite_metric_values": s["non_finite"]["total"],
        "samples_with_non_finite_metrics": s["non_finite"]["samples"],
        "sync_engagement_s": s["metrics"].get("sync_engagement_s", {}),
        "probabilities": {k: round(v["p"], 6) for k, v in s["probabilities"].items()},
    }


def run(args, error: Callable[..., int]) -> int:
    """`dctjax montecarlo`: a synchroniser study (`_montecarlo`), or with `--study MANOEUVRE`
    the whole run of each sample and its comfort metrics (`_montecarlo_manoeuvre`)."""
    manoeuvre = args.study in MANOEUVRE_SCENARIOS
    if manoeuvre and (args.horizon != "engagement" or args.cold_start):
        return error(
            f"--horizon and --cold-start apply to the synchroniser studies; a manoeuvre "
            f"({args.study}) always runs whole from t = 0"
        )
    try:
        given = {
            "vary": mc.parse_vary(args.vary or []),
            "seed": args.seed,
            "chunk_size": args.chunk,
            "sampler": args.sampler,
            "params": parameter_set(args.params or "default"),
            "out": args.out,
            "progress": not args.no_progress,
        }
        if manoeuvre:
            _, s = manoeuvre_monte_carlo(args.study, args.n, **given)
        else:
            result = mc.monte_carlo(
                args.study,
                args.n,
                horizon=args.horizon,
                warm_start=not args.cold_start,
                **given,
            )
    except (OutputError, ValueError) as e:
        return error(e)
    except OSError as e:
        return error(f"writing {args.out} failed: {e}", 1)
    if manoeuvre:
        brief = _manoeuvre_brief(s)
    elif not result.complete:
        print(f"this process finished its chunks; {args.out} waits for the others")
        return 0
    else:
        s = result.summary
        brief = _study_brief(s)
    print(json.dumps(brief, indent=2))
    if s["solver_ok"] < s["n"]:
        return error(
            f"{s['n'] - s['solver_ok']} of {s['n']} solves did not finish "
            f"(column status in {args.out}/samples.csv)",
            1,
        )
    return 0


def register(sub, error: Callable[..., int], params_help: str) -> None:
    """Add the `montecarlo` subcommand to the subparsers `sub` of `dctjax`."""
    p = sub.add_parser("montecarlo", help=HELP, description=HELP)
    p.add_argument(
        "--study",
        default="baseline",
        help="one of the paper's studies, or a manoeuvre ("
        + ", ".join(MANOEUVRE_SCENARIOS)
        + "; --vary friction=DIST scales both clutches' friction coefficients)",
    )
    p.add_argument("--n", type=int, default=1024, help="number of samples")
    p.add_argument(
        "--out",
        required=True,
        help="output folder, written when every sample is done; an interrupted run keeps its "
        "chunks in the hidden .NAME.work beside it, and the same command resumes it",
    )
    p.add_argument(
        "--vary",
        action="append",
        metavar="NAME=DIST",
        help="also sample a parameter: normal(mean,std) or uniform(a,b) (repeatable)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk", type=int, default=256, help="samples per compiled batch")
    p.add_argument("--sampler", default="sobol", help="sobol, kronecker or random")
    p.add_argument(
        "--horizon",
        default="engagement",
        help="engagement (to 0.2 s after the "
        "solenoid command) or full (the whole study with the shift)",
    )
    p.add_argument("--params", help=params_help)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--cold-start",
        action="store_true",
        help="run every sample from t = 0, not from the shared state at the solenoid command",
    )
    p.set_defaults(func=lambda args: run(args, error))
