"""Vehicle and road load, eq. 21."""

from __future__ import annotations

import math

import jax.numpy as jnp

from .._custom_types import Scalar
from .._parameter import NONNEGATIVE, Parameters, parameter

_P1 = "parameters.md s.1"


class Vehicle(Parameters):
    """Vehicle data of the road load, eq. 21 (SI units)."""

    mass: Scalar = parameter(1500.0, "kg", _P1 + " (derived from I13 = I15 = 67.56 kg m^2)")
    wheel_radius: Scalar = parameter(0.30, "m", _P1 + " (derived, as mass)")
    frontal_area: Scalar = parameter(2.2, "m^2", _P1 + " (typical C/D-segment car; low)")
    drag_coefficient: Scalar = parameter(0.30, "-", _P1 + " (typical saloon; low)", NONNEGATIVE)
    rolling_resistance: Scalar = parameter(0.015, "-", _P1 + " (passenger tyres; low)", NONNEGATIVE)
    air_density: Scalar = parameter(1.2, "kg/m^3", _P1 + " (standard atmosphere)", NONNEGATIVE)
    gravity: Scalar = parameter(9.81, "m/s^2", _P1)
    grade: Scalar = parameter(
        0.0,
        "rad",
        _P1 + " (level road; not stated in the paper)",
        (-math.pi / 2, math.pi / 2, True),
    )
    rolling_speed_scale: Scalar = parameter(
        0.1,
        "m/s",
        "estimate: rolling resistance fades as tanh(V / scale) at standstill instead "
        "of pushing the car backwards; tanh(200) = 1 at the paper's 20 m/s, so eq. 21 is unchanged",
    )


def vehicle_speed(vehicle: Vehicle, wheel_speed) -> Scalar:
    """Vehicle speed V = R_W * wheel speed (m/s), eq. 21."""
    return vehicle.wheel_radius * wheel_speed


def road_load(vehicle: Vehicle, wheel_speed) -> Scalar:
    """Vehicle resistance torque T_V at the wheels (N m), eq. 21.

    T_V = (M g sin(phi) + rho A C_D V|V| / 2 + M g C_T tanh(V / v_s)) R_W, with V = R_W * wheel
    speed. V|V| and the tanh make the drag and rolling terms oppose motion in either direction;
    for V > 0 at road speeds this is the paper's eq. 21.
    """
    v = vehicle_speed(vehicle, wheel_speed)
    grade = vehicle.mass * vehicle.gravity * jnp.sin(vehicle.grade)
    aero = (
        0.5 * vehicle.air_density * vehicle.frontal_area * vehicle.drag_coefficient * v * jnp.abs(v)
    )
    rolling = (
        vehicle.mass
        * vehicle.gravity
        * vehicle.rolling_resistance
        * jnp.tanh(v / vehicle.rolling_speed_scale)
    )
    return (grade + aero + rolling) * vehicle.wheel_radius  # eq. 21
