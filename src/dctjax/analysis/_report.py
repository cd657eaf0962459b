"""Signals, metrics, CSV, JSON and figures of a simulation (the user-facing output).

Outputs are written atomically: a run writes into a hidden temporary folder beside its output
folder and renames it into place only when everything is written, so a run that fails or is
interrupted leaves the previous complete output or none (`OutputFolder`). `metrics.json` is
strict JSON (non-finite numbers are null and listed) and records what produced it: the package
version, every parameter and scenario value, the overrides and the solver settings.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib.metadata
import json
import math
import os
import shutil
import tempfile
from typing import Any

import numpy as np

from .._simulate import status_text  # noqa: F401  (re-exported: the status line of a run)
from ..components import _synchroniser as sy
from ..dct._friction import friction_laws
from ..dct._powertrain import ACTUATORS
from ..dct._profile import event_name
from ..dct._topology import COORDINATES, LOCKS, SOURCES, dct_network
from ..hybrid._network import Network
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


class OutputError(ValueError):
    """An output location that cannot be written (raised before any solve)."""


OUTPUT_MARKER = "metrics.json"
"""The file that marks a folder as a dctjax output, which a new run may replace."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class OutputFolder:
    """A temporary folder beside `out` that becomes `out` only when the run succeeds.

    Built before the solve, so an output that cannot be written is found at once: `out` must
    be a folder or not exist, its parent must be writable, and an existing `out` is replaced
    only if it is empty or a dctjax output (holds `OUTPUT_MARKER`), never another folder.
    Use as a context manager: the body writes into `.path`; on a normal exit the folder is
    renamed to `out` (a previous `out` is moved aside first and removed after), on an exception
    it is removed. A process killed outright (SIGKILL) can leave the hidden
    `.NAME.partial-*` folder behind, but never a half-written `out`.
    """

    def __init__(self, out: str):
        self.out = out
        self.target = os.path.realpath(out)
        parent, base = os.path.split(self.target)
        if not base:
            raise OutputError(f"--out {out}: cannot replace the root folder")
        cwd = os.path.realpath(os.getcwd())
        if cwd == self.target or cwd.startswith(self.target + os.sep):
            raise OutputError(
                f"--out {out}: is the current folder or holds it; a run replaces "
                "its output folder, so choose a folder below it"
            )
        if os.path.lexists(self.target) and not os.path.isdir(self.target):
            raise OutputError(f"--out {out}: exists and is not a folder")
        if (
            os.path.isdir(self.target)
            and os.listdir(self.target)
            and not os.path.isfile(os.path.join(self.target, OUTPUT_MARKER))
        ):
            raise OutputError(
                f"--out {out}: exists and is not a dctjax output (no "
                f"{OUTPUT_MARKER}); a run replaces its output folder, so choose "
                "a new or empty folder"
            )
        ancestor = parent
        while not os.path.lexists(ancestor):
            ancestor = os.path.dirname(ancestor)
        if not os.path.isdir(ancestor):
            raise OutputError(f"--out {out}: {ancestor} is a file, not a folder")
        try:
            os.makedirs(parent, exist_ok=True)
        except OSError as e:
            raise OutputError(
                f"--out {out}: cannot create the folder {parent}: {e.strerror or e}"
            ) from None
        try:
            self.path = tempfile.mkdtemp(prefix=f".{base}.partial-", dir=parent)
        except OSError as e:
            raise OutputError(f"--out {out}: cannot write in {parent}: {e.strerror or e}") from None
        os.chmod(self.path, 0o777 & ~_umask())  # mkdtemp's 0700 would outlive the rename

    def commit(self) -> None:
        """Rename the temporary folder to `out`, replacing a previous output."""
        previous = None
        if os.path.isdir(self.target):
            previous = self.path + ".previous"
            os.rename(self.target, previous)
        try:
            os.rename(self.path, self.target)
        except OSError:
            if previous is not None:
                os.rename(previous, self.target)
            raise
        if previous is not None:
            shutil.rmtree(previous, ignore_errors=True)

    def discard(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self) -> OutputFolder:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            try:
                self.commit()
            except BaseException:
                self.discard()
                raise
        else:
            self.discard()


