"""Command line of dctjax: one subcommand a job (`dctjax --help` lists them, `dctjax COMMAND
--help` gives a job's options)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings

import jax
import numpy as np

from ._output import (
    OutputContainer,
    OutputError,
    check_output,
    check_writable_folder,
    recorded_command,
    strict_json,
)
from ._overrides import parse_assignment, toml_overrides, with_overrides
from ._parameter import parameter_table
from ._simulate import SCENARIOS, simulate
from .analysis._gearbox_manoeuvres import GEARBOX_SCENARIOS
from .analysis._gearbox_runs import gearbox_modes
from .analysis._modes import damping_ratios, natural_frequencies
from .analysis._report import run_and_write
from .analysis._reproduce import PARAMETER_SET_FOLDERS, owned_entries, reproduce
from .dct._friction import friction_laws
from .dct._params import Params, parameter_set
from .dct._reduction import ModelReduction, reduction
from .dct._six_speed import named_gearbox
from .hybrid import SimulationError
from .jobs._calibrate_cli import register as register_calibrate
from .jobs._compare_friction_cli import register as register_compare_friction
from .jobs._drive_cli import register as register_drive
from .jobs._manoeuvres_cli import register as register_manoeuvres
from .jobs._montecarlo_cli import register as register_montecarlo
from .jobs._optimise import profile_scenario
from .jobs._optimise_cli import register as register_optimise


def _print_summary(metrics: dict) -> None:
    clean, _ = strict_json({k: v for k, v in metrics.items() if not isinstance(v, (list, dict))})
    print(json.dumps(clean, indent=2))


def _error(message: object, status: int = 2) -> int:
    """Report a user error on stderr (no traceback) and return the exit status."""
    print(f"error: {message}", file=sys.stderr)
    return status


def _solve_status(metrics: dict, out: str) -> int:
    """0 for a finished solve; otherwise say so on stderr and return 1."""
    if metrics["status"] == "ok":
        return 0
    if not metrics.get("written", True):
        return _error(
            f"the solve did not finish: {metrics['status']}. {out} keeps its earlier "
            "output (a run that did not finish does not replace it; give a new --out to "
            "keep this run's record).",
            1,
        )
    return _error(
        f"the solve did not finish: {metrics['status']}. {out} holds the run up to "
        'there (metrics.json "status").',
        1,
    )


def _run(args) -> int:
    gearbox = args.scenario in GEARBOX_SCENARIOS
    if args.scenario not in SCENARIOS and not gearbox:
        names = sorted(SCENARIOS) + sorted(GEARBOX_SCENARIOS)
        return _error(f"--scenario: allowed names {names}, got {args.scenario!r}")
    if args.out is None:
        args.out = os.path.join("out", args.scenario)
    overrides, origins = {}, {}
    try:
        set_name = args.params
        if args.config:
            overrides, origins = toml_overrides(args.config)
            # A TOML file may name its parameter set; --params on the command line wins.
            from_file = overrides.pop("parameter_set", None)
            origin = origins.pop("parameter_set", args.config)
            if from_file is not None and not isinstance(from_file, str):
                raise ValueError(f"{origin}: parameter_set must be a string, got {from_file!r}")
            if set_name is None:
                set_name = from_file
        for item in args.set or []:
            name, value = parse_assignment(item)
            overrides.pop(name, None)  # re-inserted last: a --set wins over the file
            overrides[name] = value
            origins[name] = f"--set {item}"
        # Every value applied, then validated together (their order does not matter).
        if gearbox:
            # A gearbox manoeuvre's parameters are its shift's on the paper's slots.
            if set_name is not None:
                raise ValueError(
                    f"--params: scenario {args.scenario} runs on the six-speed gearbox's "
                    f"parameters; a parameter set ({set_name!r}) does not apply to it"
                )
            scenario, base = GEARBOX_SCENARIOS[args.scenario]()
        else:
            base = parameter_set(set_name or "default")
            scenario = SCENARIOS[args.scenario]()
        # Knot profiles in the file make the schedule a ProfileSchedule.
        scenario = profile_scenario(scenario, overrides)
        params, scenario = with_overrides(base, scenario, overrides, origins)
        friction = friction_laws(args.friction)
        model = _model_reduction(args, params)
        check_output(args.out, "simulate")  # an unwritable --out is found before the solve
    except ValueError as e:
        return _error(e)
    keep: dict | None = {} if args.profile else None
    try:
        metrics = run_and_write(
            scenario,
            params,
            args.out,
            keep,
            overrides=overrides,
            friction=friction,
            reduction=model,
        )
    except OutputError as e:
        return _error(e)
    except OSError as e:
        return _error(f"writing {args.out} failed: {e}", 1)
    _print_summary(metrics)
    if keep is not None:
        _print_profile(keep["result"], scenario, params, friction, model)
    return _solve_status(metrics, args.out)


def _model_reduction(args, params):
    """The `ModelReduction` of --model, --rigid and --reduce-above-hz (None: the full model);
    ValueError naming the option."""
    try:
        base = reduction(args.model) if args.model else ModelReduction()
    except ValueError as e:
        raise ValueError(f"--model: {e}") from None
    rigid = tuple(r.strip() for r in (args.rigid or "").split(",") if r.strip())
    cut = args.reduce_above_hz if args.reduce_above_hz is not None else base.reduce_above_hz
    try:
        model = ModelReduction(rigid=tuple(dict.fromkeys(base.rigid + rigid)), reduce_above_hz=cut)
    except ValueError as e:
        raise ValueError(f"--rigid/--reduce-above-hz: {e}") from None
    return ModelReduction(rigid=model.shafts(params)) if model.rigid or cut else None


def _print_profile(result, scenario, params, friction=None, model=None) -> None:
    """The run's step profile, with the time of a second (compiled) forward solve."""
    start = time.perf_counter()
    jax.block_until_ready(
        simulate(scenario, params, check=False, friction=friction, reduction=model)
    )
    print(result.step_profile(time.perf_counter() - start).table())


