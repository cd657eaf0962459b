"""Closed-loop shift control: the four clutch-to-clutch shift types and launch control.

A production shift controller runs four clutch-to-clutch shift types whose two phases come in
different orders (`shared/notes/manoeuvres.md`, "Phase order"; Hindawi Math. Probl. Eng. 2015,
213162):

| type | phases | slip-controlled in the inertia phase | engine torque |
|---|---|---|---|
| power-on upshift | torque, inertia | on-coming clutch | cut in the inertia phase |
| power-on downshift | inertia, torque | off-going clutch (the engine flares) | blip |
| coast upshift | inertia, torque | off-going clutch (the engine falls by its drag) | - |
| coast downshift | torque, inertia | on-coming clutch (drags the engine up) | blip |

On the paper's 3/4 model the upshift's off-going clutch is CL1 (3rd) and its on-coming one CL2
(4th, S2 engaged throughout); a downshift swaps them. The inertia phase runs under feedforward
plus PI control of the controlled clutch's slip speed, tracking a smootherstep from the slip at
the old gear's speed to the one at the new gear's (measured live from the two clutches' slips,
so the target follows the vehicle), with back-calculation anti-windup on the pressure limits
(0 to p_max) and a rate limit on the pressure command (a first-order command filter whose rate
is clipped). Launch control (`LaunchControl`) holds the engine at a speed target that rises,
holds and then falls to CL1's plate speed (slip reduction to lock-up; Magna / TU Darmstadt,
MDPI Appl. Sci. 12(20) 10283, 2022).

Phase switches are smootherstep ramps in time (as the Figure 5 schedule's, `_control.smooth_ramp`)
or the hybrid solve's lock-up events (the lock-up ramp to p_max starts at the on-coming
clutch's lock time in the event memory), so the commands are continuous in time and
differentiable with respect to every gain, level and time.

Controller states (appended to the powertrain's actuators, `AbstractShiftController.
controller_states`): the integral of the tracking error, and the two clutches' rate-limited
pressure commands (bar); launch control also holds the engine speed at its start.
"""

from __future__ import annotations

import abc
import enum

import equinox as eqx
import jax
import jax.numpy as jnp

from .._custom_types import Scalar
from .._parameter import NONNEGATIVE, check_declared, check_value, parameter
from ._control import AbstractClosedLoopController, Feedback, knot_profile, smooth_ramp

_M = "manoeuvres.md"
_P3 = "parameters.md s.3"
_P4 = "parameters.md s.4"
CL1, CL2 = 0, 1


def _ramp_rate(t, start, duration):
    """d/dt of `smooth_ramp(t, start, duration)` (1/s)."""
    s = jnp.clip((t - start) / duration, 0.0, 1.0)
    return 30.0 * s**2 * (1.0 - s) ** 2 / duration


class ShiftType(enum.Enum):
    """The clutch-to-clutch shift types; each value is its description."""

    POWER_ON_UPSHIFT = "power-on upshift 3->4: torque phase, then inertia phase on CL2"
    POWER_ON_DOWNSHIFT = "power-on downshift 4->3: inertia phase on CL2 (flare), then torque"
    COAST_UPSHIFT = "coast upshift 3->4: inertia phase on CL1 (engine drag), then torque"
    COAST_DOWNSHIFT = "coast downshift 4->3: torque phase, then inertia phase on CL1 (blip)"

    @property
    def message(self) -> str:
        return self.value

    @property
    def upshift(self) -> bool:
        return self in (ShiftType.POWER_ON_UPSHIFT, ShiftType.COAST_UPSHIFT)

    @property
    def power_on(self) -> bool:
        return self in (ShiftType.POWER_ON_UPSHIFT, ShiftType.POWER_ON_DOWNSHIFT)

    @property
    def torque_first(self) -> bool:
        """Whether the torque phase comes before the inertia phase."""
        return self in (ShiftType.POWER_ON_UPSHIFT, ShiftType.COAST_DOWNSHIFT)

    @property
    def off_going(self) -> int:
        """Index of the off-going clutch (0: CL1, 1: CL2)."""
        return CL1 if self.upshift else CL2

    @property
    def on_coming(self) -> int:
        return CL2 if self.upshift else CL1

    @property
    def controlled(self) -> int:
        """The clutch whose slip is controlled in the inertia phase."""
        return self.on_coming if self.torque_first else self.off_going

    @property
    def phases(self) -> tuple[str, str]:
        return ("torque", "inertia") if self.torque_first else ("inertia", "torque")

    @property
    def initial_state(self) -> int:
        """The paper's powertrain state a shift of this type starts in (2: 3rd gear with S2
        engaged, 4: 4th gear)."""
        return 2 if self.upshift else 4


