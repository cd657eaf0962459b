"""Engine mean-torque map (paper Figure 2) as a smooth, differentiable 2-D interpolation.

The paper gives Figure 2 without numbers; the table is the substitute map of
`shared/notes/parameters.md` section 2 (a 2.0 L naturally aspirated petrol engine, about 195 N m
peak; low confidence). Interpolation is a tensor-product monotone cubic Hermite (PCHIP,
Fritsch-Carlson): C1 in speed and throttle, no overshoot between table points, so gradients with
respect to speed, throttle and every table value exist and are continuous. Outside the table the
end values are held, as parameters.md advises.

Drag (motoring) torque: the map's zero-throttle row is parameters.md s.2's closed-throttle
torque T_0 = -(10 + 0.025 w) N m (about 1.2 bar friction mean effective pressure for 2 L), the
torque of an engine driven by the vehicle with the fuel cut. So coast needs no new engine
model: `motoring_torque` reads that row, and the map, which the paper's throttle-off inertia
phase already uses, stays as it was (its studies bit-identical). Below the table's 80 rad/s
(idle) the map holds its end values, as an idle controller that keeps the engine running
would; a stall is not modelled, the manoeuvres check the engine speed stays above idle.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._custom_types import Array, Float, Scalar
from .._parameter import FINITE, NONNEGATIVE, Parameters, check_declared, check_value, parameter

_SPEEDS = [80, 100, 150, 200, 250, 300, 350, 400, 450, 500, 550, 600, 650, 700]
_THROTTLES = [0.0, 0.10, 0.20, 0.30, 0.40, 0.60, 0.80, 1.00]
_TORQUE = [
    [-12, -12, -14, -15, -16, -18, -19, -20, -21, -22, -24, -25, -26, -28],
    [18, 22, 27, 30, 32, 32, 33, 33, 33, 31, 29, 25, 20, 14],
    [43, 49, 60, 66, 70, 72, 74, 75, 76, 74, 71, 65, 58, 48],
    [61, 70, 84, 93, 98, 102, 105, 107, 108, 107, 102, 95, 86, 73],
    [76, 86, 104, 115, 121, 126, 130, 133, 134, 133, 127, 119, 108, 93],
    [95, 108, 130, 143, 152, 158, 163, 167, 169, 167, 161, 151, 138, 120],
    [105, 120, 143, 158, 167, 174, 180, 184, 186, 184, 178, 167, 153, 133],
    [110, 125, 150, 165, 175, 182, 188, 192, 195, 193, 186, 175, 160, 140],
]
_SRC = "parameters.md s.2 (substitute for the paper's Figure 2; low confidence)"


class EngineMap(Parameters):
    """Mean engine torque T_E(omega, throttle), the paper's Figure 2 look-up table.

    - `speeds`: (ns,) rad/s, strictly increasing.
    - `throttles`: (nt,) throttle fraction 0..1 (0.2 is 20 %), strictly increasing.
    - `torque`: (nt, ns) N m.
    """

    speeds: Float[Array, " ns"] = parameter(_SPEEDS, "rad/s", _SRC, NONNEGATIVE, shape=None)
    throttles: Float[Array, " nt"] = parameter(_THROTTLES, "-", _SRC, (0.0, 1.0, True), shape=None)
    torque: Float[Array, "nt ns"] = parameter(_TORQUE, "N m", _SRC, FINITE, shape=None)

    def __check_init__(self):
        # Each field's type, range and finiteness first; here the shapes and the ordering.
        check_declared(self)
        if any(isinstance(x, jax.core.Tracer) for x in (self.speeds, self.throttles)):
            return
        for name in ("speeds", "throttles"):
            grid = getattr(self, name)
            if grid.ndim != 1 or grid.shape[0] < 2 or not bool(jnp.all(jnp.diff(grid) > 0)):
                raise ValueError(
                    f"EngineMap.{name}: must be a 1-D strictly increasing grid of "
                    f">= 2 points, got {grid}"
                )
        expected = (self.throttles.shape[0], self.speeds.shape[0])
        check_value("EngineMap.torque", self.torque, FINITE, expected)


def _pchip_slopes(x, y):
    """Fritsch-Carlson slopes of y(x) along the last axis (C1, shape-preserving)."""
    h = jnp.diff(x)
    delta = jnp.diff(y, axis=-1) / h
    d0, d1 = delta[..., :-1], delta[..., 1:]
    w1 = 2 * h[1:] + h[:-1]
    w2 = h[1:] + 2 * h[:-1]
    same_sign = d0 * d1 > 0
    safe0 = jnp.where(same_sign, d0, 1.0)
    safe1 = jnp.where(same_sign, d1, 1.0)
    inner = jnp.where(same_sign, (w1 + w2) / (w1 / safe0 + w2 / safe1), 0.0)

    # End slopes: one-sided three-point formula, limited as in scipy's PchipInterpolator.
    def end(h0, h1, m0, m1):
        d = ((2 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
        d = jnp.where(jnp.sign(d) != jnp.sign(m0), 0.0, d)
        return jnp.where((jnp.sign(m0) != jnp.sign(m1)) & (jnp.abs(d) > 3 * jnp.abs(m0)), 3 * m0, d)

    first = end(h[0], h[1], delta[..., 0], delta[..., 1])
    last = end(h[-1], h[-2], delta[..., -1], delta[..., -2])
    return jnp.concatenate([first[..., None], inner, last[..., None]], axis=-1)


def _hermite(x, y, slopes, xq):
    """Cubic Hermite interpolation of y(x) with the given knot `slopes`, at `xq` (end values
    held outside).

    Every interval's cubic is evaluated at `xq` (elementwise over the intervals) and the one
    holding `xq` is picked by a one-hot mask in a single sum: not by indexing with the traced
    interval number (a clamped dynamic slice for each of the six knot values) nor by one masked
    sum per knot value. This function is traced into every evaluation of the vector field, and
    each gather or reduction is a kernel of its own. The other intervals' weights are exactly
    zero (their values finite: `xq` is clipped to the table), so the sum is exactly the picked
    interval's value.
    """
    xq = jnp.clip(xq, x[0], x[-1])
    i = jnp.clip(jnp.searchsorted(x, xq, side="right", method="compare_all") - 1, 0, x.shape[0] - 2)
    one_hot = (jnp.arange(x.shape[0] - 1) == i).astype(x.dtype)
    x0, x1 = x[:-1], x[1:]
    h = x1 - x0
    s = (xq - x0) / h
    h00 = (1 + 2 * s) * (1 - s) ** 2
    h10 = s * (1 - s) ** 2
    h01 = s**2 * (3 - 2 * s)
    h11 = s**2 * (s - 1)
    value = (
        h00 * y[..., :-1]
        + h10 * h * slopes[..., :-1]
        + h01 * y[..., 1:]
        + h11 * h * slopes[..., 1:]
    )
    return jnp.sum(value * one_hot, axis=-1)


def pchip(x: Float[Array, " m"], y: Float[Array, "... m"], xq: Scalar) -> Float[Array, "..."]:
    """Monotone cubic Hermite interpolation of y(x) at `xq`, end values held outside."""
    return _hermite(x, y, _pchip_slopes(x, y), xq)


class EngineTable(eqx.Module):
    """An `EngineMap` prepared for repeated evaluation (`engine_table`): the PCHIP slopes of the
    table along speed, (nt, ns) N m s/rad, which depend on the map alone, computed once; the
    slopes along throttle depend on the speed and are computed at each evaluation."""

    speeds: Float[Array, " ns"]
    throttles: Float[Array, " nt"]
    torque: Float[Array, "nt ns"]
    torque_speed_slopes: Float[Array, "nt ns"]


def engine_table(engine: EngineMap) -> EngineTable:
    """`engine` with its speed-direction slopes computed (differentiable in the map)."""
    return EngineTable(
        engine.speeds, engine.throttles, engine.torque, _pchip_slopes(engine.speeds, engine.torque)
    )


def engine_torque(engine: EngineMap | EngineTable, speed, throttle) -> Scalar:
    """Mean engine torque (N m) at `speed` (rad/s) and `throttle` (fraction 0..1); Figure 2.

    `engine` is the map, or the same map prepared by `engine_table` (the same values, for a
    function evaluated many times such as the vector field)."""
    table = engine if isinstance(engine, EngineTable) else engine_table(engine)
    along_speed = _hermite(table.speeds, table.torque, table.torque_speed_slopes, speed)  # (nt,)
    return pchip(table.throttles, along_speed, throttle)


def motoring_torque(engine: EngineMap | EngineTable, speed) -> Scalar:
    """Drag (motoring) torque (N m, negative) at `speed` (rad/s) with the fuel cut: the map
    at zero throttle (parameters.md s.2, T_0 = -(10 + 0.025 w); see the module docstring).
    `engine.throttles` must start at 0 (the default map's do)."""
    return engine_torque(engine, speed, 0.0)
