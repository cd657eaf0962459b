"""Shift-quality metrics, all differentiable functions of a `Result` (jnp in, jnp out).

Vehicle acceleration is `R_W (alpha13 + alpha15) / 2` from the exact accelerations of the model;
jerk is its central difference on the output grid. Output torque is the torque the transmission
delivers to the differential: `K7 (theta10B - theta11) + C7 (omega10B - omega11)` (eqs 8-9).
"""

from __future__ import annotations

import enum

import jax
import jax.numpy as jnp
import numpy as np

from ..components import _synchroniser as sy
from ..components._control import Feedback
from ..components._engagement import BACK, CONTACT_FLANK, CONTACT_SLIP, IMPULSE, INTERLOCK_SLIP
from ..components._shift_control import ClutchToClutchShift, LaunchControl
from ..dct._powertrain import CL1, CL2, S2_STATES
from ..hybrid import NEVER, EventKind
from ._modes import shuffle_frequency


def vehicle_acceleration(result, params):
    """m/s^2, (N,)."""
    r = params.vehicle.wheel_radius
    return r * 0.5 * (result.acceleration("theta13") + result.acceleration("theta15"))


JERK_INTERVAL = 1.0e-3
"""s: jerk is the difference quotient of vehicle acceleration over this interval (on outputs finer
than it, the grid is subsampled), so jerk figures do not depend on the output interval."""


def vehicle_jerk(result, params):
    """m/s^3, (N,), central differences of the exact vehicle acceleration over ~1 ms.

    On a grid finer than `JERK_INTERVAL` the difference spans `round(1 ms / dt)` points either
    side, so it reads the same on every output interval.
    """
    acc = vehicle_acceleration(result, params)
    k = max(1, int(round(JERK_INTERVAL / result.output_interval)))
    if k == 1:
        return jnp.gradient(acc, result.ts)
    pad_a = jnp.concatenate([jnp.full(k, acc[0]), acc, jnp.full(k, acc[-1])])
    pad_t = jnp.concatenate([result.ts[0] - jnp.zeros(k), result.ts, result.ts[-1] + jnp.zeros(k)])
    fwd, bwd = pad_a[2 * k :], pad_a[: -2 * k]
    span = pad_t[2 * k :] - pad_t[: -2 * k]
    return (fwd - bwd) / span


def output_torque(result, params):
    """N m, (N,): transmission output torque at the final drive (K7, C7; with K7's constraint
    torque where K7 is held rigid, `Result.rigid_torque`)."""
    d = params.driveline
    return (
        d.K7 * (result.angle("theta10B") - result.angle("theta11"))
        + d.C7 * (result.speed("theta10B") - result.speed("theta11"))
        + result.rigid_torque("K7")
    )


def event_time(result, coupling: int, kind: int, after=0.0):
    """Time of the first event of `kind` on `coupling` at or after `after` (NEVER if none)."""
    h = result.hybrid
    hit = (h.event_coupling == coupling) & (h.event_kind == kind) & (h.event_times >= after)
    return jnp.min(jnp.where(hit, h.event_times, NEVER))


def stage_time(result, stage: int, after=0.0):
    """Time (s) the synchroniser first entered `stage` at or after `after` (NEVER if it did not).

    Differentiable: event times are traced (implicit function theorem on the stage guard).
    """
    return _stage_time(result.hybrid, stage, after)


def _stage_time(h, stage: int, after):
    """`stage_time` on the run's `HybridSolution` `h`."""
    hit = (h.event_kind == EventKind.SYSTEM) & (h.event_stage == stage) & (h.event_times >= after)
    return jnp.min(jnp.where(hit, h.event_times, NEVER))


def engagement_time(result, schedule):
    """Synchroniser engagement time (s): from the solenoid command to the S2 lock."""
    return stage_time(result, sy.LOCKED) - schedule.t_sync


def sync_lock_impulse(result):
    """Angular impulse (N m s) S2 absorbed when the dog teeth locked (the indexing impulse)."""
    last = jnp.max(jnp.where(result.valid, jnp.arange(result.ts.shape[0]), 0))
    return result.actuator("sync_lock_impulse")[last]


