"""The paper's DCT powertrain as a hybrid system: network, engine, road load, clutches, control,
and the S2 synchroniser whose stages (`_synchroniser`) are the system's stage events."""

from __future__ import annotations

import typing

import jax
import jax.numpy as jnp
import numpy as np

from ..components import _synchroniser as sy
from ..components._clutch import (
    pressure_for_static_torque,
)
from ..components._control import (
    AbstractClosedLoopController,
    AbstractController,
    Feedback,
    ShiftSchedule,
)
from ..components._engagement import (
    CONTACT_FLANK,
    ENGAGEMENT_STATES,
    FLANK,
    SYNC_DIR,
    VALVE,
    SynchroniserEngagement,
    X,
)
from ..components._engine import EngineTable, engine_table, engine_torque
from ..components._vehicle import road_load
from ..hybrid import (
    AbstractSystem,
    Memory,
    Mode,
    Network,
    Smoothing,
    State,
    evaluate,
    free_forces,
    law_arrays,
    quasi_static_angles,
    work_names,
)
from ._friction import FrictionLaws
from ._params import Params
from ._topology import (
    COORDINATE_INDEX,
    LOCKS,
    SOURCES,
    STATE_LOCKS,
    dct_network,
    rigid_speeds,
)

ACTUATORS: tuple[str, ...] = ("p_CL1", "p_CL2", "throttle") + ENGAGEMENT_STATES
"""Actuator states: clutch pressures (bar) after the actuation lag, throttle (fraction), then the
S2 synchroniser's states (`_engagement.ENGAGEMENT_STATES`: sleeve, solenoid and the values held
at its stage events). S2's slip psi' = theta8A'/gamma2 - theta9' is gear 2 minus the hub."""
P1, P2, THR = range(3)
S2_FIRST_ACTUATOR = 3
S2_STATES = slice(S2_FIRST_ACTUATOR, S2_FIRST_ACTUATOR + len(ENGAGEMENT_STATES))
"""S2's states in the actuator vector: index the slice with the component's slots
(`_engagement.X`, `IMPULSE`, ...); `DctPowertrain.synchroniser.slot` gives one's index here."""

CL1, CL2, S2 = (LOCKS.index(c) for c in ("CL1", "CL2", "S2"))
T_I = SOURCES.index("T_I")

ACTUATOR_INDEX: dict[str, int] = {name: i for i, name in enumerate(ACTUATORS)}


def actuator_index(name: str) -> int:
    """Index of actuator state `name` (`ACTUATORS`); ValueError listing the names."""
    if name not in ACTUATOR_INDEX:
        raise ValueError(f"actuator: allowed names {list(ACTUATORS)}, got {name!r}")
    return ACTUATOR_INDEX[name]


ENGINE, WHEEL1, WHEEL2 = (COORDINATE_INDEX[c] for c in ("theta1", "theta13", "theta15"))


