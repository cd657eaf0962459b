"""Bias of the smoothed friction law against the exact one, on the paper's studies and the
clutch shift: `friction_bias` (Python) and `dctjax compare-friction --out DIR` (CLI).

Each scenario runs once under the exact law (the reference) and once per speed scale under
`Smoothed(v, static_width)` for CL1, CL2 and the S2 cone; the report lists every metric of
`METRICS` with its value under each law and the bias: absolute (ms) for a duration or a time,
relative (%) for the others. A metric is *within* when the bias is below `TIME_TOLERANCE` or
`RELATIVE_TOLERANCE`. Outputs: `friction_bias.json`, `friction_bias.md` and
`friction_bias.png` (|bias| over its tolerance against the speed scale, per scenario).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time

import numpy as np

from .._output import (
    OutputFolder,
    config_record,
    package_version,
    provenance,
    write_json,
    write_text,
)
from .._simulate import SCENARIOS, STUDIES, simulate
from ..analysis._metrics import scenario_metrics
from ..dct._params import Params
from ..hybrid import SOLVER_PRESETS, Smoothed, SolverConfig, status_code

JOB = "compare-friction"
"""The job's name in its output folder's marker."""

SCENARIO_NAMES: tuple[str, ...] = STUDIES + ("clutch-shift",)
"""The paper's four studies and the clutch-to-clutch shift alone."""

DEFAULT_SCALES: tuple[float, ...] = (0.1, 0.03, 0.01, 0.003)
"""rad/s: the speed scales of the report (estimate: from where the explicit solver is still
cheap down to the smallest the smoothed preset solves in seconds; benchmarks/README.md)."""

STATIC_WIDTH = 20.0
"""The smoothed law's static width in the report (`Smoothed.static_width`; estimate: the peak
is 97.4 % of the static capacity, so the stuck CL1 of the shift preparation holds nearly to its
1.2x margin)."""

METRICS: tuple[str, ...] = (
    "torque_phase_s",
    "inertia_phase_s",
    "cl2_lock_s",
    "torque_hole_Nm",
    "torque_hole_area_Nms",
    "rms_jerk_mps3",
    "vdv",
    "clutch1_energy_J",
    "clutch2_energy_J",
    "post_shift_frequency_hz",
    "post_shift_amplitude_radps",
    "speed_sync_s",
    "ring_unblock_s",
    "free_fly_s",
    "indexing_s",
    "sync_engagement_s",
    "sync_lock_s",
)
"""The metrics compared (`scenario_metrics` keys; the synchroniser's only in the studies)."""

TIME_TOLERANCE = 2e-3
"""s: a duration or time (a key ending in `_s`) is within when its bias is below this."""

RELATIVE_TOLERANCE = 0.02
"""Any other metric is within when its bias relative to the exact value is below this."""


def _is_time(key: str) -> bool:
    return key.endswith("_s")


def bias(key: str, exact: float, value: float) -> float:
    """Bias of `value` against `exact`: in ms for a time, in % otherwise (NaN if undefined)."""
    if not (math.isfinite(exact) and math.isfinite(value)):
        return float("nan")
    if _is_time(key):
        return 1e3 * (value - exact)
    return 100.0 * (value - exact) / abs(exact) if exact != 0 else float("nan")


def within(key: str, b: float) -> bool:
    """Whether bias `b` (as `bias` gives it) is within the tolerance of `key`."""
    limit = 1e3 * TIME_TOLERANCE if _is_time(key) else 100.0 * RELATIVE_TOLERANCE
    return math.isfinite(b) and abs(b) <= limit


def _config(base: SolverConfig, scenario) -> SolverConfig:
    return dataclasses.replace(base, n_phases=max(base.n_phases, scenario.max_phases))


def _run(scenario, params, config, friction):
    t = time.perf_counter()
    r = simulate(scenario, params, config, check=False, friction=friction)
    status = int(status_code(r.hybrid.status))
    seconds = time.perf_counter() - t
    m = scenario_metrics(r, params, scenario) if status == 0 else {}
    return {
        "status": status,
        "steps": int(np.sum(np.asarray(r.hybrid.num_steps))),
        "wall_s": seconds,
        # The energy account's residual relative to the engine work (the smoothed friction's
        # dissipation, creep included, is in the account).
        "energy_residual_rel": float(m["energy_residual_rel"]) if m else float("nan"),
        "metrics": {k: float(m[k]) for k in METRICS if k in m},
    }


