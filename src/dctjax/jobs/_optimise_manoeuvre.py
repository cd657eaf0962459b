"""Shift optimisation of a closed-loop manoeuvre (`optimise_manoeuvre`, `dctjax optimise` on a
study whose `study` is one of `MANOEUVRE_STUDIES`): the design of a `ClutchToClutchShift`
calibration instead of the open-loop Figure 5 schedule.

The design (`ManoeuvreDesign`): the controlled clutch's inertia-phase feedforward as
`DesignSpace.knots` offsets (bar) spread evenly over the planned inertia phase
(`ClutchToClutchShift.feedforward_offsets`), the flat feedforward levels (`inertia_pressure`,
`oc_torque_pressure`), the phase timing (`inertia_duration`, `torque_duration`), the slip
loop's gains `kp` and `ki` (if `DesignSpace.gains`) and the engine torque intervention, its
level and timing (`intervention`, `intervention_delay`, `intervention_extension`; if
`DesignSpace.intervention`). The start is the scenario's own calibration (zero offsets), so
the default calibration is the reference of every figure.

The objective has the open-loop study's terms (`Objective`), each divided by its start value:
RMS jerk and VDV over the fixed cost window from the shift's start (`t_start`) to the
horizon, the torque hole's area and depth below the level of the 50 ms before the start,
from the start to the budget time (the start plus the duration budget, smooth edge), and the
shuffle after the latest allowed lock-up. Constraints, all `g <= 0`, read at fixed times (as
`_optimise_problem`'s, so that they move continuously where the lock-up time jumps): the
shift duration as the on-coming clutch's slip at the budget time (`manoeuvre_metrics`'
duration is the start to that clutch's lock-up); the friction energy of each clutch up to the
budget time within `cl2_energy_allowance` of the start's (the allowance applies to both
clutches here); no stall (the engine's lowest speed above `IDLE`). A clash (S2, engaged
throughout, leaving its lock) or a failed solve makes a step infeasible (`clash`). The box
of the design is held exactly by projection (clipping); the controller's own rate limit
bounds the pressure rate. The loop is `_optimise_algorithm.optimise`, unchanged.

Lanes (one `vmap`): each of `Robust.alignments` chamfer alignments at nominal friction or,
with `Robust.friction_spread` s > 0, at both clutches' friction coefficients times 1 - s, 1
and 1 + s; the terms are their mean (plus the quantile term), the constraints the worst lane
(the energies against the start's worst lane). An alignment enters only a manoeuvre that
moves S2; friction enters every one.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
import tomllib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._output import work_path, write_json, write_text
from .._simulate import SCENARIOS, Scenario, simulate
from ..analysis._metrics import (
    HOLE_SMOOTHING,
    event_time,
    manoeuvre_metrics,
    output_torque,
    torque_level,
    vehicle_acceleration,
    vehicle_jerk,
)
from ..analysis._plots import subplots
from ..analysis._report import provenance
from ..components import _synchroniser as sy
from ..components._shift_control import ClutchToClutchShift
from ..dct._params import Params, parameter_set
from ..hybrid import NEVER, EventKind, SolverConfig, Status, status_code, status_message
from ._optimise import STUDY_FILE, plot_overlay, run_in_work_folder, simulation_count
from ._optimise_problem import DEPTH_SMOOTHING, EDGE_SMOOTHING, SLIP_SCALE, STEP_ESTIMATE
from ._optimise_study import MANOEUVRE_STUDIES, TERMS, Study, load_study, study_dict, study_toml

IDLE = 80.0
"""rad/s: the engine's idle (parameters.md s.2), below which a manoeuvre counts as stalled."""
STALL_SCALE = 10.0
"""rad/s: the unit of the stall constraint (estimate: a tenth of the idle speed)."""
REFERENCE_LENGTH = 0.05
"""s: the torque level before the shift is the mean over this long before its start (as
`manoeuvre_metrics`)."""

