"""Shift optimisation: knot profiles of the CL1, CL2 and throttle commands and the synchroniser
timing `t_sync`, optimised with optax on a whole study (synchroniser + shift) under constraints.

The design (`DesignSpace`): the values of the CL1 and CL2 pressure commands and, optionally,
the throttle at `knots` knot times spread evenly over the shift window (`ProfileSchedule`; C2
smootherstep between knots, so the actuators' lags and the event guards see smooth commands),
and optionally `t_sync`. The start is the study's ramp schedule (the paper's Figure 5)
projected onto the knots by least squares (`project_schedule`); the metrics of both are
reported, so the cost of the projection is in view.

The objective (`Objective`) is a weighted sum of terms, each divided by its value at the start:
RMS vehicle jerk (m/s^3) and VDV (m/s^1.75) over the fixed cost window from the nominal shift
preparation to the horizon, the torque hole's area (N m s) and depth (N m) below the
pre-shift level from the preparation to the CL2 lock-up (a smooth edge at the lock-up), and
the post-shift shuffle (RMS of the detrended output torque, N m, over a fixed window that
starts after the latest allowed lock-up). Constraints (`Constraints`), all `g <= 0`: the shift
duration (CL2 lock-up after the nominal preparation) within its budget, the CL2 friction energy
within `cl2_energy_allowance` of the start, the knots' pressure rate within
`pressure_rate_limit`, the S2 lock at least `sync_margin` before the CL1 command starts to
fall; a clash of the synchroniser is checked on every accepted point. The linear ones, the
pressure limits [0, max_pressure] and the pressure-rate limit, are held exactly: every iterate
is projected onto their feasible set (`Problem.project`), the start included. The others enter
an augmented Lagrangian (Powell-Hestenes-Rockafellar), minimised by projected L-BFGS with a
backtracking line search (or projected Adam, `Optimiser.method`); the multipliers are updated
every `multiplier_interval` steps. With `Robust.alignments` K > 1 the terms are the mean (plus
`quantile_weight` times the `quantile`) over K chamfer alignments in one `vmap`, the
constraints the worst lane.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pickle
import re
import time
import tomllib
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._parameter import Parameters, setting
from .._simulate import SCENARIOS, Scenario, simulate
from ..analysis._metrics import (
    REFERENCE_WINDOW,
    output_torque,
    reference_window,
    shift_times,
    stage_time,
    torque_level,
    vehicle_acceleration,
    vehicle_jerk,
)
from ..components import _synchroniser as sy
from ..components._control import (
    PROFILES,
    ProfileSchedule,
    ShiftSchedule,
    knot_profile,
    profile_commands,
)
from ..dct._params import Params
from ..dct._powertrain import make_powertrain
from ..hybrid import NEVER, SolverConfig, Status, status_code, status_message

# --- settings ------------------------------------------------------------------------------


class DesignSpace(Parameters):
    """What the optimiser may change.

    `knots` knot times a profile over [`window_start`, `window_start + window_length`] (s),
    placed by `placement` (`knot_grids`: "schedule" or "even"); the CL1 and CL2 pressures at
    every knot but the first are free, the throttle knots if `throttle`, `t_sync` within
    [`t_sync_min`, `t_sync_max`] (s) if `t_sync`. A window start of 0 means the study's shift
    preparation `t_prep`.
    """

    knots: int = setting(
        8,
        "-",
        "estimate: about 8 a profile, ~60 ms apart (with "
        "placement 'schedule' at least the window's ends and the ramp "
        "schedule's breakpoints in it)",
        (2, 64, True),
        kind=int,
    )
    window_start: float = setting(
        0.0, "s", "0: the study's t_prep (the start of the shift preparation)", (0.0, 60.0, True)
    )
    window_length: float = setting(
        0.5,
        "s",
        "estimate: the baseline shift lasts 0.46 s (preparation to CL2 lock-up)",
        (0.01, 10.0, True),
    )
    placement: str = eqx.field(static=True, default="schedule")
    throttle: bool = eqx.field(static=True, default=True)
    t_sync: bool = eqx.field(static=True, default=True)
    t_sync_min: float = setting(
        0.0,
        "s",
        "0: the end of the start's torque-reference "
        "window (its first synchroniser or clutch command), so the "
        "reference level holds no synchroniser transient",
        (0.0, 60.0, True),
    )
    t_sync_max: float = setting(
        1.2,
        "s",
        "estimate: no later than the torque phase of the paper's schedule (1.1 s)",
        (0.0, 60.0, True),
    )


class Objective(Parameters):
    """Weights (-) of the objective's terms, each divided by its start value."""

    rms_jerk: float = setting(
        1.0, "-", "estimate: the shift-quality target, RMS jerk", (0.0, 1e6, True)
    )
    vdv: float = setting(0.0, "-", "estimate: off (the jerk term covers comfort)", (0.0, 1e6, True))
    torque_hole_area: float = setting(
        1.0, "-", "estimate: the shift-quality target, torque-hole area", (0.0, 1e6, True)
    )
    torque_hole_depth: float = setting(0.0, "-", "estimate: off", (0.0, 1e6, True))
    shuffle: float = setting(0.0, "-", "estimate: off (its window is reported)", (0.0, 1e6, True))


class Constraints(Parameters):
    """Limits of the design; a non-positive `shift_duration` means the start's duration."""

    shift_duration: float = setting(
        0.0,
        "s",
        "0: no longer than the starting schedule's (CL2 lock-up after the nominal t_prep)",
        (0.0, 10.0, True),
    )
    cl2_energy_allowance: float = setting(
        0.05,
        "-",
        "estimate: thermal load, CL2 friction energy at most +5 % of the start",
        (0.0, 10.0, True),
    )
    pressure_rate_limit: float = setting(
        500.0,
        "bar/s",
        "estimate: slew rate of a wet-clutch proportional valve, ~10 bar in 20 ms",
        (1.0, 1e6, True),
    )
    sync_margin: float = setting(
        0.02,
        "s",
        "estimate: S2 locked 20 ms (a few 632 Hz cycles of its ringing) before CL1 starts to open",
        (0.0, 1.0, True),
    )
    cl1_fall: float = setting(
        0.5,
        "bar",
        "estimate: CL1 has started to open when its command is this far below max_pressure",
        (0.01, 10.0, True),
    )
    shuffle_delay: float = setting(
        0.1,
        "s",
        "estimate: the shuffle window starts this long after the latest allowed lock-up",
        (0.0, 10.0, True),
    )


METHODS = ("lbfgs", "adam")
"""The optimisers of `Optimiser.method`: projected L-BFGS with a backtracking (Armijo) line
search on forward runs, or projected Adam (optax) at `learning_rate`."""
METHOD_NAMES = {"lbfgs": "L-BFGS", "adam": "Adam"}
"""Each method's name as written in reports and figures."""


class Optimiser(Parameters):
    """The method on the augmented Lagrangian (`METHODS`), its settings, and the stopping
    rule."""

    method: str = eqx.field(static=True, default="lbfgs")
    learning_rate: float = setting(
        0.01,
        "-",
        "estimate: (adam) 1 % of each design scale a step (0.1 bar, 1 ms of t_sync, 0.01 throttle)",
        (1e-6, 1.0, True),
    )
    memory: int = setting(
        10,
        "-",
        "estimate: (lbfgs) curvature pairs kept, about half the ~22 design variables",
        (1, 1000, True),
        kind=int,
    )
    initial_step: float = setting(
        0.1,
        "-",
        "estimate: (lbfgs) the largest change of a steepest-descent trial, in design "
        "units (1 bar, 10 ms of t_sync, 0.1 throttle)",
        (1e-6, 10.0, True),
    )
    backtracks: int = setting(
        10,
        "-",
        "estimate: (lbfgs) step halvings of the line search before it restarts from "
        "steepest descent (down to 1e-3 of the trial)",
        (1, 60, True),
        kind=int,
    )
    armijo: float = setting(
        1e-4,
        "-",
        "Nocedal and Wright, Numerical Optimization (2006), sec. 3.1: the sufficient-"
        "decrease constant c1",
        (1e-8, 0.5, True),
    )
    max_steps: int = setting(
        60,
        "-",
        "estimate: a budget of 60 gradient steps (~4 min on 2 cores)",
        (0, 100000, True),
        kind=int,
    )
    penalty: float = setting(
        10.0, "-", "estimate: PHR penalty on the normalised constraints", (1e-6, 1e6, True)
    )
    multiplier_interval: int = setting(
        5, "-", "estimate: steps between multiplier updates", (1, 100000, True), kind=int
    )
    rtol: float = setting(
        1e-4,
        "-",
        "estimate: stop when the Lagrangian changes less than this (relative) over a step",
        (0.0, 1.0, True),
    )
    gtol: float = setting(
        1e-3, "-", "estimate: ... and the projected gradient's norm is below this", (0.0, 1e6, True)
    )
    feasibility_tol: float = setting(
        1e-3, "-", "estimate: ... and every normalised constraint is below this", (0.0, 1e6, True)
    )