def shift_type(name: str | ShiftType) -> ShiftType:
    """`ShiftType` of a name ("power-on-upshift", ... or the member's name); ValueError listing
    the names."""
    if isinstance(name, ShiftType):
        return name
    names = {t.name.lower().replace("_", "-"): t for t in ShiftType}
    key = str(name).lower().replace("_", "-")
    if key not in names:
        raise ValueError(f"shift_type: allowed names {sorted(names)}, got {name!r}")
    return names[key]


STATES = ("error_integral", "p_cmd_CL1", "p_cmd_CL2")


class AbstractShiftController(AbstractClosedLoopController):
    """A closed-loop controller with a PI loop and rate-limited clutch pressure commands.

    Subclasses give the desired commands (`desired`); here the PI's anti-windup and the
    pressure and rate limits shared by both.
    """

    max_pressure: eqx.AbstractVar[Scalar]
    kp: eqx.AbstractVar[Scalar]
    ki: eqx.AbstractVar[Scalar]
    anti_windup_time: eqx.AbstractVar[Scalar]
    pressure_rate_limit: eqx.AbstractVar[Scalar]
    command_filter: eqx.AbstractVar[Scalar]

    @property
    def controller_states(self) -> tuple[str, ...]:
        return STATES

    @property
    @abc.abstractmethod
    def controlled(self) -> int:
        """Index (0: CL1, 1: CL2) of the clutch the loop acts on (static)."""

    @abc.abstractmethod
    def desired(self, t, feedback: Feedback, states):
        """`(pressures (2,) bar before the limits, feedback sign g, loop weight w, tracking
        error e, throttle, solenoid)` at `t` (s): the feedforward plus the loop's output on the
        controlled clutch; g is +1 where more pressure lowers the controlled quantity."""

    def _limited(self, t, feedback, states):
        p, g, w, e, throttle, solenoid = self.desired(t, feedback, states)
        return p, jnp.clip(p, 0.0, self.max_pressure), g, w, e, throttle, solenoid

    def closed_loop_commands(self, t, feedback: Feedback, states) -> jax.Array:
        _, _, _, _, _, throttle, solenoid = self._limited(t, feedback, states)
        return jnp.stack([states[1], states[2], throttle, solenoid])

    def state_rates(self, t, feedback: Feedback, states) -> jax.Array:
        p, p_sat, g, w, e, _, _ = self._limited(t, feedback, states)
        # Back-calculation anti-windup: the integrator is bled by the excess over the pressure
        # limits of the controlled clutch, scaled back to error units.
        excess = (p_sat - p)[self.controlled]
        ki = jnp.where(self.ki > 0, self.ki, 1.0)
        bleed = jnp.where(self.ki > 0, g * excess / (ki * self.anti_windup_time), 0.0)
        integral_rate = w * e + bleed
        limit = self.pressure_rate_limit
        p_rates = jnp.clip((p_sat - states[1:3]) / self.command_filter, -limit, limit)
        held = jnp.zeros(len(self.controller_states) - len(STATES))
        return jnp.concatenate([integral_rate[None], p_rates, held])

    def initial_states(self, t, feedback: Feedback) -> jax.Array:
        zero = self._held_states(feedback)
        _, p_sat, *_ = self._limited(t, feedback, zero)
        return zero.at[1:3].set(p_sat)

    def _held_states(self, feedback: Feedback) -> jax.Array:
        """The states at the start before the pressure commands are set: zeros."""
        return jnp.zeros(len(self.controller_states))

    def commands(self, t, t_lock, cl1_slip_pressure) -> jax.Array:
        """The feedforward levels alone at `t` given the lock-up time `t_lock` (s): no
        feedback, no rate limit, and no acceleration feedforward (it scales with the measured
        gear gap, here zero); for figures of the planned profiles."""
        slip = jnp.zeros(3)
        locks = jnp.full(3, t_lock)
        fb = Feedback(jnp.zeros(()), slip, locks)
        p, _, _, _, throttle, solenoid = self.desired(t, fb, self._held_states(fb))
        p = jnp.clip(p, 0.0, self.max_pressure)
        return jnp.stack([p[0], p[1], throttle, solenoid])