CONSTRAINTS = ("shift_duration", "clutch_energy", "stall")
CONSTRAINT_SCALES = {"shift_duration": SLIP_SCALE, "clutch_energy": 0.01, "stall": STALL_SCALE}
"""Units in which the augmented Lagrangian sees each constraint (rad/s, -, rad/s): the slip
unit of the open-loop studies, 1 % of the start's energy, `STALL_SCALE`."""

# (scale, lower, upper) of each scalar design variable; None: from the start (see `bounds`).
SCALARS = {
    "inertia_pressure": (10.0, 0.0, None),
    "oc_torque_pressure": (10.0, None, None),
    "inertia_duration": (0.1, None, None),
    "torque_duration": (0.1, 0.02, 0.2),
}
"""The flat feedforward levels (bar; 0 or the kiss point to p_max) and the phase timing (s:
the inertia phase from half to 1.5 times the start's, estimate; the torque phase 20 to 200
ms, estimate: the paper's ~50 ms and the production handovers of manoeuvres.md)."""
GAINS = {"kp": (1.0, 0.0, 2.0), "ki": (10.0, 0.0, 30.0)}
"""kp (bar s/rad) and ki (bar/rad): 0 (open loop) to 2.5 and 5 times the start's (estimate:
kp 0.8 already rings at 1.2 x friction on the upshift, `ClutchToClutchShift.kp`)."""
INTERVENTION = {
    "intervention": (1.0, None, None),
    "intervention_delay": (0.1, -0.1, 0.3),
    "intervention_extension": (0.1, -0.3, 0.1),
}
"""The intervention's level (throttle fraction, so that throttle + intervention stays in
[0, 1]) and its start and end moves (s; estimate: within the inertia phases of 0.3-0.7 s)."""
OFFSET = (10.0, -5.0, 5.0)
"""bar: scale and range of each feedforward offset (estimate: half the line pressure)."""


class ManoeuvreDesign(eqx.Module):
    """Maps the normalised design vector u to a `ClutchToClutchShift` and back: the
    feedforward offsets, then the scalars of `SCALARS`, `GAINS` if `gains` and
    `INTERVENTION` if `intervention`, each divided by its scale."""

    start: ClutchToClutchShift
    gains: bool = eqx.field(static=True)
    intervention: bool = eqx.field(static=True)

    def scalars(self) -> dict[str, tuple]:
        out = dict(SCALARS)
        if self.gains:
            out.update(GAINS)
        if self.intervention:
            out.update(INTERVENTION)
        return out

    @property
    def knots(self) -> int:
        return int(np.size(self.start.feedforward_offsets))

    def names(self) -> list[str]:
        return [f"feedforward_offsets[{i}]" for i in range(self.knots)] + list(self.scalars())

    def scales(self) -> np.ndarray:
        s = [OFFSET[0]] * self.knots + [v[0] for v in self.scalars().values()]
        return np.asarray(s, float)

    def vector(self, c: ClutchToClutchShift) -> np.ndarray:
        x = list(np.asarray(c.feedforward_offsets)) + [float(getattr(c, n)) for n in self.scalars()]
        return np.asarray(x, float) / self.scales()

    def schedule(self, u) -> ClutchToClutchShift:
        x = u * jnp.asarray(self.scales())
        names = list(self.scalars())
        leaves = [x[: self.knots]] + [x[self.knots + i] for i in range(len(names))]
        return eqx.tree_at(
            lambda c: [c.feedforward_offsets] + [getattr(c, n) for n in names], self.start, leaves
        )

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        c = self.start
        pmax, kiss = float(c.max_pressure), float(c.kiss_pressure)
        inertia = float(c.inertia_duration)
        throttle = float(c.throttle)
        defaults = {
            "inertia_pressure": (0.0, pmax),
            "oc_torque_pressure": (kiss, pmax),
            "inertia_duration": (0.5 * inertia, 1.5 * inertia),
            "intervention": (-throttle, 1.0 - throttle),
        }
        lo, hi = [OFFSET[1]] * self.knots, [OFFSET[2]] * self.knots
        for n, (_, a, b) in self.scalars().items():
            da, db = defaults.get(n, (a, b))
            lo.append(da if a is None else a)
            hi.append(db if b is None else b)
        return np.asarray(lo) / self.scales(), np.asarray(hi) / self.scales()