class Robust(Parameters):
    """Chamfer alignments (evenly over one tooth pitch from the study's own) and their
    aggregate."""

    alignments: int = setting(1, "-", "1: the study's alignment only", (1, 4096, True), kind=int)
    quantile: float = setting(0.9, "-", "estimate: a high quantile of each term", (0.0, 1.0, True))
    quantile_weight: float = setting(0.0, "-", "0: the mean alone", (0.0, 1e6, True))


class Solver(Parameters):
    """The study's horizon and output grid for the optimisation."""

    horizon: float = setting(
        1.8,
        "s",
        "the studies' own horizon: 0.39 s past the baseline "
        "lock-up (1.41 s), past the latest lock-up the duration "
        "constraint allows",
        (0.01, 60.0, True),
    )
    output_interval: float = setting(5e-4, "s", "the studies' grid", (1e-5, 1.0, True))
    fixed_step: float = setting(
        0.0,
        "s",
        "0: adaptive steps; else constant steps (SolverConfig.fixed_step)",
        (0.0, 1.4e-4, True),
    )


PLACEMENTS = ("schedule", "even")
CHOICES = {"placement": PLACEMENTS, "method": METHODS}
"""The settings that take a word, and the words allowed."""
STUDY_CHOICES = tuple(sorted(set(SCENARIOS) - {"cruise"}))


class Study(eqx.Module):
    """A whole optimisation study, as read from its TOML file (`load_study`)."""

    study: str = eqx.field(static=True, default="baseline")
    parameter_set: str = eqx.field(static=True, default="default")
    design: DesignSpace = DesignSpace()
    objective: Objective = Objective()
    constraints: Constraints = Constraints()
    optimiser: Optimiser = Optimiser()
    robust: Robust = Robust()
    solver: Solver = Solver()


_TABLES = {
    "design": DesignSpace,
    "objective": Objective,
    "constraints": Constraints,
    "optimiser": Optimiser,
    "robust": Robust,
    "solver": Solver,
}


def _fields(cls) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def _allowed(f: dataclasses.Field) -> str:
    from .._parameter import describe_bounds

    if "bounds" in f.metadata:
        kind = "an integer" if f.metadata.get("kind") is int else "a number"
        return f"{kind} in {describe_bounds(f.metadata['bounds'])} {f.metadata['unit']}".strip()
    return "true or false"


def study_from_dict(data: dict, origin: str = "study") -> Study:
    """A `Study` from nested tables (TOML); `ValueError` naming the key, the value and what
    is allowed for an unknown key or a bad value."""
    from ..dct._params import PARAMETER_SETS

    top = {k: v for k, v in data.items() if not isinstance(v, dict)}
    for k in top:
        if k not in ("study", "parameter_set"):
            raise ValueError(
                f"{origin}: unknown key {k!r}; allowed top-level keys: study, "
                f"parameter_set, and the tables [{'], ['.join(_TABLES)}]"
            )
    study = top.get("study", "baseline")
    if study not in STUDY_CHOICES:
        raise ValueError(f"{origin}: study: allowed {', '.join(STUDY_CHOICES)}, got {study!r}")
    pset = top.get("parameter_set", "default")
    if pset not in PARAMETER_SETS:
        raise ValueError(
            f"{origin}: parameter_set: allowed {', '.join(sorted(PARAMETER_SETS))}, got {pset!r}"
        )
    built = {}
    for table, values in data.items():
        if not isinstance(values, dict):
            continue
        if table not in _TABLES:
            raise ValueError(
                f"{origin}: unknown table [{table}]; allowed: [{'], ['.join(_TABLES)}]"
            )
        cls = _TABLES[table]
        fields = _fields(cls)
        kwargs = {}
        for key, value in values.items():
            if key not in fields:
                raise ValueError(
                    f"{origin}: [{table}] unknown key {key!r}; allowed: {', '.join(fields)}"
                )
            f = fields[key]
            if key in CHOICES:
                if value not in CHOICES[key]:
                    raise ValueError(
                        f"{origin}: [{table}] {key}: allowed "
                        f"{', '.join(map(repr, CHOICES[key]))}, got {value!r}"
                    )
            elif "bounds" not in f.metadata:
                if not isinstance(value, bool):
                    raise ValueError(
                        f"{origin}: [{table}] {key}: allowed true or false, got {value!r}"
                    )
            elif (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or (f.metadata.get("kind") is int and not isinstance(value, int))
            ):
                raise ValueError(f"{origin}: [{table}] {key}: allowed {_allowed(f)}, got {value!r}")
            kwargs[key] = value
        try:
            built[table] = cls(**kwargs)
        except ValueError as e:
            key = str(e).split(":")[0].split(".")[-1]
            f = fields.get(key)
            raise ValueError(
                f"{origin}: [{table}] {key}: allowed "
                f"{_allowed(f) if f else ''}, got {kwargs.get(key)!r}"
            ) from None
    s = Study(study=study, parameter_set=pset, **built)
    d = s.design
    if d.t_sync_min > 0 and d.t_sync_min > d.t_sync_max:
        raise ValueError(
            f"{origin}: [design] t_sync_min = {d.t_sync_min:g} s must be <= "
            f"t_sync_max = {d.t_sync_max:g} s"
        )
    return s


