"""Reduced models against the full one: metrics, remaining highest mode, steps, forward time.

    python -m benchmarks.reduction [--settings "cut=1500;rigid=K5+K6,rtol=1e-6"] [--solver Bosh3]
        [--scenarios baseline,clutch-shift] [--out FILE]

For each setting (the shafts held rigid, by name or by a frequency cut, `ModelReduction`, and
optionally a looser tolerance) and the full model at the default tolerance, runs the paper's four studies and the clutch shift, and
compares every metric of `scenario_metrics` with the full model's: times (keys ending in `_s`)
within `TIME_TOLERANCE_S`, every other number within `RELATIVE_TOLERANCE`. The forward time is
the best of `--repeat` calls after the compile, the full and the reduced model timed in
alternation (`_time_pair`) so that a ratio does not mix two stretches of a machine whose speed
drifts. Writes the table as JSON (`--out`) and prints it.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import equinox as eqx
import jax

import dctjax  # noqa: F401  (float64)
from benchmarks.common import write_results
from dctjax._simulate import SCENARIOS, STUDIES, simulate
from dctjax.analysis._metrics import scenario_metrics
from dctjax.dct._params import Params
from dctjax.dct._reduction import ModelReduction, highest_mode
from dctjax.hybrid import SolverConfig, status_code

TIME_TOLERANCE_S = 2e-3
"""s: the acceptance band of a time metric (stage, phase and event times)."""

RELATIVE_TOLERANCE = 0.02
"""The acceptance band of every other metric, relative to the full model's value."""

DIAGNOSTICS = ("solver_steps", "energy_residual_J", "energy_residual_rel", "t_end_s")
"""Keys of `scenario_metrics` that describe the solve, not the powertrain: not compared."""


def compare(full: dict, reduced: dict) -> dict[str, dict]:
    """Per metric: both values, the difference (s for times, relative otherwise) and whether it
    is within its band. Non-numeric and diagnostic keys are skipped; a metric NaN in both is
    equal, NaN in one only is a miss."""
    out = {}
    for key, a in full.items():
        b = reduced.get(key)
        if key in DIAGNOSTICS or isinstance(a, (bool, str)) or not isinstance(a, (int, float)):
            continue
        if math.isnan(a) and math.isnan(b):
            out[key] = {"full": a, "reduced": b, "difference": 0.0, "ok": True}
            continue
        if key.endswith("_s"):
            diff = abs(b - a)
            ok = diff <= TIME_TOLERANCE_S
        else:
            diff = abs(b - a) / abs(a) if a != 0 else abs(b - a)
            ok = diff <= RELATIVE_TOLERANCE
        out[key] = {"full": a, "reduced": b, "difference": diff, "ok": bool(ok)}
    return out


def _time_pair(f_full, f_red, repeat: int) -> tuple[float, float]:
    best_full = best_red = math.inf
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(f_full())
        best_full = min(best_full, time.perf_counter() - t)
        t = time.perf_counter()
        jax.block_until_ready(f_red())
        best_red = min(best_red, time.perf_counter() - t)
    return best_full, best_red