def _exact_only(cl2_speed_scale) -> None:
    if cl2_speed_scale is not None:
        raise ValueError(
            "a closed-loop manoeuvre's study has no [continuation]: its CL2 law is the exact "
            f"one (cl2_speed_scale None), got {cl2_speed_scale!r}"
        )


def _windows(t_start: float, budget: float, t_end: float, lockup_ramp: float, delay: float):
    """The fixed windows of one manoeuvre optimisation (values, traced): cost, reference,
    shuffle, start and budget time (s)."""
    reference = (max(0.0, t_start - REFERENCE_LENGTH), t_start)
    shuffle0 = min(t_start + budget + lockup_ramp + delay, t_end - 0.05)
    return {
        "cost": (t_start, t_end),
        "reference": reference,
        "shuffle": (shuffle0, t_end),
        "t_start": t_start,
        "budget_end": t_start + budget,
    }


def manoeuvre_run_metrics(result, params: Params, controller: ClutchToClutchShift, windows):
    """The objective's terms and the raw constraint quantities of one manoeuvre run (jnp
    scalars), all at fixed times or over fixed windows."""
    ts = result.ts
    dt = ts[1] - ts[0]
    valid = result.valid
    start, end = windows["cost"]
    w = ((ts >= start) & (ts <= end) & valid).astype(ts.dtype)
    jerk = jnp.nan_to_num(vehicle_jerk(result, params))
    acc = jnp.nan_to_num(vehicle_acceleration(result, params))
    tq = jnp.nan_to_num(output_torque(result, params))
    level = torque_level(result, params, windows["reference"])
    t0, tb = windows["t_start"], windows["budget_end"]
    edge = jax.nn.sigmoid((tb - ts) / EDGE_SMOOTHING) * (ts >= t0)
    below = HOLE_SMOOTHING * jax.nn.softplus((level - tq) / HOLE_SMOOTHING) * edge
    sw = ((ts >= windows["shuffle"][0]) & (ts <= windows["shuffle"][1]) & valid).astype(ts.dtype)
    tc = ts - windows["shuffle"][0]
    a = jnp.stack([jnp.ones_like(ts), tc], axis=1) * sw[:, None]
    coef = jnp.linalg.solve(a.T @ a, a.T @ (tq * sw))
    resid = (tq - coef[0] - coef[1] * tc) * sw
    oc = controller.shift_type.on_coming
    names = list(result.work_names)
    slip = jnp.abs(jnp.nan_to_num(result.slip[:, oc]))
    engine = jnp.where(valid, result.speed("theta1"), jnp.inf)
    s2_locks = result.coupling("locks", "S2")
    out = {
        "rms_jerk": jnp.sqrt(jnp.sum(w * jerk**2) / jnp.sum(w)),
        "vdv": (jnp.sum(w * acc**4) * dt) ** 0.25,
        "torque_hole_area": jnp.sum(below) * dt,
        "torque_hole_depth": DEPTH_SMOOTHING
        * jax.nn.logsumexp(below / DEPTH_SMOOTHING + jnp.log(edge + 1e-300)),
        "shuffle": jnp.sqrt(jnp.sum(resid**2) / jnp.sum(sw)),
        "t_lock": event_time(result, oc, EventKind.LOCK, after=t0),
        "oc_slip_budget": jnp.interp(tb, ts, slip),
        "engine_min": jnp.min(engine),
        "status": status_code(result.hybrid.status),
        "clash": jnp.any(valid & (s2_locks != 1.0)),
    }
    # Each clutch's friction energy over the whole run (J): an off-going clutch that still
    # slips after the on-coming one has locked (a tie-up) dissipates after the budget time.
    last = jnp.max(jnp.where(valid, jnp.arange(ts.shape[0]), 0))
    for i, clutch in enumerate(("CL1", "CL2")):
        out[f"energy_{i + 1}"] = result.work[last, names.index(f"dissipated_{clutch}")]
    return out


