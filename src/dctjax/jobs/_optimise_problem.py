"""The optimisation problem of a study: the knot grids and the projection of the start onto
them, the design vector, the metrics of one run at fixed times and windows, and `Problem`,
the objective and constraints as compiled functions of the design vector."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._simulate import SCENARIOS, simulate
from ..analysis._metrics import (
    HOLE_SMOOTHING,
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
    clutch1_command,
    clutch2_base_command,
    knot_profile,
    profile_commands,
    throttle_base_command,
)
from ..dct._friction import FrictionLaws
from ..dct._params import Params, parameter_set
from ..dct._powertrain import make_powertrain
from ..hybrid import (
    INTEGRAL_CONTROLLER,
    NEVER,
    Smoothed,
    SolverConfig,
    Status,
    status_code,
    status_message,
)
from ._optimise_study import MANOEUVRE_STUDIES, TERMS, Study

# --- the start and its projection onto the knots -------------------------------------------

STEP_ESTIMATE = 1.3e-4
"""s: the mean adaptive step of the studies (12.9 k steps in the 1.8 s baseline, held by the
~2 kHz shaft modes), for sizing the phases; a run out of phases stops with its status."""

SMOOTHED_CL2_STEPS = 6.2e3
"""rad/s: the adaptive steps a smoothed CL2 adds to a study's run, times its speed scale v
(measured: the baseline over 1.8 s, Bosh3 at rtol 1e-8, took 11.4 k steps under the exact
law and 11.7 k, 16.6 k, 32.0 k under `Smoothed(v, 20)` on CL2 at v = 3, 1, 0.3 rad/s: the
stuck contact's stiffness T_st / v sets the step after the lock-up), for sizing the phases of
a continuation's runs."""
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
    commands = {
        "cl1": lambda t: clutch1_command(schedule, t, slip_pressure),
        "cl2": lambda t: clutch2_base_command(schedule, t),
        "throttle": lambda t: throttle_base_command(schedule, t),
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
EDGE_SMOOTHING = 2e-3
"""s: width of the smooth edge of the hole window at the budget time (estimate: the 2 ms
command edge)."""

SLIP_SCALE = 4.0
"""rad/s: the unit of the CL2 slip at the budget time in the duration constraint (estimate:
the projected start's CL2 slip falls at ~400 rad/s^2 before its lock-up, so 4 rad/s is about
10 ms of lock-up delay, the unit of a duration in `Problem.CONSTRAINT_SCALES`)."""
TERM_UNITS = {
    "rms_jerk": "m/s^3",
    "vdv": "m/s^1.75",
    "torque_hole_area": "N m s",
    "torque_hole_depth": "N m",
    "shuffle": "N m",
}
CONSTRAINTS = ("shift_duration", "cl2_energy", "cl1_energy", "pressure_rate", "sync_before_cl1")


class Windows(NamedTuple):
    """The fixed windows of one optimisation, (start, end) s each: the cost window, the
    torque level's reference window and the shuffle window; `t_prep` (s) starts the hole and
    `budget_end` (s, `t_prep` plus the duration budget) ends it, and is where the CL2 slip
    and energy of the constraints are read. Values, not shapes: traced into the compiled
    run, so one compile serves every window."""

    cost: tuple
    reference: tuple
    shuffle: tuple
    t_prep: Any
    budget_end: Any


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
    # The hole ends at the budget time, not at the lock-up: the lock-up time jumps where the
    # CL2 slip grazes zero (a design that just misses the lock locks ms later), the budget
    # time does not move. On a feasible design (locked by then) the window holds the whole
    # hole of `torque_hole` and a little of what follows, so it bounds that hole from above.
    edge = jax.nn.sigmoid((windows.budget_end - ts) / EDGE_SMOOTHING) * (ts >= windows.t_prep)
    below = HOLE_SMOOTHING * jax.nn.softplus((level - tq) / HOLE_SMOOTHING) * edge
    sw = ((ts >= windows.shuffle[0]) & (ts <= windows.shuffle[1])).astype(ts.dtype)
    # Detrended output torque in the shuffle window (least-squares line, weights sw).
    tc = ts - windows.shuffle[0]
    a = jnp.stack([jnp.ones_like(ts), tc], axis=1) * sw[:, None]
    coef = jnp.linalg.solve(a.T @ a, a.T @ (tq * sw))
    resid = (tq - coef[0] - coef[1] * tc) * sw
    t_s2 = stage_time(result, sy.LOCKED, after=0.0)
    energy = result.work[:, list(result.work_names).index("dissipated_CL2")]
    energy_cl1 = result.work[:, list(result.work_names).index("dissipated_CL1")]
    last = jnp.max(jnp.where(result.valid, jnp.arange(ts.shape[0]), 0))
    # The slip (rad/s) and the friction energy (J) of CL2 at the budget time, linear on the
    # output grid: both move continuously with the design where the lock-up time jumps (the
    # slip is a continuous function of time, zero from the lock-up on).
    slip = jnp.abs(result.coupling("slip", "CL2"))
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
        "cl1_energy": energy_cl1[last],
        "cl2_slip_budget": jnp.interp(windows.budget_end, ts, slip),
        "cl2_energy_budget": jnp.interp(windows.budget_end, ts, energy),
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
        if study.study in MANOEUVRE_STUDIES:
            raise ValueError(
                f"study {study.study!r} is a closed-loop manoeuvre: its problem is "
                "_optimise_manoeuvre.ManoeuvreProblem (dctjax optimise picks it)"
            )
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
        # The continuation's runs: their own phases, for the smallest speed scale (one
        # compile serves every stage); the exact law keeps `config`.
        scales = study.continuation.cl2_speed_scales
        self.smoothed_config = self.config
        if scales and config is None:
            self.smoothed_config = self._config(min(scales))
        # The torque level's reference: the REFERENCE_WINDOW before the earliest activity any
        # design may have (the lower bound of t_sync, the preparation, the fill), so that no
        # design puts its synchroniser transient into the level.
        end = min(
            float(self.lower[-1] * T_SYNC_SCALE) if study.design.t_sync else np.inf,
            reference_window(self.ramp)[1],
        )
        self._windows_partial = (float(self.ramp.t_prep), (max(0.0, end - REFERENCE_WINDOW), end))
        compiled = jax.jit(self._lanes)
        # Always called with the law given (None: exact): a call that left the default out
        # would be another signature, and compile again.
        self._lanes_jit = lambda u, windows, cl2_speed_scale=None: compiled(
            u, windows, cl2_speed_scale
        )
        self.duration_budget = self._duration_budget()
        self.windows = self._windows(self.duration_budget)
        # The start's metrics on the final windows, which scale the objective and constraints.
        self.reference = self._start_metrics(self.windows)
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

    def _config(self, cl2_speed_scale: float | None = None) -> SolverConfig:
        """Short phases with a checkpoint at every step, so that `jax.grad` recomputes
        nothing (`SolverConfig` docstring), and phases for every step, event and output
        window: steps estimated at one per `STEP_ESTIMATE` s (adaptive) or the fixed step,
        plus `SMOOTHED_CL2_STEPS` / `cl2_speed_scale` under a smoothed CL2."""
        fixed = self.study.solver.fixed_step or None
        steps = self.scenario.t_end / (fixed or STEP_ESTIMATE)
        if cl2_speed_scale is not None and not fixed:
            steps += SMOOTHED_CL2_STEPS / cl2_speed_scale
        points = round(self.scenario.t_end / self.scenario.output_interval) + 1
        n = math.ceil(1.3 * steps / 100 + self.scenario.max_phases + points / 256) + 10
        sv = self.study.solver
        return SolverConfig(
            n_phases=n,
            max_steps=100,
            checkpoints=100,
            solver="Bosh3",
            fixed_step=fixed,
            rtol=sv.rtol,
            **(INTEGRAL_CONTROLLER if sv.controller == "integral" else {}),
        )

    def _windows(self, budget: float) -> Windows:
        t_prep, ref = self._windows_partial
        c = self.study.constraints
        sh0 = min(
            t_prep + budget + float(self.ramp.lockup_ramp) + c.shuffle_delay,
            self.scenario.t_end - 0.05,
        )
        return Windows(
            (t_prep, self.scenario.t_end), ref, (sh0, self.scenario.t_end), t_prep, t_prep + budget
        )

    def _duration_budget(self) -> float:
        """s: the shift-duration budget, `Constraints.shift_duration` or, when that is 0, the
        start's (its latest lane's CL2 lock-up after the nominal preparation) rounded up to
        the output grid, so that the start's CL2 slip is zero at the budget time."""
        c = self.study.constraints
        if c.shift_duration > 0:
            return float(c.shift_duration)
        t_prep = float(self.ramp.t_prep)
        m = self._start_metrics(self._windows(0.5))
        dt = self.scenario.output_interval
        t_lock = float(np.max(m["t_lock"]))
        return math.ceil(t_lock / dt - 1e-9) * dt - t_prep

    def _start_metrics(self, windows: Windows) -> dict:
        """Metrics of the start (the projected schedule) on the alignment lanes (numpy); a
        `ValueError` if its run fails, its CL2 does not lock up or a metric is not finite."""
        m = self._lanes_jit(jnp.asarray(self.u0), windows)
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
        return m

    def friction(self, cl2_speed_scale=None) -> FrictionLaws:
        """The friction laws of a run: exact everywhere for `cl2_speed_scale` None, else
        `Smoothed(cl2_speed_scale, [continuation] static_width)` on CL2 (rad/s; traced, so
        every stage of a continuation shares one compile)."""
        if cl2_speed_scale is None:
            return FrictionLaws()
        return FrictionLaws(cl2=Smoothed(cl2_speed_scale, self.study.continuation.static_width))

    @staticmethod
    def _traced(cl2_speed_scale):
        # A leaf, not a Python float: every speed scale shares the one smoothed compile.
        return None if cl2_speed_scale is None else jnp.asarray(cl2_speed_scale, jnp.float64)

    def _lanes(self, u, windows: Windows, cl2_speed_scale=None):
        sched = self.design.schedule(u)
        cl1_fall = self.study.constraints.cl1_fall
        friction = self.friction(cl2_speed_scale)

        def one(a):
            sc = eqx.tree_at(lambda s: (s.schedule, s.chamfer_alignment), self.scenario, (sched, a))
            config = self.config if cl2_speed_scale is None else self.smoothed_config
            r = simulate(sc, self.params, config, friction=friction)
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

    def _evaluate(self, u, lanes=None, cl2_speed_scale=None):
        """(terms, constraints g, lanes) at u under CL2's law at `cl2_speed_scale` (None:
        exact); `lanes` if already simulated (second, as in every study's problem: the
        derivative-free comparison calls `_evaluate(u, lanes)` on either)."""
        lanes = self._lanes(u, self.windows, cl2_speed_scale) if lanes is None else lanes
        # A smoothed CL2 has no lock: stuck, it creeps, so "locked by the budget time" is a
        # slip there no larger than its creep (`Continuation.creep_allowance`).
        creep = (
            0.0
            if cl2_speed_scale is None
            else self.study.continuation.creep_allowance * cl2_speed_scale
        )
        terms = self._aggregate(lanes)
        sched = self.design.schedule(u)
        c = self.study.constraints
        e0 = float(np.max(self.reference["cl2_energy_budget"]))
        g = {
            # The duration limit as "CL2 locked by the budget time": its slip there (rad/s),
            # zero when it holds; unlike the lock-up time it does not jump where the slip
            # grazes zero.
            "shift_duration": jnp.max(lanes["cl2_slip_budget"]) - creep,
            # The CL2 energy up to the budget time (the fixed window) against the start's.
            "cl2_energy": jnp.max(lanes["cl2_energy_budget"]) / e0 - (1.0 + c.cl2_energy_allowance),
            # CL1's energy over the run: continuous where a stick-slip of CL1 starts (its
            # slip starts from zero), unlike the stick-slip's count or time.
            "cl1_energy": jnp.max(lanes["cl1_energy"]) / c.cl1_energy_limit - 1.0
            if c.cl1_energy_limit > 0
            else jnp.asarray(-1.0),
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
        "shift_duration": SLIP_SCALE,
        "cl2_energy": 0.01,
        "cl1_energy": 0.1,
        "pressure_rate": 0.1,
        "sync_before_cl1": 0.01,
    }
    """Units in which the augmented Lagrangian sees each constraint (rad/s, -, -, -, s):
    `SLIP_SCALE`, 1 % of the start's energy, 10 % of the CL1 energy limit, 10 % of the rate
    limit, 10 ms (estimates: a violation of one unit matters as much as one unit of the
    normalised objective)."""

    def weights(self) -> dict[str, float]:
        return {k: float(getattr(self.study.objective, k)) for k in TERMS}

    def objective(self, terms) -> jax.Array:
        ref = self._aggregate({k: jnp.asarray(v) for k, v in self.reference.items()})
        return sum(w * terms[k] / ref[k] for k, w in self.weights().items() if w > 0)

    def _lagrangian(self, u, multipliers, penalty, cl2_speed_scale=None, lanes=None):
        terms, g, lanes = self._evaluate(u, lanes, cl2_speed_scale)
        f = self.objective(terms)
        al = f
        for k in CONSTRAINTS:
            gk = g[k] / self.CONSTRAINT_SCALES[k]
            lam = multipliers[k]
            al = al + jnp.sum(
                (jnp.maximum(0.0, lam + penalty * gk) ** 2 - lam**2) / (2.0 * penalty)
            )
        return al, (f, terms, g, lanes)

    def value_and_grad(self, u, multipliers, penalty, cl2_speed_scale=None):
        """(Lagrangian, (objective, terms, constraints, lanes)), gradient with respect to u,
        under CL2's exact law (`cl2_speed_scale` None) or `Smoothed` at that speed scale
        (rad/s, a continuation stage): two compiles, every smoothed scale shares its one."""
        mult = {k: jnp.asarray(v) for k, v in multipliers.items()}
        scale = self._traced(cl2_speed_scale)
        return self._vg(jnp.asarray(u), mult, jnp.asarray(penalty), scale)

    def lagrangian(self, u, multipliers, penalty, cl2_speed_scale=None):
        """(Lagrangian, (objective, terms, constraints, lanes)) at u, forward only (the
        compiled run of `evaluate`, then the cheap algebra eagerly), under CL2's law as in
        `value_and_grad`."""
        scale = self._traced(cl2_speed_scale)
        lanes = self._lanes_jit(jnp.asarray(u), self.windows, scale)
        mult = {k: jnp.asarray(v) for k, v in multipliers.items()}
        return self._lagrangian(jnp.asarray(u), mult, jnp.asarray(penalty), scale, lanes)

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
            "cl1_energy": np.zeros(()),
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
    """Whether any lane's synchroniser locked without ring unblocking (a clash) or failed;
    lanes with their own `clash` flags (a manoeuvre's) are read by them."""
    status = np.asarray(lanes["status"])
    if "clash" in lanes:
        return bool(np.any(status != status_code(Status.ok)) or np.any(lanes["clash"]))
    locked = np.asarray(lanes["t_s2_lock"]) < NEVER
    return bool(
        np.any(status != status_code(Status.ok))
        or np.any(locked & ~np.asarray(lanes["ring_unblocked"]))
    )