class ClutchToClutchShift(AbstractShiftController):
    """A closed-loop clutch-to-clutch shift of one `ShiftType` on the paper's 3/4 model.

    Times are absolute (s). Torque-first types (power-on upshift, coast downshift): from
    `t_start` the on-coming clutch ramps from the kiss point to `oc_torque_pressure` and the
    off-going one from p_max to the kiss point over `torque_duration` (then exhausts); the
    inertia phase follows under slip control of the on-coming clutch (feedforward
    `inertia_pressure`) and ends at its lock-up event, after which it ramps to p_max over
    `lockup_ramp`. Inertia-first types (power-on downshift, coast upshift): from `t_start`
    the off-going clutch falls from p_max to `inertia_pressure` over `release_ramp` and slips
    under control until `t_start + inertia_duration`, aiming `slip_overshoot` beyond the new
    gear's speed (in the sense of the power flow, so that the on-coming clutch takes torque in
    the right sense); then the torque phase: the on-coming clutch ramps from the kiss point to
    `oc_torque_pressure` while the off-going one ramps out, and the lock-up ramp follows its
    lock event. The lock-up ramp starts at the on-coming clutch's lock-up event or
    `lockup_timeout` after the last phase's planned end, whichever comes first. The engine
    torque intervention `intervention` (throttle fraction, added to `throttle`) acts over the
    inertia phase (to its planned end or the lock-up event), moved by `intervention_delay` and
    `intervention_extension`, with ramps of `intervention_ramp`. `feedforward_offsets` (n,)
    bar shape the controlled clutch's inertia-phase feedforward (knots evenly over the planned
    inertia phase; zeros: the flat level alone), the optimiser's design profile.
    """

    shift_type: ShiftType = eqx.field(static=True, default=ShiftType.POWER_ON_UPSHIFT)
    throttle: Scalar = parameter(0.20, "-", _P4 + " (theta_0 = 20 %; low)", (0.0, 1.0, True))
    throttle_lag: Scalar = parameter(0.020, "s", "parameters.md s.2 (first-order lag ~20 ms; low)")
    max_pressure: Scalar = parameter(10.0, "bar", _P3 + " (line pressure p_max; low)")
    kiss_pressure: Scalar = parameter(1.17, "bar", _P4 + " (hold p_kiss; derived s.3)", NONNEGATIVE)
    t_start: Scalar = parameter(0.05, "s", "estimate: after 50 ms of steady drive", NONNEGATIVE)
    torque_duration: Scalar = parameter(0.050, "s", _P4 + " (torque phase ~50 ms; paper)")
    inertia_duration: Scalar = parameter(
        0.25, "s", _M + " (production inertia phases ~100-200 ms, AT); paper s.4 ~250 ms"
    )
    release_ramp: Scalar = parameter(
        0.030, "s", "estimate: off-going clutch from p_max to its slip level in ~30 ms"
    )
    inertia_ramp: Scalar = parameter(0.015, "s", _P4 + " (10-20 ms ramp; low)")
    oc_torque_pressure: Scalar = parameter(
        3.1, "bar", "estimate: the on-coming clutch's torque-phase level (ShiftSchedule's)"
    )
    inertia_pressure: Scalar = parameter(
        3.5, "bar", "estimate: feedforward of the controlled clutch in the inertia phase"
    )
    acceleration_feedforward: Scalar = parameter(
        0.0163,
        "bar s^2/rad",
        "estimate: pressure per rad/s^2 of target slip acceleration, the engine side's "
        "inertia over the clutch gain, (I1 + I2 + I3) / (dT/dp) = 0.8 kg m^2 / 49 N m/bar "
        "(paper Table 3; parameters.md s.3 clutch values)",
        NONNEGATIVE,
    )
    slip_overshoot: Scalar = parameter(
        3.0,
        "rad/s",
        "estimate: the inertia phase aims this far beyond the new gear's speed: the on-coming "
        "clutch of an inertia-first shift meets a slip of the sense of the power flow, that of "
        "a torque-first one crosses synchronism with a definite slope",
        NONNEGATIVE,
    )
    kp: Scalar = parameter(
        0.4,
        "bar s/rad",
        "estimate: slip loop proportional gain, crossover ~24 rad/s on a plant of ~61 rad/s^2 "
        "per bar (49 N m/bar over I1 + I2 + I3 = 0.8 kg m^2), below the 6-7 Hz shuffle; "
        "picked from kp 0.2, 0.4, 0.5, 0.8 on the power-on upshift at +-20 % friction "
        "(0.8 rings at 1.2 x friction); cf. manoeuvres.md KP 2 counts (8HP, AT)",
        NONNEGATIVE,
    )
    ki: Scalar = parameter(
        6.0,
        "bar/rad",
        "estimate: slip loop integral gain (integral corner ki/kp = 15 rad/s); cf. "
        "manoeuvres.md KI 27 counts (AT)",
        NONNEGATIVE,
    )
    anti_windup_time: Scalar = parameter(
        0.02, "s", "estimate: back-calculation tracking time, ~the loop's lag"
    )
    pressure_rate_limit: Scalar = parameter(
        500.0, "bar/s", "estimate: proportional valve slew (p_max in 20 ms)"
    )
    command_filter: Scalar = parameter(
        0.002, "s", "estimate: command filter time constant ahead of the rate limit"
    )
    intervention: Scalar = parameter(
        0.0,
        "-",
        "engine torque intervention in the inertia phase, throttle fraction added "
        "(negative: cut; positive: blip); estimate: none",
        (-1.0, 1.0, True),
    )
    intervention_ramp: Scalar = parameter(0.010, "s", _P4 + " (throttle to zero in ~10 ms; low)")
    intervention_delay: Scalar = parameter(
        0.0,
        "s",
        "design: the intervention starts this long after the inertia phase does (negative: "
        "before); estimate: none",
        (-1.0, 1.0, True),
    )
    intervention_extension: Scalar = parameter(
        0.0,
        "s",
        "design: the intervention ends this long after the inertia phase does (negative: "
        "before); estimate: none",
        (-1.0, 1.0, True),
    )
    feedforward_offsets: jax.Array = parameter(
        (0.0, 0.0),
        "bar",
        "design: added to the controlled clutch's inertia-phase feedforward at knots spread "
        "evenly over the planned inertia phase (first knot at its start, last at its end; C2 "
        "smootherstep between them, `_control.knot_profile`); estimate: none",
        (-10.0, 10.0, True),
        shape=None,
    )
    lockup_ramp: Scalar = parameter(0.020, "s", _P4 + " (CL2 to p_max in ~20 ms; low)")
    lockup_timeout: Scalar = parameter(
        0.05,
        "s",
        "estimate: the lock-up ramp starts this long after the shift's last phase ends if no "
        "lock-up event came first (a clutch that reaches synchronism with too little capacity "
        "to hold would otherwise slip on)",
        NONNEGATIVE,
    )
    edge: Scalar = parameter(
        0.002, "s", "estimate: rise time that replaces a step (the off-going exhaust)"
    )

    def __check_init__(self):
        check_declared(self)
        if not isinstance(self.shift_type, ShiftType):
            raise ValueError(
                f"ClutchToClutchShift.shift_type: expected a ShiftType, got {self.shift_type!r}"
            )
        if isinstance(self.throttle, jax.core.Tracer):
            return
        offsets = self.feedforward_offsets
        if offsets.ndim != 1 or offsets.size < 2:
            raise ValueError(
                "ClutchToClutchShift.feedforward_offsets: expected a list of at least 2 "
                f"values (bar), got shape {offsets.shape}"
            )
        pmax = float(self.max_pressure)
        for name in ("kiss_pressure", "oc_torque_pressure", "inertia_pressure"):
            check_value(f"ClutchToClutchShift.{name}", getattr(self, name), (0.0, pmax, True), ())
        check_value(
            "ClutchToClutchShift.throttle + intervention",
            self.throttle + self.intervention,
            (0.0, 1.0, True),
            (),
        )

    @property
    def controlled(self) -> int:
        return self.shift_type.controlled

    @property
    def t_handover(self) -> Scalar:
        """Start of the second phase (s): the inertia phase of a torque-first type, the torque
        phase of an inertia-first one."""
        first = self.torque_duration if self.shift_type.torque_first else self.inertia_duration
        return self.t_start + first

    def target_slip(self, t, feedback: Feedback) -> Scalar:
        """Slip (rad/s) the controlled clutch should have at `t`: a smootherstep from the old
        gear's speed to `slip_overshoot` beyond the new gear's (in the sense of the power flow)
        over the inertia phase."""
        st = self.shift_type
        og, oc = st.off_going, st.on_coming
        # Slip of the on-coming minus the off-going clutch: the difference of the two gears'
        # input speeds, set by the vehicle speed alone.
        gap = feedback.slip[oc] - feedback.slip[og]
        sense = 1.0 if st.power_on else -1.0
        if st.torque_first:
            # Through synchronism to `slip_overshoot` beyond it, so that the slip crosses zero
            # with a definite slope and the lock-up time is well defined.
            r = smooth_ramp(t, self.t_handover, self.inertia_duration)
            return gap * (1.0 - r) - sense * self.slip_overshoot * r
        return (-gap + sense * self.slip_overshoot) * smooth_ramp(
            t, self.t_start, self.inertia_duration
        )

    def target_slip_rate(self, t, feedback: Feedback) -> Scalar:
        """d(target_slip)/dt (rad/s^2) at `t`, the gear gap taken as constant."""
        st = self.shift_type
        gap = feedback.slip[st.on_coming] - feedback.slip[st.off_going]
        sense = 1.0 if st.power_on else -1.0
        if st.torque_first:
            rate = _ramp_rate(t, self.t_handover, self.inertia_duration)
            return -(gap + sense * self.slip_overshoot) * rate
        return (-gap + sense * self.slip_overshoot) * _ramp_rate(
            t, self.t_start, self.inertia_duration
        )

    def desired(self, t, feedback: Feedback, states):
        st = self.shift_type
        og, oc, ctl = st.off_going, st.on_coming, st.controlled
        pmax, kiss = self.max_pressure, self.kiss_pressure
        t0, th, tq = self.t_start, self.t_handover, self.torque_duration
        t_lock = feedback.lock_time[oc]
        # The sign of the controlled slip (power-on: the engine drives, the slip is positive;
        # coast: negative): more pressure pulls a positive slip down and a negative one up.
        g = 1.0 if st.power_on else -1.0
        if st.torque_first:
            p_og = (
                pmax + (kiss - pmax) * smooth_ramp(t, t0, tq) - kiss * smooth_ramp(t, th, self.edge)
            )
            p_oc = (
                kiss
                + (self.oc_torque_pressure - kiss) * smooth_ramp(t, t0, tq)
                + (self.inertia_pressure - self.oc_torque_pressure)
                * smooth_ramp(t, th, self.inertia_ramp)
            )
            w = smooth_ramp(t, th, self.inertia_ramp)
            window = (th, t_lock)
            phase_end = th + self.inertia_duration
        else:
            p_og = (
                pmax
                + (self.inertia_pressure - pmax) * smooth_ramp(t, t0, self.release_ramp)
                - self.inertia_pressure * smooth_ramp(t, th, tq)
            )
            p_oc = kiss + (self.oc_torque_pressure - kiss) * smooth_ramp(t, th, tq)
            w = smooth_ramp(t, t0, self.release_ramp) * (1.0 - smooth_ramp(t, th, tq))
            window = (t0, th)
            phase_end = th + tq
        e = feedback.slip[ctl] - self.target_slip(t, feedback)
        # Feedforward of the target's acceleration (the engine inertia's torque) plus PI.
        rate = self.target_slip_rate(t, feedback)
        loop = g * w * (self.kp * e + self.ki * states[0] - self.acceleration_feedforward * rate)
        # The designed feedforward offsets over the planned inertia phase, on its weight.
        inertia_start = th if st.torque_first else t0
        n = self.feedforward_offsets.shape[0]
        fraction = (t - inertia_start) / self.inertia_duration
        offset = knot_profile(jnp.linspace(0.0, 1.0, n), self.feedforward_offsets, fraction)
        p = jnp.stack([p_og, p_oc]) if og == CL1 else jnp.stack([p_oc, p_og])
        p = p.at[ctl].add(loop + w * offset)
        # Lock-up: from the on-coming clutch's lock event (or the timeout after the last
        # phase) to p_max, never below its level.
        t_up = jnp.minimum(t_lock, phase_end + self.lockup_timeout)
        lockup = p[oc] + (pmax - p[oc]) * smooth_ramp(t, t_up, self.lockup_ramp)
        p = p.at[oc].set(jnp.where(t >= t_up, jnp.maximum(p[oc], lockup), p[oc]))
        start, end = window
        start = start + self.intervention_delay
        end = jnp.minimum(end, phase_end) + self.intervention_extension
        r = self.intervention_ramp
        throttle = self.throttle + self.intervention * (
            smooth_ramp(t, start, r) - smooth_ramp(t, end, r)
        )
        return p, g, w, e, throttle, jnp.zeros(())