class ManoeuvreProblem:
    """Objective and constraints of a manoeuvre study as compiled functions of the design
    vector u: the interface of `_optimise_problem.Problem` that `_optimise_algorithm.optimise`
    uses (`study`, `u0`, `design`, `project`, `lagrangian`, `value_and_grad`,
    `initial_multipliers`, `update_multipliers`, `violation`)."""

    def __init__(self, study: Study, params: Params | None = None, alignments=None):
        if study.study not in MANOEUVRE_STUDIES:
            raise ValueError(
                f"study {study.study!r}: a manoeuvre study is one of {', '.join(MANOEUVRE_STUDIES)}"
            )
        self.study = study
        self.params = parameter_set(study.parameter_set) if params is None else params
        base = SCENARIOS[study.study]()
        sv = study.solver
        self.scenario = dataclasses.replace(
            base, t_end=sv.horizon, output_interval=sv.output_interval
        )
        calibration = self.scenario.schedule
        self.default = calibration
        start = dataclasses.replace(calibration, feedforward_offsets=np.zeros(study.design.knots))
        self.design = ManoeuvreDesign(start, study.design.gains, study.design.intervention)
        self.lower, self.upper = self.design.bounds()
        self.u0 = self.project(self.design.vector(start))
        self.start = self.design.schedule(jnp.asarray(self.u0))
        if alignments is None:
            a0 = float(self.scenario.chamfer_alignment)
            k = study.robust.alignments
            pitch = float(sy.pitch(self.params.synchroniser))
            alignments = a0 + pitch * np.arange(k) / k
        # Lanes: every alignment at every friction factor of both clutches.
        spread = study.robust.friction_spread
        factors = [1.0] if spread == 0 else [1.0 - spread, 1.0, 1.0 + spread]
        a, f = np.meshgrid(np.asarray(alignments, float), factors, indexing="ij")
        self.alignments = jnp.asarray(a.ravel(), jnp.float64)
        self.friction = jnp.asarray(f.ravel(), jnp.float64)
        self.config = self._config()
        self._lanes_jit = jax.jit(self._lanes)
        self.duration_budget = self._duration_budget()
        self.windows = self._windows(self.duration_budget)
        self.reference = self._start_metrics(self.windows)
        self._vg = jax.jit(jax.value_and_grad(self._lagrangian, has_aux=True))

    def _config(self) -> SolverConfig:
        """As `Problem._config`: short checkpointed phases, enough for every step and event."""
        sv = self.study.solver
        fixed = sv.fixed_step or None
        steps = self.scenario.t_end / (fixed or STEP_ESTIMATE)
        points = round(self.scenario.t_end / self.scenario.output_interval) + 1
        n = math.ceil(1.3 * steps / 100 + self.scenario.max_phases + points / 256) + 10
        return SolverConfig(
            n_phases=n,
            max_steps=100,
            checkpoints=100,
            solver="Bosh3",
            fixed_step=fixed,
            rtol=sv.rtol,
        )

    def _windows(self, budget: float) -> dict:
        c = self.study.constraints
        return _windows(
            float(self.start.t_start),
            budget,
            self.scenario.t_end,
            float(self.start.lockup_ramp),
            c.shuffle_delay,
        )

    def _duration_budget(self) -> float:
        """s: `Constraints.shift_duration`, or when 0 the start's (its latest lane's lock-up
        of the on-coming clutch after `t_start`) rounded up to the output grid."""
        c = self.study.constraints
        if c.shift_duration > 0:
            return float(c.shift_duration)
        m = self._start_metrics(self._windows(0.5 * self.scenario.t_end))
        dt = self.scenario.output_interval
        t_lock = float(np.max(m["t_lock"])) - float(self.start.t_start)
        # One grid interval beyond the one after the lock-up: the lock-up ramp has closed the
        # clutch there, so the start's slip at the budget time is zero.
        return (math.ceil(t_lock / dt - 1e-9) + 1) * dt

    def _start_metrics(self, windows) -> dict:
        m = {k: np.asarray(v) for k, v in self._lanes_jit(jnp.asarray(self.u0), windows).items()}
        status = m["status"]
        if np.any(status != status_code(Status.ok)):
            raise ValueError(
                "the start's run did not finish (status "
                f"{status_message(status[status != status_code(Status.ok)][0])})"
            )
        if not np.all(m["t_lock"] < NEVER):
            raise ValueError(
                "the start's on-coming clutch does not lock up before the horizon "
                f"([solver] horizon = {self.scenario.t_end:g} s)"
            )
        bad = [k for k, v in m.items() if not np.all(np.isfinite(v))]
        if bad:
            raise ValueError(f"the start's metrics are not finite: {', '.join(bad)}")
        return m

    def _lanes(self, u, windows):
        ctl = self.design.schedule(u)

        def one(a, f):
            sc = eqx.tree_at(lambda s: (s.schedule, s.chamfer_alignment), self.scenario, (ctl, a))
            p = with_clutch_friction(self.params, f)
            r = simulate(sc, p, self.config)
            return manoeuvre_run_metrics(r, p, ctl, windows)

        return jax.vmap(one)(self.alignments, self.friction)

    def _aggregate(self, lanes):
        r = self.study.robust
        return {
            k: jnp.mean(lanes[k])
            + (r.quantile_weight * jnp.quantile(lanes[k], r.quantile) if r.quantile_weight else 0.0)
            for k in TERMS
        }

    def _evaluate(self, u, lanes=None):
        lanes = self._lanes(u, self.windows) if lanes is None else lanes
        allowance = 1.0 + self.study.constraints.cl2_energy_allowance
        energy = [
            jnp.max(lanes[f"energy_{i}"]) / float(np.max(self.reference[f"energy_{i}"]))
            for i in (1, 2)
        ]
        g = {
            "shift_duration": jnp.max(lanes["oc_slip_budget"]),
            "clutch_energy": jnp.maximum(energy[0], energy[1]) - allowance,
            "stall": IDLE - jnp.min(lanes["engine_min"]),
        }
        return self._aggregate(lanes), g, lanes

    def weights(self) -> dict[str, float]:
        return {k: float(getattr(self.study.objective, k)) for k in TERMS}

    def objective(self, terms):
        ref = self._aggregate({k: jnp.asarray(v) for k, v in self.reference.items()})
        return sum(w * terms[k] / ref[k] for k, w in self.weights().items() if w > 0)

    def _lagrangian(self, u, multipliers, penalty, lanes=None):
        terms, g, lanes = self._evaluate(u, lanes)
        f = self.objective(terms)
        al = f
        for k in CONSTRAINTS:
            gk = g[k] / CONSTRAINT_SCALES[k]
            lam = multipliers[k]
            al = al + jnp.sum((jnp.maximum(0.0, lam + penalty * gk) ** 2 - lam**2) / (2 * penalty))
        return al, (f, terms, g, lanes)

    def value_and_grad(self, u, multipliers, penalty, cl2_speed_scale=None):
        """As `Problem.value_and_grad`; a manoeuvre has no continuation (its study refuses
        the table), so its law is the exact one."""
        _exact_only(cl2_speed_scale)
        mult = {k: jnp.asarray(v) for k, v in multipliers.items()}
        return self._vg(jnp.asarray(u), mult, jnp.asarray(penalty))

    def lagrangian(self, u, multipliers, penalty, cl2_speed_scale=None):
        _exact_only(cl2_speed_scale)
        lanes = self._lanes_jit(jnp.asarray(u), self.windows)
        mult = {k: jnp.asarray(v) for k, v in multipliers.items()}
        return self._lagrangian(jnp.asarray(u), mult, jnp.asarray(penalty), lanes)

    def project(self, u) -> np.ndarray:
        """The nearest design inside the box (clipping)."""
        return np.clip(np.asarray(u, float), self.lower, self.upper)

    def initial_multipliers(self) -> dict[str, np.ndarray]:
        return {k: np.zeros(()) for k in CONSTRAINTS}

    def update_multipliers(self, mult, g, penalty):
        return {
            k: np.maximum(
                0.0, np.asarray(mult[k]) + penalty * np.asarray(g[k]) / CONSTRAINT_SCALES[k]
            )
            for k in CONSTRAINTS
        }

    def violation(self, g) -> float:
        return float(
            max(
                np.max(np.maximum(np.asarray(g[k]) / CONSTRAINT_SCALES[k], 0.0))
                for k in CONSTRAINTS
            )
        )