@typing.final
class DctPowertrain(AbstractSystem):
    """Figure 1 with eq. 21 road load, Figure 2 engine map, eq. 22 clutches and Figure 5 control.

    Actuators: `ACTUATORS`. Sources: (T_E, T_V, T_I). Couplings: (CL1, CL2, S2).
    S2 is the synchroniser (`synchroniser`, a `SynchroniserEngagement`): `mode.stage` is its
    engagement stage (`_synchroniser`), T_I its chamfer drive, and its
    coupling torque is the cone or chamfer torque of that stage; in stage 5 it is a dog clutch
    lock.
    """

    network: Network
    params: Params
    schedule: AbstractController  # a ShiftSchedule, or a test rig's controller
    chamfer_alignment: jax.Array = 0.0  # rad, see `_synchroniser` (Alignment)
    # bar: CL1's shift-preparation level, set by `make_powertrain` (`preparation_pressure`).
    cl1_slip_pressure: jax.Array = jnp.nan
    # `params.engine` prepared once (`engine_table`), set by `make_powertrain`; None: the map
    # itself, prepared at each evaluation (same values, a larger compiled program).
    engine: EngineTable | None = None
    # The law of each friction contact (`dct._friction`); None: all exact.
    friction: FrictionLaws | None = None

    def smoothing(self, mode: Mode) -> Smoothing | None:
        if self.friction is None or self.friction.is_exact:
            return None
        arrays = law_arrays(self.friction.laws)
        # The cone's law holds in speed synchronisation only; its stage guard, not a detection
        # event, ends that stage (`SynchroniserEngagement.guards`).
        cone = mode.stage == sy.SPEED_SYNC
        return Smoothing(
            arrays.scale.at[S2].set(jnp.where(cone, arrays.scale[S2], 0.0)),
            arrays.width.at[S2].set(jnp.where(cone, arrays.width[S2], 0.0)),
            arrays.detection.at[S2].set(0.0),
        )

    def _cone_detection(self):
        """rad/s: the slip at which a smoothed cone counts as synchronised (0 when exact)."""
        if self.friction is None or not self.friction.cone.is_smoothed:
            return 0.0
        return self.friction.cone.detection * self.friction.cone.speed_scale

    def forces(self, t, y: State, mode: Mode, memory: Memory):
        # S2's parts (sleeve force, cone and chamfer torques) feed both its chamfer drive T_I
        # and its capacities: computed once.
        s2_dyn, s2_stat, s2_drive = self.synchroniser.parts(self.network, t, y, mode, memory)
        omega, a = y.omega, y.actuators
        engine = self.params.engine if self.engine is None else self.engine
        t_e = engine_torque(engine, omega[ENGINE], a[THR])  # Figure 2
        wheel = 0.5 * (omega[WHEEL1] + omega[WHEEL2])
        t_v = road_load(self.params.vehicle, wheel)  # eq. 21
        c1, c2 = self.params.clutch1, self.params.clutch2
        dyn = jnp.stack([c1.dynamic_torque(a[P1]), c2.dynamic_torque(a[P2]), s2_dyn])
        stat = jnp.stack([c1.static_torque(a[P1]), c2.static_torque(a[P2]), s2_stat])
        return jnp.stack([t_e, t_v, s2_drive]), (dyn, stat)

    # -- synchroniser -------------------------------------------------------------------------

    @property
    def synchroniser(self) -> SynchroniserEngagement:
        """S2 as a component: its coupling, chamfer drive, actuator slots; the scalar
        `mode.stage` is its stage."""
        return SynchroniserEngagement(
            self.params.synchroniser,
            self.chamfer_alignment,
            coupling=S2,
            drive=T_I,
            first_actuator=S2_FIRST_ACTUATOR,
            cone_detection=self._cone_detection(),
        )

    def stage_guard(self, t, y: State, mode: Mode, memory: Memory):
        return self.synchroniser.guard(self.network, t, y, mode, memory)

    def stage_transition(self, t, y: State, mode: Mode, memory: Memory):
        return self.synchroniser.transition(self, t, y, mode, memory)

    @property
    def closed_loop(self) -> bool:
        """Whether the controller measures the powertrain and has states (static)."""
        return isinstance(self.schedule, AbstractClosedLoopController)

    @property
    def n_actuators(self) -> int:
        """Length of the actuator vector: `ACTUATORS`, then a closed-loop controller's states."""
        extra = len(self.schedule.controller_states) if self.closed_loop else 0
        return len(ACTUATORS) + extra

    def feedback(self, y: State, memory: Memory) -> Feedback:
        """What a closed-loop controller measures in state `y`: engine speed, the couplings'
        slips, the lock-up times."""
        return Feedback(y.omega[ENGINE], self.network.coupling_weights @ y.omega, memory.lock_time)

    def commands(self, t, memory: Memory, y: State | None = None):
        """(p_CL1, p_CL2, throttle, S2 solenoid) commands at time t, given the event memory
        and, for a closed-loop controller, the state `y` (its feedback and its own states)."""
        if not self.closed_loop:
            return self.schedule.commands(t, memory.lock_time[CL2], self.cl1_slip_pressure)
        if y is None:
            raise ValueError("DctPowertrain.commands: a closed-loop controller needs the state y")
        states = y.actuators[len(ACTUATORS) :]
        return self.schedule.closed_loop_commands(t, self.feedback(y, memory), states)

    def actuator_rates(self, t, y: State, mode: Mode, memory: Memory):
        cmd = self.commands(t, memory, y)
        a = y.actuators
        clutches_and_throttle = jnp.stack(
            [
                self.params.clutch1.pressure_rate(a[P1], cmd[0]),
                self.params.clutch2.pressure_rate(a[P2], cmd[1]),
                (cmd[2] - a[THR]) / self.schedule.throttle_lag,
            ]
        )
        s2 = self.synchroniser.rates(self.network, y, mode, cmd[3])
        if not self.closed_loop:
            return jnp.concatenate([clutches_and_throttle, s2])
        states = a[len(ACTUATORS) :]
        own = self.schedule.state_rates(t, self.feedback(y, memory), states)
        return jnp.concatenate([clutches_and_throttle, s2, own])


def preparation_pressure(params: Params, schedule: ShiftSchedule, engine_speed) -> jax.Array:
    """CL1 pressure (bar) of the shift preparation: static capacity `cl1_slip_margin` times
    the engine torque at `engine_speed` (rad/s) and the schedule's throttle, the torque CL1
    transmits in steady drive."""
    torque = engine_torque(params.engine, engine_speed, schedule.throttle)
    return pressure_for_static_torque(params.clutch1, schedule.cl1_slip_margin * torque)


