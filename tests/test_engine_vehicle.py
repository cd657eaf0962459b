"""Engine map (Figure 2 substitute) and road load (eq. 21)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dctjax
from dctjax.components._engine import _SPEEDS, _THROTTLES, _TORQUE

# One compiled map over speeds and one compiled derivative: called op by op, each of the many
# evaluations below dispatched (and compiled) its operations one at a time.
_torque = jax.jit(dctjax.engine_torque)
_map = jax.jit(jax.vmap(dctjax.engine_torque, in_axes=(None, 0, None)))
_dtorque_dspeed = jax.jit(jax.grad(dctjax.engine_torque, argnums=1))


def test_map_reproduces_the_table(params):
    e = params.engine
    for i, th in enumerate(_THROTTLES):
        for j, w in enumerate(_SPEEDS):
            assert float(_torque(e, float(w), th)) == pytest.approx(_TORQUE[i][j], abs=1e-9)


def test_map_is_smooth_monotone_and_held_outside(params):
    e = params.engine
    ws = jnp.linspace(80.0, 700.0, 2001)
    tq = _map(e, ws, 0.37)
    for knot in _SPEEDS[1:-1]:  # C1: no kink at the knots
        left = _dtorque_dspeed(e, float(knot) - 1e-7, 0.37)
        right = _dtorque_dspeed(e, float(knot) + 1e-7, 0.37)
        assert float(left) == pytest.approx(float(right), abs=1e-5)
    lo = np.minimum(np.asarray(_map(e, ws, 0.3)), np.asarray(_map(e, ws, 0.4)))
    assert np.all(np.asarray(tq) >= lo - 1e-9)  # monotone in throttle
    assert float(_torque(e, 50.0, 1.0)) == pytest.approx(110.0)
    assert float(_torque(e, 800.0, 0.0)) == pytest.approx(-28.0)
    assert float(jax.jit(jax.grad(dctjax.engine_torque, argnums=2))(e, 300.0, 0.25)) > 0


def test_road_load_eq21(params):
    v = params.vehicle
    wheel = 300.0 / (1.45 * 3.14)  # parameters.md s.1 table
    assert float(dctjax.vehicle_speed(v, wheel)) == pytest.approx(19.77, abs=0.01)
    expected = (0.5 * 1.2 * 2.2 * 0.30 * (0.3 * wheel) ** 2 + 1500 * 9.81 * 0.015) * 0.30
    assert float(dctjax.road_load(v, wheel)) == pytest.approx(expected, rel=1e-12)
    assert float(dctjax.road_load(v, wheel)) == pytest.approx(113.0, abs=1.0)
    graded = dctjax.Vehicle(grade=0.05)
    extra = 1500 * 9.81 * np.sin(0.05) * 0.30
    assert float(dctjax.road_load(graded, wheel) - dctjax.road_load(v, wheel)) == pytest.approx(
        extra
    )
