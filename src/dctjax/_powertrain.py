"""The paper's DCT powertrain as a hybrid system: network, engine, road load, clutches, control,
and the S2 synchroniser whose stages (`_synchroniser`) are the system's stage events."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _synchroniser as sy
from ._clutch import dynamic_torque, pressure_for_static_torque, pressure_rate, static_torque
from ._control import (
    ProfileSchedule,
    ShiftSchedule,
    clutch1_command,
    clutch2_command,
    profile_commands,
    synchroniser_command,
    throttle_command,
)
from ._dct import COORDINATE_INDEX, STATE_LOCKS, dct_network, rigid_speeds
from ._engine import EngineTable, engine_table, engine_torque
from ._hybrid import AbstractSystem, Memory, Mode, State, angles, evaluate, work_names
from ._network import Network, free_forces, lock_velocity_reset, quasi_static_angles
from ._params import Params
from ._vehicle import road_load

ACTUATORS: tuple[str, ...] = (
    "p_CL1",
    "p_CL2",
    "throttle",
    "sleeve_x",
    "sleeve_v",
    "valve",
    "psi_unblock",
    "flank",
    "sync_lock_impulse",
    "sleeve_backtravel",
    "sync_direction",
    "contact_flank",
    "contact_slip",
    "interlock_slip",
)
"""Actuator states: clutch pressures (bar) after the actuation lag, throttle (fraction); the S2
sleeve position (m) and speed (m/s), solenoid opening (-, the fraction of supply pressure it
delivers; the chamber pressures follow from it and the sleeve speed,
`_synchroniser.chamber_pressures`); held values
set at stage events: the relative gear-hub angle psi at the end of ring unblocking (rad), the
contact flank lambda (+-1), the S2 lock impulse (N m s), the sleeve's backward travel while
indexing (m, accumulated), the cone slip direction during speed synchronisation (+-1), and at
the first dog-chamfer contact the flank in the paper's sense (+1 when the chamfer torque acts
with the relative speed, -1 against it; 0 before contact) and the relative speed psi' (rad/s);
at the dog-tooth interlock (the S2 lock) the relative speed psi' (rad/s) just before the
lock impact. psi' = theta8A'/gamma2 - theta9' is gear 2 minus the hub (the S2 slip)."""
(
    P1,
    P2,
    THR,
    X,
    V,
    VALVE,
    PSI0,
    FLANK,
    IMPULSE,
    BACK,
    SYNC_DIR,
    CONTACT_FLANK,
    CONTACT_SLIP,
    INTERLOCK_SLIP,
) = range(len(ACTUATORS))

DOG_CAPACITY = 1.0e9
"""N m: static capacity of an engaged dog clutch (S2 locked): it does not break away."""

APEX_MARGIN = 1.0e-9
"""m: how far past a chamfer boundary (roof apex, ring contact) a stage guard fires, so that a
guard that starts a stage exactly on its boundary starts positive. The transitions onto a
boundary put the sleeve exactly on it: a guard that started at or below zero would never see a
sign change, and, being part of the phase's one scalar guard, would hide every other event."""

RESEAT_MARGIN = 1.0e-6
"""m: how far the sleeve must be pushed back past the ring-contact point, during unblocking,
before the ring re-seats on its blocking chamfer (back to speed synchronisation). The K5 mode
(1.96 kHz) that the cone torque step sets ringing moves the slip through zero a few times at the
start of unblocking, moving the sleeve back and forth by ~1e-9 m; without the margin each swing
would be two stage events. 1 um is 4e-5 rad of ring rotation."""

CL1, CL2, S2 = 0, 1, 2

ACTUATOR_INDEX: dict[str, int] = {name: i for i, name in enumerate(ACTUATORS)}


def actuator_index(name: str) -> int:
    """Index of actuator state `name` (`ACTUATORS`); ValueError listing the names."""
    if name not in ACTUATOR_INDEX:
        raise ValueError(f"actuator: allowed names {list(ACTUATORS)}, got {name!r}")
    return ACTUATOR_INDEX[name]


ENGINE, WHEEL1, WHEEL2 = (COORDINATE_INDEX[c] for c in ("theta1", "theta13", "theta15"))


