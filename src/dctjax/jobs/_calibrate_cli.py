"""`dctjax calibrate`: the command line of `_calibrate` (its arguments, their errors and the
printed summary)."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from ..dct._params import parameter_set
from . import _calibrate as cal

HELP = """Fit parameters to measured experiments (Levenberg-Marquardt, forward-mode Jacobian)
and write calibration.json (estimates, standard errors, correlations, verdicts, provenance),
calibrated.toml (load with `dctjax simulate --config`) and figures into --out, atomically.

Example:
  dctjax calibrate --experiment calibration/examples/clutch_shift.toml:calibration/examples/clutch_shift.csv \\
      --fit driveline.K9 --fit driveline.C9 --tie K11=K9 --tie C10=C9 \\
      --nuisance output_torque:delay,offset --out out/calibration

A scenario TOML holds `scenario = "<name>"`, optional `fit_window = [t0, t1]` (s) and any
overrides (`t_end = 0.8`, `[schedule] ...`). A measured CSV has a header of names with units in
brackets: `time [s], output_torque [N m], theta1_dot [rad/s]`; an MDF4 file (.mf4) is read by
channel name and unit (asammdf; give --channels)."""


def split_experiment(text: str) -> tuple[str, str]:
    """`SCENARIO.toml:MEASURED` -> the two paths (split after `.toml`)."""
    i = text.find(".toml:")
    if i < 0:
        raise ValueError(f"--experiment {text!r}: expected SCENARIO.toml:MEASURED(.csv|.mf4)")
    return text[: i + 5], text[i + 6 :]


def _noise(items) -> dict[str, float]:
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise ValueError(
                f"--noise {item!r}: expected CHANNEL=SIGMA (a number in the channel's unit)"
            ) from None
        if not sep:
            raise ValueError(f"--noise {item!r}: expected CHANNEL=SIGMA")
    return out


def run(args, error: Callable[..., int]) -> int:
    try:
        experiments = [split_experiment(e) for e in args.experiment]
        channels = (
            [c.strip() for c in args.channels.split(",") if c.strip()] if args.channels else None
        )
        params = parameter_set(args.params or "default")
        report = cal.calibrate(
            experiments,
            args.fit,
            args.tie or [],
            args.nuisance or [],
            _noise(args.noise) or None,
            out=args.out,
            channels=channels,
            params=params,
            max_steps=args.max_steps,
            figures=not args.no_figures,
        )
    except cal.CalibrationError as e:
        return error(e, 1)
    except ValueError as e:  # bad input or output folder (OutputError): nothing written
        return error(e)
    except OSError as e:
        return error(f"writing {args.out} failed: {e}", 1)
    print(cal.summary(report))
    print(f"wrote {args.out}/calibration.json and {args.out}/calibrated.toml")
    if not report["converged"]:
        return error(
            'Levenberg-Marquardt did not converge (calibration.json "converged": '
            "false); raise --max-steps or fit fewer parameters",
            1,
        )
    return 0


def register(sub, error: Callable[..., int]) -> None:
    """Add the `calibrate` subcommand to the subparsers `sub` of `dctjax`."""
    p = sub.add_parser(
        "calibrate",
        help="fit parameters to measured experiments",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--experiment",
        action="append",
        required=True,
        metavar="SCENARIO.toml:MEASURED",
        help="an experiment (repeatable)",
    )
    p.add_argument(
        "--fit",
        action="append",
        required=True,
        metavar="NAME[:log|:bounded:LO:HI]",
        help="a parameter to fit, by its --set name (repeatable; log by default)",
    )
    p.add_argument(
        "--tie",
        action="append",
        metavar="NAME=FITTED",
        help="set NAME to FITTED's value (repeatable), e.g. K11=K9",
    )
    p.add_argument(
        "--nuisance",
        action="append",
        metavar="CHANNEL:delay,gain,offset",
        help="sensor parameters fitted per channel (repeatable)",
    )
    p.add_argument(
        "--noise",
        action="append",
        metavar="CHANNEL=SIGMA",
        help="noise level in the channel's unit (default: estimated from the data)",
    )
    p.add_argument(
        "--channels",
        help="comma-separated channels to fit (default: every known "
        "column of the CSV; required for MDF)",
    )
    p.add_argument("--params", help="parameter set to start from (default 'default')")
    p.add_argument(
        "--max-steps",
        type=int,
        default=100,
        help="most Levenberg-Marquardt steps (each ~1-2 s after the compile)",
    )
    p.add_argument("--no-figures", action="store_true")
    p.add_argument(
        "--out",
        default="out/calibration",
        help="output folder (replaced atomically if it holds an earlier output)",
    )
    p.set_defaults(func=lambda args: run(args, error))
