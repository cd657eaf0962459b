"""`dctjax optimise`: the command line of `_optimise` (argument parsing and the messages; the job
itself is `_optimise.optimise_shift`)."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from ._optimise import load_study, optimise_shift
from ._optimise_manoeuvre import is_manoeuvre_run, optimise_manoeuvre

HELP = """Optimise the CL1, CL2 and throttle command profiles (knots) and the synchroniser timing
t_sync of a study (synchroniser + shift): projected L-BFGS (or Adam, optax) on an augmented
Lagrangian, gradients through the hybrid solve. While it runs, a checkpoint written after every
step lives in the hidden work folder .NAME.work beside --out (PARENT/NAME), which --resume
continues exactly; once the run completes, --out appears (replacing only an earlier dctjax optimise
output) with optimise.json (history of objective, terms, constraints, multipliers, gradient norms,
seconds; provenance), best_schedule.toml (runs with
`dctjax simulate --scenario STUDY --config best_schedule.toml`), start_schedule.toml, study.toml,
metrics.md (paper schedule, projected start, best) and history.png, overlay.png.

Example:
  dctjax optimise --config optimise/baseline.toml --out out/optimise-baseline
  dctjax optimise --resume out/optimise-baseline        # after an interruption

A study TOML holds `study = "baseline"` (or another study, or "clutch-shift", or a
closed-loop manoeuvre such as "downshift-power-on", whose controller calibration is designed
instead: optimise/downshift.toml),
`parameter_set`, and the tables [design] [objective] [constraints] [optimiser] [robust]
[solver] (every key, its unit and allowed range: optimise/README.md)."""


def run(args, error: Callable[..., int]) -> int:
    out = args.out or args.resume
    if out is None:
        return error("give --out DIR (a new run) or --resume DIR (continue one)")
    if args.resume and args.out and args.resume != args.out:
        return error(
            f"--resume {args.resume} continues in its own folder; --out {args.out} "
            "differs (give one of them)"
        )
    if args.steps is not None and args.steps < 0:
        return error(f"--steps: allowed an integer >= 0, got {args.steps}")
    if args.verify < 0:
        return error(f"--verify: allowed an integer >= 0, got {args.verify}")
    try:
        # A resumed run without --config takes the study saved in its work folder.
        study = load_study(args.config) if args.config else None
        # A closed-loop manoeuvre's study designs its controller (`_optimise_manoeuvre`).
        job = (
            optimise_manoeuvre
            if is_manoeuvre_run(study, out, bool(args.resume))
            else optimise_shift
        )
        record = job(
            study,
            out,
            resume=bool(args.resume),
            steps=args.steps,
            progress=not args.no_progress,
            verify_alignments=args.verify,
            figures=not args.no_figures,
        )
    except FloatingPointError as e:
        return error(e, 1)
    except ValueError as e:
        return error(e)
    except OSError as e:
        return error(f"writing {out} failed: {e}", 1)
    best = record["best"]
    start = record["history"][0]
    print(
        f"stop: {record['stop_reason']} after {record['steps']} steps, "
        f"{record['wall_seconds']:.0f} s; objective {start['objective']:.4f} -> "
        f"{best['objective']:.4f} (step {best['step']}), violation {best['violation']:.2e}"
    )
    print(open(f"{out}/metrics.md").read())
    print(f"wrote {out}/optimise.json, best_schedule.toml, metrics.md, figures")
    return 0


def register(sub, error: Callable[..., int]) -> None:
    """Add the `optimise` subcommand to the subparsers `sub` of `dctjax`."""
    p = sub.add_parser(
        "optimise",
        help="optimise shift pressure profiles and t_sync",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", help="study TOML (default: the baseline study, defaults)")
    p.add_argument("--out", help="output folder (new, empty, or an earlier dctjax optimise output)")
    p.add_argument(
        "--resume",
        metavar="DIR",
        help="continue the unfinished run of the output DIR (its work folder .DIR.work)",
    )
    p.add_argument("--steps", type=int, help="step cap (overrides [optimiser] max_steps)")
    p.add_argument(
        "--verify",
        type=int,
        default=0,
        metavar="N",
        help="re-simulate start and "
        "best over N unseen alignments on the horizon + 0.5 s (exact friction law)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-figures", action="store_true")
    p.set_defaults(func=lambda args: run(args, error))