def shift_times(result, schedule):
    """(torque-phase start, inertia-phase start = CL1 break-away, CL2 lock-up), s.

    The inertia phase starts at the last CL1 break-away before CL2 lock-up (after it CL1 slips
    for good); earlier ones are stick-slip: micro-slips of CL1 near its slip point, or the
    synchroniser's lock impulse meeting the reduced CL1 capacity (the paper's Figure 10).
    Under a smoothed friction law (`hybrid._friction`) the lock-up and break-away are the
    detections of synchronisation (`EventKind.SYNC`) and slipping (`EventKind.SLIP`).
    """
    t_torque = schedule.t_torque
    t_lock = jnp.minimum(
        event_time(result, CL2, EventKind.LOCK, after=t_torque),
        event_time(result, CL2, EventKind.SYNC, after=t_torque),
    )
    h = result.hybrid
    hit = (
        (h.event_coupling == CL1)
        & ((h.event_kind == EventKind.BREAK) | (h.event_kind == EventKind.SLIP))
        & (h.event_times >= schedule.t_prep)
        & (h.event_times < t_lock)
    )
    t_break = jnp.max(jnp.where(hit, h.event_times, -NEVER))
    t_break = jnp.where(jnp.any(hit), t_break, NEVER)
    return t_torque, t_break, t_lock


def _window(ts, start, end):
    return ((ts >= start) & (ts <= end)).astype(ts.dtype)


REFERENCE_WINDOW = 0.2
"""s: the torque level before a shift is the mean output torque over this long, more than one
3rd-gear shuffle period (0.16 s), ending where the first synchroniser or clutch command starts
(`reference_window`)."""


def reference_window(schedule) -> tuple:
    """(start, end) s of the steady window that sets the torque level of the torque-hole
    metrics: the `REFERENCE_WINDOW` s before the first synchroniser or clutch activity (the
    solenoid command `t_sync`, the shift preparation `t_prep`, the CL2 fill `t_fill`), clipped
    at t = 0. A level taken later would contain the synchroniser's own engagement transient
    (in the baseline, a torque bump of ~11 N m at 0.75-0.95 s). Concrete floats: the window
    is not differentiated."""
    end = min(float(schedule.t_sync), float(schedule.t_prep), float(schedule.t_fill))
    return max(0.0, end - REFERENCE_WINDOW), end


def torque_level(result, params, window):
    """Mean output torque (N m) over `window` = (start, end) s."""
    ref = _window(result.ts, *window)
    return jnp.sum(ref * output_torque(result, params)) / jnp.sum(ref)


def _hole(result, params, level, start, end):
    dt = result.ts[1] - result.ts[0]
    drop = jnp.maximum(level - output_torque(result, params), 0.0) * _window(result.ts, start, end)
    return jnp.max(drop), jnp.sum(drop) * dt


def torque_hole(result, params, schedule):
    """Depth (N m) and area (N m s) of the output torque below its pre-shift level, from the
    shift preparation to CL2 lock-up (the preparation dip and the torque-phase hole together,
    `torque_hole_parts`). The level is the mean over `reference_window(schedule)`."""
    _, _, t_lock = shift_times(result, schedule)
    level = torque_level(result, params, reference_window(schedule))
    return _hole(result, params, level, schedule.t_prep, t_lock)


def torque_hole_parts(result, params, schedule) -> dict:
    """The hole split where the paper splits it, each as (depth N m, area N m s):

    - `"preparation"`: the dip in the shift preparation, [t_prep, t_torque] (CL1 at its slip
      point; the CL1 stick-slip of the paper's Figure 10 shows here);
    - `"shift"`: the paper's "torque hole at the beginning of shifting", from the torque
      phase start to CL2 lock-up (in an upshift the output torque is below the level in the
      torque phase and the start of the inertia phase only).
    """
    t_torque, _, t_lock = shift_times(result, schedule)
    level = torque_level(result, params, reference_window(schedule))
    return {
        "preparation": _hole(result, params, level, schedule.t_prep, t_torque),
        "shift": _hole(result, params, level, t_torque, t_lock),
    }