class LaunchControl(AbstractShiftController):
    """Launch from rest in the gear of CL1 (3rd on the paper's model) under engine-speed control.

    The engine speed target rises from the speed at the start (a held state) to `hold_speed`
    over `rise_time`, holds, and from `t_slip_reduction` falls to CL1's plate speed (measured)
    over `slip_reduction_time`; CL1's pressure is a feedforward (from the kiss point to
    `feedforward_pressure` over `rise_time`) plus PI on the engine
    speed error, and from CL1's lock-up event ramps to p_max. The throttle rises from 0 to
    `throttle` over `throttle_rise`. CL2 stays open, S2 in neutral.
    """

    throttle: Scalar = parameter(1.0, "-", "launch pedal (full throttle)", (0.0, 1.0, True))
    throttle_lag: Scalar = parameter(0.020, "s", "parameters.md s.2 (first-order lag ~20 ms; low)")
    throttle_rise: Scalar = parameter(0.10, "s", "estimate: pedal applied in ~100 ms")
    max_pressure: Scalar = parameter(10.0, "bar", _P3 + " (line pressure p_max; low)")
    hold_speed: Scalar = parameter(
        200.0, "rad/s", "estimate: launch engine speed ~1900 rpm (MDPI 12(20) 10283 shape)"
    )
    rise_time: Scalar = parameter(0.4, "s", "estimate: engine speed rise of the launch")
    t_slip_reduction: Scalar = parameter(
        1.5, "s", "estimate: start of the slip reduction", NONNEGATIVE
    )
    slip_reduction_time: Scalar = parameter(1.0, "s", "estimate: slip reduction to lock-up")
    kiss_pressure: Scalar = parameter(1.17, "bar", _P4 + " (hold p_kiss; derived s.3)", NONNEGATIVE)
    feedforward_pressure: Scalar = parameter(
        3.5,
        "bar",
        "estimate: ~115 N m of CL1 torque (49 N m/bar above the kiss point)",
        NONNEGATIVE,
    )
    kp: Scalar = parameter(
        0.5,
        "bar s/rad",
        "estimate: engine-speed loop gain, crossover ~30 rad/s on a plant of ~61 rad/s^2 per "
        "bar (49 N m/bar over I1 + I2 + I3 = 0.8 kg m^2)",
        NONNEGATIVE,
    )
    ki: Scalar = parameter(
        5.0, "bar/rad", "estimate: integral corner at ki/kp = 10 rad/s", NONNEGATIVE
    )
    anti_windup_time: Scalar = parameter(
        0.02, "s", "estimate: back-calculation tracking time, ~the loop's lag"
    )
    pressure_rate_limit: Scalar = parameter(
        500.0, "bar/s", "estimate: proportional valve slew (p_max in 20 ms)"
    )
    command_filter: Scalar = parameter(
        0.002, "s", "estimate: command filter time constant ahead of the rate limit"
    )
    lockup_ramp: Scalar = parameter(0.10, "s", "estimate: CL1 to p_max after lock-up")

    @property
    def controller_states(self) -> tuple[str, ...]:
        return STATES + ("start_speed",)

    @property
    def controlled(self) -> int:
        return CL1

    def target_speed(self, t, feedback: Feedback, start_speed) -> Scalar:
        """Engine speed target (rad/s) at `t`: rise, hold, slip reduction."""
        rising = start_speed + (self.hold_speed - start_speed) * smooth_ramp(t, 0.0, self.rise_time)
        plates = feedback.engine_speed - feedback.slip[CL1]
        r = smooth_ramp(t, self.t_slip_reduction, self.slip_reduction_time)
        return rising + (plates - rising) * r

    def desired(self, t, feedback: Feedback, states):
        pmax = self.max_pressure
        e = feedback.engine_speed - self.target_speed(t, feedback, states[3])
        kiss = self.kiss_pressure
        ff = kiss + (self.feedforward_pressure - kiss) * smooth_ramp(t, 0.0, self.rise_time)
        p1 = ff + self.kp * e + self.ki * states[0]
        t_lock = feedback.lock_time[CL1]
        lockup = p1 + (pmax - p1) * smooth_ramp(t, t_lock, self.lockup_ramp)
        p1 = jnp.where(t >= t_lock, jnp.maximum(p1, lockup), p1)
        throttle = self.throttle * smooth_ramp(t, 0.0, self.throttle_rise)
        return jnp.stack([p1, jnp.zeros(())]), 1.0, 1.0, e, throttle, jnp.zeros(())

    def _held_states(self, feedback: Feedback) -> jax.Array:
        return jnp.zeros(len(self.controller_states)).at[3].set(feedback.engine_speed)
