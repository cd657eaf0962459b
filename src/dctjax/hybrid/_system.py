"""What a system gives the engine (`AbstractSystem`), and what the engine computes of it at
one `(t, y, mode)` (`Evaluation`, `evaluate`): accelerations, lock and coupling torques, work
rates and event guards, the vector field and the guard of a phase."""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from ._friction import Smoothing, regularised_torque
from ._network import Network, constrained_solution, free_forces
from ._state import NEVER, Memory, Mode, State, angles


class AbstractSystem(eqx.Module):
    """A network with its torque sources, friction capacities, actuators and stages: what the
    engine asks of a model.

    Every hook is abstract, so a concrete system states each of them (a system without staged
    components or smoothed laws says so in its own `stage_guard`, `stage_transition` and
    `smoothing`); concrete systems are final. The hooks that take `(t, y, mode, memory)` must
    be continuous in `t` and `y` within a phase.
    """

    network: eqx.AbstractVar[Network]

    @abc.abstractmethod
    def forces(
        self, t, y: State, mode: Mode, memory: Memory
    ) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
        """`(source_torques, (dynamic, static))`: the torques of the network's sources (nq,)
        N m and the dynamic and static friction capacity of each coupling (nc,) N m, >= 0.
        One method for both, so that a system whose sources and capacities share an
        intermediate (a component's contact force) computes it once: it is traced into every
        evaluation of the vector field, its guards and its transitions."""

    @abc.abstractmethod
    def actuator_rates(self, t, y: State, mode: Mode, memory: Memory) -> jax.Array:
        """Time derivative of the actuator states (na,)."""

    @abc.abstractmethod
    def smoothing(self, mode: Mode) -> Smoothing | None:
        """The couplings' smoothed friction laws in `mode` (`_friction.Smoothing`, scale 0 where
        a coupling's law is exact), or None when every law is exact. None is a Python
        (trace-time) answer: the exact laws then compile to the program without smoothing."""

    @abc.abstractmethod
    def stage_guard(self, t, y: State, mode: Mode, memory: Memory) -> jax.Array:
        """Guards of the staged components' stage changes, positive until a change, in the
        shape of `mode.stage` (one per staged component); `jnp.inf` for a system without
        stages."""

    @abc.abstractmethod
    def stage_transition(self, t, y: State, mode: Mode, memory: Memory) -> tuple[State, Mode]:
        """New `(y, mode)` when the smallest of `stage_guard` fired (the system transitions that
        component); `(y, mode)` unchanged for a system without stages."""


class Evaluation(eqx.Module):
    """Everything the model computes at one `(t, y, mode)`; the vector field is a part of it."""

    accelerations: jax.Array
    lock_torques: jax.Array
    coupling_torques: jax.Array  # transmitted by each coupling: friction or lock torque, N m
    slip: jax.Array
    source_torques: jax.Array
    dynamic_capacity: jax.Array
    static_capacity: jax.Array
    actuator_rates: jax.Array
    work_rates: jax.Array
    guards: jax.Array
    constraint_torques: jax.Array  # (nk,) N m, of the network's rigid constraints


def work_names(net: Network) -> tuple[str, ...]:
    """Names of the work accumulators: source work, damper and coupling dissipation (J)."""
    return (
        tuple(f"work_{s}" for s in net.source_names)
        + tuple(f"dissipated_{d}" for d in net.damper_names)
        + tuple(f"dissipated_{c}" for c in net.coupling_names)
        + ("dissipated_lock_impacts",)
    )