HOLE_SMOOTHING = 0.1
"""N m: scale of the smooth max(level - torque, 0) in `shift_cost` (estimate: 1e-3 of the
~100 N m hole depths). With the exact max, each output sample crossing the level is a kink in
the cost (measured on the clutch shift: finite differences of t_fill at h = 1e-4 s were off by
2e-3); smoothed, the area is larger by 0.005 N m s of 34.5 (1e-4)."""


def shift_cost(result, params, window, reference=None, hole_smoothing=HOLE_SMOOTHING):
    """RMS vehicle jerk (m/s^3) plus torque-hole area (N m s) over a fixed `window` (s, s).

    `window` is constants, not differentiated: a window that moved with the parameters (say
    from the torque-phase start to the lock-up event) would make the cost jump each time a
    grid point entered or left it. The torque level is the mean output torque over
    `reference` = (start, end) s, by default the `REFERENCE_WINDOW` before the window
    (clipped at 0); the studies use `reference_window(schedule)`; the area integrates
    `hole_smoothing * softplus((level - torque) / hole_smoothing)` (N m), a smooth max(., 0).
    A smooth scalar to minimise with respect to the schedule.
    """
    start, end = window
    if reference is None:
        # jnp, not max: the window may be a traced argument of a jitted cost.
        reference = (jnp.maximum(0.0, start - REFERENCE_WINDOW), start)
    ts = result.ts
    dt = ts[1] - ts[0]
    w = _window(ts, start, end)
    tq = output_torque(result, params)
    level = torque_level(result, params, reference)
    below = hole_smoothing * jax.nn.softplus((level - tq) / hole_smoothing)
    area = jnp.sum(below * w) * dt
    rms = jnp.sqrt(jnp.sum(w * vehicle_jerk(result, params) ** 2) / jnp.sum(w))
    return rms + area


def cost_window(scenario) -> tuple[float, float]:
    """The fixed cost window of a shift scenario: from the nominal shift preparation to the end."""
    return float(scenario.schedule.t_prep), float(scenario.t_end)


def _shuffle(ts, signal, start, end):
    """Frequency (Hz) and amplitude of the oscillation of `signal` in [start, end] (numpy)."""
    sel = (ts >= start) & (ts <= end) & np.isfinite(signal)
    t, x = ts[sel], signal[sel]
    if t.size < 10:
        return float("nan"), float("nan")
    x = x - np.polyval(np.polyfit(t, x, 1), t)
    s = np.sign(x)
    idx = np.flatnonzero(s[:-1] * s[1:] < 0)
    if idx.size < 3:
        return float("nan"), float(0.5 * (x.max() - x.min()))
    # Linear interpolation of the zero crossings; half a period between neighbours.
    tz = t[idx] - x[idx] * (t[idx + 1] - t[idx]) / (x[idx + 1] - x[idx])
    return float(1.0 / (2.0 * np.mean(np.diff(tz)))), float(0.5 * (x.max() - x.min()))


