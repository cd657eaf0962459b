"""Signals, metrics, CSV, JSON and figures of a simulation (the user-facing output)."""

from __future__ import annotations

import csv
import json
import os

import numpy as np

from . import _synchroniser as sy
from ._dct import COORDINATES, LOCKS
from ._hybrid import EVENT_KINDS, EVENT_SYSTEM, Status, solver_result_message
from ._network import Network
from ._plots import plot_common, plot_shift, plot_synchroniser
from ._powertrain import ACTUATORS, make_powertrain


def _np(x):
    return np.asarray(x)


def spring_torques(net: Network, theta) -> np.ndarray:
    """Torque in every spring (N m), (N, ns)."""
    return _np(theta) @ _np(net.spring_weights).T * _np(net.stiffness)


def signals(result, params, scenario) -> dict[str, np.ndarray]:
    """All signals of a result as named columns (units: rad, rad/s, N m, bar, -, J)."""
    net = make_powertrain(params, scenario.schedule).network
    cols: dict[str, np.ndarray] = {"time": _np(result.ts)}
    for i, name in enumerate(COORDINATES):
        cols[name] = _np(result.theta[:, i])
    for i, name in enumerate(COORDINATES):
        cols[f"{name}_dot"] = _np(result.omega[:, i])
    for i, name in enumerate(LOCKS):
        cols[f"lock_{name}"] = _np(result.locks[:, i])
    cols["T_E"] = _np(result.source_torques[:, 0])
    cols["T_V"] = _np(result.source_torques[:, 1])
    cols["T_I"] = _np(result.source_torques[:, 2])
    for i, name in enumerate(("T_C1", "T_C2", "T_S2")):
        cols[name] = _np(result.coupling_torques[:, i])
    for i, name in enumerate(LOCKS):
        cols[f"lock_torque_{name}"] = _np(result.lock_torques[:, i])
        cols[f"slip_{name}"] = _np(result.slip[:, i])
    for i, name in enumerate(ACTUATORS):
        cols[name] = _np(result.actuators[:, i])
    # Chamber pressures from the sleeve speed of each stage (quasi-steady flow).
    s = params.synchroniser
    x_dot = np.gradient(cols["sleeve_x"], cols["time"])
    p_a, p_b = sy.chamber_pressures(s, x_dot, cols["valve"])
    cols["p_A"], cols["p_B"] = _np(p_a), _np(p_b)
    cols["sync_stage"] = _np(result.hybrid.stages)
    for name, tq in zip(net.spring_names, spring_torques(net, result.theta).T, strict=True):
        cols[f"shaft_{name}"] = tq
    for i, name in enumerate(result.work_names):
        cols[name] = _np(result.work[:, i])
    cols["kinetic_energy"] = _np(result.kinetic)
    cols["elastic_energy"] = _np(result.elastic)
    cols["energy_residual"] = _np(result.energy_residual)
    return cols


def events(result) -> list[dict]:
    """The state changes of a run, `[{"t": s, "name": "CL2 lock"}, ...]`."""
    h = result.hybrid
    out = []
    previous = None
    for t, c, k, st in zip(_np(h.event_times), _np(h.event_coupling), _np(h.event_kind),
                           _np(h.event_stage), strict=True):
        if k == 0:
            continue
        if k == EVENT_SYSTEM:
            name = ("S2 roof apex crossed (flank change)" if previous == st == sy.INDEXING
                    else f"S2 {sy.STAGE_NAMES[int(st)]}")
        else:
            name = f"{LOCKS[int(c)]} {EVENT_KINDS[int(k)]}"
            if int(c) == 2 and previous is not None and previous < sy.LOCKED:
                name = f"S2 ({sy.STAGE_NAMES[int(st)]}) {EVENT_KINDS[int(k)]}"
        previous = int(st)
        out.append({"t": float(t), "name": name})
    return out


def energy_account(result) -> dict[str, float]:
    """Where the energy went by the end of the run (J), and the residual."""
    last = int(np.flatnonzero(np.isfinite(_np(result.kinetic)))[-1])
    account = {name: float(result.work[last, i]) for i, name in enumerate(result.work_names)}
    account["kinetic_change"] = float(result.kinetic[last] - result.kinetic[0])
    account["elastic_change"] = float(result.elastic[last] - result.elastic[0])
    account["residual"] = float(result.energy_residual[last])
    return account


def _non_finite_quantities(result) -> list[str]:
    """Names of the non-finite entries of the state where the run stopped (first few)."""
    y = result.hybrid.y_final
    names = {"theta": COORDINATES, "omega": tuple(f"{c}_dot" for c in COORDINATES),
             "actuators": ACTUATORS, "work": tuple(result.work_names)}
    out = []
    for field, labels in names.items():
        values = _np(getattr(y, field))
        for k in np.flatnonzero(~np.isfinite(values)):
            out.append(labels[k] if k < len(labels) else f"{field}[{k}]")
    return out


def status_text(result) -> str:
    """"ok", or what stopped the run, when, and what to change (`Status` messages)."""
    h = result.hybrid
    s = int(h.status)
    if s == Status.OK:
        return "ok"
    text = f"{Status.describe(s)}; stopped at t = {float(h.t_final):.6f} s"
    if s == Status.OUT_OF_PHASES:
        text += f" after all {len(_np(h.num_steps))} phases"
    elif s == Status.NON_FINITE:
        bad = _non_finite_quantities(result)
        text += (f" (non-finite: {', '.join(bad[:5])})" if bad else
                 " (the state there is finite; the next step's state or derivative was not)")
    elif s == Status.SOLVER_FAILED:
        codes = _np(h.solver_results)
        failed = sorted({solver_result_message(c) for c in codes if c not in (0, 1, 2)})
        if failed:
            text += f" (diffrax: {'; '.join(failed)})"
    return text


def write_csv(path: str, cols: dict[str, np.ndarray]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols.keys())
        for row in zip(*cols.values(), strict=True):
            w.writerow([f"{v:.10g}" for v in row])


def write_json(path: str, data: dict) -> None:
    with open(path, "w") as f:
        json.dump(data, f, indent=2)


def run_and_write(scenario, params, out: str, keep: dict | None = None) -> dict:
    """Simulate `scenario` and write `out/metrics.json`, `out/signals.csv` and the figures.

    If `keep` is a dict, the signal columns are left in it under "cols" (for combined figures).
    """
    from ._metrics import scenario_metrics
    from ._simulate import simulate

    os.makedirs(out, exist_ok=True)
    result = simulate(scenario, params)
    cols = signals(result, params, scenario)
    metrics = scenario_metrics(result, params, scenario)
    metrics["status"] = status_text(result)
    metrics["events"] = events(result)
    metrics["energy_account_J"] = energy_account(result)
    write_csv(os.path.join(out, "signals.csv"), cols)
    marks = [(e["t"], e["name"]) for e in metrics["events"]]
    files = plot_common(out, cols, params, marks)
    if scenario.name != "cruise":
        files += plot_shift(out, cols, params, scenario, metrics)
    if scenario.state == 1 and "sync_outcome" in metrics:
        metrics["sync_stage_starts"] = {
            e["name"].removeprefix("S2 "): e["t"] for e in reversed(metrics["events"])
            if e["name"].removeprefix("S2 ") in sy.STAGE_NAMES}
        files += plot_synchroniser(out, cols, params, scenario, metrics)
    metrics["figures"] = files
    write_json(os.path.join(out, "metrics.json"), metrics)
    if keep is not None:
        keep["cols"] = cols
    return metrics
