"""Finite differences of a cost of the shift schedule, shared by the gradient checks of the
exact law (test_shift) and of the smoothed law (test_friction)."""

import dataclasses

import equinox as eqx
import numpy as np
from jax.flatten_util import ravel_pytree


def schedule_vector(schedule):
    """The schedule's parameters (every traced field, 25) as one vector, their names, lower
    bounds and a rebuild."""
    arrs, static = eqx.partition(schedule, eqx.is_inexact_array)
    x0, unravel = ravel_pytree(arrs)
    fields = [
        f for f in dataclasses.fields(schedule) if eqx.is_inexact_array(getattr(schedule, f.name))
    ]
    lower = np.array([f.metadata["bounds"][0] for f in fields])
    return x0, [f.name for f in fields], lower, lambda x: eqx.combine(unravel(x), static)


def richardson_fd(f, x0, i, h, lower, one_sided=False):
    """d f / d x_i by Richardson-extrapolated differences, (4 D(h/2) - D(h)) / 3, and how far
    the CL2 lock-up moved between the points used (s). `f(x)` returns (cost, lock-up time).

    D is the central difference, or the one-sided (forward) second-order one where x - h would
    leave the parameter's range (inertia_throttle = 0) or where `one_sided` is set: at a knot
    of a table that is only C1 there (the engine map's PCHIP), where the central difference's
    error is O(h) (the jump of f'' times h / 4) and the one-sided one's O(h^2). Truncation
    error O(h^4) (O(h^3) one-sided) where f is smooth on the side(s) used."""
    x = float(x0[i])

    def d(step):
        if one_sided or x - step < lower:
            (c0, t0), (c1, _), (c2, t2) = (f(x0.at[i].add(k * step)) for k in (0, 1, 2))
            return (-3 * float(c0) + 4 * float(c1) - float(c2)) / (2 * step), float(t2 - t0)
        (cp, tp), (cm, tm) = f(x0.at[i].add(step)), f(x0.at[i].add(-step))
        return (float(cp) - float(cm)) / (2 * step), float(tp - tm)

    (d1, moved), (d2, _) = d(h), d(h / 2)
    return (4 * d2 - d1) / 3, abs(moved)