def scenario_metrics(result, params, scenario) -> dict:
    """The metrics written to metrics.json (floats); a manoeuvre's (a closed-loop controller,
    a throttle step) are `manoeuvre_metrics`."""
    if is_manoeuvre(scenario):
        return manoeuvre_metrics(result, params, scenario)
    ts = np.asarray(result.ts)
    last = int(np.flatnonzero(np.isfinite(np.asarray(result.kinetic)))[-1])
    work = dict(zip(result.work_names, np.asarray(result.work[last]), strict=True))
    engine_work = float(work["work_T_E"])
    m = {
        "scenario": scenario.name,
        "t_end_s": float(ts[last]),
        "engine_speed_final_radps": float(result.speed("theta1")[last]),
        "vehicle_speed_final_mps": float(
            params.vehicle.wheel_radius
            * 0.5
            * (result.speed("theta13")[last] + result.speed("theta15")[last])
        ),
        "engine_work_J": engine_work,
        "energy_residual_J": float(result.energy_residual[last]),
        "energy_residual_rel": float(abs(result.energy_residual[last]) / abs(engine_work)),
        "solver_steps": int(np.sum(np.asarray(result.hybrid.num_steps))),
    }
    if scenario.name == "cruise":
        return m
    s = scenario.schedule
    t_torque, t_break, t_lock = (float(x) for x in shift_times(result, s))
    depth, area = (float(x) for x in torque_hole(result, params, s))
    parts = {k: tuple(float(x) for x in v) for k, v in torque_hole_parts(result, params, s).items()}
    jerk = np.asarray(vehicle_jerk(result, params))
    acc = np.asarray(vehicle_acceleration(result, params))
    w = (ts >= t_torque) & (ts <= min(t_lock + 0.2, ts[last]))
    dt = float(ts[1] - ts[0])
    period = 1.0 / shuffle_frequency(params, 4)  # 4th-gear shuffle of this parameter set
    freq, amp = _shuffle(
        ts, np.asarray(result.speed("theta1")), t_lock + float(s.lockup_ramp) + 0.05, ts[last]
    )
    locked = t_lock < NEVER
    m.update(
        {
            "torque_phase_s": t_break - t_torque if t_break < NEVER else float("nan"),
            "inertia_phase_s": t_lock - t_break if locked and t_break < NEVER else float("nan"),
            "shift_duration_s": t_lock - float(s.t_prep) if locked else float("nan"),
            "cl2_lock_s": t_lock if locked else float("nan"),
            "torque_level_Nm": float(torque_level(result, params, reference_window(s))),
            "torque_hole_Nm": depth,
            "torque_hole_area_Nms": area,
            "preparation_dip_Nm": parts["preparation"][0],
            "preparation_dip_area_Nms": parts["preparation"][1],
            "shift_hole_Nm": parts["shift"][0],
            "shift_hole_area_Nms": parts["shift"][1],
            "peak_jerk_mps3": float(np.max(np.abs(jerk[w]))) if w.any() else float("nan"),
            "rms_jerk_mps3": float(np.sqrt(np.mean(jerk[w] ** 2))) if w.any() else float("nan"),
            "vdv": float((np.sum(acc[w] ** 4) * dt) ** 0.25) if w.any() else float("nan"),
            "clutch1_energy_J": float(work["dissipated_CL1"]),
            "clutch2_energy_J": float(work["dissipated_CL2"]),
            "post_shift_frequency_hz": freq,
            "post_shift_amplitude_radps": amp,
            "shift_cost": float(
                shift_cost(result, params, cost_window(scenario), reference_window(s))
            ),
        }
    )
    t_cl1_early = min(
        float(event_time(result, CL1, kind, after=s.t_prep))
        for kind in (EventKind.BREAK, EventKind.SLIP)
    )
    m["cl1_stick_slip_s"] = t_cl1_early if t_cl1_early < t_break else float("nan")
    if scenario.state == 1:
        m.update(synchroniser_metrics(result, scenario))
        m["post_sync_vibration_rms_Nm"] = post_sync_vibration(result, params, scenario)
    if locked:
        sel = (ts >= t_lock + 0.1) & (ts <= t_lock + 0.1 + period)
        if sel.any():
            eng = float(np.mean(np.asarray(result.speed("theta1"))[sel]))
            wheel = float(
                np.mean(np.asarray(result.speed("theta13") + result.speed("theta15"))[sel] / 2)
            )
            d = params.driveline
            m["engine_speed_after_lockup_radps"] = eng
            m["engine_speed_4th_ratio_radps"] = wheel * float(d.gamma2 * d.gamma4)
        else:
            # The horizon ends less than 0.1 s after lock-up: no settled window to average.
            m["engine_speed_after_lockup_radps"] = float("nan")
            m["engine_speed_4th_ratio_radps"] = float("nan")
    return m


