"""The hybrid state: the continuous ODE state (`State`), the discrete mode (`Mode`), and the
event times the controllers may read (`Memory`)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

NEVER = 1.0e6
"""Time stamp (s) of an event that has not happened (finite, so gradients stay finite)."""


class State(eqx.Module):
    """ODE state: angles (n,) rad, speeds (n,) rad/s, actuator states (na,), work (nw,) J."""

    theta: jax.Array
    omega: jax.Array
    actuators: jax.Array
    work: jax.Array


class Mode(eqx.Module):
    """Discrete state: lock flags (nc,) 1.0/0.0, slip directions (nc,) +-1, and the stage of
    the system's staged components: shape () for a system with one, (ns,) for ns of them (one
    entry each, the shape the system's `stage_guard` returns)."""

    locks: jax.Array
    directions: jax.Array
    stage: jax.Array


class Memory(eqx.Module):
    """Event times the controllers may react to: last lock and break-away of each coupling (s),
    and the speeds (n,) rad/s of the rotating frame in which the solver holds the angles.

    Inside a solve `State.theta` is `theta - frame_speed * t`: absolute angles grow by hundreds
    of radians, and a relative tolerance on them would allow twist errors of ~1e-6 rad (N m on
    the stiff shafts); in the frame they stay small. `simulate_hybrid` converts in and out, so
    callers always see true angles; `angles` gives them inside a system's methods.
    """

    lock_time: jax.Array
    break_time: jax.Array
    stage_time: jax.Array  # s, last stage event of each staged component (`Mode.stage`'s shape)
    frame_speed: jax.Array


def fresh_memory(nc: int, n: int, stage_shape: tuple[int, ...] = ()) -> Memory:
    """Memory before any event: no lock, break-away or stage yet, a frame at rest."""
    return Memory(
        jnp.full(nc, NEVER), jnp.full(nc, NEVER), jnp.full(stage_shape, NEVER), jnp.zeros(n)
    )


def angles(t, y: "State", memory: Memory) -> jax.Array:
    """True angles (rad) of a solver state at time t."""
    return y.theta + memory.frame_speed * t
