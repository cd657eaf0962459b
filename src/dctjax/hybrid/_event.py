"""Events of the hybrid solve: their kinds (`EventKind`) and record (`EventRecord`), the mode
change at an event (`event_transition`), the settling of a phase's start (`_settle`) and the
consistent mode at t0 (`consistent_mode`)."""

from __future__ import annotations

import enum

import equinox as eqx
import jax
import jax.numpy as jnp

from ._network import kinetic_energy, lock_velocity_reset
from ._state import NEVER, Memory, Mode, State
from ._system import AbstractSystem, evaluate, evaluate_pair, synchronised


class EventKind(enum.IntEnum):
    """What a phase end did, each kind with its message (`EventKind.LOCK.message`).

    An int enumeration, not a `Status`-like JAX enumeration: `HybridSolution.event_kind` is a
    record of many events, an int array that the reports filter and count with numpy, and it
    compares with the members directly (`h.event_kind == EventKind.LOCK`)."""

    NONE = 0, "no event"
    LOCK = 1, "lock"
    BREAK = 2, "break-away"
    REVERSE = 3, "slip reversal"
    SYSTEM = 4, "stage"
    SYNC = 5, "synchronised (smoothed)"
    SLIP = 6, "slipping (smoothed)"

    def __new__(cls, value: int, message: str):
        member = int.__new__(cls, value)
        member._value_ = value
        member.message = message
        return member


EVENT_KINDS = {
    k: k.message for k in EventKind if k not in (EventKind.NONE, EventKind.SYNC, EventKind.SLIP)
}
"""The exact law's event kinds by message (the detections of a smoothed law, `SYNC` and
`SLIP`, are named by `EventKind.message`)."""


class EventRecord(eqx.Module):
    """Events in order (k,): time (s; `NEVER` where none), coupling (-1 - j for a stage event of
    staged component j), kind (`EventKind`; `EventKind.NONE` where none) and the stages after it
    ((k,) + `Mode.stage`'s shape)."""

    times: jax.Array
    couplings: jax.Array
    kinds: jax.Array
    stages: jax.Array


def consistent_mode(system: AbstractSystem, t, y: State, mode: Mode, memory: Memory) -> Mode:
    """Make `mode` consistent with the forces at `(t, y)`: run once at `simulate_hybrid`'s t0.

    - a slipping coupling's direction becomes the sign of its slip (kept where the slip is 0);
    - a locked coupling whose lock torque exceeds its static capacity breaks away, in the
      direction of the torque it carried;
    - a slipping coupling with exactly zero slip locks if the lock would hold (static capacity
      > 0 and lock torque within it).

    The couplings are visited one at a time, `nc` sweeps, re-evaluating after each change, so a
    lock set settles the way an event iteration would. Speeds are not changed. The `nc * nc`
    visits are one `lax.fori_loop` (one traced body, not `nc * nc` unrolled copies).
    """
    net = system.network
    nc = net.coupling_weights.shape[0]
    slip = net.coupling_weights @ y.omega
    directions = jnp.where(slip > 0, 1.0, jnp.where(slip < 0, -1.0, mode.directions))
    mode = Mode(mode.locks, directions, mode.stage)
    smooth = system.smoothing(mode)
    exact = jnp.ones(nc, bool) if smooth is None else smooth.scale <= 0
    mode = Mode(jnp.where(exact, mode.locks, 0.0), directions, mode.stage)  # never locked

    def visit(k, mode):
        i = k % nc
        locked = mode.locks[i] > 0
        trial = Mode(mode.locks.at[i].set(1.0), mode.directions, mode.stage)
        ev, ev_trial = evaluate_pair(system, t, (y, y), (mode, trial), memory)
        breaks = locked & (jnp.abs(ev.lock_torques[i]) > ev.static_capacity[i])
        holds = (
            ~locked
            & exact[i]
            & (slip[i] == 0)
            & (ev_trial.static_capacity[i] > 0)
            & (jnp.abs(ev_trial.lock_torques[i]) <= ev_trial.static_capacity[i])
        )
        locks = mode.locks.at[i].set(jnp.where(breaks, 0.0, jnp.where(holds, 1.0, mode.locks[i])))
        break_dir = jnp.where(ev.lock_torques[i] >= 0, 1.0, -1.0)
        dirs = mode.directions.at[i].set(jnp.where(breaks, break_dir, mode.directions[i]))
        return Mode(locks, dirs, mode.stage)

    return jax.lax.fori_loop(0, nc * nc, visit, mode)


