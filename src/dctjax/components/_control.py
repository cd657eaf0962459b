"""The four-phase clutch-to-clutch shift controller of the paper's Figure 5, as a schedule.

Phases (paper, "Transmission control"): (1) shift preparation: CL1 down to the slip point, CL2
filled to the kiss point; (2) torque phase (~50 ms, throttle held): CL1 ramps out while CL2 ramps
in; (3) inertia phase: throttle to zero, CL2 pulls the engine down to the CL2 speed; it ends on the
CL2 lock-up *event*, not at a fixed time; (4) lock-up: CL2 to maximum, throttle restored.

Commands are C2 functions of time: each ramp is a smootherstep over its duration (steps are
2 ms ramps), so the lagged pressures are C3 and every event guard stays smooth; each knot time
and level is a traced leaf, so gradients with respect to the schedule exist. Default levels and timings are
`shared/notes/parameters.md` section 4 (timings from the paper's text; levels calibrated there
from the section 3 clutch values).
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._custom_types import Scalar
from .._parameter import NONNEGATIVE, Parameters, check_declared, check_value, parameter

_P4 = "parameters.md s.4"


class AbstractController(Parameters):
    """What a powertrain asks of its controller: the commands at time t, and the lag with which
    the engine follows the throttle command. A test rig with other commands is a controller
    value of its own (a final class), given to the powertrain in place of a schedule."""

    throttle_lag: eqx.AbstractVar[Scalar]

    @abc.abstractmethod
    def commands(self, t, t_lock, cl1_slip_pressure) -> jax.Array:
        """(p_CL1 bar, p_CL2 bar, throttle -, S2 solenoid -) commands (4,) at time `t` (s),
        given the CL2 lock-up time `t_lock` (s; a large value before it happens) and CL1's
        shift-preparation pressure `cl1_slip_pressure` (bar)."""


class Feedback(eqx.Module):
    """What a closed-loop controller measures at time t.

    - `engine_speed`: rad/s, the engine (theta1').
    - `slip`: (3,) rad/s, the slip of each coupling (CL1, CL2, S2; drum minus plates for the
      clutches, so positive while the engine turns faster than the clutch's gear input).
    - `lock_time`: (3,) s, the lock-up event times of the event memory (a large value before
      they happen).
    """

    engine_speed: Scalar
    slip: jax.Array
    lock_time: jax.Array


class AbstractClosedLoopController(AbstractController):
    """A controller with feedback and states of its own (integrators, rate limiters).

    The powertrain gives it the measured `Feedback` and its states (`controller_states`,
    appended to the powertrain's actuator vector after the synchroniser's); an open-loop
    controller (a plain `AbstractController`) gets neither, so its program is unchanged.
    `commands` is the feedforward alone (zero feedback), for figures of what the controller
    would command without its loops.
    """

    @property
    @abc.abstractmethod
    def controller_states(self) -> tuple[str, ...]:
        """Names of its states (static), in the order of its state vector."""

    @abc.abstractmethod
    def closed_loop_commands(self, t, feedback: Feedback, states) -> jax.Array:
        """(p_CL1 bar, p_CL2 bar, throttle -, S2 solenoid -) commands (4,) at time `t` (s)
        given `feedback` and its `states` (n,)."""

    @abc.abstractmethod
    def state_rates(self, t, feedback: Feedback, states) -> jax.Array:
        """Time derivatives (n,) of its states."""

    @abc.abstractmethod
    def initial_states(self, t, feedback: Feedback) -> jax.Array:
        """Its states (n,) at the start time `t` (s) of a run."""


class ShiftSchedule(AbstractController):
    """Pressure (bar) and throttle (fraction) commands of a 3rd-to-4th clutch-to-clutch upshift.

    Times are absolute (s). Phase 4 is timed from the CL2 lock-up event.
    """

    throttle: Scalar = parameter(0.20, "-", _P4 + " (theta_0 = 20 %; low)", (0.0, 1.0, True))
    inertia_throttle: Scalar = parameter(
        0.0, "-", "paper: throttle to zero in the inertia phase", (0.0, 1.0, True)
    )
    throttle_lag: Scalar = parameter(0.020, "s", "parameters.md s.2 (first-order lag ~20 ms; low)")
    max_pressure: Scalar = parameter(10.0, "bar", "parameters.md s.3 (line pressure p_max; low)")
    t_sync: Scalar = parameter(
        0.70, "s", _P4 + " (S2 solenoid opens; paper; Fig. 10 case 0.90)", NONNEGATIVE
    )
    t_prep: Scalar = parameter(0.95, "s", _P4 + " (start of shift preparation)", NONNEGATIVE)
    prep_duration: Scalar = parameter(0.05, "s", _P4 + " (CL1 ramp to the slip point)")
    cl1_slip_margin: Scalar = parameter(
        1.2,
        "-",
        "estimate: CL1's static capacity in the shift preparation as a multiple of the "
        "engine torque at the start (the torque CL1 transmits in steady drive), the paper's "
        "'reduced to the point of slip'. 1.2 is the lowest round value whose dynamic capacity "
        "(mu_D/mu_S = 0.857 of it, 1.03x) stays above the engine torque, so a CL1 that slips can "
        "re-stick. parameters.md s.4's fixed 2.6 bar gave 1.14x static but 0.98x dynamic",
        (1.0, 10.0, False),
    )
    cl1_release_pressure: Scalar = parameter(
        1.17,
        "bar",
        "estimate: CL1 ramps to its kiss point (zero torque) over the torque phase, "
        "then exhausts. parameters.md s.4 ramps to 0 bar, which with the s.3 clutch values "
        "leaves CL1 without capacity 55 % into the torque phase: it slips after ~14 ms and the "
        "engine flares",
        NONNEGATIVE,
    )
    t_fill: Scalar = parameter(1.00, "s", _P4 + " (CL2 fill starts)", NONNEGATIVE)
    fill_pulse_pressure: Scalar = parameter(
        1.17,
        "bar",
        "estimate: no fill pulse (= kiss pressure). parameters.md s.4 offers an "
        "optional 3 bar, 20 ms pulse to speed piston travel; the lag actuation model has no "
        "piston travel, so a pulse would only put a ~70 N m torque spike on CL2",
        NONNEGATIVE,
    )
    fill_pulse_duration: Scalar = parameter(0.020, "s", _P4 + " (fill pulse; low)")
    cl2_kiss_pressure: Scalar = parameter(
        1.17, "bar", _P4 + " (hold p_kiss; derived s.3)", NONNEGATIVE
    )
    t_torque: Scalar = parameter(1.10, "s", _P4 + " (torque phase starts; paper)", NONNEGATIVE)
    torque_duration: Scalar = parameter(0.050, "s", _P4 + " (torque phase ~50 ms; paper)")
    cl2_torque_pressure: Scalar = parameter(
        3.1,
        "bar",
        "estimate: CL2 leads. parameters.md s.4 commands 2.65 bar (T_D ~ T_E); "
        "after the 10 ms pressure lag that delivers only ~0.8 T_E when CL1 exhausts, so CL1 "
        "breaks away forwards, re-locks and chatters near grazing (measured: break, lock, "
        "break within 1.7 ms). 3.1 bar delivers ~1.05 T_E at the end of the torque phase, so "
        "CL1 breaks away once, backwards, as the inertia phase begins",
        NONNEGATIVE,
    )
    cl2_inertia_pressure: Scalar = parameter(
        5.85, "bar", _P4 + " (T_D ~ 230 N m, ~250 ms inertia phase; low)", NONNEGATIVE
    )
    inertia_ramp: Scalar = parameter(0.015, "s", _P4 + " (10-20 ms ramp; low)")
    throttle_cut: Scalar = parameter(0.010, "s", _P4 + " (throttle to zero in ~10 ms; low)")
    lockup_ramp: Scalar = parameter(0.020, "s", _P4 + " (CL2 to p_max in ~20 ms; low)")
    throttle_recovery: Scalar = parameter(0.050, "s", _P4 + " (throttle back over ~50 ms; assumed)")
    edge: Scalar = parameter(
        0.002, "s", "estimate: rise time that replaces command steps, keeps guards continuous"
    )
    tip_in_time: Scalar = parameter(
        1.0e3,
        "s",
        "estimate: never (a throttle step for calibration experiments, e.g. a tip-in from cruise)",
        NONNEGATIVE,
    )
    tip_in_step: Scalar = parameter(
        0.0,
        "-",
        "estimate: none; throttle added from tip_in_time (the sum is not clipped to [0, 1])",
        (-1.0, 1.0, True),
    )
    tip_in_duration: Scalar = parameter(
        0.020, "s", "estimate: a pedal step in ~20 ms, as throttle_cut"
    )

    def __check_init__(self):
        check_declared(self)  # each field's type and range before the checks across fields
        if isinstance(self.t_prep, jax.core.Tracer):
            return
        pmax = float(self.max_pressure)
        for name in (
            "cl1_release_pressure",
            "fill_pulse_pressure",
            "cl2_kiss_pressure",
            "cl2_torque_pressure",
            "cl2_inertia_pressure",
        ):
            check_value(f"ShiftSchedule.{name}", getattr(self, name), (0.0, pmax, True), ())
        order = [
            ("t_prep + prep_duration", self.t_prep + self.prep_duration, "t_torque"),
            ("t_fill + fill_pulse_duration", self.t_fill + self.fill_pulse_duration, "t_torque"),
        ]
        for left, value, right in order:
            if float(value) > float(getattr(self, right)):
                raise ValueError(
                    f"ShiftSchedule: phases out of order, {left} = {float(value):g} s "
                    f"must be <= {right} = {float(getattr(self, right)):g} s"
                )

    @property
    def t_inertia(self) -> Scalar:
        """Start of the inertia phase (s): end of the torque-phase ramps."""
        return self.t_torque + self.torque_duration

    def commands(self, t, t_lock, cl1_slip_pressure) -> jax.Array:
        """The Figure 5 ramps (`clutch1_command`, `clutch2_command`, `throttle_command`,
        `synchroniser_command`)."""
        return jnp.stack(
            [
                clutch1_command(self, t, cl1_slip_pressure),
                clutch2_command(self, t, t_lock),
                throttle_command(self, t, t_lock),
                synchroniser_command(self, t),
            ]
        )


def _ramp(t, start, duration):
    """0 before `start`, 1 after `start + duration`, a C2 smootherstep between.

    A linear ramp would put a kink into the vector field at each knot; the step-size
    controller then meets a local error that depends on where the knot falls between steps,
    and since diffrax does not differentiate the step sizes, gradients and finite differences
    of a knot time (t_fill, the lock-up ramp) disagreed by 0.7 %. With C2 knots they agree.
    """
    s = jnp.clip((t - start) / duration, 0.0, 1.0)
    return s**3 * (10.0 + s * (6.0 * s - 15.0))


def clutch1_command(s: ShiftSchedule, t, slip_pressure) -> Scalar:
    """CL1 pressure command (bar): closed, ramp to the slip point, ramp out in the torque phase.

    `slip_pressure` (bar) is the preparation level, the pressure at which CL1's static capacity
    is `cl1_slip_margin` times the engine torque (`_powertrain.preparation_pressure`).
    """
    return (
        s.max_pressure
        + (slip_pressure - s.max_pressure) * _ramp(t, s.t_prep, s.prep_duration)
        + (s.cl1_release_pressure - slip_pressure) * _ramp(t, s.t_torque, s.torque_duration)
        - s.cl1_release_pressure * _ramp(t, s.t_inertia, s.edge)
    )


def _clutch2_base(s: ShiftSchedule, t) -> Scalar:
    return (
        s.fill_pulse_pressure * _ramp(t, s.t_fill, s.edge)
        + (s.cl2_kiss_pressure - s.fill_pulse_pressure)
        * _ramp(t, s.t_fill + s.fill_pulse_duration, s.edge)
        + (s.cl2_torque_pressure - s.cl2_kiss_pressure) * _ramp(t, s.t_torque, s.torque_duration)
        + (s.cl2_inertia_pressure - s.cl2_torque_pressure) * _ramp(t, s.t_inertia, s.inertia_ramp)
    )


def clutch2_command(s: ShiftSchedule, t, t_lock) -> Scalar:
    """CL2 pressure command (bar): fill, torque-phase ramp, inertia level, to p_max after lock-up.

    `t_lock` is the CL2 lock-up event time (s; a large value before it happens).
    """
    base = _clutch2_base(s, t)
    at_lock = _clutch2_base(s, t_lock)
    lockup = at_lock + (s.max_pressure - at_lock) * _ramp(t, t_lock, s.lockup_ramp)
    return jnp.where(t >= t_lock, jnp.maximum(base, lockup), base)


def _throttle_base(s: ShiftSchedule, t) -> Scalar:
    return s.throttle + (s.inertia_throttle - s.throttle) * _ramp(t, s.t_inertia, s.throttle_cut)


def throttle_command(s: ShiftSchedule, t, t_lock) -> Scalar:
    """Throttle command (fraction): held, cut in the inertia phase, restored after lock-up, plus
    the tip-in step (`tip_in_step` from `tip_in_time`; zero by default)."""
    base = _throttle_base(s, t)
    at_lock = _throttle_base(s, t_lock)
    restored = at_lock + (s.throttle - at_lock) * _ramp(t, t_lock, s.throttle_recovery)
    tip = s.tip_in_step * _ramp(t, s.tip_in_time, s.tip_in_duration)
    return jnp.where(t >= t_lock, restored, base) + tip


def synchroniser_command(s: ShiftSchedule, t) -> Scalar:
    """S2 solenoid command (0 closed, 1 open to supply): opens at `t_sync` and stays open."""
    return _ramp(t, s.t_sync, s.edge)


def cruise_schedule(throttle: float = 0.2) -> ShiftSchedule:
    """A schedule that never shifts: CL1 closed, CL2 open, S2 in neutral, constant throttle."""
    far = 1.0e3
    return ShiftSchedule(throttle=throttle, t_sync=far, t_prep=far, t_fill=far, t_torque=far + 0.1)


# --- knot profiles ------------------------------------------------------------------------


def _knots(unit: str, source: str, bounds=NONNEGATIVE):
    """A required, keyword-only array `parameter` (one value a knot; shapes checked together
    by `ProfileSchedule`)."""
    from .._parameter import _to_float64

    return eqx.field(
        kw_only=True,
        converter=_to_float64,
        metadata=dict(unit=unit, source=source, bounds=bounds, shape=None, doc=""),
    )


PROFILES = ("cl1", "cl2", "throttle")
"""The command profiles of a `ProfileSchedule`: CL1 and CL2 pressure (bar), throttle (-)."""


class ProfileSchedule(ShiftSchedule):
    """A `ShiftSchedule` whose CL1, CL2 and throttle commands are knot profiles.

    It extends the ramp schedule (the one controller that is not final): it inherits the ramp
    fields, which the metrics and the optimiser's constraints read by name, and overrides only
    `commands`.

    Each profile `P` in `PROFILES` has its knot times `P_times` (s, (n_P,), increasing, at
    least 2) and values `P_knots` (bar for the clutches, fraction for the throttle, (n_P,)).
    At a knot the command takes its value; between two knots it moves by a C2 smootherstep
    (`_ramp`), so the lagged pressures stay C3 and the event guards smooth, as with the ramp
    schedule; before the first knot and after the last it holds. Phase 4 stays an event: from
    the CL2 lock-up, CL2 rises to `max_pressure` over `lockup_ramp` (never below its profile)
    and the throttle returns to `throttle` over `throttle_recovery`, as in `clutch2_command`
    and `throttle_command`. The synchroniser command and the tip-in step are the ramp
    schedule's. The inherited ramp fields keep their meaning for the metrics (`t_prep`,
    `t_torque`, `t_fill` mark the nominal phases and set the reference windows) but do not
    shape the commands.
    """

    cl1_times: jax.Array = _knots("s", "design: CL1 profile knot times")
    cl1_knots: jax.Array = _knots("bar", "design: CL1 pressure command at its knots")
    cl2_times: jax.Array = _knots("s", "design: CL2 profile knot times")
    cl2_knots: jax.Array = _knots("bar", "design: CL2 pressure command at its knots")
    throttle_times: jax.Array = _knots("s", "design: throttle profile knot times")
    throttle_knots: jax.Array = _knots(
        "-", "design: throttle command at its knots", (0.0, 1.0, True)
    )

    def __check_init__(self):
        check_declared(self)
        if isinstance(self.cl1_times, jax.core.Tracer):
            return
        for p in PROFILES:
            times, knots = np.asarray(getattr(self, f"{p}_times")), getattr(self, f"{p}_knots")
            if times.ndim != 1 or times.size < 2:
                raise ValueError(
                    f"ProfileSchedule.{p}_times: expected a list of at least 2 "
                    f"times, got shape {times.shape}"
                )
            if np.shape(knots) != times.shape:
                raise ValueError(
                    f"ProfileSchedule.{p}_knots: expected {times.size} values "
                    f"(one a knot time), got shape {np.shape(knots)}"
                )
            if not np.all(np.diff(times) > 0):
                raise ValueError(
                    f"ProfileSchedule.{p}_times: must be strictly increasing, got {times.tolist()}"
                )
        for p in ("cl1", "cl2"):
            check_value(
                f"ProfileSchedule.{p}_knots",
                getattr(self, f"{p}_knots"),
                (0.0, float(self.max_pressure), True),
                None,
            )

    def commands(self, t, t_lock, cl1_slip_pressure) -> jax.Array:
        """The knot profiles (`profile_commands`); the ramp schedule's fields keep their
        meaning for the metrics only."""
        return profile_commands(self, t, t_lock)


def knot_profile(times, values, t) -> Scalar:
    """The knot profile through `values` at `times` ((n,) each), at time `t` (s): a C2
    smootherstep from each knot to the next, constant outside the knots."""
    steps = _ramp(t, times[:-1], times[1:] - times[:-1])
    return values[0] + jnp.sum((values[1:] - values[:-1]) * steps)


def profile_commands(s: ProfileSchedule, t, t_lock) -> jax.Array:
    """(p_CL1 bar, p_CL2 bar, throttle, S2 solenoid) commands of a `ProfileSchedule` at `t`,
    given the CL2 lock-up time `t_lock` (s; a large value before it happens)."""
    p1 = knot_profile(s.cl1_times, s.cl1_knots, t)
    base = knot_profile(s.cl2_times, s.cl2_knots, t)
    at_lock = knot_profile(s.cl2_times, s.cl2_knots, t_lock)
    lockup = at_lock + (s.max_pressure - at_lock) * _ramp(t, t_lock, s.lockup_ramp)
    p2 = jnp.where(t >= t_lock, jnp.maximum(base, lockup), base)
    thr = knot_profile(s.throttle_times, s.throttle_knots, t)
    thr_lock = knot_profile(s.throttle_times, s.throttle_knots, t_lock)
    restored = thr_lock + (s.throttle - thr_lock) * _ramp(t, t_lock, s.throttle_recovery)
    tip = s.tip_in_step * _ramp(t, s.tip_in_time, s.tip_in_duration)
    thr = jnp.where(t >= t_lock, restored, thr) + tip
    return jnp.stack([p1, p2, thr, synchroniser_command(s, t)])