def make_powertrain(
    params: Params,
    schedule: AbstractController,
    chamfer_alignment,
    engine_speed,
    friction: FrictionLaws | None = None,
    rigid: tuple[str, ...] = (),
) -> DctPowertrain:
    """The powertrain system; `chamfer_alignment` (rad) as `Scenario.chamfer_alignment`,
    `engine_speed` (rad/s) the initial engine speed, which sets CL1's preparation level;
    `friction` the contacts' laws (None: all exact); `rigid` the shafts held rigid
    (`dct_network`)."""
    return DctPowertrain(
        dct_network(params.driveline, rigid),
        params,
        schedule,
        jnp.asarray(chamfer_alignment, jnp.float64),
        # Only the Figure 5 schedule has a shift preparation level.
        (
            preparation_pressure(params, schedule, engine_speed)
            if isinstance(schedule, ShiftSchedule)
            else jnp.asarray(jnp.nan)
        ),
        engine_table(params.engine),
        friction,
    )


FROM_REST = 0
"""The start of a launch: the vehicle at rest, CL1, CL2 and S2 open (not one of the paper's
States 1-4, which all drive in a gear), the engine turning (`initial_state`)."""


def initial_state(system: DctPowertrain, state: int, engine_speed, t0, memory: Memory):
    """Steady start in powertrain `state` (1, 2 or 4; or `FROM_REST`) at `engine_speed` (rad/s).

    Speeds are the rigid-body speeds of the gear (free-wheeling lines at their viscous balance,
    the open cone's drag included), actuators at their commanded values, and shaft twists at
    quasi-static equilibrium under the torques acting at t0 (no start-up transient). In State 1
    the S2 sleeve is in neutral (stage 0) with the solenoid closed; in States 2 and 4 it is
    fully engaged (stage 5). `FROM_REST`: the engine side (theta1-theta3) turns at
    `engine_speed`, everything behind the open clutches stands still, S2 in neutral, and the
    shafts start untwisted (a free engine and a free vehicle have no quasi-static twist to
    start from; the engine torque at t0 sets off a small transient of the engine-side shafts).
    A closed-loop controller's states start at its `initial_states` for the feedback there.
    """
    s = system.params.synchroniser
    net = system.network
    if state == FROM_REST:
        lock_flags = (0.0, 0.0, 0.0)
        omega = jnp.zeros(net.size).at[:3].set(engine_speed)
    else:
        lock_flags = STATE_LOCKS[state]
        omega = rigid_speeds(
            system.params.driveline,
            engine_speed,
            lock_flags,
            cone_drag=sy.cone_drag_coefficient(s),
        )
    locks = jnp.asarray(lock_flags, jnp.float64)
    slip = net.coupling_weights @ omega
    neutral = state in (1, FROM_REST)
    stage = sy.FREE_FLY if neutral else sy.LOCKED
    mode = Mode(locks, jnp.where(slip >= 0, 1.0, -1.0), jnp.asarray(stage))
    acts = jnp.zeros(system.n_actuators)
    if system.closed_loop:
        probe = State(jnp.zeros(net.size), omega, acts, jnp.zeros(len(work_names(net))))
        own = system.schedule.initial_states(t0, system.feedback(probe, memory))
        acts = acts.at[len(ACTUATORS) :].set(own)
    probe = State(jnp.zeros(net.size), omega, acts, jnp.zeros(len(work_names(net))))
    cmd = system.commands(t0, memory, probe)
    x0 = 0.0 if neutral else s.full_travel
    s2 = system.synchroniser
    acts = (
        acts.at[P1]
        .set(cmd[0])
        .at[P2]
        .set(cmd[1])
        .at[THR]
        .set(cmd[2])
        .at[s2.slot(X)]
        .set(x0)
        .at[s2.slot(VALVE)]
        .set(cmd[3])
        .at[s2.slot(FLANK)]
        .set(1.0)
        .at[s2.slot(SYNC_DIR)]
        .set(1.0)
        .at[s2.slot(CONTACT_FLANK)]
        .set(0.0)
    )
    y = State(jnp.zeros(net.size), omega, acts, jnp.zeros(len(work_names(net))))
    if state == FROM_REST:
        return y, mode
    ev = evaluate(system, t0, y, mode, memory)
    friction = mode.directions * ev.dynamic_capacity
    force = free_forces(net, jnp.zeros(net.size), omega, ev.source_torques, friction, locks)
    locked = tuple(int(i) for i in np.flatnonzero(np.array(lock_flags)))
    theta = quasi_static_angles(net, locked, force)
    return State(theta, omega, y.actuators, y.work), mode
