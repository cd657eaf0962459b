"""Wet multi-plate clutches (paper eq. 22) and their hydraulic actuation.

Actuation is a first-order lag from the pressure command to the clutch pressure (parameters.md
section 3: the paper treats pressures as control signals, Fig. 5). Piston fill to the kiss point
is expressed through the return spring: the clamp force is `A_p p - F_RS(X0)` once the pressure
exceeds the kiss-point pressure `p_kiss = F_RS(X0) / A_p` (the piston has travelled X >= X0), and
0 below it (eq. 22, line 1). That onset is the one switch smoothed here: a softplus of width
`contact_smoothing` (bar), which converges to the sharp onset as the width goes to 0.
"""

from __future__ import annotations

import abc

import jax
import jax.numpy as jnp

from .._custom_types import Scalar
from .._parameter import FRICTION, Parameters, check_declared, check_value, parameter

_P3 = "parameters.md s.3"
BAR = 1.0e5  # Pa


class AbstractClutch(Parameters):
    """What a powertrain asks of a friction clutch: its sliding torque and static capacity at a
    clutch pressure, and how that pressure follows its command."""

    @abc.abstractmethod
    def dynamic_torque(self, pressure) -> Scalar:
        """Sliding torque (N m, >= 0) at `pressure` (bar)."""

    @abc.abstractmethod
    def static_torque(self, pressure) -> Scalar:
        """Static capacity (N m, >= the sliding torque) at `pressure` (bar)."""

    @abc.abstractmethod
    def pressure_rate(self, pressure, command) -> Scalar:
        """d(pressure)/dt (bar/s) at `pressure` under `command` (bar)."""


class WetClutch(AbstractClutch):
    """One wet clutch pack (CL1 or CL2; the paper uses one formula for both), eq. 22.

    Friction coefficients are in (0, 1] (`_parameter.FRICTION`, an estimate) with
    `mu_static >= mu_dynamic`.
    """

    n_surfaces: Scalar = parameter(8.0, "-", _P3 + " (typical wet DCT pack; low)")
    r_outer: Scalar = parameter(0.095, "m", _P3 + " (typical; low)")
    r_inner: Scalar = parameter(0.075, "m", _P3 + " (typical; low)")
    mu_dynamic: Scalar = parameter(0.12, "-", _P3 + " (paper-based lining in ATF; low)", FRICTION)
    mu_static: Scalar = parameter(0.14, "-", _P3 + " (mu_S/mu_D ~ 1.17; low)", FRICTION)
    piston_area: Scalar = parameter(6.0e-3, "m^2", _P3 + " (typical annular piston; low)")
    return_spring_force: Scalar = parameter(700.0, "N", _P3 + " (F_RS at X0; low)")
    pressure_lag: Scalar = parameter(0.010, "s", _P3 + " (first-order lag tau ~ 10 ms; low)")
    contact_smoothing: Scalar = parameter(
        0.02,
        "bar",
        "estimate: width of the smoothed kiss-point onset; 2 % of p_kiss, well "
        "below the pressure steps of the schedule",
    )

    def __check_init__(self):
        check_declared(self)  # each field's type and range before the checks across fields
        if isinstance(self.r_inner, jax.core.Tracer):
            return
        check_value(
            "WetClutch.r_inner", self.r_inner, (0.0, float(self.r_outer) * (1 - 1e-9), False), ()
        )
        check_value(
            "WetClutch.mu_static", self.mu_static, (float(self.mu_dynamic), float("inf"), True), ()
        )

    def dynamic_torque(self, pressure) -> Scalar:
        return dynamic_torque(self, pressure)

    def static_torque(self, pressure) -> Scalar:
        return static_torque(self, pressure)

    def pressure_rate(self, pressure, command) -> Scalar:
        return pressure_rate(self, pressure, command)


def mean_radius(c: WetClutch) -> Scalar:
    """R_m = (2/3)(r_O^3 - r_I^3)/(r_O^2 - r_I^2), m (eq. 22, Vasca et al.)."""
    return (2.0 / 3.0) * (c.r_outer**3 - c.r_inner**3) / (c.r_outer**2 - c.r_inner**2)


def kiss_pressure(c: WetClutch) -> Scalar:
    """Pressure (bar) at which the plates touch (X = X0): F_RS(X0) / A_p."""
    return c.return_spring_force / (c.piston_area * BAR)


def clamp_force(c: WetClutch, pressure) -> Scalar:
    """Clamp force F_A (N) at clutch `pressure` (bar): A_p (p - p_kiss), smoothed at p_kiss."""
    s = c.contact_smoothing
    return c.piston_area * BAR * s * jax.nn.softplus((pressure - kiss_pressure(c)) / s)


def dynamic_torque(c: WetClutch, pressure) -> Scalar:
    """Sliding torque n mu_D R_m F_A (N m), eq. 22 line 2."""
    return c.n_surfaces * c.mu_dynamic * mean_radius(c) * clamp_force(c, pressure)


def static_torque(c: WetClutch, pressure) -> Scalar:
    """Static capacity T_C,S = n mu_S R_m F_A (N m), eq. 22 line 4."""
    return c.n_surfaces * c.mu_static * mean_radius(c) * clamp_force(c, pressure)


def pressure_for_static_torque(c: WetClutch, torque) -> Scalar:
    """Pressure (bar) at which the static capacity is `torque` (N m): the inverse of
    `static_torque`, smoothed onset included (torque > 0)."""
    force = torque / (c.n_surfaces * c.mu_static * mean_radius(c))
    s = c.contact_smoothing
    # softplus^-1(u) = log(expm1(u)), written stably for large u.
    u = force / (c.piston_area * BAR * s)
    return kiss_pressure(c) + s * (u + jnp.log(-jnp.expm1(-u)))


def pressure_rate(c: WetClutch, pressure, command) -> Scalar:
    """d(pressure)/dt (bar/s) of the first-order actuation lag."""
    return (jnp.clip(command, 0.0, None) - pressure) / c.pressure_lag
