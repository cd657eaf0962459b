"""The optimisation study's settings: the tables of a study TOML file as `Parameters` values
(`DesignSpace`, `Objective`, `Constraints`, `Optimiser`, `Continuation`, `Robust`, `Solver`),
the `Study`
that holds them, and its reading (`load_study`, `study_from_dict`, errors naming the key)
and writing (`study_dict`, `study_toml`)."""

from __future__ import annotations

import dataclasses
import tomllib
from typing import Any

import equinox as eqx

from .._parameter import Parameters, describe_bounds, setting
from .._simulate import SCENARIOS, SHIFT_SCENARIOS
from ..components._shift_control import ClutchToClutchShift
from ..dct._params import PARAMETER_SETS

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
    gains: bool = eqx.field(static=True, default=True)
    """(manoeuvres) the slip loop's gains kp and ki are free."""
    intervention: bool = eqx.field(static=True, default=True)
    """(manoeuvres) the engine torque intervention's level and timing are free."""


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
    cl1_energy_limit: float = setting(
        0.0,
        "J",
        "0: no limit; else the CL1 friction energy over the run at most this (the off-going "
        "clutch of a power-on upshift unloads without slipping: a stick-slip of CL1, a mode "
        "switch the optimiser may fall into, dissipates ~10 J on the baseline, the start "
        "0.1 J)",
        (0.0, 1e6, True),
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
    window: int = setting(
        10,
        "-",
        "estimate: (progress rule) the steps over which the progress is measured, about the "
        "L-BFGS memory",
        (1, 100000, True),
        kind=int,
    )
    progress: float = setting(
        0.01,
        "-",
        "estimate: (progress rule) stop when the best feasible objective fell less than this "
        "(relative) over the last `window` steps (1 %, ~0.1 % a step)",
        (0.0, 1.0, True),
    )


SPEED_SCALE_RANGE = (1e-3, 100.0)
"""rad/s: the allowed speed scales of a continuation stage (the CL2 slip falls at ~400 rad/s^2
before its lock-up, so 100 rad/s smooths a quarter-second of it and 1e-3 rad/s is already
stiffer than the explicit solver of the studies follows)."""
MAX_STAGES = 16
"""The most smoothed stages a continuation may have."""
SPEED_SCALES_ALLOWED = (
    f"a list of at most {MAX_STAGES} strictly decreasing numbers in "
    f"[{SPEED_SCALE_RANGE[0]:g}, {SPEED_SCALE_RANGE[1]:g}] rad/s"
)


class Continuation(Parameters):
    """The continuation through the smoothed friction law of CL2 (`hybrid._friction.Smoothed`)
    before the optimisation under the exact law.

    Each speed scale v of `cl2_speed_scales` (rad/s, strictly decreasing) is one stage: the
    optimiser runs on the study with `Smoothed(v, static_width)` on CL2 (CL1 and the S2 cone
    stay exact) for at most `stage_steps` steps or until its stopping rule fires, from the
    design the stage before it ended at; then the exact law takes over from there (the
    polish) for the rest of `[optimiser] max_steps`. Empty: the exact law alone."""

    cl2_speed_scales: tuple = eqx.field(
        static=True,
        default=(),
        converter=lambda v: tuple(float(x) for x in v),
        metadata=dict(
            allowed=SPEED_SCALES_ALLOWED,
            unit="rad/s",
            source="empty: no continuation, the exact law throughout",
        ),
    )
    stage_steps: int = setting(
        15,
        "-",
        "estimate: (each smoothed stage) about the L-BFGS memory and a progress window",
        (1, 100000, True),
        kind=int,
    )
    creep_allowance: float = setting(
        1.0,
        "-",
        "the CL2 slip at the budget time, in units of v, up to which a smoothed CL2 counts as "
        "locked in the duration constraint (measured: a stuck smoothed CL2 creeps at 0.1 v to "
        "0.25 v; 1: the tanh(1) = 76 % of its static capacity)",
        (0.0, 10.0, True),
    )
    static_width: float = setting(
        20.0,
        "-",
        "the smoothed law's static width w (hybrid._friction: a stuck CL2 holds up to ~its "
        "static capacity, as under the exact law; the 'smoothed' solver preset's 20)",
        (1.0, 1e6, False),
    )

    def __check_init__(self):
        super().__check_init__()
        v = self.cl2_speed_scales
        lo, hi = SPEED_SCALE_RANGE
        if (
            len(v) > MAX_STAGES
            or not all(lo <= x <= hi for x in v)  # (also false for NaN)
            or any(b >= a for a, b in zip(v, v[1:], strict=False))
        ):
            raise ValueError(
                f"Continuation.cl2_speed_scales: allowed {SPEED_SCALES_ALLOWED}, got {list(v)!r}"
            )


class Robust(Parameters):
    """Chamfer alignments (evenly over one tooth pitch from the study's own) and their
    aggregate."""

    alignments: int = setting(1, "-", "1: the study's alignment only", (1, 4096, True), kind=int)
    quantile: float = setting(0.9, "-", "estimate: a high quantile of each term", (0.0, 1.0, True))
    quantile_weight: float = setting(0.0, "-", "0: the mean alone", (0.0, 1e6, True))
    friction_spread: float = setting(
        0.0,
        "-",
        "(manoeuvres) 0: nominal friction only; else lanes also at both clutches' friction "
        "coefficients times 1 - spread and 1 + spread (estimate: 0.2, the closed-loop checks)",
        (0.0, 0.5, True),
    )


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
    rtol: float = setting(
        1e-8,
        "-",
        "SolverConfig.rtol's default: the local error tolerance of the optimisation's solves",
        (1e-14, 1e-3, True),
    )
    controller: str = eqx.field(static=True, default="pi")


CONTROLLERS = ("pi", "integral")
"""The step-size controllers of `Solver.controller`: `SolverConfig`'s default PI one, or
diffrax's integral one (`INTEGRAL_CONTROLLER`)."""
PLACEMENTS = ("schedule", "even")
CHOICES = {"placement": PLACEMENTS, "method": METHODS, "controller": CONTROLLERS}
"""The settings that take a word, and the words allowed."""
MANOEUVRE_STUDIES = tuple(
    n for n in SHIFT_SCENARIOS if isinstance(SCENARIOS[n]().schedule, ClutchToClutchShift)
)
"""The closed-loop shifts a study may design (`_optimise_manoeuvre`): the controller's
feedforward, gains and torque intervention instead of the Figure 5 schedule."""
STUDY_CHOICES = tuple(
    sorted(set(SCENARIOS) - {"cruise"} - (set(SHIFT_SCENARIOS) - set(MANOEUVRE_STUDIES)))
)
SCHEDULE_ONLY_KEYS = {
    "design": ("window_start", "window_length", "placement", "throttle", "t_sync"),
    "constraints": ("cl1_energy_limit", "pressure_rate_limit", "sync_margin", "cl1_fall"),
    "continuation": ("cl2_speed_scales", "stage_steps", "creep_allowance", "static_width"),
}
"""Keys that shape the open-loop schedule's design and have no meaning for a manoeuvre (its
feedforward knots span the planned inertia phase, its pressure rate is the controller's own
limit, and its synchroniser S2 stays engaged; its continuation is not built); `t_sync_min`
and `t_sync_max` go with `t_sync`."""
MANOEUVRE_ONLY_KEYS = {"design": ("gains", "intervention"), "robust": ("friction_spread",)}
"""Keys of a manoeuvre's design that an open-loop schedule has not."""


def _not_applying(study: str) -> dict[str, tuple[str, ...]]:
    """The keys of each table that do not apply to the study named `study`."""
    if study not in MANOEUVRE_STUDIES:
        return dict(MANOEUVRE_ONLY_KEYS)
    out = dict(SCHEDULE_ONLY_KEYS)
    out["design"] = out["design"] + ("t_sync_min", "t_sync_max")
    return out


def _check_keys_apply(data: dict, study: str, origin: str) -> None:
    """`ValueError` naming a key given in `data` that does not apply to `study`."""
    manoeuvre = study in MANOEUVRE_STUDIES
    refused = _not_applying(study)
    for table, keys in refused.items():
        given = [k for k in keys if k in data.get(table, {})]
        if given:
            what = (
                f"the closed-loop manoeuvre {study!r}"
                if manoeuvre
                else f"the open-loop study {study!r} (the manoeuvres' only: "
                f"{', '.join(MANOEUVRE_STUDIES)})"
            )
            raise ValueError(
                f"{origin}: [{table}] {', '.join(given)}: do{'es' if len(given) == 1 else ''} "
                f"not apply to {what}; remove {'it' if len(given) == 1 else 'them'}"
            )


class Study(eqx.Module):
    """A whole optimisation study, as read from its TOML file (`load_study`)."""

    study: str = eqx.field(static=True, default="baseline")
    parameter_set: str = eqx.field(static=True, default="default")
    design: DesignSpace = DesignSpace()
    objective: Objective = Objective()
    constraints: Constraints = Constraints()
    optimiser: Optimiser = Optimiser()
    continuation: Continuation = Continuation()
    robust: Robust = Robust()
    solver: Solver = Solver()


_TABLES = {
    "design": DesignSpace,
    "objective": Objective,
    "constraints": Constraints,
    "optimiser": Optimiser,
    "continuation": Continuation,
    "robust": Robust,
    "solver": Solver,
}


def _fields(cls) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def _allowed(f: dataclasses.Field) -> str:
    if "allowed" in f.metadata:
        return f.metadata["allowed"]
    if "bounds" in f.metadata:
        kind = "an integer" if f.metadata.get("kind") is int else "a number"
        return f"{kind} in {describe_bounds(f.metadata['bounds'])} {f.metadata['unit']}".strip()
    return "true or false"


def study_from_dict(data: dict, origin: str = "study") -> Study:
    """A `Study` from nested tables (TOML); `ValueError` naming the key, the value and what
    is allowed for an unknown key or a bad value."""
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
    _check_keys_apply(data, study, origin)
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
            elif "allowed" in f.metadata:
                if not isinstance(value, list) or not all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) for x in value
                ):
                    raise ValueError(
                        f"{origin}: [{table}] {key}: allowed {_allowed(f)}, got {value!r}"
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
    if not any(getattr(s.objective, k) > 0 for k in TERMS):
        raise ValueError(
            f"{origin}: [objective] every weight is 0 ({', '.join(TERMS)}): nothing to "
            "optimise; give at least one a positive weight"
        )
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


TERMS = ("rms_jerk", "vdv", "torque_hole_area", "torque_hole_depth", "shuffle")
"""The objective's terms (the fields of `Objective`)."""


def study_toml(study: Study) -> str:
    """The study as a TOML text `load_study` reads back."""
    d = study_dict(study)
    lines = [f'study = "{d["study"]}"', f'parameter_set = "{d["parameter_set"]}"']
    # (the keys that do not apply to the study are left out, so that it reads back)
    skip = _not_applying(study.study)
    for table in _TABLES:
        lines.append(f"\n[{table}]")
        for k, v in d[table].items():
            if k in skip.get(table, ()):
                continue
            if isinstance(v, bool):
                text = str(v).lower()
            elif isinstance(v, tuple):
                text = "[" + ", ".join(repr(x) for x in v) + "]"
            else:
                text = repr(v)
            lines.append(f"{k} = {text}")
    return "\n".join(lines) + "\n"