def friction_bias(
    scales=DEFAULT_SCALES,
    scenarios=SCENARIO_NAMES,
    params: Params | None = None,
    static_width: float | None = STATIC_WIDTH,
    exact_config: SolverConfig | None = None,
    smoothed_config: SolverConfig | None = None,
    progress=print,
) -> dict:
    """Run each scenario under the exact law and under `Smoothed(v, static_width)` for each
    speed scale v (rad/s) in `scales`; return the report (`write_friction_bias` writes it).

    Configs: `SOLVER_PRESETS["exact"]` and `["smoothed"]` by default, with `n_phases` at least
    each scenario's `max_phases`. `wall_s` includes the compile of a first call.
    """
    scales = tuple(float(v) for v in scales)
    for v in scales:
        Smoothed(v, static_width)  # a bad scale fails before any solve
    for name in scenarios:
        if name not in SCENARIOS:
            raise ValueError(f"scenarios: allowed names {sorted(SCENARIOS)}, got {name!r}")
    params = Params() if params is None else params
    exact_config = SOLVER_PRESETS["exact"] if exact_config is None else exact_config
    smoothed_config = SOLVER_PRESETS["smoothed"] if smoothed_config is None else smoothed_config
    runs = {}
    for name in scenarios:
        sc = SCENARIOS[name]()
        runs[name] = {"exact": _run(sc, params, _config(exact_config, sc), None)}
        progress(f"{name}: exact, {runs[name]['exact']['steps']} steps")
        for v in scales:
            law = Smoothed(v, static_width)
            runs[name][str(v)] = _run(sc, params, _config(smoothed_config, sc), law)
            progress(f"{name}: smoothed {v:g} rad/s, {runs[name][str(v)]['steps']} steps")
    rows = []
    for name in scenarios:
        exact = runs[name]["exact"]["metrics"]
        for key in METRICS:
            if key not in exact:
                continue
            values = {str(v): runs[name][str(v)]["metrics"].get(key, float("nan")) for v in scales}
            biases = {v: bias(key, exact[key], x) for v, x in values.items()}
            rows.append(
                {
                    "scenario": name,
                    "metric": key,
                    "unit": "ms" if _is_time(key) else "%",
                    "exact": exact[key],
                    "smoothed": values,
                    "bias": biases,
                    "within": {v: within(key, b) for v, b in biases.items()},
                }
            )
    smallest = str(min(scales))
    return {
        "dctjax_version": package_version(),
        "provenance": provenance(
            params=params,
            scenarios=list(scenarios),
            scales_radps=list(scales),
            static_width=static_width,
        ),
        "exact_config": config_record(exact_config),
        "smoothed_config": config_record(smoothed_config),
        "scales_radps": list(scales),
        "static_width": static_width,
        "exact_solver": exact_config.solver,
        "smoothed_solver": smoothed_config.solver,
        "time_tolerance_ms": 1e3 * TIME_TOLERANCE,
        "relative_tolerance_pct": 100.0 * RELATIVE_TOLERANCE,
        "runs": {
            n: {k: {x: y for x, y in run.items() if x != "metrics"} for k, run in r.items()}
            for n, r in runs.items()
        },
        "rows": rows,
        "all_within_at_smallest_scale": all(r["within"][smallest] for r in rows),
        "outside_at_smallest_scale": [
            f"{r['scenario']} {r['metric']}" for r in rows if not r["within"][smallest]
        ],
    }


def _markdown(report: dict) -> str:
    scales = [str(v) for v in report["scales_radps"]]
    lines = [
        "# Smoothed against exact friction",
        "",
        f"Smoothed law: `Smoothed(v, static_width={report['static_width']})` on CL1, CL2 and the "
        f"S2 cone, solver {report['smoothed_solver']} (Newton kappa "
        f"{report['smoothed_config']['newton_kappa']}); exact law: solver "
        f"{report['exact_solver']}. Bias: ms for times (within: <= "
        f"{report['time_tolerance_ms']:g} ms), % of the exact value otherwise (within: <= "
        f"{report['relative_tolerance_pct']:g} %); `*` marks a bias outside.",
        "",
        "| scenario | metric | exact | " + " | ".join(f"v = {v} rad/s" for v in scales) + " |",
        "|---|---|---|" + "---|" * len(scales),
    ]
    for r in report["rows"]:
        cells = []
        for v in scales:
            b = r["bias"][v]
            mark = "" if r["within"][v] else " *"
            cells.append(f"{r['smoothed'][v]:.6g} ({b:+.3g} {r['unit']}){mark}")
        lines.append(
            f"| {r['scenario']} | {r['metric']} | {r['exact']:.6g} | " + " | ".join(cells) + " |"
        )
    lines += [
        "",
        "| scenario | law | status | steps | energy residual / engine work "
        "| wall s (first call compiles) |",
        "|---|---|---|---|---|---|",
    ]
    for name, runs in report["runs"].items():
        for law, run in runs.items():
            label = "exact" if law == "exact" else f"smoothed {law} rad/s"
            lines.append(
                f"| {name} | {label} | {run['status']} | {run['steps']} "
                f"| {run['energy_residual_rel']:.1e} | {run['wall_s']:.2f} |"
            )
    verdict = (
        "every metric within"
        if report["all_within_at_smallest_scale"]
        else "outside: " + ", ".join(report["outside_at_smallest_scale"])
    )
    lines += ["", f"At the smallest scale ({min(report['scales_radps'])} rad/s): {verdict}.", ""]
    return "\n".join(lines)


def _plot(report: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(report["runs"])
    scales = report["scales_radps"]
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.6), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, names, strict=True):
        for r in (r for r in report["rows"] if r["scenario"] == name):
            limit = (
                report["time_tolerance_ms"]
                if r["unit"] == "ms"
                else report["relative_tolerance_pct"]
            )
            y = [abs(r["bias"][str(v)]) / limit for v in scales]
            ax.loglog(scales, np.maximum(y, 1e-4), marker="o", lw=1, label=r["metric"])
        ax.axhline(1.0, color="k", ls="--", lw=0.8)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("speed scale v (rad/s)")
    axes[0].set_ylabel("|bias| / tolerance")
    axes[-1].legend(fontsize=5, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_friction_bias(report: dict, out: str) -> list[str]:
    """Write `friction_bias.json`, `.md` and `.png` into the folder `out`, atomically (the
    analysis package's `OutputFolder`: `out` appears whole or not at all, and replaces only an
    empty folder or an earlier dctjax output); returns the paths."""
    names = [f"friction_bias.{ext}" for ext in ("json", "md", "png")]
    with OutputFolder(out, JOB) as folder:
        tmp = [os.path.join(folder.path, n) for n in names]
        write_json(tmp[0], report)
        write_text(tmp[1], _markdown(report))
        _plot(report, tmp[2])
    return [os.path.join(out, n) for n in names]