def synchroniser_quantities(hybrid, t_sync, actuators, final_stage) -> dict[str, jax.Array]:
    """The synchroniser metrics of one run as jnp scalars: the one definition that
    `synchroniser_metrics` (one run, to floats) and the Monte-Carlo batch (traced, under
    `vmap`) both use. `hybrid`: the run's `HybridSolution` (its events); `t_sync` (s): the
    solenoid command; `actuators` (S2's states, `_engagement` slots) and `final_stage`: the held values
    and the stage at the end of the run. Durations in s, the impulse in N m s, the back-travel in mm,
    speeds in rad/s, NaN where undefined (no lock: no engagement time); `contact_flank` +1,
    -1 or 0 (tooth gap); `outcome` the index of the `EngagementOutcome` (`outcome_index`)."""
    t = {k: _stage_time(hybrid, k, t_sync) for k in range(1, 6)}
    nan = jnp.nan

    def span(a, b):
        return jnp.where((a < NEVER) & (b < NEVER), b - a, nan)

    acts = actuators  # S2's states (`_engagement` slots)
    locked = t[sy.LOCKED] < NEVER
    chamfer = t[sy.INDEXING] < NEVER
    interlock = jnp.where(locked, acts[INTERLOCK_SLIP], nan)
    return {
        "first_free_fly_s": span(t_sync, t[sy.SPEED_SYNC]),
        "speed_sync_s": span(t[sy.SPEED_SYNC], t[sy.RING_UNBLOCK]),
        "ring_unblock_s": span(t[sy.RING_UNBLOCK], t[sy.SECOND_FREE_FLY]),
        "free_fly_s": span(t[sy.SECOND_FREE_FLY], jnp.where(chamfer, t[sy.INDEXING], t[sy.LOCKED])),
        "indexing_s": jnp.where(
            chamfer, span(t[sy.INDEXING], t[sy.LOCKED]), jnp.where(locked, 0.0, nan)
        ),
        "sync_engagement_s": span(t_sync, t[sy.LOCKED]),
        "sync_lock_s": jnp.where(locked, t[sy.LOCKED], nan),
        "sync_lock_impulse_Nms": jnp.where(locked, acts[IMPULSE], nan),
        "sleeve_max_backtravel_mm": acts[BACK] * 1e3,
        "contact_flank": acts[CONTACT_FLANK],
        "indexing_relative_speed_radps": jnp.where(locked | chamfer, acts[CONTACT_SLIP], nan),
        "interlock_relative_speed_radps": interlock,
        "outcome": outcome_index(locked, t[sy.RING_UNBLOCK] < NEVER, final_stage, interlock),
    }


FLANK_NAMES = {1.0: "positive", -1.0: "negative"}
"""`contact_flank` values and their names (any other: "none (tooth gap)")."""


def synchroniser_metrics(result, scenario) -> dict:
    """Stage durations, lock impulse, sleeve back-travel and the outcome of the S2 engagement
    (`synchroniser_quantities` of the run, as floats and names)."""
    last = int(np.flatnonzero(np.asarray(result.valid))[-1])
    q = synchroniser_quantities(
        result.hybrid,
        float(scenario.schedule.t_sync),
        jnp.asarray(result.actuators[last])[S2_STATES],
        jnp.asarray(result.hybrid.stages[last]),
    )
    outcome = OUTCOMES[int(q.pop("outcome"))]
    m = {"sync_outcome": outcome.value, "sync_outcome_reason": outcome.message}
    for k, v in q.items():
        m[k] = FLANK_NAMES.get(float(v), "none (tooth gap)") if k == "contact_flank" else float(v)
    return m


PARTIAL_CLASH_SPEED = 0.1
"""rad/s: relative speed of gear and hub at dog-tooth interlock above which an engagement is a
partial clash (estimate: about 1 rpm, the slip below which the dog teeth are taken as
synchronised; with the ~5.5e-3 kg m^2 reduced inertia of the gear-2 line, the interlock
impulse below it is under 6e-4 N m s, against the 0.015 N m s of the baseline)."""


class EngagementOutcome(enum.Enum):
    """How a synchroniser engagement ended, in the paper's and Socin and Walters' terms."""

    CLEAN = "clean"
    PARTIAL_CLASH = "partial clash"
    CLASH = "clash"
    BLOCK_OUT = "block-out"
    NOT_ENGAGED = "not engaged"

    @property
    def message(self) -> str:
        return _OUTCOME_MESSAGES[self]


_OUTCOME_MESSAGES = {
    EngagementOutcome.CLEAN: "the dog teeth interlocked with a relative speed within "
    f"{PARTIAL_CLASH_SPEED} rad/s",
    EngagementOutcome.PARTIAL_CLASH: "the dog teeth interlocked with a relative speed above "
    f"{PARTIAL_CLASH_SPEED} rad/s: an impulse at the completion of indexing (paper, Fig 6b)",
    EngagementOutcome.CLASH: "the ring unblocked prematurely (its chamfer torque beats the cone "
    "torque) and the sleeve met the dog teeth unsynchronised",
    EngagementOutcome.BLOCK_OUT: "the cone could not synchronise: the run ended in speed "
    "synchronisation",
    EngagementOutcome.NOT_ENGAGED: "the synchroniser had not locked by the end of the run",
}