class DctPowertrain(AbstractSystem):
    """Figure 1 with eq. 21 road load, Figure 2 engine map, eq. 22 clutches and Figure 5 control.

    Actuators: `ACTUATORS`. Sources: (T_E, T_V). Couplings: (CL1, CL2, S2).
    S2 is the synchroniser: `mode.stage` is its engagement stage (`_synchroniser`), and its
    coupling torque is the cone or chamfer torque of that stage; in stage 5 it is a dog clutch
    lock.
    """

    network: Network
    params: Params
    schedule: ShiftSchedule
    chamfer_alignment: jax.Array = 0.0  # rad, see `_synchroniser` (Alignment)
    # bar: CL1's shift-preparation level, set by `make_powertrain` (`preparation_pressure`).
    cl1_slip_pressure: jax.Array = jnp.nan
    # `params.engine` prepared once (`engine_table`), set by `make_powertrain`; None: the map
    # itself, prepared at each evaluation (same values, a larger compiled program).
    engine: EngineTable | None = None

    def source_torques(self, t, y: State, mode: Mode, memory: Memory):
        return self.forces(t, y, mode, memory)[0]

    def capacities(self, t, y: State, mode: Mode, memory: Memory):
        return self.forces(t, y, mode, memory)[1]

    def forces(self, t, y: State, mode: Mode, memory: Memory):
        # S2's parts (sleeve force, cone and chamfer torques) feed both its chamfer drive T_I
        # and its capacities: computed once.
        s2_dyn, s2_stat, s2_drive = self._s2_parts(t, y, mode, memory)
        omega, a = y.omega, y.actuators
        engine = self.params.engine if self.engine is None else self.engine
        t_e = engine_torque(engine, omega[ENGINE], a[THR])  # Figure 2
        wheel = 0.5 * (omega[WHEEL1] + omega[WHEEL2])
        t_v = road_load(self.params.vehicle, wheel)  # eq. 21
        c1, c2 = self.params.clutch1, self.params.clutch2
        dyn = jnp.stack([dynamic_torque(c1, a[P1]), dynamic_torque(c2, a[P2]), s2_dyn])
        stat = jnp.stack([static_torque(c1, a[P1]), static_torque(c2, a[P2]), s2_stat])
        return jnp.stack([t_e, t_v, s2_drive]), (dyn, stat)

    # -- synchroniser -------------------------------------------------------------------------

    def _psi(self, t, y, memory):
        """Relative angle (rad) of gear 2 and the S2 hub, theta8A / gamma2 - theta9."""
        return self.network.coupling_weights[S2] @ angles(t, y, memory)

    def _alignment(self, t, y, memory):
        """Angle (rad) of the sleeve tooth from the nearest dog-roof apex (eq. 29's phi)."""
        s = self.params.synchroniser
        return sy.wrap_alignment(
            s, self.chamfer_alignment + self._psi(t, y, memory) - y.actuators[PSI0]
        )

    def _sleeve_speed(self, y, mode):
        """Sleeve speed x' (m/s) of the stage: held on the ring, led by the chamfer."""
        s = self.params.synchroniser
        a = y.actuators
        slip = self.network.coupling_weights[S2] @ y.omega
        lead = sy.chamfer_lead(s)
        stage = mode.stage
        return jnp.select(
            [stage == sy.SPEED_SYNC, stage == sy.RING_UNBLOCK, stage == sy.INDEXING],
            [0.0, -a[SYNC_DIR] * lead * slip, a[FLANK] * lead * slip],
            a[V],
        )

    def _sleeve(self, y, mode):
        """Sleeve speed x' (m/s) of the stage and the sleeve force F (N) on the ring or chamfer."""
        x_dot = self._sleeve_speed(y, mode)
        return x_dot, sy.sleeve_force(self.params.synchroniser, x_dot, y.actuators[VALVE])

    def _s2_parts(self, t, y, mode, memory):
        """S2 friction capacity (dynamic, static; N m) and chamfer drive T_I (N m) of the stage.

        Friction (opposing the slip): viscous cone drag (eq. 26 line 1) in free fly, cone
        friction (eq. 26 line 2) in speed synchronisation, the friction band of eq. 29 on a
        chamfer; the dog clutch lock in stage 5. The chamfer drive turns ring and gear back
        against the synchronisation slip in unblocking, and along the flank lambda in indexing.
        """
        s = self.params.synchroniser
        a = y.actuators
        slip = self.network.coupling_weights[S2] @ y.omega
        d = mode.directions[S2]
        stage = mode.stage
        _, force = self._sleeve(y, mode)
        load = jnp.maximum(force, 0.0)
        drag = sy.cone_drag_coefficient(s) * d * slip  # eq. 26 line 1
        cone = sy.cone_torque(s, load)  # eq. 26 line 2
        mean, half = sy.chamfer_torque_parts(s, load)  # eq. 29
        on_chamfer = (stage == sy.RING_UNBLOCK) | (stage == sy.INDEXING)
        dyn = jnp.select(
            [stage == sy.SPEED_SYNC, on_chamfer, stage == sy.LOCKED], [cone, half, 0.0], drag
        )
        stat = jnp.select([on_chamfer, stage == sy.LOCKED], [half, DOG_CAPACITY], 0.0)
        drive = jnp.select(
            [stage == sy.RING_UNBLOCK, stage == sy.INDEXING],
            [-a[SYNC_DIR] * mean, a[FLANK] * mean],
            0.0,
        )
        return dyn, stat, drive

    def stage_guards(self, t, y: State, mode: Mode, memory: Memory):
        """(end-of-stage guard, back-of-stage guard) of the present stage, positive until it
        fires: 0 ring contact; 1 cone slip zero; 2 past the ring chamfer / pushed back onto the
        ring; 3 sleeve meets the dog roof; 4 into the tooth gap / back over the roof apex."""
        s = self.params.synchroniser
        a = y.actuators
        x = a[X]
        slip = self.network.coupling_weights[S2] @ y.omega
        d = mode.directions[S2]
        phi = self._alignment(t, y, memory)
        roof = s.dog_contact + sy.chamfer_lead(s) * jnp.minimum(jnp.abs(phi), sy.roof_half_width(s))
        stage = mode.stage
        inf = jnp.inf
        # Position guards in mm, so that the event tolerance (SolverConfig.event_atol) reads
        # as 1e-6 mm; the cone guard in rad/s.
        mm = 1.0e3
        end = jnp.select(
            [
                stage == sy.FREE_FLY,
                stage == sy.SPEED_SYNC,
                stage == sy.RING_UNBLOCK,
                stage == sy.SECOND_FREE_FLY,
                stage == sy.INDEXING,
            ],
            [
                mm * (s.ring_contact - x),
                d * slip,
                mm * (s.ring_contact + s.ring_chamfer_depth - x),
                mm * (roof - x),
                mm * (s.dog_contact + s.dog_chamfer_depth - x),
            ],
            inf,
        )
        back = jnp.select(
            [stage == sy.RING_UNBLOCK, stage == sy.INDEXING],
            [mm * (x - s.ring_contact + RESEAT_MARGIN), mm * (x - s.dog_contact + APEX_MARGIN)],
            inf,
        )
        return end, back

    def stage_guard(self, t, y: State, mode: Mode, memory: Memory):
        end, back = self.stage_guards(t, y, mode, memory)
        return jnp.minimum(end, back)

    def stage_transition(self, t, y: State, mode: Mode, memory: Memory):
        s = self.params.synchroniser
        net = self.network
        a = y.actuators
        stage = mode.stage
        end, back = self.stage_guards(t, y, mode, memory)
        forward = end <= back
        slip = net.coupling_weights[S2] @ y.omega
        d = mode.directions[S2]
        psi = self._psi(t, y, memory)
        x_dot, force = self._sleeve(y, mode)
        # Premature unblocking: the ring chamfer torque beats the cone torque for any force.
        cone_per_n = sy.cone_torque(s, 1.0)
        chamfer_per_n = sy.indexing_torque(s, 1.0, 1.0, 1.0)
        premature = cone_per_n <= chamfer_per_n
        # Speed synchronised: the stuck cone must carry T_SYN (eq. 27) within its static limit.
        trial = Mode(mode.locks.at[S2].set(1.0), mode.directions, mode.stage)
        ev = evaluate(self, t, y, trial, memory)
        sticks = jnp.abs(ev.lock_torques[S2]) <= sy.cone_static_torque(s, jnp.maximum(force, 0.0))
        # Unblocking starts held on the ring chamfer if its friction band can carry the torque.
        # The cone event leaves a slip of the order of the event tolerance; it is projected to
        # exactly zero (a momentum-conserving correction), so that the new phase's slip guard
        # starts at +slip_offset whichever way the ring then turns.
        omega_synced, _ = lock_velocity_reset(net, y.omega, mode.locks.at[S2].set(1.0))
        ring_mode = Mode(
            mode.locks.at[S2].set(1.0),
            mode.directions,
            jnp.asarray(sy.RING_UNBLOCK, mode.stage.dtype),
        )
        y_ring = State(y.theta, omega_synced, a, y.work)
        ev_ring = evaluate(self, t, y_ring, ring_mode, memory)
        ring_holds = jnp.abs(ev_ring.lock_torques[S2]) <= ev_ring.static_capacity[S2]
        ring_dir = jnp.where(ev_ring.lock_torques[S2] >= 0, 1.0, -1.0)
        phi = self._alignment(t, y, memory)
        in_gap = jnp.abs(phi) >= sy.roof_half_width(s)
        flank = jnp.where(phi >= 0, 1.0, -1.0)

        def first(value, index=CONTACT_FLANK):
            return jnp.where(a[CONTACT_FLANK] == 0, value, a[index])

        # Lock at the end of indexing: a plastic, momentum-conserving impact.
        lock_set = mode.locks.at[S2].set(1.0)
        omega_locked, impulse = lock_velocity_reset(net, y.omega, lock_set)

        def case(new_stage, locks=mode.locks, directions=mode.directions, omega=y.omega, held=None):
            acts = a
            for k, v in (held or {}).items():
                acts = acts.at[k].set(v)
            return (
                State(y.theta, omega, acts, y.work),
                Mode(locks, directions, jnp.asarray(new_stage, mode.stage.dtype)),
            )

        d2 = mode.directions.at[S2]
        sync_dir = jnp.where(slip >= 0, 1.0, -1.0)
        locked = case(
            sy.LOCKED,
            locks=lock_set,
            omega=omega_locked,
            held={
                IMPULSE: impulse[S2],
                V: x_dot,
                INTERLOCK_SLIP: slip,
                CONTACT_SLIP: first(slip, CONTACT_SLIP),
            },
        )
        cases = [
            # 0 -> 1 (sleeve stops on the ring), or straight to 3 when the ring cannot block.
            (stage == sy.FREE_FLY) & ~premature,
            case(sy.SPEED_SYNC, held={X: s.ring_contact, V: 0.0, SYNC_DIR: sync_dir}),
            (stage == sy.FREE_FLY) & premature,
            case(sy.SECOND_FREE_FLY, held={PSI0: psi, SYNC_DIR: sync_dir}),
            # 1 -> 2 when the cone sticks; otherwise its slip reverses.
            (stage == sy.SPEED_SYNC) & sticks & ring_holds,
            case(sy.RING_UNBLOCK, locks=mode.locks.at[S2].set(1.0), omega=omega_synced),
            (stage == sy.SPEED_SYNC) & sticks & ~ring_holds,
            case(sy.RING_UNBLOCK, directions=d2.set(ring_dir), omega=omega_synced),
            (stage == sy.SPEED_SYNC) & ~sticks,
            case(sy.SPEED_SYNC, directions=d2.set(-d)),
            (stage == sy.RING_UNBLOCK) & forward,
            case(sy.SECOND_FREE_FLY, held={PSI0: psi, V: x_dot}),
            (stage == sy.RING_UNBLOCK) & ~forward,
            case(sy.SPEED_SYNC, held={X: s.ring_contact, V: 0.0}),
            (stage == sy.SECOND_FREE_FLY) & in_gap,
            locked,
            (stage == sy.SECOND_FREE_FLY) & ~in_gap,
            case(
                sy.INDEXING,
                held={
                    FLANK: flank,
                    CONTACT_FLANK: first(flank * d),
                    CONTACT_SLIP: first(slip, CONTACT_SLIP),
                },
            ),
            (stage == sy.INDEXING) & forward,
            locked,
            (stage == sy.INDEXING) & ~forward,
            case(sy.INDEXING, held={X: s.dog_contact, FLANK: -a[FLANK]}),
        ]
        out_y, out_mode = y, mode
        for cond, (yc, mc) in zip(cases[0::2], cases[1::2], strict=True):
            out_y = jax.tree.map(lambda n, o, c=cond: jnp.where(c, n, o), yc, out_y)
            out_mode = jax.tree.map(lambda n, o, c=cond: jnp.where(c, n, o), mc, out_mode)
        return out_y, out_mode

    def commands(self, t, memory: Memory):
        """(p_CL1, p_CL2, throttle, S2 solenoid) commands at time t, given the event memory."""
        t_lock = memory.lock_time[CL2]
        if isinstance(self.schedule, ProfileSchedule):  # a Python (trace-time) choice
            return profile_commands(self.schedule, t, t_lock)
        return jnp.stack(
            [
                clutch1_command(self.schedule, t, self.cl1_slip_pressure),
                clutch2_command(self.schedule, t, t_lock),
                throttle_command(self.schedule, t, t_lock),
                synchroniser_command(self.schedule, t),
            ]
        )

    def actuator_rates(self, t, y: State, mode: Mode, memory: Memory):
        cmd = self.commands(t, memory)
        s = self.params.synchroniser
        a = y.actuators
        x_dot = self._sleeve_speed(y, mode)
        force = sy.sleeve_force(s, a[V], a[VALVE])
        stop = sy.end_stop_force(s, a[X], a[V])
        free = (mode.stage == sy.FREE_FLY) | (mode.stage == sy.SECOND_FREE_FLY)
        v_dot = jnp.where(
            free,
            force / s.sleeve_mass,
            jnp.where(mode.stage == sy.LOCKED, (force + stop) / s.sleeve_mass, 0.0),
        )
        slip = self.network.coupling_weights[S2] @ y.omega
        receding = (mode.stage == sy.INDEXING) & (a[FLANK] * mode.directions[S2] < 0)
        back = jnp.where(receding, sy.chamfer_lead(s) * jnp.abs(slip), 0.0)
        zero = jnp.zeros(())
        return jnp.stack(
            [
                pressure_rate(self.params.clutch1, a[P1], cmd[0]),
                pressure_rate(self.params.clutch2, a[P2], cmd[1]),
                (cmd[2] - a[THR]) / self.schedule.throttle_lag,
                x_dot,
                v_dot,
                (cmd[3] - a[VALVE]) / s.solenoid_time,
                zero,
                zero,
                zero,
                back,
                zero,
                zero,
                zero,
                zero,
            ]
        )