# --- re-simulation, verification, outputs ---------------------------------------------------


def with_clutch_friction(params: Params, factor) -> Params:
    """`params` with both clutches' static and dynamic friction coefficients times `factor`
    (-; a float or a traced scalar)."""
    for c in ("clutch1", "clutch2"):
        clutch = getattr(params, c)
        params = eqx.tree_at(
            lambda q, c=c: (getattr(q, c).mu_dynamic, getattr(q, c).mu_static),
            params,
            (clutch.mu_dynamic * factor, clutch.mu_static * factor),
        )
    return params


def exact_manoeuvre_metrics(
    problem: ManoeuvreProblem, controller, alignment=None, friction: float = 1.0
):
    """(`manoeuvre_metrics` with the status and a clash flag, Result) of one forward run of
    the study's scenario with `controller` at its default solver settings."""
    sc = dataclasses.replace(problem.scenario, schedule=controller)
    if alignment is not None:
        sc = eqx.tree_at(lambda s: s.chamfer_alignment, sc, jnp.asarray(alignment))
    p = with_clutch_friction(problem.params, friction)
    r = simulate(sc, p, check=False)
    m = manoeuvre_metrics(r, p, sc)
    m["status"] = Status[r.hybrid.status]
    m["ok"] = bool(r.hybrid.status == Status.ok)
    valid = np.asarray(r.valid)
    m["clash"] = bool(np.any(np.asarray(r.coupling("locks", "S2"))[valid] != 1.0))
    return m, r