OUTCOMES = tuple(EngagementOutcome)
"""The outcomes in the order of `outcome_index`."""


def outcome_index(locked, unblocked, final_stage, interlock_speed) -> jax.Array:
    """The outcome rule, traceable: the index in `OUTCOMES` of how an engagement ended, from
    `locked` (S2 reached stage 5), `unblocked` (it went through ring unblocking), the stage at
    the end and the relative speed (rad/s) at interlock."""
    code = {o: OUTCOMES.index(o) for o in OUTCOMES}
    return jnp.where(
        locked & ~jnp.asarray(unblocked),
        code[EngagementOutcome.CLASH],
        jnp.where(
            locked,
            jnp.where(
                jnp.abs(interlock_speed) > PARTIAL_CLASH_SPEED,
                code[EngagementOutcome.PARTIAL_CLASH],
                code[EngagementOutcome.CLEAN],
            ),
            jnp.where(
                final_stage == sy.SPEED_SYNC,
                code[EngagementOutcome.BLOCK_OUT],
                code[EngagementOutcome.NOT_ENGAGED],
            ),
        ),
    )


def engagement_outcome(
    locked: bool, unblocked: bool, final_stage: int, interlock_speed: float
) -> EngagementOutcome:
    """Classify an engagement (`outcome_index`, as an `EngagementOutcome`)."""
    return OUTCOMES[
        int(outcome_index(jnp.asarray(locked), unblocked, final_stage, interlock_speed))
    ]


def post_sync_vibration(result, params, scenario) -> float:
    """RMS (N m) of the output torque about its linear trend from the S2 lock to the shift
    preparation: the vibration the synchroniser engagement leaves in the powertrain (numpy;
    NaN if S2 did not lock before the preparation)."""
    t_lock = float(stage_time(result, sy.LOCKED, after=float(scenario.schedule.t_sync)))
    ts = np.asarray(result.ts)
    tq = np.asarray(output_torque(result, params))
    sel = (ts >= t_lock) & (ts <= float(scenario.schedule.t_prep)) & np.isfinite(tq)
    if sel.sum() < 10:
        return float("nan")
    x = tq[sel] - np.polyval(np.polyfit(ts[sel], tq[sel], 1), ts[sel])
    return float(np.sqrt(np.mean(x**2)))


# --- comfort metrics of any manoeuvre -----------------------------------------------------

SETTLING_BAND = 0.1
"""Fraction of the shuffle amplitude within which the output torque counts as settled
(`settling_time`; estimate: a 10 % band, as for a step response)."""

SHUFFLE_WINDOW = 0.5
"""s: the shuffle after a manoeuvre is measured over this long after its end (estimate: three
periods of the 6.1 Hz 3rd-gear shuffle, four of the 7.4 Hz 4th-gear one)."""


AFTER_WINDOW = 0.3
"""s: the torque level after a manoeuvre is the mean output torque over the last this long of
the `SHUFFLE_WINDOW` after its end (estimate: about two periods of the 6.1 Hz 3rd-gear shuffle,
so that the ringing averages out)."""


def response_time(result, params, t_command, level_before, level_after, fraction=0.5):
    """s from `t_command` until the output torque first passes `fraction` of the way from
    `level_before` to `level_after` (N m), interpolated between output points
    (differentiable in the torques at the crossing); NaN if it never does."""
    ts = result.ts
    goal = level_before + fraction * (level_after - level_before)
    x = (output_torque(result, params) - goal) * jnp.sign(level_after - level_before)
    passed = (x >= 0) & (ts >= t_command)
    i = jnp.argmax(passed)
    i0 = jnp.maximum(i - 1, 0)
    x0, x1 = x[i0], x[i]
    frac = jnp.where(x1 != x0, -x0 / jnp.where(x1 != x0, x1 - x0, 1.0), 0.0)
    t = ts[i0] + jnp.clip(frac, 0.0, 1.0) * (ts[i] - ts[i0])
    return jnp.where(jnp.any(passed), t - t_command, jnp.nan)