def preparation_pressure(params: Params, schedule: ShiftSchedule, engine_speed) -> jax.Array:
    """CL1 pressure (bar) of the shift preparation: static capacity `cl1_slip_margin` times
    the engine torque at `engine_speed` (rad/s) and the schedule's throttle, the torque CL1
    transmits in steady drive."""
    torque = engine_torque(params.engine, engine_speed, schedule.throttle)
    return pressure_for_static_torque(params.clutch1, schedule.cl1_slip_margin * torque)


def make_powertrain(
    params: Params,
    schedule: ShiftSchedule,
    chamfer_alignment,
    engine_speed,
    rigid: tuple[str, ...] = (),
) -> DctPowertrain:
    """The powertrain system; `chamfer_alignment` (rad) as `Scenario.chamfer_alignment`,
    `engine_speed` (rad/s) the initial engine speed, which sets CL1's preparation level;
    `rigid` the shafts held rigid (`dct_network`)."""
    return DctPowertrain(
        dct_network(params.driveline, rigid),
        params,
        schedule,
        jnp.asarray(chamfer_alignment, jnp.float64),
        preparation_pressure(params, schedule, engine_speed),
        engine_table(params.engine),
    )


def initial_state(system: DctPowertrain, state: int, engine_speed, t0, memory: Memory):
    """Steady start in powertrain `state` (1 or 2) at `engine_speed` (rad/s).

    Speeds are the rigid-body speeds of the gear (free-wheeling lines at their viscous balance,
    the open cone's drag included), actuators at their commanded values, and shaft twists at
    quasi-static equilibrium under the torques acting at t0 (no start-up transient). In State 1
    the S2 sleeve is in neutral (stage 0) with the solenoid closed; in State 2 it is
    fully engaged (stage 5).
    """
    s = system.params.synchroniser
    locks = jnp.asarray(STATE_LOCKS[state], jnp.float64)
    omega = rigid_speeds(
        system.params.driveline,
        engine_speed,
        STATE_LOCKS[state],
        cone_drag=sy.cone_drag_coefficient(s),
    )
    net = system.network
    slip = net.coupling_weights @ omega
    stage = sy.FREE_FLY if state == 1 else sy.LOCKED
    mode = Mode(locks, jnp.where(slip >= 0, 1.0, -1.0), jnp.asarray(stage))
    cmd = system.commands(t0, memory)
    x0 = 0.0 if state == 1 else s.full_travel
    acts = jnp.zeros(len(ACTUATORS))
    acts = (
        acts.at[P1]
        .set(cmd[0])
        .at[P2]
        .set(cmd[1])
        .at[THR]
        .set(cmd[2])
        .at[X]
        .set(x0)
        .at[VALVE]
        .set(cmd[3])
        .at[FLANK]
        .set(1.0)
        .at[SYNC_DIR]
        .set(1.0)
        .at[CONTACT_FLANK]
        .set(0.0)
    )
    y = State(jnp.zeros(net.size), omega, acts, jnp.zeros(len(work_names(net))))
    ev = evaluate(system, t0, y, mode, memory)
    friction = mode.directions * ev.dynamic_capacity
    force = free_forces(net, jnp.zeros(net.size), omega, ev.source_torques, friction, locks)
    locked = tuple(int(i) for i in np.flatnonzero(np.array(STATE_LOCKS[state])))
    theta = quasi_static_angles(net, locked, force)
    return State(theta, omega, y.actuators, y.work), mode
