"""Driveline parameters: the inertias, stiffnesses and dampings of Table 3, the ratios of Table 2,
and the structural damping of the engine-side and gearbox shafts that Table 3 leaves out."""

from __future__ import annotations

import math

from .._custom_types import Scalar
from .._parameter import NONNEGATIVE, Parameters, parameter


class Driveline(Parameters):
    """Lumped torsional driveline of the paper (Figure 1, Tables 2-3).

    Inertias in kg m^2, stiffnesses in N m/rad, dampings in N m s/rad, ratios dimensionless.
    Every field is a float64 scalar JAX array, so any of them can be differentiated or batched.
    Built with the paper's values by default; e.g. `Driveline(K9=25e3)` changes one of them.

    **Structural damping** (a modelling decision, parameters.md section 8): Table 3 damps
    nothing across the shafts of the engine side and the gearbox, so their modes (87 Hz to
    2 kHz) ring almost undamped (zeta 1e-4 to 5e-3) and set off clutch stick-slip that the paper
    does not show. Every spring K1-K7 gets a damper `beta K_i` in parallel (stiffness
    proportional, `beta = 2 shaft_damping_ratio / (2 pi shaft_damping_frequency)`), so that a
    mode of frequency f above the reference, with its strain energy in these shafts, has a
    damping ratio of at least `shaft_damping_ratio * f / shaft_damping_frequency`. The
    half-shafts and tyres (K8-K11), which carry the 2-7 Hz shuffle, keep Table 3's values.
    `shaft_damping_ratio = 0` is Table 3 alone (`paper_exact`).

    Raises `ValueError` naming the field for inertia, stiffness or ratio <= 0, negative damping,
    NaN/inf or a non-scalar value.
    """

    I1: Scalar = parameter(0.4, "kg m^2", "paper Table 3", doc="engine")
    I2: Scalar = parameter(0.2, "kg m^2", "paper Table 3", doc="flywheel")
    I3: Scalar = parameter(0.2, "kg m^2", "paper Table 3", doc="clutch drum")
    I4: Scalar = parameter(0.0072, "kg m^2", "paper Table 3", doc="CL1 (clutch 1 plates)")
    I5A: Scalar = parameter(
        0.0145, "kg m^2", "paper Table 3", doc="gear 1 (3rd-gear wheel on input shaft 1)"
    )
    I5B: Scalar = parameter(0.0025, "kg m^2", "paper Table 3", doc="pinion 1")
    I6: Scalar = parameter(0.005, "kg m^2", "paper Table 3", doc="synchroniser S1")
    I7: Scalar = parameter(0.0125, "kg m^2", "paper Table 3", doc="CL2 (clutch 2 plates)")
    I8A: Scalar = parameter(
        0.0094, "kg m^2", "paper Table 3", doc="gear 2 (4th-gear wheel on input shaft 2)"
    )
    I8B: Scalar = parameter(0.0013, "kg m^2", "paper Table 3", doc="pinion 2")
    I9: Scalar = parameter(0.005, "kg m^2", "paper Table 3", doc="synchroniser S2 (sleeve and hub)")
    I10A: Scalar = parameter(0.0028, "kg m^2", "paper Table 3", doc="final drive 1")
    I10B: Scalar = parameter(0.00094, "kg m^2", "paper Table 3", doc="final drive 2")
    I10C: Scalar = parameter(0.16, "kg m^2", "paper Table 3", doc="final drive 3")
    I11: Scalar = parameter(1.0, "kg m^2", "paper Table 3", doc="differential")
    I12: Scalar = parameter(1.2, "kg m^2", "paper Table 3", doc="wheel hub 1")
    I13: Scalar = parameter(67.56, "kg m^2", "paper Table 3", doc="tyre and half vehicle 1")
    I14: Scalar = parameter(1.2, "kg m^2", "paper Table 3", doc="wheel hub 2")
    I15: Scalar = parameter(67.56, "kg m^2", "paper Table 3", doc="tyre and half vehicle 2")

    K1: Scalar = parameter(94250.0, "N m/rad", "paper Table 3", doc="engine - flywheel (eqs 1-2)")
    K2: Scalar = parameter(
        200000.0, "N m/rad", "paper Table 3", doc="flywheel - clutch drum (eqs 2-3)"
    )
    K3: Scalar = parameter(
        210000.0, "N m/rad", "paper Table 3", doc="CL1 plates - gear 1, input shaft 1 (eqs 3-4, 17)"
    )
    K4: Scalar = parameter(
        560000.0,
        "N m/rad",
        "paper Table 3",
        doc="gear 1/pinion 1 - final drive, output shaft 1 (eqs 4, 8)",
    )
    K5: Scalar = parameter(
        870000.0, "N m/rad", "paper Table 3", doc="CL2 plates - gear 2, input shaft 2 (eqs 5-6)"
    )
    K6: Scalar = parameter(
        470000.0, "N m/rad", "paper Table 3", doc="S2 - final drive, output shaft 2 (eqs 7-8)"
    )
    K7: Scalar = parameter(
        488000.0, "N m/rad", "paper Table 3", doc="final drive - differential (eqs 8-9)"
    )
    K8: Scalar = parameter(
        49000.0,
        "N m/rad",
        "paper Table 3",
        doc="differential - wheel hub 1, half-shaft 1 (eqs 9-10)",
    )
    K9: Scalar = parameter(
        20000.0, "N m/rad", "paper Table 3", doc="wheel hub 1 - tyre/half vehicle 1 (eqs 10-11)"
    )
    K10: Scalar = parameter(
        49000.0,
        "N m/rad",
        "paper Table 3",
        doc="differential - wheel hub 2, half-shaft 2 (eqs 9, 12)",
    )
    K11: Scalar = parameter(
        20000.0, "N m/rad", "paper Table 3", doc="wheel hub 2 - tyre/half vehicle 2 (eqs 12-13)"
    )

    C1: Scalar = parameter(
        2.0, "N m s/rad", "paper Table 3", NONNEGATIVE, doc="flywheel - drum (eqs 2-3)"
    )
    C2: Scalar = parameter(
        0.049,
        "N m s/rad",
        "paper Table 3",
        NONNEGATIVE,
        doc="viscous drag between the clutch packs, CL1 plates - CL2 plates (eqs 3, 5, 17)",
    )
    C3: Scalar = parameter(
        0.0044,
        "N m s/rad",
        "paper Table 3",
        NONNEGATIVE,
        doc="gear 1 to ground, gear losses (eq 4)",
    )
    C4: Scalar = parameter(
        0.0052,
        "N m s/rad",
        "paper Table 3",
        NONNEGATIVE,
        doc="gear 2 to ground, gear losses (eq 6)",
    )
    C5: Scalar = parameter(
        0.01,
        "N m s/rad",
        "paper Table 3",
        NONNEGATIVE,
        doc="final drive to ground, with C6 as (gamma3 C5 + gamma4 C6) (eq 8)",
    )
    C6: Scalar = parameter(
        0.023, "N m s/rad", "paper Table 3", NONNEGATIVE, doc="final drive to ground (eq 8)"
    )
    C7: Scalar = parameter(
        10.0, "N m s/rad", "paper Table 3", NONNEGATIVE, doc="final drive - differential (eqs 8-9)"
    )
    C8: Scalar = parameter(
        0.1,
        "N m s/rad",
        "paper Table 3",
        NONNEGATIVE,
        doc="listed in Table 3 but used in none of eqs 1-20; kept, unused",
    )
    C9: Scalar = parameter(
        40.0,
        "N m s/rad",
        "paper Table 3",
        NONNEGATIVE,
        doc="wheel hub 1 - tyre/half vehicle 1 (eqs 10-11)",
    )
    C10: Scalar = parameter(
        40.0,
        "N m s/rad",
        "paper Table 3",
        NONNEGATIVE,
        doc="wheel hub 2 - tyre/half vehicle 2 (eqs 12-13)",
    )

    shaft_damping_ratio: Scalar = parameter(
        0.02,
        "-",
        "parameters.md s.8 (estimate: damping ratio of geared shafts, 1-5 % usual in "
        "driveline models; the low end) at shaft_damping_frequency",
        (0.0, 1.0, True),
        doc="structural damping of K1-K7, stiffness proportional",
    )
    shaft_damping_frequency: Scalar = parameter(
        100.0,
        "Hz",
        "estimate: the top of the paper's band of interest (3-100 Hz), so every "
        "mode above it gets at least shaft_damping_ratio",
        doc="reference frequency of the structural damping",
    )

    gamma1: Scalar = parameter(1.45, "-", "paper Table 2", doc="third gear")
    gamma2: Scalar = parameter(1.08, "-", "paper Table 2", doc="fourth gear")
    gamma3: Scalar = parameter(3.14, "-", "paper Table 2", doc="final drive 1")
    gamma4: Scalar = parameter(3.14, "-", "paper Table 2", doc="final drive 2")

    @property
    def shaft_damping_beta(self) -> Scalar:
        """s: stiffness-proportional factor of the structural dampers, `C_Ki = beta K_i`."""
        return 2.0 * self.shaft_damping_ratio / (2.0 * math.pi * self.shaft_damping_frequency)


STRUCTURALLY_DAMPED: tuple[str, ...] = ("K1", "K2", "K3", "K4", "K5", "K6", "K7")
"""Springs that carry a structural damper `beta K_i` in parallel (`Driveline`)."""
