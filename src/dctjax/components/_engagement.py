"""A synchroniser's engagement as a component of a hybrid system: its state slots, its torques on
the network, and its stage machine (guards and transitions of the stages of `_synchroniser`).

`SynchroniserEngagement` knows where its quantities live in the system's arrays (its coupling,
its chamfer-drive source, its first actuator slot, its entry of `Mode.stage`) and nothing else of
the system, so a network may hold several synchronisers, each with its own stages: the DCT has
one (S2), the two-synchroniser rig (`rigs._two_synchronisers`) two. A system wires it in four
places: its coupling capacities and chamfer drive (`parts`), its stage guard (`guard`), its stage
transition (`transition`) and the rates of its actuator states (`rates`).
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from ..hybrid import AbstractSystem, Memory, Mode, State, angles, evaluate_pair, lock_velocity_reset
from . import _synchroniser as sy

ENGAGEMENT_STATES: tuple[str, ...] = (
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
"""A synchroniser's actuator states, in this order from its first slot: the sleeve position (m)
and speed (m/s), the solenoid opening (-, the fraction of supply pressure it delivers; the
chamber pressures follow from it and the sleeve speed, `_synchroniser.chamber_pressures`); held
values set at stage events: the relative gear-hub angle psi at the end of ring unblocking (rad),
the contact flank lambda (+-1), the lock impulse (N m s), the sleeve's backward travel while
indexing (m, accumulated), the cone slip direction during speed synchronisation (+-1), and at the
first dog-chamfer contact the flank in the paper's sense (+1 when the chamfer torque acts with the
relative speed, -1 against it; 0 before contact) and the relative speed psi' (rad/s); at the
dog-tooth interlock (the lock) the relative speed psi' (rad/s) just before the lock impact. psi'
is the synchroniser's coupling slip, gear minus hub."""
(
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
) = range(len(ENGAGEMENT_STATES))

DOG_CAPACITY = 1.0e9
"""N m: static capacity of an engaged dog clutch (locked): it does not break away."""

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


class AbstractSynchroniser(eqx.Module):
    """What a system asks of a synchroniser wired into it: the friction capacities of its
    coupling and its chamfer drive (`parts`), the rates of its actuator states (`rates`), its
    stage guard (`guard`) and stage transition (`transition`)."""

    @abc.abstractmethod
    def parts(self, network, t, y: State, mode: Mode, memory: Memory):
        """(dynamic capacity N m, static capacity N m, chamfer drive N m) of the stage."""

    @abc.abstractmethod
    def rates(self, network, y: State, mode: Mode, valve_command) -> jax.Array:
        """Time derivatives of its actuator states."""

    @abc.abstractmethod
    def guard(self, network, t, y: State, mode: Mode, memory: Memory) -> jax.Array:
        """Its stage guard, positive until a stage event."""

    @abc.abstractmethod
    def transition(self, system: AbstractSystem, t, y: State, mode: Mode, memory: Memory):
        """New `(y, mode)` of `system` when its guard fired."""