def parse_setting(text: str) -> dict:
    """A setting from `"cut=300"`, `"rigid=K5+K6,rtol=1e-6"`, `"full,rtol=1e-6"`: the shafts held
    rigid (by name, or every one above a cut in Hz) and the tolerance (rtol = atol)."""
    out: dict = {"label": text, "rigid": (), "cut": None, "rtol": None}
    for item in text.split(","):
        key, _, value = item.partition("=")
        if key == "full":
            continue
        if key == "cut":
            out["cut"] = float(value)
        elif key == "rigid":
            out["rigid"] = tuple(v for v in value.split("+") if v)
        elif key == "rtol":
            out["rtol"] = float(value)
        else:
            raise ValueError(f"setting {text!r}: allowed keys full, cut, rigid, rtol; got {key!r}")
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--settings",
        default="cut=1500;cut=300",
        help="settings separated by ';', each e.g. 'cut=300', 'rigid=K5+K6,rtol=1e-6', "
        "'full,rtol=1e-6' (the reference is always the full model at rtol = atol = 1e-8)",
    )
    ap.add_argument("--solver", default="Bosh3")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--scenarios", default=",".join((*STUDIES, "clutch-shift")))
    ap.add_argument("--out", default="benchmarks/reduction.json")
    args = ap.parse_args(argv)
    params = Params()
    settings = [parse_setting(t) for t in args.settings.split(";") if t]
    names = [n for n in args.scenarios.split(",") if n]
    res: dict = {"solver": args.solver, "device": str(jax.devices()[0]), "settings": {}}
    full_top = highest_mode(params)
    res["full_highest_mode"] = {"hz": full_top[0], "state": full_top[1]}
    # One jit around `simulate` (as benchmarks/run.py) so that the timing holds no Python
    # overhead; the reduction is passed by its shafts' names, resolved once per setting.
    fwd = eqx.filter_jit(lambda p, s, red, cfg: simulate(s, p, cfg, check=False, reduction=red))
    full_runs: dict = {}
    for setting in settings:
        red = ModelReduction(rigid=setting["rigid"], reduce_above_hz=setting["cut"])
        rigid = red.shafts(params)
        red = ModelReduction(rigid=rigid)
        top = highest_mode(params, rigid)
        entry = {
            "rigid": list(rigid),
            "rtol": setting["rtol"],
            "highest_mode_hz": top[0],
            "highest_mode_state": top[1],
        }
        for name in names:
            scenario = SCENARIOS[name]()
            cfg_full = SolverConfig(n_phases=scenario.max_phases, solver=args.solver)
            tol = setting["rtol"]
            cfg = cfg_full if tol is None else dataclasses.replace(cfg_full, rtol=tol, atol=tol)
            if name not in full_runs:
                t = time.perf_counter()
                r_full = jax.block_until_ready(fwd(params, scenario, None, cfg_full))
                full_runs[name] = (r_full, time.perf_counter() - t)
            r_full, first_full = full_runs[name]
            t = time.perf_counter()
            r_red = jax.block_until_ready(fwd(params, scenario, red, cfg))
            first_red = time.perf_counter() - t
            t_full, t_red = _time_pair(
                lambda s=scenario, c=cfg_full: fwd(params, s, None, c),
                lambda s=scenario, c=cfg, red=red: fwd(params, s, red, c),
                args.repeat,
            )
            m_full = scenario_metrics(r_full, params, scenario)
            m_red = scenario_metrics(r_red, params, scenario)
            cmp = compare(m_full, m_red)
            worst_time = max(
                (v["difference"] for k, v in cmp.items() if k.endswith("_s")), default=0
            )
            worst_rel = max(
                (v["difference"] for k, v in cmp.items() if not k.endswith("_s")), default=0
            )
            entry[name] = {
                "status_full": int(status_code(r_full.hybrid.status)),
                "status_reduced": int(status_code(r_red.hybrid.status)),
                "steps_full": m_full["solver_steps"],
                "steps_reduced": m_red["solver_steps"],
                "forward_full_s": t_full,
                "forward_reduced_s": t_red,
                "speedup": t_full / t_red,
                "first_call_full_s": first_full,
                "first_call_reduced_s": first_red,
                "energy_residual_rel_reduced": m_red["energy_residual_rel"],
                "sync_outcome": [m_full.get("sync_outcome"), m_red.get("sync_outcome")],
                "worst_time_difference_s": worst_time,
                "worst_relative_difference": worst_rel,
                "misses": {k: v for k, v in cmp.items() if not v["ok"]},
                "all_within": all(v["ok"] for v in cmp.values()),
                "metrics": cmp,
            }
            e = entry[name]
            print(
                f"{setting['label']:<24} rigid {','.join(rigid):<18} {name:<15} steps "
                f"{e['steps_full']:6d} -> {e['steps_reduced']:6d}  forward "
                f"{t_full * 1e3:7.1f} -> {t_red * 1e3:7.1f} ms ({e['speedup']:.2f}x)  worst "
                f"{worst_time * 1e3:.3f} ms, {worst_rel * 100:.2f} %  misses "
                + ", ".join(
                    f"{k} {v['full']:.4g}->{v['reduced']:.4g}" for k, v in e["misses"].items()
                ),
                flush=True,
            )
        res["settings"][setting["label"]] = entry
        # After each setting: a long run keeps what it did.
        write_results(args.out, res, default=float)
    return res


if __name__ == "__main__":
    main()