VERIFY_KEYS = (
    "rms_jerk_mps3",
    "peak_jerk_mps3",
    "torque_hole_area_Nms",
    "shift_duration_s",
    "clutch1_energy_J",
    "clutch2_energy_J",
    "engine_speed_min_radps",
    "shuffle_amplitude_Nm",
)
VERIFY_FRICTION = (0.8, 1.2)
"""Friction factors of both clutches at which `verify_manoeuvre` re-runs each calibration
too (the +-20 % of the closed-loop robustness checks)."""


def verify_manoeuvre(problem: ManoeuvreProblem, controllers: dict, n: int) -> dict:
    """Re-simulate each controller over `n` chamfer alignments the optimisation did not use
    (midway between n even points of a pitch, offset from the study's) and at the nominal
    alignment with the friction factors `VERIFY_FRICTION`; mean and max of `VERIFY_KEYS`,
    stall and clash counts."""
    pitch = float(sy.pitch(problem.params.synchroniser))
    a0 = float(problem.scenario.chamfer_alignment)
    alignments = a0 + pitch * (np.arange(n) + 0.5) / n + 0.1234 * pitch / n
    out: dict = {"alignments": n, "friction_factors": list(VERIFY_FRICTION)}
    for label, ctl in controllers.items():
        groups = {
            "alignments": [exact_manoeuvre_metrics(problem, ctl, a)[0] for a in alignments],
            "friction": [
                exact_manoeuvre_metrics(problem, ctl, None, f)[0] for f in VERIFY_FRICTION
            ],
        }
        summary = {}
        for group, rows in groups.items():
            s = {}
            for k in VERIFY_KEYS:
                v = np.array([float(r.get(k, np.nan)) for r in rows])
                fin = v[np.isfinite(v)]
                s[k] = {
                    "mean": float(np.mean(fin)) if fin.size else None,
                    "max": float(np.max(fin)) if fin.size else None,
                    "min": float(np.min(fin)) if fin.size else None,
                    "finite": int(fin.size),
                }
            s["stalls"] = sum(r["engine_speed_min_radps"] <= IDLE for r in rows)
            s["clashes"] = sum(r["clash"] for r in rows)
            s["solver_ok"] = sum(r["ok"] for r in rows)
            summary[group] = s
        out[label] = summary
    return out