def _parameter_set(args):
    try:
        return parameter_set(args.params or "default")
    except ValueError as e:
        print(f"error: --params: {e}", file=sys.stderr)
        return None


def _print_modes(as_json: bool, record: dict, heading: str, freq, zeta) -> int:
    """Print the modes `freq` (Hz) and `zeta` (damping ratios, NaN for none) of a model: one
    JSON line of `record` with `frequencies_hz` and `damping_ratios` (null for none), or
    `heading` and a table of the modes. Returns 0."""
    freq = [float(f) for f in freq]
    zeta = [None if not np.isfinite(z) else float(z) for z in zeta]
    if as_json:
        print(json.dumps(record | {"frequencies_hz": freq, "damping_ratios": zeta}))
        return 0
    print(heading)
    print(f"{'mode':>4}  {'frequency (Hz)':>14}  {'damping ratio':>13}")
    for i, (f, z) in enumerate(zip(freq, zeta, strict=True), 1):
        shown = "-" if z is None else f"{z:.4f}"
        print(f"{i:>4}  {f:>14.3f}  {shown:>13}" + ("  (rigid body)" if f == 0 else ""))
    return 0


def _gearbox_modes(args) -> int:
    if args.state is not None:
        print("error: --state: not with --gearbox (give --engaged and --clutch)", file=sys.stderr)
        return 2
    clutches = tuple(c for c in (args.clutch or "").split(",") if c)
    engaged = tuple(g for g in (args.engaged or "").split(",") if g)
    try:
        gb = named_gearbox(args.gearbox)
        freq, zeta, dof = gearbox_modes(gb, clutches, engaged)
    except ValueError as e:
        return _error(f"--gearbox {args.gearbox}: {e}")
    return _print_modes(
        args.json,
        {"gearbox": gb.name, "clutches": list(clutches), "engaged": list(engaged), "dof": dof},
        f"gearbox {gb.name}, clutches locked {list(clutches)}, gears engaged {list(engaged)}"
        f" (and those always engaged: {list(gb.fixed)}): {dof} degrees of freedom",
        freq,
        zeta,
    )


def _modes(args) -> int:
    if args.gearbox is not None:
        return _gearbox_modes(args)
    if args.state is None:
        return _error("modes: give --state N (1-4) or --gearbox NAME with --engaged and --clutch")
    if args.state not in (1, 2, 3, 4):
        print(f"error: --state: allowed values 1, 2, 3, 4, got {args.state}", file=sys.stderr)
        return 2
    params = _parameter_set(args)
    if params is None:
        return 2
    freq, _ = natural_frequencies(params, args.state)
    dof, name = len(freq), args.params or "default"
    return _print_modes(
        args.json,
        {"state": args.state, "parameter_set": name, "dof": dof},
        f"State {args.state} ({name} parameters): {dof} degrees of freedom",
        np.asarray(freq),
        damping_ratios(params, args.state),
    )


def _params(args) -> int:
    params = _parameter_set(args)
    if params is None:
        return 2
    for row in parameter_table(params):
        value = row["value"]
        shown = f"{value:g}" if isinstance(value, float) else "table"
        print(f"{row['name']:<40} {shown:>12} {row['unit']:<10} {row['range']:<12} {row['source']}")
    return 0


def _demo(args) -> int:
    names = ("cruise", "clutch-shift")
    try:
        check_writable_folder(args.out)
        for name in names:
            check_output(os.path.join(args.out, name), "simulate")
        OutputContainer(args.out, "reproduce", owned_entries()).discard()
    except OutputError as e:
        return _error(e)
    status = 0
    for name in names:
        out = os.path.join(args.out, name)
        print(f"== {name} -> {out}")
        try:
            metrics = run_and_write(SCENARIOS[name](), Params(), out)
        except OSError as e:
            return _error(f"writing {out} failed: {e}", 1)
        _print_summary(metrics)
        status |= _solve_status(metrics, out)
    print(f"== the paper's four studies -> {args.out}")
    status |= _reproduce(args)
    return int(status)


