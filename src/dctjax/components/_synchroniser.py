"""The S2 synchroniser (paper eqs 26-29, Table 1) and its double-acting hydraulic actuator.

Engagement is a sequence of *stages* (parameters.md section 5, after Walker and Zhang 2012):

| stage | sleeve travel x | torque between gear 2 and the S2 hub |
|---|---|---|
| 0 first free fly | 0 -> X_S0 | viscous cone drag, eq. 26 line 1 |
| 1 speed synchronisation | held at X_S0 by the ring chamfers | cone friction f_C F R_C / sin(alpha), eq. 26 line 2 |
| 2 ring unblocking | X_S0 -> X_S0 + dX_R | ring chamfer torque T_I(F) of eq. 29 turns ring and gear back |
| 3 second free fly | -> the dog-tooth roof | viscous cone drag |
| 4 indexing | on a dog chamfer face | T_I(F) of eq. 29, sign from the contact flank and x' |
| 5 locked | dog teeth engaged | S2 is a lock (exact constraint), the paper's State 2 |

The stage changes are events of the hybrid engine: the sleeve reaching the ring (0 -> 1), the
cone slip reaching zero with the stuck cone able to hold (1 -> 2: unblocking starts), the
sleeve past the ring chamfer (2 -> 3), the sleeve meeting the dog-tooth roof (3 -> 4), the
sleeve tip crossing the roof apex (4 -> 4 on the other flank) and the sleeve entering the tooth
gap (4 -> 5, a momentum-conserving lock: the "impulse at the completion of indexing").

**Chamber and sleeve.** Chamber A (the engaging side) is fed from the supply through an on/off
solenoid whose delivered pressure rises with a first-order lag `solenoid_time`; chamber B
exhausts to tank. The fluid is taken as incompressible (the quasi-steady limit): with the
section 5 values the chamber compliance time `V_0 / (beta_e dQ/dp)` is about 5 us, and keeping
it would put a 1e5 1/s eigenvalue into the vector field for no visible effect. The orifices then
set the chamber pressures from the sleeve speed, `p_A = p_supply - k x'|x'|` and
`p_B = p_T + k x'|x'|` with `k = rho/2 (A_S / (C_d a_o))^2` (sharp-edged orifices), so the
pressure drops while the sleeve moves and rises at once when it is blocked, and B shows the
back-pressure (Figure 4(b)); the free-fly speed is `sqrt(p_s / 2k)` = 0.25 m/s (parameters.md
section 5). The sleeve force is `F = (p_A - p_B) A_S - c_S x'`.

**Kinematic stages.** While the sleeve rides a chamfer (stages 2 and 4) its axial motion is
slaved to the relative rotation of gear and hub, `x' = R_I psi' / tan(beta)` (chamfer
kinematics), and the chamfer turns the sleeve force into the torque T_I of eq. 29. The sleeve's
own inertia on the chamfer, `m_S (R_I / tan beta)^2 = 4.7e-4 kg m^2`, is 2 % of the gear side
(0.027 kg m^2) and is neglected there.

**Alignment.** `Scenario.chamfer_alignment` is the angle (rad) of a sleeve tooth from the apex
of the dog-tooth roof at the end of ring unblocking; from there it turns with the relative rotation
psi = theta8A / gamma2 - theta9 of gear and hub, so the contact flank at indexing follows from
the dynamics and a Monte-Carlo over alignment is a `vmap` over one float.

**Chamfer torque.** Eq. 29 is applied as a driving torque `T_I` (a source of the network on the
S2 relative rotation, its work `work_T_I` is the work the sleeve force does on the rotations)
plus a Coulomb friction band on S2 (`chamfer_torque_parts`), so a chamfer that can hold the
sleeve against the drag sticks (an exact lock) instead of chattering.

**Energy.** The torsional network's account holds the chamfer work, the cone friction and drag
(`dissipated_S2`) and the lock impulse. The sleeve and the fluid are outside that account.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .._custom_types import Scalar
from .._parameter import (
    COEFFICIENT,
    FRICTION,
    FRICTION_NONNEGATIVE,
    NONNEGATIVE,
    Parameters,
    check_declared,
    check_value,
    parameter,
)

_T1 = "paper Table 1"
_P5 = "parameters.md s.5"
BAR = 1.0e5  # Pa

FREE_FLY, SPEED_SYNC, RING_UNBLOCK, SECOND_FREE_FLY, INDEXING, LOCKED = range(6)
STAGE_NAMES: tuple[str, ...] = (
    "first free fly",
    "speed synchronisation",
    "ring unblocking",
    "second free fly",
    "indexing",
    "locked",
    "released",
)
RELEASED = 6
"""Stage after a release: the sleeve, pulled back (a negative solenoid command, the double-acting
cylinder's other chamber), has left the dog teeth; the coupling is open with the free gear's
cone drag (eq. 26 line 1), and the sleeve travels back to the neutral stop at x = 0. A released
sleeve is not engaged again in the same run. The friction of loaded dog teeth, which holds a
sleeve against the pull, is not modelled: a controller releases a gear once its shaft's clutch
is open, when the teeth carry only the free line's drag."""


class Synchroniser(Parameters):
    """S2 cone synchroniser, chamfers, sleeve and hydraulic actuator (SI units; pressures bar).

    Friction coefficients are in (0, 1] (`_parameter.FRICTION`, an estimate; the chamfer's may
    be 0), the discharge coefficient in (0, 1] (`_parameter.COEFFICIENT`).
    """

    cone_friction: Scalar = parameter(0.12, "-", _T1 + " (f_C)", FRICTION)
    cone_static_friction: Scalar = parameter(
        0.14, "-", _P5 + " (f_C,S; brass/oil ratio ~1.17; low)", FRICTION
    )
    cone_radius: Scalar = parameter(0.0475, "m", _T1 + " (R_C)")
    cone_angle: Scalar = parameter(7.0, "deg", _T1 + " (alpha)", (0.0, 90.0, False))
    chamfer_friction: Scalar = parameter(0.04, "-", _T1 + " (mu_I)", FRICTION_NONNEGATIVE)
    chamfer_radius: Scalar = parameter(0.060, "m", _T1 + " (R_I)")
    chamfer_angle: Scalar = parameter(
        65.0, "deg", _T1 + " (beta; ring and dog chamfers)", (0.0, 90.0, False)
    )
    viscosity: Scalar = parameter(0.010, "Pa s", _P5 + " (ATF near 80 C; low)")
    cone_gap: Scalar = parameter(1.0e-4, "m", _P5 + " (cone separation h; low)")
    cone_half_width: Scalar = parameter(4.0e-3, "m", _P5 + " (half cone generatrix b; low)")
    n_chamfers: Scalar = parameter(40.0, "-", _P5 + " (N_C, pitch 9 deg; low)")
    sleeve_mass: Scalar = parameter(0.6, "kg", _P5 + " (sleeve + fork + piston; low)")
    sleeve_damping: Scalar = parameter(100.0, "N s/m", _P5 + " (c_S; low)", NONNEGATIVE)
    ring_contact: Scalar = parameter(3.0e-3, "m", _P5 + " (X_S0; low)")
    ring_chamfer_depth: Scalar = parameter(1.0e-3, "m", _P5 + " (dX_R; low)")
    dog_contact: Scalar = parameter(6.0e-3, "m", _P5 + " (X_S2; low)")
    dog_chamfer_depth: Scalar = parameter(1.1e-3, "m", _P5 + " (dX_I; low)")
    full_travel: Scalar = parameter(9.0e-3, "m", _P5 + " (X_S,max end stop; low)")
    stop_stiffness: Scalar = parameter(1.0e7, "N/m", _P5 + " (end-stop contact k_c; low)")
    stop_damping: Scalar = parameter(
        1.0e3, "N s/m", _P5 + " (end-stop contact c_c; low)", NONNEGATIVE
    )
    supply_pressure: Scalar = parameter(20.0, "bar", _P5 + " (p_s; low)")
    tank_pressure: Scalar = parameter(0.0, "bar", _P5 + " (p_T, gauge)", NONNEGATIVE)
    piston_area: Scalar = parameter(
        2.25e-4, "m^2", _P5 + " (A_S; calibrated there to 60 ms speed sync)"
    )
    solenoid_time: Scalar = parameter(2.0e-3, "s", _P5 + " (tau_sol; low)")
    orifice_diameter: Scalar = parameter(1.5e-3, "m", _P5 + " (d_o; low)")
    discharge_coefficient: Scalar = parameter(0.65, "-", _P5 + " (C_d, sharp edged)", COEFFICIENT)
    fluid_density: Scalar = parameter(850.0, "kg/m^3", _P5 + " (ATF)")
    stop_smoothing: Scalar = parameter(
        1.0e-5, "m", "estimate: softplus width of the end-stop contact (1 % of the travel left)"
    )

    def __check_init__(self):
        check_declared(self)  # each field's type and range before the checks across fields
        if isinstance(self.n_chamfers, jax.core.Tracer):
            return
        order = [
            ("ring_contact", self.ring_contact),
            ("ring_contact + ring_chamfer_depth", self.ring_contact + self.ring_chamfer_depth),
            ("dog_contact", self.dog_contact),
            ("dog_contact + dog_chamfer_depth", self.dog_contact + self.dog_chamfer_depth),
            ("full_travel", self.full_travel),
        ]
        for (a, va), (b, vb) in zip(order[:-1], order[1:], strict=True):
            if not float(va) < float(vb):
                raise ValueError(
                    f"Synchroniser: sleeve travel out of order, {a} = {float(va):g} m "
                    f"must be < {b} = {float(vb):g} m"
                )
        check_value(
            "Synchroniser.cone_static_friction",
            self.cone_static_friction,
            (float(self.cone_friction), math.inf, True),
            (),
        )
        if float(self.chamfer_friction) * math.tan(math.radians(float(self.chamfer_angle))) >= 1:
            raise ValueError(
                "Synchroniser.chamfer_friction: mu_I tan(beta) must be < 1 (the "
                "chamfer self-locks otherwise)"
            )


def _rad(deg):
    return deg * (jnp.pi / 180.0)


def pitch(s: Synchroniser) -> Scalar:
    """Angular pitch of the sleeve teeth, 2 pi / N_C (rad)."""
    return 2.0 * jnp.pi / s.n_chamfers


def cone_drag_coefficient(s: Synchroniser) -> Scalar:
    """4 pi mu R_C^3 b / h (N m s/rad), eq. 26 line 1: the open cone's viscous torque per slip."""
    return 4.0 * jnp.pi * s.viscosity * s.cone_radius**3 * s.cone_half_width / s.cone_gap


def cone_torque(s: Synchroniser, force) -> Scalar:
    """Energised cone torque f_C F R_C / sin(alpha) (N m), eq. 26 line 2; `force` N."""
    return s.cone_friction * force * s.cone_radius / jnp.sin(_rad(s.cone_angle))


def cone_static_torque(s: Synchroniser, force) -> Scalar:
    """Static cone capacity f_C,S F R_C / sin(alpha) (N m), eq. 26 line 4."""
    return s.cone_static_friction * force * s.cone_radius / jnp.sin(_rad(s.cone_angle))


def _chamfer_factors(s: Synchroniser):
    """eq. 29's factors: (1 - mu tan b)/(mu + tan b) advancing, (1 + mu tan b)/(tan b - mu)
    receding."""
    tb = jnp.tan(_rad(s.chamfer_angle))
    mu = s.chamfer_friction
    return (1.0 - mu * tb) / (mu + tb), (1.0 + mu * tb) / (tb - mu)


def indexing_torque(s: Synchroniser, force, flank, sleeve_direction) -> Scalar:
    """Chamfer torque T_I (N m) of eq. 29 for sleeve force `force` (N).

    `flank` is the contact flank lambda (+1/-1), `sleeve_direction` the sign of x' (+1/-1).
    Friction on the chamfer opposes the sliding: it reduces the torque while the sleeve
    advances and increases it while the sleeve is pushed back.
    """
    advancing, receding = _chamfer_factors(s)  # eq. 29 lines 1, 3 and 2, 4
    factor = jnp.where(sleeve_direction >= 0, advancing, receding)
    return flank * force * s.chamfer_radius * factor


def chamfer_lead(s: Synchroniser) -> Scalar:
    """R_I / tan(beta) (m/rad): sleeve travel per radian of relative rotation on a chamfer."""
    return s.chamfer_radius / jnp.tan(_rad(s.chamfer_angle))


def chamfer_torque_parts(s: Synchroniser, force) -> tuple[Scalar, Scalar]:
    """eq. 29 split into a driving and a friction part (N m) for sleeve force `force` (N):
    `mean = F R_I (a + r) / 2` and `half = F R_I (r - a) / 2`, with `a`, `r` the advancing and
    receding factors of eq. 29. The chamfer torque is `lambda (mean - half)` while the sleeve
    advances and `lambda (mean + half)` while it is pushed back (`indexing_torque`), so `half`
    is a Coulomb friction on the relative rotation: the chamfer holds the sleeve (stick) while
    the torque it must carry stays within `mean +- half`.
    """
    advancing, receding = _chamfer_factors(s)
    scale = force * s.chamfer_radius
    return 0.5 * scale * (advancing + receding), 0.5 * scale * (receding - advancing)


def roof_half_width(s: Synchroniser) -> Scalar:
    """Half angular width (rad) of a dog-tooth roof: the rotation that takes the sleeve tip from
    the apex down a chamfer face to the tooth gap, dX_I tan(beta) / R_I."""
    return s.dog_chamfer_depth / chamfer_lead(s)


def orifice_coefficient(s: Synchroniser) -> Scalar:
    """k = rho/2 (A_S / (C_d a_o))^2 (Pa s^2/m^2): pressure drop across an orifice per (x')^2."""
    area = 0.25 * jnp.pi * s.orifice_diameter**2
    return 0.5 * s.fluid_density * (s.piston_area / (s.discharge_coefficient * area)) ** 2


def chamber_pressures(s: Synchroniser, x_dot, valve) -> tuple[Scalar, Scalar]:
    """Chamber pressures (p_A, p_B) in bar for sleeve speed `x_dot` (m/s) and solenoid
    opening `valve` (0..1; the fraction of supply pressure it delivers), quasi-steady flow.

    A negative `valve` (-1..0, a release) supplies chamber B instead, which pulls the sleeve
    back; chamber A then drains to tank through the orifice."""
    drop = orifice_coefficient(s) * x_dot * jnp.abs(x_dot) / BAR
    p_a = s.tank_pressure + valve * (s.supply_pressure - s.tank_pressure) - drop
    p_b = s.tank_pressure + drop
    # `where`, not a max: for valve >= 0 the pressures and their derivatives are the
    # engagement's as before, bit for bit.
    release = valve < 0
    p_a = jnp.where(release, s.tank_pressure - drop, p_a)
    p_b = jnp.where(
        release, s.tank_pressure - valve * (s.supply_pressure - s.tank_pressure) + drop, p_b
    )
    return p_a, p_b


def sleeve_force(s: Synchroniser, x_dot, valve) -> Scalar:
    """F = (p_A - p_B) A_S - c_S x' (N) at sleeve speed `x_dot` (m/s)."""
    p_a, p_b = chamber_pressures(s, x_dot, valve)
    return (p_a - p_b) * BAR * s.piston_area - s.sleeve_damping * x_dot


def end_stop_force(s: Synchroniser, x, v) -> Scalar:
    """Contact force (N, negative pushes back) of the end stop at `full_travel`."""
    w = s.stop_smoothing
    pen = (x - s.full_travel) / w
    return -(s.stop_stiffness * w * jax.nn.softplus(pen) + s.stop_damping * jax.nn.sigmoid(pen) * v)


def neutral_stop_force(s: Synchroniser, x, v) -> Scalar:
    """Contact force (N, positive pushes forward) of the neutral stop at x = 0, the end stop's
    mirror (same stiffness, damping and smoothing); acts only on a released sleeve."""
    w = s.stop_smoothing
    pen = -x / w
    return s.stop_stiffness * w * jax.nn.softplus(pen) - s.stop_damping * jax.nn.sigmoid(pen) * v


def wrap_alignment(s: Synchroniser, phi) -> Scalar:
    """`phi` (rad) wrapped to one pitch, [-pitch/2, pitch/2): angle from the nearest roof apex."""
    p = pitch(s)
    return jnp.mod(phi + 0.5 * p, p) - 0.5 * p