def jerk_measures(result, params, start, end):
    """(peak |jerk| m/s^3, RMS jerk m/s^3, VDV m/s^1.75 of the vehicle acceleration) over
    [start, end] s."""
    w = _window(result.ts, start, end)
    dt = result.ts[1] - result.ts[0]
    jerk = vehicle_jerk(result, params)
    acc = vehicle_acceleration(result, params)
    peak = jnp.max(jnp.abs(jerk) * w)
    rms = jnp.sqrt(jnp.sum(w * jerk**2) / jnp.sum(w))
    vdv = (jnp.sum(w * acc**4) * dt) ** 0.25
    return peak, rms, vdv


def engine_flare(result, sense, start, end):
    """rad/s: how far the engine runs beyond both clutches' speeds over [start, end] s: above
    both for `sense` +1 (power on: a flare), below both for -1 (coast: a sag); 0 if never."""
    s1 = result.coupling("slip", "CL1")
    s2 = result.coupling("slip", "CL2")
    beyond = jnp.maximum(jnp.minimum(sense * s1, sense * s2), 0.0)
    return jnp.max(beyond * _window(result.ts, start, end))


def shuffle_measures(result, params, start, end):
    """(amplitude N m, settling time s) of the output torque after a manoeuvre, over [start,
    end] s: the amplitude is half the peak-to-peak of the output torque about its mean over
    the last third of the window; the settling time is when it last leaves a band of
    `SETTLING_BAND` times the amplitude about that mean, from `start` (0 if it never does)."""
    ts = result.ts
    w = _window(ts, start, end)
    tail = _window(ts, start + 2.0 * (end - start) / 3.0, end)
    tq = output_torque(result, params)
    final = jnp.sum(tail * tq) / jnp.sum(tail)
    dev = (tq - final) * w
    amplitude = 0.5 * (
        jnp.max(jnp.where(w > 0, tq, -jnp.inf)) - jnp.min(jnp.where(w > 0, tq, jnp.inf))
    )
    outside = (jnp.abs(dev) > SETTLING_BAND * amplitude) & (w > 0)
    settle = jnp.max(jnp.where(outside, ts, start)) - start
    return amplitude, settle


def clutch_energies(result):
    """(CL1, CL2) friction energy (J) dissipated over the run."""
    names = list(result.work_names)
    last = result.work[jnp.argmax(jnp.where(jnp.isfinite(result.kinetic), result.ts, -1.0))]
    return last[names.index("dissipated_CL1")], last[names.index("dissipated_CL2")]


def slip_tracking_error(result, controller: ClutchToClutchShift, end):
    """(max |error|, RMS error) rad/s of the controlled clutch's slip against the controller's
    target (`ClutchToClutchShift.target_slip`) over its inertia phase, to `end` s (the lock-up,
    or the start of the torque phase of an inertia-first shift)."""
    st = controller.shift_type
    ts = result.ts
    if st.torque_first:
        start, stop = controller.t_handover, end
    else:
        start = controller.t_start + controller.release_ramp
        stop = jnp.minimum(controller.t_handover, end)
    never = jnp.full(3, NEVER)
    slips = jnp.nan_to_num(result.slip)
    target = jax.vmap(lambda t, s: controller.target_slip(t, Feedback(0.0, s, never)))(ts, slips)
    w = _window(ts, start, stop)
    err = (slips[:, st.controlled] - target) * w
    return jnp.max(jnp.abs(err)), jnp.sqrt(jnp.sum(err**2) / jnp.sum(w))


def is_manoeuvre(scenario) -> bool:
    """Whether `scenario` is a manoeuvre (a closed-loop shift, a launch, a throttle step) rather
    than the paper's Figure 5 shift or a cruise."""
    s = scenario.schedule
    if isinstance(s, (ClutchToClutchShift, LaunchControl)):
        return True
    return float(getattr(s, "tip_in_step", 0.0)) != 0.0


