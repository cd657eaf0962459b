"""Signals, metrics, CSV, JSON and figures of a simulation (the user-facing output)."""

from __future__ import annotations

import csv
import json
import os

import numpy as np

from ._dct import COORDINATES, LOCKS
from ._hybrid import EVENT_KINDS, STATUS_OK, STATUS_OUT_OF_PHASES
from ._network import Network
from ._plots import plot_common, plot_shift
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
    for i, name in enumerate(("T_C1", "T_C2", "T_S2")):
        cols[name] = _np(result.coupling_torques[:, i])
    for i, name in enumerate(LOCKS):
        cols[f"lock_torque_{name}"] = _np(result.lock_torques[:, i])
        cols[f"slip_{name}"] = _np(result.slip[:, i])
    for i, name in enumerate(ACTUATORS):
        cols[name] = _np(result.actuators[:, i])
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
    for t, c, k in zip(_np(h.event_times), _np(h.event_coupling), _np(h.event_kind), strict=True):
        if k == 0:
            continue
        who = LOCKS[int(c)] if c >= 0 else "S2 stage"
        out.append({"t": float(t), "name": f"{who} {EVENT_KINDS[int(k)]}"})
    return out


def energy_account(result) -> dict[str, float]:
    """Where the energy went by the end of the run (J), and the residual."""
    last = int(np.flatnonzero(np.isfinite(_np(result.kinetic)))[-1])
    account = {name: float(result.work[last, i]) for i, name in enumerate(result.work_names)}
    account["kinetic_change"] = float(result.kinetic[last] - result.kinetic[0])
    account["elastic_change"] = float(result.elastic[last] - result.elastic[0])
    account["residual"] = float(result.energy_residual[last])
    return account


def status_text(result) -> str:
    h = result.hybrid
    s = int(h.status)
    if s == STATUS_OK:
        return "ok"
    where = f"at t = {float(h.t_final):.6f} s"
    if s == STATUS_OUT_OF_PHASES:
        return (f"stopped {where}: all {len(_np(h.num_steps))} phases used (raise "
                "SolverConfig.n_phases)")
    codes = [int(c) for c in _np(h.solver_results) if c not in (0, 11)]
    return (f"solver failed {where} (diffrax result code {codes}; see SolverConfig: max_steps, "
            "tolerances)")


def write_csv(path: str, cols: dict[str, np.ndarray]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols.keys())
        for row in zip(*cols.values(), strict=True):
            w.writerow([f"{v:.10g}" for v in row])


def write_json(path: str, data: dict) -> None:
    with open(path, "w") as f:
        json.dump(data, f, indent=2)


def run_and_write(scenario, params, out: str) -> dict:
    """Simulate `scenario` and write `out/metrics.json`, `out/signals.csv` and the figures."""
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
    metrics["figures"] = files
    write_json(os.path.join(out, "metrics.json"), metrics)
    return metrics