def event_transition(
    system: AbstractSystem,
    t,
    y: State,
    mode: Mode,
    memory: Memory,
    fired,
    offset,
    settle=False,
):
    """Mode change after a phase ended on its guard (`fired`); identity when not fired.

    The most negative guard (couplings and stage) is the one transitioned. With `settle` (a
    bool, traced or not), it is transitioned only if it is at or below zero (`fired` then says
    whether the run is active): one sweep of the phase-start settling.

    Returns `(y, mode, memory, kind, coupling, ev, stage_g)`: the new state, mode and memory,
    the `EventKind` and coupling of the transition, and the `Evaluation` and smallest stage guard
    at the state before it.
    """
    net = system.network
    ev = evaluate(system, t, y, mode, memory, offset)
    stage_guards = system.stage_guard(t, y, mode, memory)
    stage_g = jnp.min(stage_guards)
    j = jnp.argmin(jnp.ravel(stage_guards))
    stage_fired = jax.nn.one_hot(j, stage_guards.size).reshape(stage_guards.shape) > 0
    coupling_g = jnp.min(ev.guards)
    fired = fired & (~jnp.asarray(settle) | (jnp.minimum(coupling_g, stage_g) <= 0))
    coupling_first = coupling_g <= stage_g
    i = jnp.argmin(ev.guards)
    onehot = jax.nn.one_hot(i, net.coupling_weights.shape[0])
    was_locked = mode.locks[i] > 0
    # Slipping coupling reached zero slip: lock if the lock can hold, else reverse.
    trial_locks = jnp.maximum(mode.locks, onehot)
    # Project onto the whole new lock set: correcting only the new lock would move inertias it
    # shares with locks already held, leaving them a small permanent slip.
    omega_locked, _ = lock_velocity_reset(net, y.omega, trial_locks)
    y_trial = State(y.theta, omega_locked, y.actuators, y.work)
    trial_mode = Mode(trial_locks, mode.directions, mode.stage)
    ev_trial = evaluate(system, t, y_trial, trial_mode, memory, offset)
    holds = jnp.abs(ev_trial.lock_torques[i]) <= ev_trial.static_capacity[i]
    holds = holds & (ev_trial.static_capacity[i] > 0)
    smooth = system.smoothing(mode)
    exact = jnp.asarray(True) if smooth is None else smooth.scale[i] <= 0
    do_lock = fired & coupling_first & ~was_locked & holds & exact
    do_reverse = fired & coupling_first & ~was_locked & ~holds & exact
    do_break = fired & coupling_first & was_locked & exact
    do_stage = fired & ~coupling_first
    # A smoothed coupling's guard is its detection: it records a time, nothing else changes.
    do_sync = fired & coupling_first & ~exact & ~synchronised(memory)[i]
    do_slip = fired & coupling_first & ~exact & synchronised(memory)[i]
    new_dir_break = jnp.where(ev.lock_torques[i] >= 0, 1.0, -1.0)
    locks = jnp.where(
        do_lock, trial_locks, jnp.where(do_break, mode.locks * (1 - onehot), mode.locks)
    )
    directions = jnp.where(
        do_reverse,
        mode.directions * (1 - 2 * onehot),
        jnp.where(
            do_break, mode.directions * (1 - onehot) + new_dir_break * onehot, mode.directions
        ),
    )
    omega = jnp.where(do_lock, omega_locked, y.omega)
    loss = jnp.where(do_lock, kinetic_energy(net, y.omega) - kinetic_energy(net, omega), 0.0)
    y_new = State(y.theta, omega, y.actuators, y.work)
    mode_new = Mode(locks, directions, mode.stage)
    y_stage, mode_stage = system.stage_transition(t, y, mode, memory)
    y_new = jax.tree.map(lambda a, b: jnp.where(do_stage, a, b), y_stage, y_new)
    mode_new = jax.tree.map(lambda a, b: jnp.where(do_stage, a, b), mode_stage, mode_new)
    loss = loss + jnp.where(
        do_stage, kinetic_energy(net, y.omega) - kinetic_energy(net, y_stage.omega), 0.0
    )
    y_new = State(y_new.theta, y_new.omega, y_new.actuators, y_new.work.at[-1].add(loss))
    memory_new = Memory(
        lock_time=jnp.where((do_lock | do_sync) & (onehot > 0), t, memory.lock_time),
        break_time=jnp.where((do_break | do_slip) & (onehot > 0), t, memory.break_time),
        stage_time=jnp.where(do_stage & stage_fired, t, memory.stage_time),
        frame_speed=memory.frame_speed,
    )
    kind = jnp.where(
        do_lock,
        EventKind.LOCK,
        jnp.where(
            do_break,
            EventKind.BREAK,
            jnp.where(
                do_reverse,
                EventKind.REVERSE,
                jnp.where(
                    do_stage,
                    EventKind.SYSTEM,
                    jnp.where(
                        do_sync, EventKind.SYNC, jnp.where(do_slip, EventKind.SLIP, EventKind.NONE)
                    ),
                ),
            ),
        ),
    )
    coupling = jnp.where(do_stage, -1 - j, i)
    return y_new, mode_new, memory_new, kind, coupling, ev, stage_g