def replace_file(path: str, write) -> None:
    """Write a file atomically: `write(tmp_path)` into a temporary file beside `path`, then
    `os.replace` it onto `path`; on failure `path` is untouched and the temporary removed."""
    folder, base = os.path.split(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(
        prefix=f".{base}.partial-", dir=folder, suffix=os.path.splitext(base)[1]
    )
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def check_writable_folder(out: str) -> None:
    """Create `out` if needed and check that files can be created in it (`OutputError`)."""
    if os.path.lexists(out) and not os.path.isdir(out):
        raise OutputError(f"--out {out}: exists and is not a folder")
    try:
        os.makedirs(out, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check-", dir=out)
        os.close(fd)
        os.remove(probe)
    except OSError as e:
        raise OutputError(f"--out {out}: cannot write in it: {e.strerror or e}") from None


def strict_json(data: Any) -> tuple[Any, list[str]]:
    """`data` with every non-finite float replaced by None, and the keys where that happened
    (`"speed_sync_s"`, `"events[3].t"`); NumPy and JAX values become Python ones."""
    bad: list[str] = []

    def walk(x, key):
        if isinstance(x, dict):
            return {str(k): walk(v, f"{key}.{k}" if key else str(k)) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [walk(v, f"{key}[{i}]") for i, v in enumerate(x)]
        if hasattr(x, "__array__") and not isinstance(x, (str, bytes)):
            x = np.asarray(x)
            return walk(x.tolist(), key) if x.ndim else walk(x.item(), key)
        if isinstance(x, bool) or x is None or isinstance(x, (int, str)):
            return x
        if isinstance(x, float):
            if math.isfinite(x):
                return x
            bad.append(key)
            return None
        return repr(x)

    return walk(data, ""), bad


def package_version() -> str:
    """The installed dctjax version, or the source tree's `__version__` if not installed."""
    try:
        return importlib.metadata.version("dctjax")
    except importlib.metadata.PackageNotFoundError:
        from .. import __version__

        return __version__


def write_csv(path: str, cols: dict[str, np.ndarray]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols.keys())
        for row in zip(*cols.values(), strict=True):
            w.writerow([f"{v:.10g}" for v in row])


def write_json(path: str, data: dict) -> list[str]:
    """Write `data` as strict JSON (non-finite floats as null); return the keys that were."""
    clean, bad = strict_json(data)
    if bad and isinstance(clean, dict):
        clean["non_finite_keys"] = bad
    with open(path, "w") as f:
        f.write(json.dumps(clean, indent=2, allow_nan=False))
        f.write("\n")
    return bad


def provenance(scenario, params, config, overrides: dict | None) -> dict[str, Any]:
    """What produced a run: package version, every value of `params` and `scenario` (as
    overridden), the overrides given, the solver settings and the XLA flags of the process."""
    from .._parameter import as_dict

    return {
        "dctjax_version": package_version(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "parameters": as_dict(params),
        "scenario": as_dict(scenario),
        "overrides": dict(overrides or {}),
        "solver_config": config_record(config),
    }


def config_record(config) -> dict[str, Any]:
    """Every field of a `SolverConfig` as plain values, for a run's record."""
    return {
        f.name: np.asarray(v).item() if isinstance(v, np.ndarray) else v
        for f in dataclasses.fields(config)
        for v in [getattr(config, f.name)]
    }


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
    under "non_finite_keys"). A solve that stops early is still written, with its status.
    """
    from .._simulate import default_config, simulate
    from ._metrics import is_manoeuvre, scenario_metrics

    config = default_config(scenario, friction) if config is None else config
    with OutputFolder(out) as folder:
        tmp = folder.path
        # check=False: a run that stops early is written with its status (what it did, and
        # where and why it stopped), not lost; the CLI then exits 1.
        result = simulate(
            scenario, params, config, check=False, friction=friction, reduction=reduction
        )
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
        metrics["figures"] = [os.path.join(out, os.path.basename(f)) for f in files]
        metrics["provenance"] = provenance(scenario, params, config, overrides)
        metrics["friction"] = friction_laws(friction).describe()
        bad = write_json(os.path.join(tmp, OUTPUT_MARKER), metrics)
        metrics["non_finite_keys"] = bad
    if keep is not None:
        keep["cols"] = cols
        keep["result"] = result
    return metrics
