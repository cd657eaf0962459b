"""Shift-quality metrics, all differentiable functions of a `Result` (jnp in, jnp out).

Vehicle acceleration is `R_W (alpha13 + alpha15) / 2` from the exact accelerations of the model;
jerk is its central difference on the output grid. Output torque is the torque the transmission
delivers to the differential: `K7 (theta10B - theta11) + C7 (omega10B - omega11)` (eqs 8-9).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._hybrid import EVENT_BREAK, EVENT_LOCK, NEVER
from ._modes import shuffle_frequency
from ._powertrain import CL1, CL2


def vehicle_acceleration(result, params):
    """m/s^2, (N,)."""
    r = params.vehicle.wheel_radius
    return r * 0.5 * (result.accelerations[:, 11] + result.accelerations[:, 13])


def vehicle_jerk(result, params):
    """m/s^3, (N,), central differences of the exact vehicle acceleration."""
    return jnp.gradient(vehicle_acceleration(result, params), result.ts)


def output_torque(result, params):
    """N m, (N,): transmission output torque at the final drive (K7, C7)."""
    d = params.driveline
    return (d.K7 * (result.theta[:, 8] - result.theta[:, 9])
            + d.C7 * (result.omega[:, 8] - result.omega[:, 9]))


def event_time(result, coupling: int, kind: int, after=0.0):
    """Time of the first event of `kind` on `coupling` at or after `after` (NEVER if none)."""
    h = result.hybrid
    hit = (h.event_coupling == coupling) & (h.event_kind == kind) & (h.event_times >= after)
    return jnp.min(jnp.where(hit, h.event_times, NEVER))


def shift_times(result, schedule):
    """(torque-phase start, inertia-phase start = CL1 break-away, CL2 lock-up), s."""
    t_torque = schedule.t_torque
    t_break = event_time(result, CL1, EVENT_BREAK, after=schedule.t_prep)
    t_lock = event_time(result, CL2, EVENT_LOCK, after=t_torque)
    return t_torque, t_break, t_lock


def _window(ts, start, end):
    return ((ts >= start) & (ts <= end)).astype(ts.dtype)


def torque_hole(result, params, schedule, reference_window=0.05):
    """Depth (N m) and area (N m s) of the output torque below its pre-shift level.

    The level is the mean over `reference_window` s before the torque phase; the hole is
    measured from the torque-phase start to CL2 lock-up.
    """
    ts = result.ts
    dt = ts[1] - ts[0]
    tq = output_torque(result, params)
    t_torque, _, t_lock = shift_times(result, schedule)
    ref = _window(ts, t_torque - reference_window, t_torque)
    level = jnp.sum(ref * tq) / jnp.sum(ref)
    w = _window(ts, t_torque, t_lock)
    drop = jnp.maximum(level - tq, 0.0) * w
    return jnp.max(drop), jnp.sum(drop) * dt


def shift_cost(result, params, window, reference_window=0.05):
    """RMS vehicle jerk (m/s^3) plus torque-hole area (N m s) over a fixed `window` (s, s).

    `window` is plain floats, not traced: a window that moved with the parameters (say from
    the torque-phase start to the lock-up event) would make the cost jump each time a grid point
    entered or left it. The torque level is the mean output torque over `reference_window` s
    before the window. A smooth scalar to minimise with respect to the schedule.
    """
    start, end = window
    ts = result.ts
    dt = ts[1] - ts[0]
    w = _window(ts, start, end)
    ref = _window(ts, start - reference_window, start)
    tq = output_torque(result, params)
    level = jnp.sum(ref * tq) / jnp.sum(ref)
    area = jnp.sum(jnp.maximum(level - tq, 0.0) * w) * dt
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
    """The metrics written to metrics.json (floats)."""
    ts = np.asarray(result.ts)
    last = int(np.flatnonzero(np.isfinite(np.asarray(result.kinetic)))[-1])
    work = dict(zip(result.work_names, np.asarray(result.work[last]), strict=True))
    engine_work = float(work["work_T_E"])
    m = {
        "scenario": scenario.name,
        "t_end_s": float(ts[last]),
        "engine_speed_final_radps": float(result.omega[last, 0]),
        "vehicle_speed_final_mps": float(params.vehicle.wheel_radius
                                         * 0.5 * (result.omega[last, 11] + result.omega[last, 13])),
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
    jerk = np.asarray(vehicle_jerk(result, params))
    acc = np.asarray(vehicle_acceleration(result, params))
    w = (ts >= t_torque) & (ts <= min(t_lock + 0.2, ts[last]))
    dt = float(ts[1] - ts[0])
    period = 1.0 / shuffle_frequency(params, 4)   # 4th-gear shuffle of this parameter set
    freq, amp = _shuffle(ts, np.asarray(result.omega[:, 0]), t_lock + float(s.lockup_ramp)
                         + 0.05, ts[last])
    locked = t_lock < NEVER
    m.update({
        "torque_phase_s": t_break - t_torque if t_break < NEVER else float("nan"),
        "inertia_phase_s": t_lock - t_break if locked and t_break < NEVER else float("nan"),
        "shift_duration_s": t_lock - float(s.t_prep) if locked else float("nan"),
        "cl2_lock_s": t_lock if locked else float("nan"),
        "torque_hole_Nm": depth,
        "torque_hole_area_Nms": area,
        "peak_jerk_mps3": float(np.max(np.abs(jerk[w]))),
        "rms_jerk_mps3": float(np.sqrt(np.mean(jerk[w] ** 2))),
        "vdv": float((np.sum(acc[w] ** 4) * dt) ** 0.25),
        "clutch1_energy_J": float(work["dissipated_CL1"]),
        "clutch2_energy_J": float(work["dissipated_CL2"]),
        "post_shift_frequency_hz": freq,
        "post_shift_amplitude_radps": amp,
        "shift_cost": float(shift_cost(result, params, cost_window(scenario))),
    })
    if locked:
        sel = (ts >= t_lock + 0.1) & (ts <= t_lock + 0.1 + period)
        eng = float(np.mean(np.asarray(result.omega[sel, 0])))
        wheel = float(np.mean(np.asarray(result.omega[sel, 11] + result.omega[sel, 13]) / 2))
        d = params.driveline
        m["engine_speed_after_lockup_radps"] = eng
        m["engine_speed_4th_ratio_radps"] = wheel * float(d.gamma2 * d.gamma4)
    return m
