"""Signals, metrics, CSV, JSON and figures of a simulation (the user-facing output).

Outputs are written atomically through the shared output module (`dctjax._output`): a run
writes into a hidden temporary folder beside its output folder and renames it into place, with
the package's marker, only when everything is written, so a run that fails or is interrupted
leaves the previous complete output or none (`OutputFolder`). `metrics.json` is
strict JSON (non-finite numbers are null and listed) and records what produced it: the package
version, every parameter and scenario value, the overrides and the solver settings.
"""

from __future__ import annotations

import os

import numpy as np

from .. import _simulate as simulation  # by module: a test may stand in for `simulate`
from .._output import (  # noqa: F401  (re-exported: the shared output module's names)
    MARKER,
    OutputError,
    OutputFolder,
    check_writable_folder,
    config_record,
    package_version,
    provenance,
    replace_file,
    strict_json,
    write_csv,
    write_json,
)
from .._simulate import (
    default_config,
    status_text,  # noqa: F401  (re-exported: the status line of a run)
)
from ..components import _synchroniser as sy
from ..dct._friction import friction_laws
from ..dct._powertrain import ACTUATORS
from ..dct._profile import event_name
from ..dct._topology import COORDINATES, LOCKS, SOURCES, dct_network
from ..hybrid import Network
from ._metrics import is_manoeuvre, scenario_metrics
from ._plots import plot_common, plot_shift, plot_synchroniser


def _np(x):
    return np.asarray(x)


def spring_torques(net: Network, theta) -> np.ndarray:
    """Torque in every spring (N m), (N, ns)."""
    return _np(theta) @ _np(net.spring_weights).T * _np(net.stiffness)


def signals(result, params, scenario) -> dict[str, np.ndarray]:
    """All signals of a result as named columns (units: rad, rad/s, N m, bar, -, J)."""
    net = dct_network(params.driveline)
    cols: dict[str, np.ndarray] = {"time": _np(result.ts)}
    for i, name in enumerate(COORDINATES):
        cols[name] = _np(result.theta[:, i])
    for i, name in enumerate(COORDINATES):
        cols[f"{name}_dot"] = _np(result.omega[:, i])
    for i, name in enumerate(LOCKS):
        cols[f"lock_{name}"] = _np(result.locks[:, i])
    for name in SOURCES:
        cols[name] = _np(result.source_torque(name))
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
        cols[f"shaft_{name}"] = tq + _np(result.rigid_torque(name))  # a rigid shaft's lock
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
    for t, c, k, st in zip(
        _np(h.event_times),
        _np(h.event_coupling),
        _np(h.event_kind),
        _np(h.event_stage),
        strict=True,
    ):
        if k == 0:
            continue
        name = event_name(int(c), int(k), int(st), previous)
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


def run_and_write(
    scenario,
    params,
    out: str,
    keep: dict | None = None,
    *,
    config=None,
    overrides: dict | None = None,
    friction=None,
    reduction=None,
    job: str = "simulate",
    shown_as: str | None = None,
) -> dict:
    """Simulate `scenario` and write `out/metrics.json`, `out/signals.csv` and the figures.

    `reduction`: the shafts held rigid (`simulate`'s argument; None: the full model); the
    shafts used are recorded as `metrics["rigid_shafts"]`.

    The output folder is checked before the solve (`OutputError`, a `ValueError`, if it cannot
    be written) and written atomically (`OutputFolder`). `config` is the `SolverConfig`
    (default: `default_config(scenario, friction)`, as `simulate`); `overrides` (the
    overrides given, for the record) goes into `metrics["provenance"]`. If `keep` is a dict,
    the signal columns are left in it under "cols" (for combined figures) and the `Result` under
    "result". `friction`: the contacts' friction laws, as `simulate` takes them (recorded as
    `metrics["friction"]`).

    Returns the metrics (non-finite values as floats; in the file they are null and listed
    under "non_finite_keys"). A solve that stops early is written with its status into a
    new or empty `out`, but does not replace an earlier output (`metrics["written"]` is then
    False, and the earlier output is left as it was).
    `job` names the job in the folder's marker; `shown_as` is the folder the figures are
    recorded under (default `out`; a job that stages its output elsewhere gives the final one).
    """
    config = default_config(scenario, friction) if config is None else config
    shown_as = out if shown_as is None else shown_as
    folder = OutputFolder(out, job)
    earlier = os.path.isdir(folder.target) and bool(os.listdir(folder.target))
    try:
        tmp = folder.path
        # check=False: a run that stops early is written with its status (what it did, and
        # where and why it stopped), not lost; the CLI then exits 1.
        result = simulation.simulate(
            scenario, params, config, check=False, friction=friction, reduction=reduction
        )
        cols, files = None, []
        if np.isfinite(np.asarray(result.kinetic)).any():
            cols = signals(result, params, scenario)
            metrics = scenario_metrics(result, params, scenario)
            metrics["rigid_shafts"] = list(result.rigid_shafts)
            metrics["status"] = status_text(result)
            metrics["events"] = events(result)
            metrics["energy_account_J"] = energy_account(result)
            write_csv(os.path.join(tmp, "signals.csv"), cols)
            marks = [(e["t"], e["name"]) for e in metrics["events"]]
            files = plot_common(tmp, cols, params, marks)
            if scenario.name != "cruise" and not is_manoeuvre(scenario):
                files += plot_shift(tmp, cols, params, scenario, metrics)
            if scenario.state == 1 and "sync_outcome" in metrics:
                metrics["sync_stage_starts"] = {
                    e["name"].removeprefix("S2 "): e["t"]
                    for e in reversed(metrics["events"])
                    if e["name"].removeprefix("S2 ") in sy.STAGE_NAMES
                }
                files += plot_synchroniser(tmp, cols, params, scenario, metrics)
        else:  # stopped before its first output point: no signal, only the status
            metrics = {"status": status_text(result), "events": events(result)}
            metrics["rigid_shafts"] = list(result.rigid_shafts)
        metrics["figures"] = [os.path.join(shown_as, os.path.basename(f)) for f in files]
        metrics["provenance"] = provenance(scenario, params, config, overrides)
        metrics["friction"] = friction_laws(friction).describe()
        bad = write_json(os.path.join(tmp, "metrics.json"), metrics)
        metrics["non_finite_keys"] = bad
        # A run that did not finish is written where there was nothing (its record is all
        # there is), but never over an earlier complete output (that is what the user had).
        metrics["written"] = metrics["status"] == "ok" or not earlier
        if metrics["written"]:
            folder.commit()
        else:
            folder.discard()
    except BaseException:
        folder.discard()
        raise
    if keep is not None:
        keep["cols"] = cols
        keep["result"] = result
    return metrics