TABLE_KEYS = (
    "rms_jerk_mps3",
    "peak_jerk_mps3",
    "vdv_mps175",
    "torque_hole_Nm",
    "torque_hole_area_Nms",
    "shift_duration_s",
    "clutch1_energy_J",
    "clutch2_energy_J",
    "engine_speed_min_radps",
    "shuffle_amplitude_Nm",
    "slip_tracking_error_max_radps",
    "energy_residual_rel",
)


def manoeuvre_table(columns: dict[str, dict]) -> str:
    """A Markdown table of `TABLE_KEYS` for each labelled `manoeuvre_metrics`, with the change
    of the last column against the first."""
    labels = list(columns)
    rows = [
        "| metric | " + " | ".join(labels) + " | change |",
        "|---|" + "---|" * (len(labels) + 1),
    ]
    for k in TABLE_KEYS:
        vals = [float(columns[c].get(k, np.nan)) for c in labels]
        a, b = vals[0], vals[-1]
        change = f"{100 * (b - a) / abs(a):+.1f} %" if np.isfinite(a * b) and a != 0 else ""
        rows.append(f"| {k} | " + " | ".join(f"{v:.5g}" for v in vals) + f" | {change} |")
    return "\n".join(rows) + "\n"


def controller_toml(study: Study, scenario: Scenario, controller, note: str) -> str:
    """A TOML file that `dctjax simulate --scenario STUDY --config FILE` runs: the horizon,
    grid and every numeric value of the controller."""

    def fmt(v):
        a = np.asarray(v, float)
        if a.ndim:
            return "[" + ", ".join(f"{float(x):.12g}" for x in a) + "]"
        return f"{float(a):.12g}"

    lines = [
        f"# {note}",
        f"# dctjax simulate --scenario {study.study} --config THIS_FILE",
        f'parameter_set = "{study.parameter_set}"',
        f"t_end = {scenario.t_end:.12g}",
        f"output_interval = {scenario.output_interval:.12g}",
        "",
        "[schedule]",
    ]
    for f in dataclasses.fields(controller):
        if f.metadata.get("static") or "unit" not in f.metadata:
            continue
        lines.append(f"{f.name} = {fmt(getattr(controller, f.name))}")
    return "\n".join(lines) + "\n"