class SynchroniserEngagement(AbstractSynchroniser):
    """One cone synchroniser (eqs 26-29) wired into a system (see the module docstring).

    - `params`: its `Synchroniser` values (Table 1, parameters.md section 5).
    - `chamfer_alignment`: rad, the angle of a sleeve tooth from the dog-roof apex at the end of
      ring unblocking (`_synchroniser`, Alignment); a traced value.
    - `coupling`: index of its lockable coupling in the network (slip psi' = gear - hub).
    - `drive`: index of its chamfer-drive source T_I (eq. 29) in the network.
    - `first_actuator`: index of its first actuator state; `ENGAGEMENT_STATES` follow in order.
    - `stage_slot`: its entry of `Mode.stage`; None when the system's stage is this
      synchroniser's alone (a scalar).
    - `cone_detection`: rad/s, see the field.
    """

    params: sy.Synchroniser
    chamfer_alignment: jax.Array
    coupling: int = eqx.field(static=True)
    drive: int = eqx.field(static=True)
    first_actuator: int = eqx.field(static=True)
    stage_slot: int | None = eqx.field(static=True, default=None)
    # rad/s: the slip at which a cone with a smoothed friction law counts as synchronised (it
    # only creeps towards zero slip); 0.0 for the exact law.
    cone_detection: float | jax.Array = 0.0

    # -- where its values live ----------------------------------------------------------------

    def slot(self, state: int) -> int:
        """Index in the system's actuator vector of engagement state `state` (`X`, `V`, ...)."""
        return self.first_actuator + state

    def states(self, y: State) -> jax.Array:
        """Its actuator states (`ENGAGEMENT_STATES`,) from the system's state."""
        return y.actuators[self.first_actuator : self.first_actuator + len(ENGAGEMENT_STATES)]

    def stage(self, mode: Mode) -> jax.Array:
        """Its stage (`_synchroniser` stage numbers) in `mode`."""
        return mode.stage if self.stage_slot is None else mode.stage[self.stage_slot]

    def _set_stage(self, mode: Mode, new_stage) -> jax.Array:
        new = jnp.asarray(new_stage, mode.stage.dtype)
        return new if self.stage_slot is None else mode.stage.at[self.stage_slot].set(new)

    def slip(self, network, y: State) -> jax.Array:
        """psi' (rad/s), gear minus hub: its coupling's slip speed."""
        return network.coupling_weights[self.coupling] @ y.omega

    def psi(self, network, t, y: State, memory: Memory) -> jax.Array:
        """Relative angle (rad) of gear and hub, the coupling's combination of the angles."""
        return network.coupling_weights[self.coupling] @ angles(t, y, memory)

    def alignment(self, network, t, y: State, memory: Memory) -> jax.Array:
        """Angle (rad) of the sleeve tooth from the nearest dog-roof apex (eq. 29's phi)."""
        a = self.states(y)
        return sy.wrap_alignment(
            self.params, self.chamfer_alignment + self.psi(network, t, y, memory) - a[PSI0]
        )

    # -- equations ----------------------------------------------------------------------------

    def sleeve_speed(self, network, y: State, mode: Mode) -> jax.Array:
        """Sleeve speed x' (m/s) of the stage: held on the ring, led by the chamfer."""
        a = self.states(y)
        slip = self.slip(network, y)
        lead = sy.chamfer_lead(self.params)
        stage = self.stage(mode)
        return jnp.select(
            [stage == sy.SPEED_SYNC, stage == sy.RING_UNBLOCK, stage == sy.INDEXING],
            [0.0, -a[SYNC_DIR] * lead * slip, a[FLANK] * lead * slip],
            a[V],
        )

    def sleeve(self, network, y: State, mode: Mode):
        """Sleeve speed x' (m/s) of the stage and the sleeve force F (N) on the ring or chamfer."""
        x_dot = self.sleeve_speed(network, y, mode)
        return x_dot, sy.sleeve_force(self.params, x_dot, self.states(y)[VALVE])

    def parts(self, network, t, y: State, mode: Mode, memory: Memory):
        """Friction capacity (dynamic, static; N m) of its coupling and its chamfer drive T_I
        (N m) in the present stage.

        Friction (opposing the slip): viscous cone drag (eq. 26 line 1) in free fly, cone
        friction (eq. 26 line 2) in speed synchronisation, the friction band of eq. 29 on a
        chamfer; the dog clutch lock in stage 5. The chamfer drive turns ring and gear back
        against the synchronisation slip in unblocking, and along the flank lambda in indexing.
        """
        s = self.params
        a = self.states(y)
        slip = self.slip(network, y)
        d = mode.directions[self.coupling]
        stage = self.stage(mode)
        _, force = self.sleeve(network, y, mode)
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

    def rates(self, network, y: State, mode: Mode, valve_command) -> jax.Array:
        """Time derivatives of its actuator states (`ENGAGEMENT_STATES`,) for the solenoid
        command `valve_command` (-): the sleeve's travel and speed (free, held or led by a
        chamfer; the end stop once locked), the solenoid lag, the backward travel while a
        chamfer pushes the sleeve back; the held values do not change within a phase."""
        s = self.params
        a = self.states(y)
        stage = self.stage(mode)
        x_dot = self.sleeve_speed(network, y, mode)
        force = sy.sleeve_force(s, a[V], a[VALVE])
        stop = sy.end_stop_force(s, a[X], a[V])
        free = (stage == sy.FREE_FLY) | (stage == sy.SECOND_FREE_FLY)
        v_dot = jnp.where(
            free,
            force / s.sleeve_mass,
            jnp.where(stage == sy.LOCKED, (force + stop) / s.sleeve_mass, 0.0),
        )
        neutral = sy.neutral_stop_force(s, a[X], a[V])
        v_dot = jnp.where(stage == sy.RELEASED, (force + neutral) / s.sleeve_mass, v_dot)
        slip = self.slip(network, y)
        receding = (stage == sy.INDEXING) & (a[FLANK] * mode.directions[self.coupling] < 0)
        back = jnp.where(receding, sy.chamfer_lead(s) * jnp.abs(slip), 0.0)
        zero = jnp.zeros(())
        return jnp.stack(
            [
                x_dot,
                v_dot,
                (valve_command - a[VALVE]) / s.solenoid_time,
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

    # -- stage machine ------------------------------------------------------------------------

    def guards(self, network, t, y: State, mode: Mode, memory: Memory):
        """(end-of-stage guard, back-of-stage guard) of the present stage, positive until it
        fires: 0 ring contact; 1 cone slip zero; 2 past the ring chamfer / pushed back onto the
        ring; 3 sleeve meets the dog roof; 4 into the tooth gap / back over the roof apex; 5, under
        a release command (negative solenoid), the sleeve out of the dog teeth."""
        s = self.params
        a = self.states(y)
        x = a[X]
        slip = self.slip(network, y)
        d = mode.directions[self.coupling]
        phi = self.alignment(network, t, y, memory)
        roof = s.dog_contact + sy.chamfer_lead(s) * jnp.minimum(jnp.abs(phi), sy.roof_half_width(s))
        stage = self.stage(mode)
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
                d * slip - self.cone_detection,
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
        # Release: a locked sleeve pulled back (negative solenoid command) leaves the dog teeth
        # when it passes their contact face. Inf while the command is not a release, so that an
        # engagement's runs are those without release, bit for bit.
        release = (stage == sy.LOCKED) & (a[VALVE] < 0)
        end = jnp.where(release, mm * (x - s.dog_contact), end)
        return end, back

    def guard(self, network, t, y: State, mode: Mode, memory: Memory) -> jax.Array:
        """Its stage guard: the nearer of the two `guards`, positive until a stage event."""
        end, back = self.guards(network, t, y, mode, memory)
        return jnp.minimum(end, back)

    def transition(self, system: AbstractSystem, t, y: State, mode: Mode, memory: Memory):
        """New `(y, mode)` of `system` when its `guard` fired: the next stage, with the held
        values it sets, a slip reversal, or the lock impact. `system` is evaluated with trial
        locks to decide whether the stuck cone and the ring chamfer can hold."""
        s = self.params
        net = system.network
        k = self.coupling
        a = self.states(y)
        stage = self.stage(mode)
        end, back = self.guards(net, t, y, mode, memory)
        forward = end <= back
        slip = self.slip(net, y)
        d = mode.directions[k]
        psi = self.psi(net, t, y, memory)
        x_dot, force = self.sleeve(net, y, mode)
        # Premature unblocking: the ring chamfer torque beats the cone torque for any force.
        cone_per_n = sy.cone_torque(s, 1.0)
        chamfer_per_n = sy.indexing_torque(s, 1.0, 1.0, 1.0)
        premature = cone_per_n <= chamfer_per_n
        # Speed synchronised: the stuck cone must carry T_SYN (eq. 27) within its static limit.
        trial = Mode(mode.locks.at[k].set(1.0), mode.directions, mode.stage)
        # Unblocking starts held on the ring chamfer if its friction band can carry the torque.
        # The cone event leaves a slip of the order of the event tolerance; it is projected to
        # exactly zero (a momentum-conserving correction), so that the new phase's slip guard
        # starts at +slip_offset whichever way the ring then turns.
        omega_synced, _ = lock_velocity_reset(net, y.omega, mode.locks.at[k].set(1.0))
        ring_mode = Mode(
            mode.locks.at[k].set(1.0), mode.directions, self._set_stage(mode, sy.RING_UNBLOCK)
        )
        y_ring = State(y.theta, omega_synced, y.actuators, y.work)
        # The two trial evaluations as one batch (the transition is traced into the program).
        ev, ev_ring = evaluate_pair(system, t, (y, y_ring), (trial, ring_mode), memory)
        sticks = jnp.abs(ev.lock_torques[k]) <= sy.cone_static_torque(s, jnp.maximum(force, 0.0))
        ring_holds = jnp.abs(ev_ring.lock_torques[k]) <= ev_ring.static_capacity[k]
        ring_dir = jnp.where(ev_ring.lock_torques[k] >= 0, 1.0, -1.0)
        phi = self.alignment(net, t, y, memory)
        in_gap = jnp.abs(phi) >= sy.roof_half_width(s)
        flank = jnp.where(phi >= 0, 1.0, -1.0)

        def first(value, index=CONTACT_FLANK):
            return jnp.where(a[CONTACT_FLANK] == 0, value, a[index])

        # Lock at the end of indexing: a plastic, momentum-conserving impact.
        lock_set = mode.locks.at[k].set(1.0)
        omega_locked, impulse = lock_velocity_reset(net, y.omega, lock_set)

        def case(new_stage, locks=mode.locks, directions=mode.directions, omega=y.omega, held=None):
            acts = y.actuators
            for i, v in (held or {}).items():
                acts = acts.at[self.slot(i)].set(v)
            return (
                State(y.theta, omega, acts, y.work),
                Mode(locks, directions, self._set_stage(mode, new_stage)),
            )

        dk = mode.directions.at[k]
        sync_dir = jnp.where(slip >= 0, 1.0, -1.0)
        locked = case(
            sy.LOCKED,
            locks=lock_set,
            omega=omega_locked,
            held={
                IMPULSE: impulse[k],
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
            case(sy.RING_UNBLOCK, locks=mode.locks.at[k].set(1.0), omega=omega_synced),
            (stage == sy.SPEED_SYNC) & sticks & ~ring_holds,
            case(sy.RING_UNBLOCK, directions=dk.set(ring_dir), omega=omega_synced),
            (stage == sy.SPEED_SYNC) & ~sticks,
            case(sy.SPEED_SYNC, directions=dk.set(-d)),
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
            # 5 -> released: the dog teeth part, the coupling opens (cone drag after it).
            stage == sy.LOCKED,
            case(sy.RELEASED, locks=mode.locks.at[k].set(0.0), directions=dk.set(sync_dir)),
        ]
        out_y, out_mode = y, mode
        for cond, (yc, mc) in zip(cases[0::2], cases[1::2], strict=True):
            out_y = jax.tree.map(lambda n, o, c=cond: jnp.where(c, n, o), yc, out_y)
            out_mode = jax.tree.map(lambda n, o, c=cond: jnp.where(c, n, o), mc, out_mode)
        return out_y, out_mode
