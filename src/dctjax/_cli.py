"""Command line: `dctjax simulate | reproduce | modes | params | demo`."""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np


def _print_summary(metrics: dict) -> None:
    print(json.dumps({k: v for k, v in metrics.items() if not isinstance(v, (list, dict))},
                     indent=2))


def _run(args) -> int:
    from ._overrides import load_toml, parse_assignment, with_overrides
    from ._params import Params
    from ._report import run_and_write
    from ._simulate import SCENARIOS

    if args.scenario not in SCENARIOS:
        print(f"error: scenario: allowed names {sorted(SCENARIOS)}, got {args.scenario!r}",
              file=sys.stderr)
        return 2
    overrides = {}
    try:
        if args.config:
            overrides.update(load_toml(args.config))
        for item in args.set or []:
            name, value = parse_assignment(item)
            overrides[name] = value
        params, scenario = with_overrides(Params(), SCENARIOS[args.scenario](), overrides)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    metrics = run_and_write(scenario, params, args.out)
    _print_summary(metrics)
    return 0 if metrics["status"] == "ok" else 1


def _modes(args) -> int:
    from ._modes import natural_frequencies
    from ._params import Params

    if args.state not in (1, 2, 3, 4):
        print(f"error: --state: allowed values 1, 2, 3, 4, got {args.state}", file=sys.stderr)
        return 2
    freq, _ = natural_frequencies(Params(), args.state)
    freq = [float(f) for f in np.asarray(freq)]
    if args.json:
        print(json.dumps({"state": args.state, "dof": len(freq), "frequencies_hz": freq}))
    else:
        print(f"State {args.state}: {len(freq)} degrees of freedom")
        print(f"{'mode':>4}  {'frequency (Hz)':>14}")
        for i, f in enumerate(freq, 1):
            print(f"{i:>4}  {f:>14.3f}" + ("  (rigid body)" if f == 0 else ""))
    return 0


def _params(args) -> int:
    from ._parameter import parameter_table
    from ._params import Params

    for row in parameter_table(Params()):
        value = row["value"]
        shown = f"{value:g}" if isinstance(value, float) else "table"
        print(f"{row['name']:<32} {shown:>12} {row['unit']:<10} {row['source']}")
    return 0


def _demo(args) -> int:
    from ._params import Params
    from ._report import run_and_write
    from ._simulate import SCENARIOS

    status = 0
    for name in ("cruise", "clutch-shift"):
        out = os.path.join(args.out, name)
        print(f"== {name} -> {out}")
        metrics = run_and_write(SCENARIOS[name](), Params(), out)
        _print_summary(metrics)
        status |= metrics["status"] != "ok"
    print(f"== the paper's four studies -> {args.out}")
    status |= _reproduce(args)
    return int(status)


def _reproduce(args) -> int:
    from ._reproduce import reproduce

    metrics = reproduce(args.out)
    print(open(os.path.join(args.out, "comparison.md")).read())
    return int(any(m["status"] != "ok" for m in metrics.values()))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dctjax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("simulate", help="simulate a scenario, write metrics.json, CSV and PNGs")
    p.add_argument("--scenario", default="cruise")
    p.add_argument("--out", default="out")
    p.add_argument("--set", action="append", metavar="NAME=VALUE",
                   help="override a parameter or scenario value (repeatable)")
    p.add_argument("--config", help="TOML file of overrides ([driveline] K9 = 2.5e4 ...)")
    p.set_defaults(func=_run)
    p = sub.add_parser("reproduce", help="the paper's four studies and a comparison table")
    p.add_argument("--out", default="out")
    p.set_defaults(func=_reproduce)
    p = sub.add_parser("modes", help="natural frequencies of a powertrain state")
    p.add_argument("--state", type=int, required=True)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_modes)
    p = sub.add_parser("params", help="list every parameter with unit and source")
    p.set_defaults(func=_params)
    p = sub.add_parser("demo", help="the main job: run the scenarios, write figures and metrics")
    p.add_argument("--out", default="out")
    p.set_defaults(func=_demo)
    args = parser.parse_args(argv)
    from ._hybrid import SimulationError

    try:
        return args.func(args)
    except SimulationError as e:   # a run that did not finish: say why, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