def manoeuvre_window(result, scenario):
    """(start s, end s, sense) of a manoeuvre: the start of the shift (`t_start`), the
    launch (0) or the throttle step (`tip_in_time`); its end, the on-coming clutch's lock-up
    event (CL1's for a launch) or, for a throttle step, the start plus `SHUFFLE_WINDOW`; the
    sense of the power flow (+1 power on, -1 coast)."""
    s = scenario.schedule
    if isinstance(s, ClutchToClutchShift):
        st = s.shift_type
        end = event_time(result, st.on_coming, EventKind.LOCK, after=s.t_start)
        return s.t_start, end, 1.0 if st.power_on else -1.0
    if isinstance(s, LaunchControl):
        return jnp.zeros(()), event_time(result, CL1, EventKind.LOCK, after=0.0), 1.0
    return s.tip_in_time, s.tip_in_time + SHUFFLE_WINDOW, jnp.sign(s.tip_in_step + 1e-300)


def manoeuvre_metrics(result, params, scenario) -> dict:
    """The named comfort metrics of a manoeuvre (floats; each from a differentiable jnp
    function above): response time (to half the torque change), shift duration (start to
    lock-up), peak and RMS jerk and VDV (start to `SHUFFLE_WINDOW` after the end), torque hole
    depth and area below the level before the start (start to end), friction energy per
    clutch, engine flare, shuffle amplitude and settling time (after the end)."""
    ts = np.asarray(result.ts)
    last = int(np.flatnonzero(np.isfinite(np.asarray(result.kinetic)))[-1])
    t_last = float(ts[last])
    start, end, sense = (float(x) for x in manoeuvre_window(result, scenario))
    step = not isinstance(scenario.schedule, (ClutchToClutchShift, LaunchControl))
    done = end < NEVER
    stop = min(end, t_last) if done else t_last
    before = torque_level(result, params, (max(0.0, start - 0.05), start))
    after_end = min(stop + SHUFFLE_WINDOW, t_last)
    after = torque_level(result, params, (max(stop, after_end - AFTER_WINDOW), after_end))
    peak, rms, vdv = jerk_measures(result, params, start, after_end)
    depth, area = _hole(result, params, before, start, stop)
    e1, e2 = clutch_energies(result)
    amp, settle = shuffle_measures(result, params, stop, after_end)
    work = float(result.work[last, list(result.work_names).index("work_T_E")])
    engine = np.asarray(result.speed("theta1"))
    m = {
        "manoeuvre": scenario.name,
        "model": "paper model (3rd/4th gears)",
        "start_s": start,
        "end_s": end if done else float("nan"),
        "shift_duration_s": end - start if done and not step else float("nan"),
        "response_time_s": float(response_time(result, params, start, before, after)),
        "torque_before_Nm": float(before),
        "torque_after_Nm": float(after),
        "peak_jerk_mps3": float(peak),
        "rms_jerk_mps3": float(rms),
        "vdv_mps175": float(vdv),
        "torque_hole_Nm": float(depth),
        "torque_hole_area_Nms": float(area),
        "clutch1_energy_J": float(e1),
        "clutch2_energy_J": float(e2),
        "engine_flare_radps": float(engine_flare(result, sense, start, stop)),
        "shuffle_amplitude_Nm": float(amp),
        "settling_time_s": float(settle),
        "engine_speed_min_radps": float(np.nanmin(engine)),
        "vehicle_speed_final_mps": float(
            params.vehicle.wheel_radius
            * 0.5
            * (result.speed("theta13")[last] + result.speed("theta15")[last])
        ),
        "engine_work_J": work,
        "energy_residual_rel": float(abs(result.energy_residual[last]) / abs(work)),
        "solver_steps": int(np.sum(np.asarray(result.hybrid.num_steps))),
    }
    if isinstance(scenario.schedule, ClutchToClutchShift):
        worst, rms_err = slip_tracking_error(result, scenario.schedule, stop)
        m["slip_tracking_error_max_radps"] = float(worst)
        m["slip_tracking_error_rms_radps"] = float(rms_err)
        m["shift_type"] = scenario.schedule.shift_type.message
    if isinstance(scenario.schedule, LaunchControl):
        m["model"] = "paper model, 3rd gear (launch in the paper's only CL1 gear)"
    return m