def plot_manoeuvre_history(path: str, record: dict) -> None:
    """Objective and Lagrangian, constraints and multipliers against the step (PNG)."""
    h = record["history"]
    steps = [r["step"] for r in h]
    fig, ax = subplots(1, 3, figsize=(15, 4))
    ax[0].plot(steps, [r["objective"] for r in h], "o-", label="objective")
    ax[0].plot(steps, [r["lagrangian"] for r in h], ".--", label="augmented Lagrangian")
    ax[0].set(xlabel="step", ylabel="(start = sum of weights)", title="cost")
    ax[0].legend()
    for c in CONSTRAINTS:
        ax[1].plot(steps, [r["constraints"][c] for r in h], label=c)
        ax[2].plot(steps, [r["multipliers"][c] for r in h], label=c)
    ax[1].axhline(0.0, color="k", lw=0.5)
    ax[1].set(xlabel="step", ylabel="g (<= 0 feasible; rad/s or -)", title="constraints")
    ax[2].set(xlabel="step", ylabel="multiplier", title="multipliers")
    ax[1].legend(fontsize=7)
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def is_manoeuvre_run(study: Study | None, out: str | None, resume: bool) -> bool:
    """Whether a run of `dctjax optimise` designs a manoeuvre: its study's, or with `resume`
    and no study, the study saved in the work folder of `out`."""
    if study is None and resume and out is not None:
        path = os.path.join(work_path(out), STUDY_FILE)
        try:
            with open(path, "rb") as f:
                name = tomllib.load(f).get("study")
        except (OSError, tomllib.TOMLDecodeError):
            return False
        return name in MANOEUVRE_STUDIES
    return study is not None and study.study in MANOEUVRE_STUDIES


def optimise_manoeuvre(
    study: Study | str,
    out: str | None = None,
    *,
    resume: bool = False,
    steps: int | None = None,
    progress: bool = True,
    params: Params | None = None,
    verify_alignments: int = 0,
    figures: bool = True,
    stop_after: int | None = None,
    problem: ManoeuvreProblem | None = None,
) -> dict:
    """Optimise the closed-loop manoeuvre of `study` (a `Study` or a study TOML path) and,
    with `out`, write the folder as `_optimise.optimise_shift` does (work folder with the
    checkpoint while it runs, `out` once it completes): `optimise.json`, `study.toml`,
    `best_controller.toml` and `start_controller.toml` (run with `dctjax simulate --scenario
    STUDY --config FILE`), `metrics.md` (default calibration, best) and the figures.
    `verify_alignments` > 0 re-simulates both over that many unseen alignments and at
    +-20 % friction (`verify_manoeuvre`). Returns the record."""
    if isinstance(study, str):
        study = load_study(study)
    t0 = time.perf_counter()  # wall_seconds: setup, run and verification
    study, problem, work, record, best = run_in_work_folder(
        ManoeuvreProblem, study, params, problem, out, resume, steps, progress, stop_after
    )
    if best is None:
        return record
    m_start, r_start = exact_manoeuvre_metrics(problem, problem.default)
    m_best, r_best = exact_manoeuvre_metrics(problem, best)
    record.update(
        {
            "study": study_dict(study),
            "design_variables": problem.design.names(),
            "design_scales": problem.design.scales().tolist(),
            "start_x": (problem.u0 * problem.design.scales()).tolist(),
            "duration_budget_s": problem.duration_budget,
            "windows": problem.windows,
            "metrics": {"default_calibration": m_start, "best": m_best},
            "simulations": simulation_count(record["history"]),
            "provenance": provenance(problem.scenario, problem.params, problem.config, None),
            "wall_seconds": time.perf_counter() - t0,
        }
    )
    if verify_alignments > 0:
        record["verification"] = verify_manoeuvre(
            problem, {"default_calibration": problem.default, "best": best}, verify_alignments
        )
    if work is not None:

        def write(folder):
            write_json(os.path.join(folder, "optimise.json"), record)
            write_text(os.path.join(folder, STUDY_FILE), study_toml(study))
            for name, ctl, note in (
                ("best_controller.toml", best, "best calibration found"),
                ("start_controller.toml", problem.default, "the default calibration"),
            ):
                text = controller_toml(study, problem.scenario, ctl, note)
                write_text(os.path.join(folder, name), text)
            table = manoeuvre_table({"default calibration": m_start, "best": m_best})
            write_text(os.path.join(folder, "metrics.md"), table)
            if figures:
                plot_manoeuvre_history(os.path.join(folder, "history.png"), record)
                runs = {"default": r_start, "best": r_best}
                plot_overlay(os.path.join(folder, "overlay.png"), problem.params, runs)

        work.finish(write)
    return record