def _settle(
    system: AbstractSystem,
    t,
    y: State,
    mode: Mode,
    memory: Memory,
    pending,
    active,
    offset,
    sweeps: int,
):
    """The transition of the event that ended the previous phase at `t` (if `pending`), then,
    one at a time, the guards at or below zero at `(t, y)` (`sweeps` at most, if `active`).

    One loop of `2 + sweeps` transitions, so that the transition (two model evaluations and a
    stage transition) is traced and compiled once; the last one transitions nothing and only
    evaluates the settled state. Returns the new `(y, mode, memory)`, the `EventRecord`,
    (1 + sweeps,): first the pending event (time `NEVER` if none), then the sweeps (time `NEVER`
    and kind `EventKind.NONE` where nothing fired), and the settled state's `Evaluation` and
    smallest stage guard.
    """

    def sweep(k, carry):
        y, mode, memory, rec, _, _ = carry
        first = k == 0
        fired = jnp.where(first, pending, active & (k <= sweeps))
        y, mode, memory, kind, coupling, ev, stage_g = event_transition(
            system, t, y, mode, memory, fired, offset, settle=~first
        )
        did = jnp.where(first, pending, kind != EventKind.NONE)
        rec = EventRecord(
            rec.times.at[k].set(jnp.where(did, t, NEVER)),
            rec.couplings.at[k].set(jnp.where(did, coupling, -1).astype(jnp.int32)),
            rec.kinds.at[k].set(jnp.where(did, kind, EventKind.NONE).astype(jnp.int32)),
            rec.stages.at[k].set(mode.stage.astype(rec.stages.dtype)),
        )
        return y, mode, memory, rec, ev, stage_g

    size = 2 + sweeps
    record = EventRecord(
        jnp.full(size, NEVER, jnp.result_type(t)),
        jnp.full(size, -1, jnp.int32),
        jnp.zeros(size, jnp.int32),
        jnp.broadcast_to(mode.stage, (size,) + mode.stage.shape),
    )
    shapes = jax.eval_shape(lambda: event_transition(system, t, y, mode, memory, False, offset)[5:])
    ev0, stage_g0 = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    y, mode, memory, record, ev, stage_g = jax.lax.fori_loop(
        0, size, sweep, (y, mode, memory, record, ev0, stage_g0)
    )
    return y, mode, memory, jax.tree.map(lambda a: a[:-1], record), ev, stage_g