def _reproduce(args) -> int:
    try:
        results = reproduce(args.out)
    except OutputError as e:
        return _error(e)
    except OSError as e:
        return _error(f"writing {args.out} failed: {e}", 1)
    with open(os.path.join(args.out, "comparison.md")) as f:
        print(f.read())
    failed = [
        (k, name)
        for k, (metrics, _) in results.items()
        for name, m in metrics.items()
        if m["status"] != "ok"
    ]
    for k, name in failed:
        folder = os.path.join(args.out, PARAMETER_SET_FOLDERS[k], name)
        _solve_status(results[k][0][name], folder)
    return int(bool(failed))


PARAMS_HELP = (
    "parameter set: 'default' (Tables 1-3 completed, with structural shaft damping) "
    "or 'paper-exact' (Table 3 damping alone)"
)


FRICTION_HELP = (
    "friction law of CL1, CL2 and the S2 cone: 'exact' (default, stick-slip events), "
    "'smoothed:V' (regularised Coulomb, speed scale V rad/s; 'smoothed:V:W' with the static "
    "capacity over W speed scales) or per contact 'cl1=LAW,cl2=LAW,cone=LAW'"
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="dctjax",
        description="Simulate, optimise, calibrate and Monte-Carlo the gear shifts of a dual-"
        "clutch transmission; `dctjax COMMAND --help` gives a command's options.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("simulate", help="simulate a scenario, write metrics.json, CSV and PNGs")
    p.add_argument("--scenario", default="cruise")
    p.add_argument(
        "--out",
        help="output folder, replaced atomically if it holds an earlier "
        "output (default: out/SCENARIO)",
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="override a parameter or scenario value (repeatable)",
    )
    p.add_argument(
        "--config",
        help="TOML file of overrides ([driveline] K9 = 2.5e4 ...; "
        'parameter_set = "paper-exact" at the top selects the set)',
    )
    p.add_argument("--params", help=PARAMS_HELP)
    p.add_argument("--friction", default="exact", help=FRICTION_HELP)
    p.add_argument(
        "--model",
        help="a named model reduction (full, batch: shafts held rigid for batch work)",
    )
    p.add_argument(
        "--rigid",
        metavar="K5,K6",
        help="hold these shafts (springs K1-K11) rigid: an exact lock across each",
    )
    p.add_argument(
        "--reduce-above-hz",
        type=float,
        metavar="HZ",
        help="hold rigid the shafts whose modes lie above HZ (>= 100 Hz)",
    )
    p.add_argument(
        "--profile",
        action="store_true",
        help="also print the step profile: steps accepted and rejected, span and ending "
        "event of each solver phase, with a second forward solve timed",
    )
    p.set_defaults(func=_run)
    p = sub.add_parser("reproduce", help="the paper's four studies and a comparison table")
    p.add_argument("--out", default="out")
    p.set_defaults(func=_reproduce)
    p = sub.add_parser("modes", help="natural frequencies of a powertrain state")
    p.add_argument("--state", type=int)
    p.add_argument("--json", action="store_true")
    p.add_argument("--params", help=PARAMS_HELP)
    p.add_argument(
        "--gearbox", help="a gearbox instead of --state: paper, six-speed or a FILE.toml"
    )
    p.add_argument("--engaged", help="with --gearbox: the engaged gears, e.g. 3,4")
    p.add_argument("--clutch", help="with --gearbox: the locked clutches, e.g. CL1")
    p.set_defaults(func=_modes)
    p = sub.add_parser("params", help="list every parameter with unit, allowed range and source")
    p.add_argument("--params", help=PARAMS_HELP)
    p.set_defaults(func=_params)
    p = sub.add_parser("demo", help="the main job: run the scenarios, write figures and metrics")
    p.add_argument("--out", default="out")
    p.set_defaults(func=_demo)

    register_calibrate(sub, _error)

    register_montecarlo(sub, _error, PARAMS_HELP)

    register_optimise(sub, _error)

    register_compare_friction(sub, _error)
    register_manoeuvres(sub, _error)
    register_drive(sub, _error)
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse has printed its message; return its status
        return e.code if isinstance(e.code, int) else 2
    command = ["dctjax", *(sys.argv[1:] if argv is None else argv)]
    try:
        with warnings.catch_warnings(), recorded_command(command):
            warnings.showwarning = _show_warning
            return args.func(args)
    except SimulationError as e:  # a run that did not finish: say why, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(
            "interrupted: earlier outputs are left as they were (an interrupted montecarlo "
            "resumes when the same command is run again, an optimise with --resume DIR)",
            file=sys.stderr,
        )
        return 130


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning on the command line: one line on stderr, no source location."""
    print(f"warning: {message}", file=sys.stderr)


if __name__ == "__main__":
    raise SystemExit(main())