def load_study(path: str) -> Study:
    """Read a study TOML file (`study_from_dict`); errors name the file."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as e:
        raise ValueError(f"--config {path}: cannot read the file: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"--config {path}: TOML syntax error: {e}") from None
    return study_from_dict(data, path)


def study_dict(study: Study) -> dict:
    """The study as nested tables (the inverse of `study_from_dict`)."""
    out: dict[str, Any] = {"study": study.study, "parameter_set": study.parameter_set}
    for table in _TABLES:
        m = getattr(study, table)
        out[table] = {f.name: getattr(m, f.name) for f in dataclasses.fields(m)}
    return out


# --- the start and its projection onto the knots -------------------------------------------

STEP_ESTIMATE = 1.3e-4
"""s: the mean adaptive step of the studies (12.9 k steps in the 1.8 s baseline, held by the
~2 kHz shaft modes), for sizing the phases; a run out of phases stops with its status."""

PROJECTION_INTERVAL = 5e-4
"""s: the grid on which the ramp schedule is sampled for its least-squares projection onto the
knot profile (the studies' output interval)."""


def _breakpoints(s: ShiftSchedule) -> dict[str, list[float]]:
    """The times (s) at which each ramp command of `s` starts or ends a ramp before lock-up."""
    ti = float(s.t_inertia)
    cl1 = [s.t_prep, s.t_prep + s.prep_duration, s.t_torque, ti, ti + s.edge]
    cl2 = [s.t_fill, s.t_fill + s.edge, s.t_torque, ti, ti + s.inertia_ramp]
    if float(s.fill_pulse_pressure) != float(s.cl2_kiss_pressure):
        cl2 += [s.t_fill + s.fill_pulse_duration, s.t_fill + s.fill_pulse_duration + s.edge]
    throttle = [ti, ti + s.throttle_cut]
    return {
        "cl1": [float(t) for t in cl1],
        "cl2": [float(t) for t in cl2],
        "throttle": [float(t) for t in throttle],
    }


def knot_grids(study: Study, schedule: ShiftSchedule) -> dict[str, np.ndarray]:
    """Knot times (s) of each profile over the window [start, start + window_length].

    `placement = "schedule"`: the window's ends and the ramp schedule's own breakpoints inside
    it (so that its projection is exact where the knots can carry it), then, while fewer than
    `knots`, a knot in the middle of the widest gap; `"even"`: `knots` evenly spaced."""
    d = study.design
    a = d.window_start if d.window_start > 0 else float(schedule.t_prep)
    b = a + d.window_length
    if d.placement == "even":
        grid = np.linspace(a, b, d.knots)
        return {p: grid.copy() for p in PROFILES}
    out = {}
    for p, times in _breakpoints(schedule).items():
        t = sorted({round(x, 12) for x in [a, b] + times if a <= x <= b})
        while len(t) < d.knots:
            k = int(np.argmax(np.diff(t)))
            t.insert(k + 1, 0.5 * (t[k] + t[k + 1]))
        out[p] = np.asarray(t)
    return out


def _basis(times: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """(len(ts), n): the profile at `ts` is this matrix times the knot values."""
    eye = np.eye(times.size)
    return np.stack(
        [
            np.asarray(
                jax.vmap(lambda t, e=e: knot_profile(jnp.asarray(times), jnp.asarray(e), t))(
                    jnp.asarray(ts)
                )
            )
            for e in eye
        ],
        axis=1,
    )


def project_schedule(
    schedule: ShiftSchedule, grids: dict[str, np.ndarray], slip_pressure: float
) -> ProfileSchedule:
    """The ramp `schedule`'s CL1, CL2 and throttle commands before lock-up, fitted by least
    squares on each profile's [first knot, last knot] (the first knot exactly: it also holds
    before the window) and clipped to the allowed ranges, as a `ProfileSchedule` with the same
    other fields. `slip_pressure` (bar) is CL1's preparation level
    (`_powertrain.preparation_pressure`)."""
    from ..components._control import _clutch2_base, _throttle_base, clutch1_command

    commands = {
        "cl1": lambda t: clutch1_command(schedule, t, slip_pressure),
        "cl2": lambda t: _clutch2_base(schedule, t),
        "throttle": lambda t: _throttle_base(schedule, t),
    }
    upper = {
        "cl1": float(schedule.max_pressure),
        "cl2": float(schedule.max_pressure),
        "throttle": 1.0,
    }
    fields = {f.name: getattr(schedule, f.name) for f in dataclasses.fields(ShiftSchedule)}
    for p in PROFILES:
        times = grids[p]
        ts = np.arange(times[0], times[-1] + 0.5 * PROJECTION_INTERVAL, PROJECTION_INTERVAL)
        B = _basis(times, ts)
        y = np.asarray(jax.vmap(commands[p])(jnp.asarray(ts)))
        rest = np.linalg.lstsq(B[:, 1:], y - y[0] * B[:, 0], rcond=None)[0]
        fields[f"{p}_times"] = times
        fields[f"{p}_knots"] = np.clip(np.concatenate([[y[0]], rest]), 0.0, upper[p])
    return ProfileSchedule(**fields)


# --- the design vector ---------------------------------------------------------------------

PRESSURE_SCALE = 10.0
"""bar: a unit of the design vector for pressure knots (the default line pressure), so that
one Adam step of `learning_rate` moves a knot by `learning_rate` x 10 bar."""
THROTTLE_SCALE = 1.0
"""-: a unit of the design vector for throttle knots."""
T_SYNC_SCALE = 0.1
"""s: a unit of the design vector for t_sync."""


class Design(eqx.Module):
    """Maps the normalised design vector u to a `ProfileSchedule` and back: every knot value
    but each profile's first (the command before the window), the throttle's only if
    `throttle`, then t_sync if `t_sync`, each divided by its scale."""

    start: ProfileSchedule
    throttle: bool = eqx.field(static=True)
    t_sync: bool = eqx.field(static=True)

    @property
    def profiles(self) -> tuple[str, ...]:
        return PROFILES if self.throttle else PROFILES[:2]

    def sizes(self) -> dict[str, int]:
        return {p: int(np.size(getattr(self.start, f"{p}_knots"))) - 1 for p in self.profiles}

    def names(self) -> list[str]:
        out = [f"{p}_knots[{i}]" for p, m in self.sizes().items() for i in range(1, m + 1)]
        return out + (["t_sync"] if self.t_sync else [])

    def scales(self) -> np.ndarray:
        unit = {"cl1": PRESSURE_SCALE, "cl2": PRESSURE_SCALE, "throttle": THROTTLE_SCALE}
        s = [unit[p] for p, m in self.sizes().items() for _ in range(m)]
        return np.asarray(s + ([T_SYNC_SCALE] if self.t_sync else []))

    def vector(self, s: ProfileSchedule) -> np.ndarray:
        parts = [np.asarray(getattr(s, f"{p}_knots"))[1:] for p in self.profiles]
        if self.t_sync:
            parts.append(np.atleast_1d(np.asarray(s.t_sync)))
        return np.concatenate(parts) / self.scales()

    def schedule(self, u) -> ProfileSchedule:
        x = u * jnp.asarray(self.scales())
        leaves, where, k = [], [], 0
        for p, m in self.sizes().items():
            leaves.append(jnp.asarray(getattr(self.start, f"{p}_knots")).at[1:].set(x[k : k + m]))
            where.append(lambda s, p=p: getattr(s, f"{p}_knots"))
            k += m
        if self.t_sync:
            leaves.append(x[k])
            where.append(lambda s: s.t_sync)
        return eqx.tree_at(lambda s: [w(s) for w in where], self.start, leaves)

    def bounds(self, study: Study, t_sync_floor: float) -> tuple[np.ndarray, np.ndarray]:
        """Box of the normalised design; `t_sync_floor` (s) is used when `t_sync_min` is 0."""
        top = {
            "cl1": float(self.start.max_pressure),
            "cl2": float(self.start.max_pressure),
            "throttle": 1.0,
        }
        lo = [0.0 for p, m in self.sizes().items() for _ in range(m)]
        hi = [top[p] for p, m in self.sizes().items() for _ in range(m)]
        if self.t_sync:
            lo.append(study.design.t_sync_min or t_sync_floor)
            hi.append(study.design.t_sync_max)
        return np.asarray(lo) / self.scales(), np.asarray(hi) / self.scales()


# --- metrics of one run --------------------------------------------------------------------

DEPTH_SMOOTHING = 1.0
"""N m: scale of the smooth maximum (log-sum-exp) of the hole depth (estimate: 1 % of the
~100 N m depths)."""
HOLE_SMOOTHING = 0.1
"""N m: scale of the smooth max(level - torque, 0) (as `_metrics.HOLE_SMOOTHING`)."""
EDGE_SMOOTHING = 2e-3
"""s: width of the smooth edge of the hole window at the CL2 lock-up (estimate: the 2 ms
command edge), so the area is a smooth function of the lock-up time."""

TERMS = ("rms_jerk", "vdv", "torque_hole_area", "torque_hole_depth", "shuffle")
TERM_UNITS = {
    "rms_jerk": "m/s^3",
    "vdv": "m/s^1.75",
    "torque_hole_area": "N m s",
    "torque_hole_depth": "N m",
    "shuffle": "N m",
}
CONSTRAINTS = ("shift_duration", "cl2_energy", "pressure_rate", "sync_before_cl1")


class Windows(NamedTuple):
    """The fixed windows of one optimisation, (start, end) s each: the cost window, the
    torque level's reference window and the shuffle window; `t_prep` (s) starts the hole.
    Values, not shapes: traced into the compiled run, so one compile serves every window."""

    cost: tuple
    reference: tuple
    shuffle: tuple
    t_prep: Any


def run_metrics(
    result, params: Params, schedule: ProfileSchedule, windows: Windows, cl1_fall: float
) -> dict[str, jax.Array]:
    """The objective's terms and the raw constraint quantities of one run (jnp scalars)."""
    ts = result.ts
    dt = ts[1] - ts[0]
    start, end = windows.cost
    w = ((ts >= start) & (ts <= end)).astype(ts.dtype)
    jerk = vehicle_jerk(result, params)
    acc = vehicle_acceleration(result, params)
    tq = output_torque(result, params)
    level = torque_level(result, params, windows.reference)
    _, _, t_lock = shift_times(result, schedule)
    t_lock_c = jnp.minimum(t_lock, end)
    edge = jax.nn.sigmoid((t_lock_c - ts) / EDGE_SMOOTHING) * (ts >= windows.t_prep)
    below = HOLE_SMOOTHING * jax.nn.softplus((level - tq) / HOLE_SMOOTHING) * edge
    sw = ((ts >= windows.shuffle[0]) & (ts <= windows.shuffle[1])).astype(ts.dtype)
    # Detrended output torque in the shuffle window (least-squares line, weights sw).
    tc = ts - windows.shuffle[0]
    a = jnp.stack([jnp.ones_like(ts), tc], axis=1) * sw[:, None]
    coef = jnp.linalg.solve(a.T @ a, a.T @ (tq * sw))
    resid = (tq - coef[0] - coef[1] * tc) * sw
    t_s2 = stage_time(result, sy.LOCKED, after=0.0)
    energy = result.work[:, list(result.work_names).index("dissipated_CL2")]
    last = jnp.max(jnp.where(result.valid, jnp.arange(ts.shape[0]), 0))
    return {
        "rms_jerk": jnp.sqrt(jnp.sum(w * jerk**2) / jnp.sum(w)),
        "vdv": (jnp.sum(w * acc**4) * dt) ** 0.25,
        "torque_hole_area": jnp.sum(below) * dt,
        "torque_hole_depth": DEPTH_SMOOTHING
        * jax.nn.logsumexp(below / DEPTH_SMOOTHING + jnp.log(edge + 1e-300)),
        "shuffle": jnp.sqrt(jnp.sum(resid**2) / jnp.sum(sw)),
        "t_lock": t_lock,
        "t_s2_lock": t_s2,
        "t_cl1_fall": cl1_fall_time(schedule, cl1_fall),
        "cl2_energy": energy[last],
        "status": status_code(result.hybrid.status),
        "ring_unblocked": stage_time(result, sy.RING_UNBLOCK, after=0.0) < NEVER,
    }


def cl1_fall_time(schedule: ProfileSchedule, fall: float) -> jax.Array:
    """s: when the CL1 command first falls `fall` bar below `max_pressure` (linear
    interpolation on a `PROJECTION_INTERVAL` grid over the knots; the last knot if never)."""
    t0, t1 = schedule.cl1_times[0], schedule.cl1_times[-1]
    n = 2048
    ts = t0 + (t1 - t0) * jnp.linspace(0.0, 1.0, n)
    p = jax.vmap(lambda t: profile_commands(schedule, t, NEVER)[0])(ts)
    level = schedule.max_pressure - fall
    below = p < level
    k = jnp.argmax(below)
    k = jnp.maximum(k, 1)
    frac = (p[k - 1] - level) / jnp.where(p[k - 1] == p[k], 1.0, p[k - 1] - p[k])
    t_cross = ts[k - 1] + jnp.clip(frac, 0.0, 1.0) * (ts[k] - ts[k - 1])
    return jnp.where(jnp.any(below), jnp.where(below[0], ts[0], t_cross), t1)


SMOOTHERSTEP_PEAK = 15.0 / 8.0
"""-: the peak slope of a smootherstep over its mean (d/ds of 6s^5 - 15s^4 + 10s^3 at s = 1/2),
so the peak rate of a knot interval is this times its mean rate."""


def pressure_rates(schedule: ProfileSchedule) -> jax.Array:
    """bar/s, (n_cl1 - 1 + n_cl2 - 1,): the peak command rate between neighbouring knots of
    CL1 and CL2 (`SMOOTHERSTEP_PEAK` times the mean rate of the interval)."""
    return jnp.concatenate(
        [
            SMOOTHERSTEP_PEAK
            * jnp.abs(jnp.diff(getattr(schedule, f"{p}_knots")))
            / jnp.diff(getattr(schedule, f"{p}_times"))
            for p in ("cl1", "cl2")
        ]
    )


def project_chain(
    x: np.ndarray,
    first: float,
    lower: np.ndarray,
    upper: np.ndarray,
    reach: np.ndarray,
    tol: float = 1e-12,
    max_sweeps: int = 100_000,
) -> np.ndarray:
    """The Euclidean projection of the knot values `x` (n,) of one profile whose value before
    them is `first` onto {`lower` <= x <= `upper`, |v[i+1] - v[i]| <= `reach`[i]} with
    v = (first, x) (`reach` (n,), in the unit of x): the box and the rate limit of its knots.

    Dykstra's alternating projections (Boyle and Dykstra, 1986) over three convex sets whose
    own projections are exact: the box, the even neighbour pairs and the odd ones (each pair
    moved symmetrically onto its slab). They converge to the projection onto the
    intersection, which is never empty (the constant profile at `first` is in it when `first`
    is in the box); a `RuntimeError` if `max_sweeps` sweeps do not bring the change of a
    sweep below `tol`."""
    v = np.concatenate([[first], np.asarray(x, float)])
    lo = np.concatenate([[first], lower])
    hi = np.concatenate([[first], upper])
    c = np.asarray(reach, float)
    if not (lo[1:] <= hi[1:]).all() or (c < 0).any() or not lower.size == x.size == c.size:
        raise ValueError("project_chain: needs lower <= upper, reach >= 0 and equal sizes")
    if not lower[0] - c[0] <= first <= upper[0] + c[0]:
        raise ValueError(
            f"project_chain: the fixed value {first:g} is more than reach[0] from the first "
            "knot's box"
        )

    def pairs(z, j):
        z = z.copy()
        a, b = z[j:-1:2], z[j + 1 :: 2]
        n = min(a.size, b.size)
        a, b, r = a[:n], b[:n], c[j::2][:n]
        mid, d = 0.5 * (a + b), np.clip(b - a, -r, r)
        z[j : j + 2 * n : 2], z[j + 1 : j + 2 * n + 1 : 2] = mid - 0.5 * d, mid + 0.5 * d
        return z

    sets = (lambda z: np.clip(z, lo, hi), lambda z: pairs(z, 0), lambda z: pairs(z, 1))
    increments = [np.zeros_like(v) for _ in sets]
    for _ in range(max_sweeps):
        before = v
        for i, proj in enumerate(sets):
            y = v + increments[i]
            v = proj(y)
            increments[i] = y - v
        if np.max(np.abs(v - before)) <= tol:
            return v[1:]
    raise RuntimeError(f"project_chain: no convergence in {max_sweeps} sweeps")


# --- the problem ---------------------------------------------------------------------------


class Problem:
    """Objective and constraints of a study as compiled functions of the design vector u."""

    def __init__(
        self,
        study: Study,
        params: Params | None = None,
        config: SolverConfig | None = None,
        alignments=None,
    ):
        from ..dct._params import parameter_set

        self.study = study
        self.params = parameter_set(study.parameter_set) if params is None else params
        base = SCENARIOS[study.study]()
        sv = study.solver
        self.scenario = dataclasses.replace(
            base, name=study.study, t_end=sv.horizon, output_interval=sv.output_interval
        )
        self.ramp = self.scenario.schedule
        engine = self.scenario.engine_speed
        system = make_powertrain(self.params, self.ramp, self.scenario.chamfer_alignment, engine)
        self.slip_pressure = float(system.cl1_slip_pressure)
        grids = knot_grids(study, self.ramp)
        last = max(float(g[-1]) for g in grids.values())
        if last >= sv.horizon:
            raise ValueError(
                f"[design] window_length: the last knot ({last:g} s) must be "
                f"before the horizon ([solver] horizon = {sv.horizon:g} s)"
            )
        fitted = project_schedule(self.ramp, grids, self.slip_pressure)
        self.design = Design(fitted, study.design.throttle, study.design.t_sync)
        self.lower, self.upper = self.design.bounds(study, reference_window(self.ramp)[1])
        self._chains = self._rate_chains()
        # The start: the least-squares fit, then its projection onto the feasible set of the
        # linear constraints (the box and the pressure-rate limit), where every iterate stays.
        self.u0 = self.project(self.design.vector(fitted))
        self.start = self.design.schedule(jnp.asarray(self.u0))
        if alignments is None:
            a0 = float(self.scenario.chamfer_alignment)
            k = study.robust.alignments
            pitch = float(sy.pitch(self.params.synchroniser))
            alignments = a0 + pitch * np.arange(k) / k
        self.alignments = jnp.asarray(alignments, jnp.float64)
        self.config = self._config() if config is None else config
        # The torque level's reference: the REFERENCE_WINDOW before the earliest activity any
        # design may have (the lower bound of t_sync, the preparation, the fill), so that no
        # design puts its synchroniser transient into the level.
        end = min(
            float(self.lower[-1] * T_SYNC_SCALE) if study.design.t_sync else np.inf,
            reference_window(self.ramp)[1],
        )
        self._windows_partial = (float(self.ramp.t_prep), (max(0.0, end - REFERENCE_WINDOW), end))
        self._lanes_jit = jax.jit(self._lanes)
        self.reference = self._reference()
        self.windows = self._windows(self.duration_budget)
        # The start's metrics on the final windows (the shuffle window moves with the budget).
        self.reference = {
            k: np.asarray(v) for k, v in self._lanes_jit(jnp.asarray(self.u0), self.windows).items()
        }
        self._vg = jax.jit(jax.value_and_grad(self._lagrangian, has_aux=True))

    def _rate_chains(self) -> list[tuple[slice, float, np.ndarray]]:
        """(slice of u, fixed first value, reach (n,)) of each pressure profile, in design
        units: the pressure-rate limit as |v[i+1] - v[i]| <= reach[i] (`pressure_rates`)."""
        out, k = [], 0
        scales = self.design.scales()
        limit = self.study.constraints.pressure_rate_limit
        for p, m in self.design.sizes().items():
            if p in ("cl1", "cl2"):
                times = np.asarray(getattr(self.design.start, f"{p}_times"))
                first = float(np.asarray(getattr(self.design.start, f"{p}_knots"))[0])
                reach = limit * np.diff(times) / SMOOTHERSTEP_PEAK / scales[k]
                out.append((slice(k, k + m), first / scales[k], reach))
            k += m
        return out

    def project(self, u) -> np.ndarray:
        """The nearest design (Euclidean, in design units) to `u` inside the box and the
        pressure-rate limit (`project_chain` for each pressure profile): the feasible set of
        the linear constraints, onto which every iterate of `optimise` is projected."""
        u = np.clip(np.asarray(u, float), self.lower, self.upper)
        for sl, first, reach in self._chains:
            u[sl] = project_chain(u[sl], first, self.lower[sl], self.upper[sl], reach)
        return u

    def _config(self) -> SolverConfig:
        """Short phases with a checkpoint at every step, so that `jax.grad` recomputes
        nothing (`SolverConfig` docstring), and phases for every step, event and output
        window: steps estimated at one per `STEP_ESTIMATE` s (adaptive) or the fixed step."""
        fixed = self.study.solver.fixed_step or None
        steps = self.scenario.t_end / (fixed or STEP_ESTIMATE)
        points = round(self.scenario.t_end / self.scenario.output_interval) + 1
        n = math.ceil(1.3 * steps / 100 + self.scenario.max_phases + points / 256) + 10
        return SolverConfig(
            n_phases=n, max_steps=100, checkpoints=100, solver="Bosh3", fixed_step=fixed
        )

    def _windows(self, budget: float) -> Windows:
        t_prep, ref = self._windows_partial
        c = self.study.constraints
        sh0 = min(
            t_prep + budget + float(self.ramp.lockup_ramp) + c.shuffle_delay,
            self.scenario.t_end - 0.05,
        )
        return Windows((t_prep, self.scenario.t_end), ref, (sh0, self.scenario.t_end), t_prep)

    def _reference(self) -> dict:
        """Metrics of the start (the projected schedule) on the alignment lanes, and the
        duration budget they set."""
        c = self.study.constraints
        budget = c.shift_duration if c.shift_duration > 0 else 0.5
        m = self._lanes_jit(jnp.asarray(self.u0), self._windows(budget))
        m = {k: np.asarray(v) for k, v in m.items()}
        status = np.asarray(m["status"])
        if np.any(status != status_code(Status.ok)):
            raise ValueError(
                f"the start's run did not finish (status "
                f"{status_message(status[status != status_code(Status.ok)][0])})"
            )
        if not np.all(m["t_lock"] < NEVER):
            raise ValueError(
                "the start's CL2 does not lock up before the horizon "
                f"([solver] horizon = {self.scenario.t_end:g} s)"
            )
        # The objective and constraints are scaled by these values: a non-finite one would
        # make every later value and gradient non-finite, so it is an error here, by name.
        bad = [k for k, v in m.items() if k != "t_lock" and not np.all(np.isfinite(v))]
        if bad:
            lanes = np.flatnonzero(~np.isfinite(m[bad[0]]))
            raise ValueError(
                f"the start's metrics are not finite: {', '.join(bad)} (lanes {lanes.tolist()} "
                f"of {status.size})"
            )
        self.duration_budget = (
            c.shift_duration
            if c.shift_duration > 0
            else float(np.max(m["t_lock"])) - float(self.ramp.t_prep)
        )
        return m

    def _lanes(self, u, windows: Windows):
        sched = self.design.schedule(u)
        cl1_fall = self.study.constraints.cl1_fall

        def one(a):
            sc = eqx.tree_at(lambda s: (s.schedule, s.chamfer_alignment), self.scenario, (sched, a))
            r = simulate(sc, self.params, self.config)
            return run_metrics(r, self.params, sched, windows, cl1_fall)

        return jax.vmap(one)(self.alignments)

    def _aggregate(self, lanes):
        r = self.study.robust
        terms = {}
        for k in TERMS:
            v = lanes[k]
            terms[k] = jnp.mean(v) + (
                r.quantile_weight * jnp.quantile(v, r.quantile) if r.quantile_weight > 0 else 0.0
            )
        return terms

    def _evaluate(self, u, lanes=None):
        """(terms, constraints g, lanes) at u; `lanes` if already simulated."""
        lanes = self._lanes(u, self.windows) if lanes is None else lanes
        terms = self._aggregate(lanes)
        sched = self.design.schedule(u)
        c = self.study.constraints
        t_prep = self.windows.t_prep
        e0 = float(np.max(self.reference["cl2_energy"]))
        g = {
            # s over the budget (normalised by 0.1 s below)
            "shift_duration": jnp.max(lanes["t_lock"]) - t_prep - self.duration_budget,
            "cl2_energy": jnp.max(lanes["cl2_energy"]) / e0 - (1.0 + c.cl2_energy_allowance),
            "pressure_rate": pressure_rates(sched) / c.pressure_rate_limit - 1.0,
            # (a study that starts with S2 engaged, State 2, has nothing to wait for)
            "sync_before_cl1": (
                jnp.max(lanes["t_s2_lock"]) + c.sync_margin - lanes["t_cl1_fall"][0]
            )
            if self.scenario.state == 1
            else jnp.asarray(-1.0),
        }
        return terms, g, lanes

    CONSTRAINT_SCALES = {
        "shift_duration": 0.01,
        "cl2_energy": 0.01,
        "pressure_rate": 0.1,
        "sync_before_cl1": 0.01,
    }
    """Units in which the augmented Lagrangian sees each constraint (s, -, -, s): 10 ms, 1 %
    of the start's energy, 10 % of the rate limit, 10 ms (estimates: a violation of one unit
    matters as much as one unit of the normalised objective)."""

    def weights(self) -> dict[str, float]:
        return {k: float(getattr(self.study.objective, k)) for k in TERMS}

    def objective(self, terms) -> jax.Array:
        ref = self._aggregate({k: jnp.asarray(v) for k, v in self.reference.items()})
        return sum(w * terms[k] / ref[k] for k, w in self.weights().items() if w > 0)

    def _lagrangian(self, u, multipliers, penalty, lanes=None):
        terms, g, lanes = self._evaluate(u, lanes)
        f = self.objective(terms)
        al = f
        for k in CONSTRAINTS:
            gk = g[k] / self.CONSTRAINT_SCALES[k]
            lam = multipliers[k]
            al = al + jnp.sum(
                (jnp.maximum(0.0, lam + penalty * gk) ** 2 - lam**2) / (2.0 * penalty)
            )
        return al, (f, terms, g, lanes)

    def value_and_grad(self, u, multipliers, penalty):
        """(Lagrangian, (objective, terms, constraints, lanes)), gradient with respect to u."""
        mult = {k: jnp.asarray(v) for k, v in multipliers.items()}
        return self._vg(jnp.asarray(u), mult, jnp.asarray(penalty))

    def lagrangian(self, u, multipliers, penalty):
        """(Lagrangian, (objective, terms, constraints, lanes)) at u, forward only (the
        compiled run of `evaluate`, then the cheap algebra eagerly)."""
        lanes = self._lanes_jit(jnp.asarray(u), self.windows)
        mult = {k: jnp.asarray(v) for k, v in multipliers.items()}
        return self._lagrangian(jnp.asarray(u), mult, jnp.asarray(penalty), lanes)

    def evaluate(self, u, windows: Windows | None = None) -> dict:
        """The lanes' metrics (numpy) at u, forward only (the compiled run the reference
        uses)."""
        w = self.windows if windows is None else windows
        return {k: np.asarray(v) for k, v in self._lanes_jit(jnp.asarray(u), w).items()}

    def initial_multipliers(self) -> dict[str, np.ndarray]:
        n = int(np.size(pressure_rates(self.start)))
        return {
            "shift_duration": np.zeros(()),
            "cl2_energy": np.zeros(()),
            "pressure_rate": np.zeros(n),
            "sync_before_cl1": np.zeros(()),
        }

    def update_multipliers(self, mult, g, penalty):
        return {
            k: np.maximum(
                0.0, np.asarray(mult[k]) + penalty * np.asarray(g[k]) / self.CONSTRAINT_SCALES[k]
            )
            for k in CONSTRAINTS
        }

    def violation(self, g) -> float:
        """Largest normalised constraint violation (0 when feasible)."""
        return float(
            max(
                np.max(np.maximum(np.asarray(g[k]) / self.CONSTRAINT_SCALES[k], 0.0))
                for k in CONSTRAINTS
            )
        )


def clash(lanes) -> bool:
    """Whether any lane's synchroniser locked without ring unblocking (a clash) or failed."""
    status = np.asarray(lanes["status"])
    locked = np.asarray(lanes["t_s2_lock"]) < NEVER
    return bool(
        np.any(status != status_code(Status.ok))
        or np.any(locked & ~np.asarray(lanes["ring_unblocked"]))
    )


# --- the optimisation loop -----------------------------------------------------------------

CHECKPOINT = "checkpoint.pkl"


def _projected_gradient(u, g, project) -> float:
    """Norm of the projected-gradient step u - P(u - g) (zero at a KKT point of the feasible
    set of the linear constraints, `Problem.project`)."""
    return float(np.linalg.norm(u - project(u - g)))


def _runtime_reason(error: Exception) -> str:
    """The message of the run-time check that failed inside a compiled function (the
    paragraph after an equinox error's name), else the error's first line."""
    text = str(error)
    m = re.search(r"EquinoxRuntimeError: (.*?)(?:\n\s*\n|$)", text, re.DOTALL)
    if m:
        return " ".join(m.group(1).split())
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[0] if lines else type(error).__name__


def _two_loop(g, pairs) -> np.ndarray:
    """-H g: the L-BFGS direction from the curvature `pairs` [(s, y), ...], oldest first, with
    the initial matrix (s'y / y'y) I of the newest pair (Nocedal and Wright, 2006, alg. 7.4)."""
    q = np.array(g, float)
    alphas = []
    for s, y in reversed(pairs):
        rho = 1.0 / float(np.dot(y, s))
        a = rho * float(np.dot(s, q))
        q -= a * y
        alphas.append((rho, a, s, y))
    s, y = pairs[-1]
    q *= float(np.dot(s, y)) / float(np.dot(y, y))
    for rho, a, s, y in reversed(alphas):
        q += (a - rho * float(np.dot(y, q))) * s
    return -q


def _lbfgs_step(problem, u, al, grad, mult, state) -> tuple[np.ndarray, dict, dict]:
    """One projected L-BFGS step from u (Lagrangian `al`, gradient `grad`): the direction
    from the kept pairs (steepest descent scaled to `initial_step` if none), trials
    P(u + a d) for a = 1, 1/2, ... accepted on sufficient decrease (Armijo, on the decrease
    the projected step predicts), each a forward run; if none is accepted the pairs are
    dropped and the steepest descent is tried. Returns (new u, new state, line-search
    record); the new u is u itself when no trial decreased the Lagrangian."""
    opt = problem.study.optimiser
    pairs = list(state["pairs"])

    def steepest():
        return -grad * (opt.initial_step / max(float(np.max(np.abs(grad))), 1e-300))

    d = _two_loop(grad, pairs) if pairs else steepest()
    forwards = 0
    for attempt in ("quasi-newton", "steepest") if pairs else ("steepest",):
        if attempt == "steepest" and pairs:
            pairs, d = [], steepest()
        a = 1.0
        for _ in range(opt.backtracks + 1):
            trial = problem.project(u + a * d)
            predicted = float(np.dot(grad, trial - u))
            if not predicted < 0.0:
                break  # not a descent direction once projected: no smaller step helps
            try:
                value = float(problem.lagrangian(trial, mult, opt.penalty)[0])
            except jax.errors.JaxRuntimeError:
                value = np.nan  # a run-time check failed at the trial: reject it
            forwards += 1
            if np.isfinite(value) and value <= float(al) + opt.armijo * predicted:
                new = {"pairs": pairs, "u_prev": u, "g_prev": grad, "pair_valid": True}
                return trial, new, {"forward_evaluations": forwards, "step": a, "kind": attempt}
            a *= 0.5
    new = {"pairs": [], "u_prev": None, "g_prev": None, "pair_valid": False}
    return u, new, {"forward_evaluations": forwards, "step": 0.0, "kind": "none"}


def _add_pair(state, u, grad, memory) -> dict:
    """The state with the pair (u - u_prev, grad - g_prev) kept if its curvature is positive
    (s'y > 1e-10 |s| |y|, so that H stays positive definite)."""
    if not state["pair_valid"] or state["u_prev"] is None:
        return state
    s, y = np.asarray(u) - state["u_prev"], np.asarray(grad) - state["g_prev"]
    pairs = list(state["pairs"])
    if float(np.dot(s, y)) > 1e-10 * float(np.linalg.norm(s) * np.linalg.norm(y)):
        pairs = (pairs + [(s, y)])[-memory:]
    return dict(state, pairs=pairs)


def _save_checkpoint(folder: str, state: dict) -> None:
    from ..analysis._report import replace_file

    def write(path):
        with open(path, "wb") as f:
            pickle.dump(state, f)

    replace_file(os.path.join(folder, CHECKPOINT), write)


def _load_checkpoint(folder: str) -> dict:
    path = os.path.join(folder, CHECKPOINT)
    if not os.path.isfile(path):
        raise ValueError(
            f"--resume {folder}: no {CHECKPOINT} there (not an optimisation "
            "folder, or its run stopped before the first step)"
        )
    with open(path, "rb") as f:
        return pickle.load(f)


def _record(k, f, al, terms, g, gnorm, pgnorm, mult, u, problem, seconds, lanes):
    return {
        "step": k,
        "objective": float(f),
        "lagrangian": float(al),
        "terms": {t: float(v) for t, v in terms.items()},
        "constraints": {c: float(np.max(np.asarray(v))) for c, v in g.items()},
        "multipliers": {c: float(np.max(np.asarray(v))) for c, v in mult.items()},
        "violation": problem.violation(g),
        "gradient_norm": gnorm,
        "projected_gradient_norm": pgnorm,
        "clash": clash(lanes),
        "t_lock_s": float(np.max(np.asarray(lanes["t_lock"]))),
        "x": (np.asarray(u) * problem.design.scales()).tolist(),
        "seconds": seconds,
        "forward_evaluations": 0,
    }


def optimise(
    problem: Problem,
    steps: int | None = None,
    folder: str | None = None,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict:
    """Minimise the augmented Lagrangian of `problem` over the feasible set of its linear
    constraints (`Problem.project`) by `Optimiser.method`: projected L-BFGS with a
    backtracking line search (`_lbfgs_step`) or projected Adam; returns the run's record
    (history, best point, stop reason). With `folder`, a checkpoint (design vector, the
    method's state, multipliers, history) is written there atomically after every step, and
    `resume` continues from it exactly. `stop_after` (steps) ends the call early as an
    interruption would (for tests of the resume).

    A step is one value-and-gradient; an L-BFGS step adds the forward runs of its line
    search (`forward_evaluations` in its record). If no trial decreases the Lagrangian, not
    even along the steepest descent, the multipliers are updated at once while a constraint
    is violated, and the run stops ("line search failed") once every constraint holds."""
    opt = problem.study.optimiser
    steps = opt.max_steps if steps is None else steps
    adam = optax.adam(opt.learning_rate)

    def fresh_state():
        if opt.method == "adam":
            return adam.init(jnp.asarray(problem.u0))
        return {"pairs": [], "u_prev": None, "g_prev": None, "pair_valid": False}

    if resume:
        ck = _load_checkpoint(folder)
        if not np.array_equal(ck["u0"], problem.u0) or ck["study"] != study_dict(problem.study):
            raise ValueError(
                f"--resume {folder}: the checkpoint is of another study "
                "(a different configuration or start)"
            )
        u, state, mult, history = ck["u"], ck["state"], ck["multipliers"], ck["history"]
        k0, elapsed = ck["step"], ck["seconds"]
    else:
        u, state = problem.u0.copy(), fresh_state()
        mult, history, k0, elapsed = problem.initial_multipliers(), [], 0, 0.0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, initial=min(k0, steps), desc="optimise", unit="step")
    t_start = time.perf_counter() - elapsed
    reason = "step cap"
    k = k0
    done = 0
    while True:
        try:
            (al, (f, terms, g, lanes)), grad = problem.value_and_grad(u, mult, opt.penalty)
        except jax.errors.JaxRuntimeError as e:
            raise FloatingPointError(
                f"optimise: the value and gradient at step {k} failed inside the compiled "
                f"solve ({_runtime_reason(e)}); "
                + (
                    f"the checkpoint keeps the {k} steps before it"
                    if folder is not None and k > 0
                    else "no step was taken"
                )
            ) from None
        grad = np.asarray(grad)
        if not (np.isfinite(float(al)) and np.all(np.isfinite(grad))):
            raise FloatingPointError(f"optimise: Lagrangian or gradient not finite at step {k}")
        if opt.method == "lbfgs":
            state = _add_pair(state, u, grad, opt.memory)
        pg = _projected_gradient(np.asarray(u), grad, problem.project)
        rec = _record(
            k,
            f,
            al,
            terms,
            g,
            float(np.linalg.norm(grad)),
            pg,
            mult,
            u,
            problem,
            time.perf_counter() - t_start,
            lanes,
        )
        if len(history) > k:  # resumed exactly at a recorded step
            history = history[:k]
        history.append(rec)
        if bar is not None:
            bar.set_postfix(cost=f"{rec['objective']:.4f}", violation=f"{rec['violation']:.2e}")
        prev = history[-2]["lagrangian"] if len(history) > 1 else None
        converged = (
            prev is not None
            and abs(prev - rec["lagrangian"]) <= opt.rtol * abs(prev)
            and pg <= opt.gtol
            and rec["violation"] <= opt.feasibility_tol
            and not rec["clash"]
        )
        if converged:
            reason = "converged"
            break
        if k >= steps:
            break
        update_now = False
        if opt.method == "adam":
            updates, state = adam.update(jnp.asarray(grad), state, jnp.asarray(u))
            u = problem.project(np.asarray(optax.apply_updates(jnp.asarray(u), updates)))
        else:
            u, state, search = _lbfgs_step(problem, np.asarray(u), al, grad, mult, state)
            rec["line_search"] = search
            rec["forward_evaluations"] = search["forward_evaluations"]
            if search["kind"] == "none":
                if rec["violation"] <= opt.feasibility_tol:
                    reason = "line search failed"
                    break
                update_now = True
        k += 1
        if update_now or k % opt.multiplier_interval == 0:
            mult = problem.update_multipliers(mult, g, opt.penalty)
            if opt.method == "lbfgs":
                # The Lagrangian changed: a pair across the update would mix two functions.
                state = dict(state, pair_valid=False)
        if bar is not None:
            bar.update(1)
        if folder is not None:
            _save_checkpoint(
                folder,
                {
                    "u": u,
                    "state": jax.device_get(state),
                    "multipliers": mult,
                    "history": history,
                    "step": k,
                    "seconds": time.perf_counter() - t_start,
                    "u0": problem.u0,
                    "study": study_dict(problem.study),
                },
            )
        done += 1
        if stop_after is not None and done >= stop_after:
            reason = "interrupted"
            break
    if bar is not None:
        bar.close()
    feasible = [h for h in history if h["violation"] <= opt.feasibility_tol and not h["clash"]]
    best = min(feasible or history, key=lambda h: h["objective"])
    return {
        "history": history,
        "best": best,
        "stop_reason": reason,
        "feasible_best": bool(feasible),
        "steps": history[-1]["step"],
        "method": opt.method,
        "forward_evaluations": sum(h["forward_evaluations"] for h in history),
        "seconds": time.perf_counter() - t_start,
        "multipliers": {c: np.asarray(v).tolist() for c, v in mult.items()},
    }


# --- re-simulation, outputs and the product ------------------------------------------------

STUDY_FILE = "study.toml"


def profile_scenario(scenario: Scenario, overrides: dict) -> Scenario:
    """`scenario` with a `ProfileSchedule` built from the knot values among `overrides`
    (`schedule.cl1_times`, `cl1_knots`, ... `throttle_knots`, flattened names), or
    unchanged if there are none; `ValueError` naming what is missing."""
    keys = tuple(f"{p}_{k}" for p in PROFILES for k in ("times", "knots"))
    found = {
        k: v
        for name, v in overrides.items()
        for k in keys
        if name in (k, f"schedule.{k}", f"scenario.schedule.{k}")
    }
    if not found:
        return scenario
    missing = [k for k in keys if k not in found]
    if missing:
        raise ValueError(
            f"a knot-profile schedule needs all of {', '.join(keys)}; missing {', '.join(missing)}"
        )
    s = scenario.schedule
    fields = {f.name: getattr(s, f.name) for f in dataclasses.fields(ShiftSchedule)}
    return dataclasses.replace(scenario, schedule=ProfileSchedule(**fields, **found))


def schedule_toml(
    study: Study, scenario: Scenario, schedule: ProfileSchedule, note: str = ""
) -> str:
    """A TOML file that `dctjax simulate --scenario STUDY --config FILE` runs: the horizon,
    grid and every schedule value (the knot profiles and the scalar fields)."""

    def fmt(v):
        a = np.asarray(v)
        if a.ndim:
            return "[" + ", ".join(f"{float(x):.12g}" for x in a) + "]"
        return f"{float(a):.12g}"

    lines = [
        f"# {note}" if note else "",
        f"# dctjax simulate --scenario {study.study} --config THIS_FILE",
        f'parameter_set = "{study.parameter_set}"',
        f"t_end = {scenario.t_end:.12g}",
        f"output_interval = {scenario.output_interval:.12g}",
        "",
        "[schedule]",
    ]
    for f in dataclasses.fields(schedule):
        lines.append(f"{f.name} = {fmt(getattr(schedule, f.name))}")
    return "\n".join(x for x in lines if x is not None) + "\n"


def study_toml(study: Study) -> str:
    """The study as a TOML text `load_study` reads back."""
    d = study_dict(study)
    lines = [f'study = "{d["study"]}"', f'parameter_set = "{d["parameter_set"]}"']
    for table in _TABLES:
        lines.append(f"\n[{table}]")
        for k, v in d[table].items():
            lines.append(f"{k} = {str(v).lower() if isinstance(v, bool) else repr(v)}")
    return "\n".join(lines) + "\n"


def exact_metrics(
    problem: Problem,
    schedule: ShiftSchedule,
    t_end: float | None = None,
    alignment: float | None = None,
):
    """(`scenario_metrics`, Result) of one run of the study with `schedule` at the
    study's solver settings (exact friction law, adaptive steps)."""
    from ..analysis._metrics import scenario_metrics

    sc = dataclasses.replace(problem.scenario, schedule=schedule)
    if t_end is not None:
        sc = dataclasses.replace(sc, t_end=t_end)
    if alignment is not None:
        sc = eqx.tree_at(lambda s: s.chamfer_alignment, sc, jnp.asarray(alignment))
    r = simulate(
        sc, problem.params, SolverConfig(n_phases=problem.config.n_phases + 100), check=False
    )
    m = scenario_metrics(r, problem.params, sc)
    m["status"] = Status[r.hybrid.status]
    return m, r


VERIFY_KEYS = (
    "rms_jerk_mps3",
    "torque_hole_area_Nms",
    "torque_hole_Nm",
    "vdv",
    "shift_duration_s",
    "clutch2_energy_J",
    "post_shift_amplitude_radps",
    "cl1_stick_slip_s",
)


def verify(
    problem: Problem, schedules: dict[str, ShiftSchedule], n: int = 64, extra_horizon: float = 0.5
) -> dict:
    """Re-simulate each schedule on the horizon + `extra_horizon` (s) over `n` chamfer
    alignments the optimisation did not use (midway between n even points of a pitch, offset
    from the study's), forward with the exact friction law; mean, max and the fraction of
    clean / partial-clash outcomes of each metric in `VERIFY_KEYS`."""
    from ..analysis._metrics import scenario_metrics

    pitch = float(sy.pitch(problem.params.synchroniser))
    a0 = float(problem.scenario.chamfer_alignment)
    alignments = a0 + pitch * (np.arange(n) + 0.5) / n + 0.1234 * pitch / n
    sc = dataclasses.replace(problem.scenario, t_end=problem.scenario.t_end + extra_horizon)
    config = SolverConfig(n_phases=problem.config.n_phases + 150)
    out = {"alignments": n, "extra_horizon_s": extra_horizon, "t_end_s": sc.t_end}
    for label, schedule in schedules.items():
        rows = []
        for a in alignments:
            s = eqx.tree_at(
                lambda x: (x.schedule, x.chamfer_alignment),
                dataclasses.replace(sc, schedule=schedule),
                (schedule, jnp.asarray(a)),
            )
            r = simulate(s, problem.params, config, check=False)
            m = scenario_metrics(r, problem.params, s)
            m["ok"] = bool(r.hybrid.status == Status.ok)
            rows.append(m)
        summary = {}
        for k in VERIFY_KEYS:
            v = np.array([float(r.get(k, np.nan)) for r in rows])
            fin = v[np.isfinite(v)]
            summary[k] = {
                "mean": float(np.mean(fin)) if fin.size else None,
                "max": float(np.max(fin)) if fin.size else None,
                "finite": int(fin.size),
            }
        outcomes = [r.get("sync_outcome", "n/a") for r in rows]
        summary["outcomes"] = {o: outcomes.count(o) for o in sorted(set(outcomes))}
        summary["solver_ok"] = int(sum(r["ok"] for r in rows))
        out[label] = summary
    return out


TABLE_KEYS = (
    "rms_jerk_mps3",
    "torque_hole_area_Nms",
    "torque_hole_Nm",
    "vdv",
    "shift_duration_s",
    "cl2_lock_s",
    "clutch2_energy_J",
    "clutch1_energy_J",
    "post_shift_amplitude_radps",
    "cl1_stick_slip_s",
    "sync_lock_s",
    "sync_outcome",
    "shift_cost",
    "solver_steps",
)


def metrics_table(columns: dict[str, dict]) -> str:
    """A Markdown table of `TABLE_KEYS` for each labelled `scenario_metrics`, with the change
    of the last column against the first."""
    labels = list(columns)
    head = "| metric | " + " | ".join(labels) + " | change |\n|---|" + "---|" * (len(labels) + 1)
    rows = [head]
    for k in TABLE_KEYS:
        vals = [columns[c].get(k, float("nan")) for c in labels]

        def f(v):
            return v if isinstance(v, str) else f"{float(v):.5g}"

        change = ""
        a, b = vals[0], vals[-1]
        if not isinstance(a, str) and np.isfinite(a) and np.isfinite(b) and a != 0:
            change = f"{100 * (b - a) / abs(a):+.1f} %"
        rows.append(f"| {k} | " + " | ".join(f(v) for v in vals) + f" | {change} |")
    return "\n".join(rows) + "\n"


def plot_history(path: str, record: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = record["history"]
    steps = [r["step"] for r in h]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    ax[0].plot(steps, [r["objective"] for r in h], "o-", label="objective")
    ax[0].plot(steps, [r["lagrangian"] for r in h], ".--", label="augmented Lagrangian")
    ax[0].set(xlabel="step", ylabel="(start = sum of weights)", title="cost")
    ax[0].legend()
    for c in CONSTRAINTS:
        ax[1].plot(steps, [r["constraints"][c] for r in h], label=c)
        ax[2].plot(steps, [r["multipliers"][c] for r in h], label=c)
    ax[1].axhline(0.0, color="k", lw=0.5)
    ax[1].set(xlabel="step", ylabel="g (<= 0 feasible; s or -)", title="constraints")
    ax[2].set(xlabel="step", ylabel="multiplier", title="multipliers")
    ax[1].legend(fontsize=7)
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_overlay(path: str, params: Params, runs: dict) -> None:
    """Pressures, throttle, speeds, output torque and jerk of each labelled Result."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 2, figsize=(14, 11))
    ax = ax.ravel()
    for (label, r), style in zip(runs.items(), ("-", "--", ":"), strict=False):
        t = np.asarray(r.ts)
        ax[0].plot(t, np.asarray(r.actuator("p_CL1")), style, label=f"CL1 {label}")
        ax[0].plot(t, np.asarray(r.actuator("p_CL2")), style, label=f"CL2 {label}")
        ax[1].plot(t, np.asarray(r.actuator("throttle")), style, label=label)
        ax[2].plot(t, np.asarray(r.speed("theta1")), style, label=f"engine {label}")
        ax[3].plot(t, np.asarray(r.actuator("sleeve_x")) * 1e3, style, label=label)
        ax[4].plot(t, np.asarray(output_torque(r, params)), style, label=label)
        ax[5].plot(t, np.asarray(vehicle_jerk(r, params)), style, label=label)
    titles = [
        ("clutch pressures (lagged)", "bar"),
        ("throttle", "-"),
        ("engine speed", "rad/s"),
        ("S2 sleeve", "mm"),
        ("output torque", "N m"),
        ("vehicle jerk", "m/s^3"),
    ]
    for a, (title, unit) in zip(ax, titles, strict=True):
        a.set(title=title, ylabel=unit, xlabel="t (s)")
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _prepare_folder(out: str, resume: bool) -> None:
    if resume:
        if not os.path.isfile(os.path.join(out, CHECKPOINT)):
            _load_checkpoint(out)  # raises the message naming the folder
        return
    if os.path.lexists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out}: exists and is not a folder")
    if os.path.isdir(out) and os.listdir(out):
        if os.path.isfile(os.path.join(out, CHECKPOINT)):
            raise ValueError(
                f"--out {out}: holds an optimisation; continue it with --resume "
                f"{out}, or choose a new folder"
            )
        raise ValueError(f"--out {out}: exists and is not empty; choose a new or empty folder")
    os.makedirs(out, exist_ok=True)


def optimise_shift(
    study: Study | str | dict = "baseline",
    out: str | None = None,
    *,
    resume: bool = False,
    steps: int | None = None,
    progress: bool = True,
    params: Params | None = None,
    verify_alignments: int = 0,
    figures: bool = True,
    stop_after: int | None = None,
    problem: Problem | None = None,
) -> dict:
    """Optimise the shift of `study` (a `Study`, a study TOML path, nested tables, or the
    name of a study, with the defaults) and, with `out`, write `optimise.json`,
    `best_schedule.toml`, `start_schedule.toml`, `metrics.md` and the figures there (a
    checkpoint after every step; `resume=True` continues the run in `out`). `steps` overrides
    the study's step cap; `verify_alignments` > 0 re-simulates start and best over that many
    unseen alignments on the horizon + 0.5 s; `problem`, the study's compiled `Problem` if one
    is at hand. Returns the record written to optimise.json."""
    from ..analysis._report import provenance, replace_file, write_json

    if isinstance(study, str) and study.endswith(".toml"):
        study = load_study(study)
    elif isinstance(study, str):
        study = study_from_dict({"study": study})
    elif isinstance(study, dict):
        study = study_from_dict(study)
    if out is not None:
        if resume:
            saved = os.path.join(out, STUDY_FILE)
            if os.path.isfile(saved):
                on_disk = load_study(saved)
                if study_dict(on_disk) != study_dict(study) and study != Study():
                    raise ValueError(
                        f"--resume {out}: the study differs from the one the run "
                        f"started with ({saved})"
                    )
                study = on_disk
        _prepare_folder(out, resume)
        if not resume:
            replace_file(
                os.path.join(out, STUDY_FILE), lambda p: open(p, "w").write(study_toml(study))
            )
    t0 = time.perf_counter()
    problem = Problem(study, params) if problem is None else problem
    setup_s = time.perf_counter() - t0
    record = optimise(problem, steps, out, resume, progress, stop_after)
    record["setup_seconds"] = setup_s
    if record["stop_reason"] == "interrupted":
        return record
    best = problem.design.schedule(
        jnp.asarray(np.asarray(record["best"]["x"]) / problem.design.scales())
    )
    m_ramp, r_ramp = exact_metrics(problem, problem.ramp)
    m_start, r_start = exact_metrics(problem, problem.start)
    m_best, r_best = exact_metrics(problem, best)
    record.update(
        {
            "study": study_dict(study),
            "design_variables": problem.design.names(),
            "design_scales": problem.design.scales().tolist(),
            "start_x": (problem.u0 * problem.design.scales()).tolist(),
            "duration_budget_s": problem.duration_budget,
            "windows": problem.windows._asdict(),
            "metrics": {"paper_schedule": m_ramp, "projected_start": m_start, "best": m_best},
            "simulations": simulation_count(record["history"]),
            "provenance": provenance(problem.scenario, problem.params, problem.config, None),
            "wall_seconds": time.perf_counter() - t0,
        }
    )
    if verify_alignments > 0:
        record["verification"] = verify(
            problem, {"projected_start": problem.start, "best": best}, verify_alignments
        )
    if out is not None:
        write_json(os.path.join(out, "optimise.json"), record)
        for name, sched, note in (
            ("best_schedule.toml", best, "best schedule found"),
            ("start_schedule.toml", problem.start, "the paper's schedule projected onto the knots"),
        ):
            text = schedule_toml(study, problem.scenario, sched, note)
            replace_file(os.path.join(out, name), lambda p, t=text: open(p, "w").write(t))
        table = metrics_table(
            {"paper schedule": m_ramp, "projected start": m_start, "best": m_best}
        )
        replace_file(os.path.join(out, "metrics.md"), lambda p: open(p, "w").write(table))
        if figures:
            plot_history(os.path.join(out, "history.png"), record)
            plot_overlay(
                os.path.join(out, "overlay.png"),
                problem.params,
                {"paper": r_ramp, "start": r_start, "best": r_best},
            )
    return record


def simulation_count(history, gradient_ratio: float | None = None) -> dict:
    """Simulations an optimisation used: each gradient step is one simulation plus its
    measured cost ratio (gradient time / forward time), if given, and each forward run of a
    line search one."""
    n = len(history)
    forwards = sum(h.get("forward_evaluations", 0) for h in history)
    return {
        "gradient_evaluations": n,
        "forward_evaluations": forwards,
        "gradient_ratio": gradient_ratio,
        "equivalent_simulations": n * (1.0 + gradient_ratio) + forwards if gradient_ratio else None,
    }