def evaluate(
    system: AbstractSystem, t, y: State, mode: Mode, memory: Memory, slip_offset: float = 1e-7
) -> Evaluation:
    net = system.network
    src, (dyn, stat) = system.forces(t, y, mode, memory)
    friction = mode.directions * dyn
    locks = mode.locks
    smooth = system.smoothing(mode)
    if smooth is not None:
        # A smoothed coupling is never a constraint; its torque follows its slip.
        smoothed = smooth.scale > 0
        locks = jnp.where(smoothed, 0.0, locks)
        law = regularised_torque(
            dyn,
            stat,
            net.coupling_weights @ y.omega,
            jnp.where(smoothed, smooth.scale, 1.0),
            smooth.width,
        )
        friction = jnp.where(smoothed, law, friction)
    force = free_forces(net, angles(t, y, memory), y.omega, src, friction, locks)
    accel, lam, mu = constrained_solution(net, force, locks)
    slip = net.coupling_weights @ y.omega
    transmitted = jnp.where(locks > 0, lam, friction)
    power_sources = src * (net.source_weights @ y.omega)
    power_dampers = net.damping * (net.damper_weights @ y.omega) ** 2
    power_couplings = (1.0 - locks) * friction * slip
    # The last accumulator (lock impacts) changes only at events (see `event_transition`).
    work_rates = jnp.concatenate([power_sources, power_dampers, power_couplings, jnp.zeros(1)])
    guards = jnp.where(mode.locks > 0, stat - jnp.abs(lam), mode.directions * slip + slip_offset)
    if smooth is not None:
        guards = jnp.where(smoothed, _detection_guards(smooth, slip, memory), guards)
    return Evaluation(
        accel,
        lam,
        transmitted,
        slip,
        src,
        dyn,
        stat,
        system.actuator_rates(t, y, mode, memory),
        work_rates,
        guards,
        mu,
    )


def synchronised(memory: Memory) -> jax.Array:
    """(nc,) bool: whether each smoothed coupling was last detected synchronised (its last
    `EventKind.SYNC`, stored as its lock time, is later than its last `EventKind.SLIP`)."""
    return (memory.lock_time < NEVER) & (
        (memory.break_time >= NEVER) | (memory.break_time < memory.lock_time)
    )


def _detection_guards(smooth: Smoothing, slip, memory: Memory) -> jax.Array:
    """Guards (nc,) of smoothed couplings: |slip| falling to the detection speed, or, once
    synchronised, rising past twice that (a hysteresis, so that a detection leaves the other
    guard well positive instead of firing it again at once); `NEVER` (no event) where the
    detection speed is 0."""
    speed = jnp.abs(slip)
    guard = jnp.where(
        synchronised(memory), 2.0 * smooth.detection - speed, speed - smooth.detection
    )
    return jnp.where(smooth.detection > 0, guard, NEVER)


def vector_field(t, y: State, args) -> State:
    """The ODE right-hand side of a phase (diffrax's `ODETerm` signature): `args` is
    `(system, mode, memory, slip_offset)`; the angle rate is relative to the rotating frame of
    `memory.frame_speed`."""
    system, mode, memory, offset = args
    ev = evaluate(system, t, y, mode, memory, offset)
    return State(y.omega - memory.frame_speed, ev.accelerations, ev.actuator_rates, ev.work_rates)


def event_guard(t, y, args, **kwargs):
    """The phase's one scalar guard (diffrax's `Event` condition signature, `args` as for
    `vector_field`): the minimum of the couplings' guards and the stage guards, positive until
    an event."""
    system, mode, memory, offset = args
    ev = evaluate(system, t, y, mode, memory, offset)
    return jnp.minimum(jnp.min(ev.guards), jnp.min(system.stage_guard(t, y, mode, memory)))


def evaluate_pair(system: AbstractSystem, t, ys, modes, memory: Memory, *slip_offset):
    """`evaluate` at two states `ys` and modes `modes` (pairs) at one time, as one batched
    evaluation: traced once, where two calls would each be traced and compiled. `slip_offset`,
    if given, is `evaluate`'s."""
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), (ys[0], modes[0]), (ys[1], modes[1]))
    out = jax.vmap(lambda y, mode: evaluate(system, t, y, mode, memory, *slip_offset))(*stacked)
    return jax.tree.map(lambda x: x[0], out), jax.tree.map(lambda x: x[1], out)
