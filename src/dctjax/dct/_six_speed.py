"""A public six-speed DCT: the figures of MathWorks' open Simscape dual-clutch example
(`mathworks/Simscape-Dual-Clutch`, `Scripts_Data/DCT_Model_PARAM.m`; `shared/notes/
manoeuvres.md`), completed with the paper's Tables 1-3 where the example gives none.

Layout (an estimate, the example's Simscape blocks do not fix it): odd gears 1, 3, 5 on input
shaft 1 (CL1) driving output shaft 1, even gears 2, 4, 6 on input shaft 2 (CL2) driving output
shaft 2, as gears 3 and 4 in the paper's Figure 1; double-acting sleeves S13 (1/3) and S24
(2/4), single sleeves S5 and S6. Both output shafts drive the final drive at the example's
one ratio, 3.7. The example's reverse gear has no published ratio in the notes: not modelled.
"""

from __future__ import annotations

from .._custom_types import Scalar
from .._parameter import FRICTION, Parameters, parameter
from ..components._clutch import WetClutch
from ..components._synchroniser import Synchroniser
from ..components._vehicle import Vehicle
from ._driveline import Driveline
from ._gearbox import Gear, Gearbox, Sleeve, load_gearbox
from ._gearbox_network import paper_gearbox, paper_shafts
from ._params import Params

_MW = "MathWorks Simscape dual-clutch example, DCT_Model_PARAM.m (manoeuvres.md)"
_ODD = "estimate: the paper's 3rd gear on input shaft 1 (Table 3, {}), no wheel data published"
_EVEN = "estimate: the paper's 4th gear on input shaft 2 (Table 3, {}), no wheel data published"


class SixSpeedData(Parameters):
    """The published figures of the six-speed set and the estimates that complete it (SI
    units). `six_speed_gearbox` and `six_speed_parameters` build the model from them."""

    ratio1: Scalar = parameter(3.78, "-", _MW + ": 1st gear")
    ratio2: Scalar = parameter(2.18, "-", _MW + ": 2nd gear")
    ratio3: Scalar = parameter(1.43, "-", _MW + ": 3rd gear")
    ratio4: Scalar = parameter(1.03, "-", _MW + ": 4th gear")
    ratio5: Scalar = parameter(0.935, "-", _MW + ": 5th gear")
    ratio6: Scalar = parameter(0.84, "-", _MW + ": 6th gear")
    final_drive_ratio: Scalar = parameter(3.7, "-", _MW + ": final drive (one, both shafts)")
    vehicle_mass: Scalar = parameter(1600.0, "kg", _MW)
    clutch_outer_radius: Scalar = parameter(
        0.14, "m", "estimate: a 20 mm annulus about the example's 130 mm clutch radius"
    )
    clutch_inner_radius: Scalar = parameter(
        0.12, "m", "estimate: as clutch_outer_radius (effective radius 130.3 mm)"
    )
    clutch_surfaces: Scalar = parameter(4.0, "-", _MW + ": 4 friction surfaces")
    clutch_mu_dynamic: Scalar = parameter(0.30, "-", _MW + ": sliding friction", FRICTION)
    clutch_mu_static: Scalar = parameter(0.31, "-", _MW + ": static friction", FRICTION)
    tyre_inertia: Scalar = parameter(
        0.06,
        "kg m^2",
        "parameters.md s.1: the paper's I13 less (M_V / 2) R_W^2 (67.56 - 67.50)",
    )
    odd_drive_inertia: Scalar = parameter(0.0145, "kg m^2", _ODD.format("I5A"))
    odd_driven_inertia: Scalar = parameter(0.0025, "kg m^2", _ODD.format("I5B"))
    odd_input_stiffness: Scalar = parameter(210000.0, "N m/rad", _ODD.format("K3"))
    odd_loss_damping: Scalar = parameter(0.0044, "N m s/rad", _ODD.format("C3"))
    even_drive_inertia: Scalar = parameter(0.0094, "kg m^2", _EVEN.format("I8A"))
    even_driven_inertia: Scalar = parameter(0.0013, "kg m^2", _EVEN.format("I8B"))
    even_input_stiffness: Scalar = parameter(870000.0, "N m/rad", _EVEN.format("K5"))
    even_loss_damping: Scalar = parameter(0.0052, "N m s/rad", _EVEN.format("C4"))
    hub_inertia: Scalar = parameter(
        0.005, "kg m^2", "estimate: every sleeve and hub as the paper's S2 (Table 3, I9)"
    )


def six_speed_gearbox(data: SixSpeedData | None = None) -> Gearbox:
    """The six-speed gearbox (module docstring) from `data`; the output shafts' stiffnesses,
    pinions and losses are the paper's output shafts 1 and 2 (Table 3: K4, I10A, C5; K6, I10C,
    C6), the engine and wheel sides the paper's (`Driveline`) with the tyres and half vehicles
    of the example's mass at the paper's wheel radius."""
    s = SixSpeedData() if data is None else data
    d0 = Driveline()
    half_vehicle = 0.5 * s.vehicle_mass * Vehicle().wheel_radius ** 2 + s.tyre_inertia
    driveline = Driveline(I13=half_vehicle, I15=half_vehicle)

    def gear(n: int, sleeve: str) -> Gear:
        odd = n % 2 == 1
        return Gear(
            name=str(n),
            ratio=getattr(s, f"ratio{n}"),
            input_shaft=1 if odd else 2,
            output_shaft=1 if odd else 2,
            sleeve=sleeve,
            drive_inertia=s.odd_drive_inertia if odd else s.even_drive_inertia,
            driven_inertia=s.odd_driven_inertia if odd else s.even_driven_inertia,
            input_stiffness=s.odd_input_stiffness if odd else s.even_input_stiffness,
            loss_damping=s.odd_loss_damping if odd else s.even_loss_damping,
        )

    input_shafts, output_shafts = paper_shafts(d0, (s.final_drive_ratio, s.final_drive_ratio))
    return Gearbox(
        name="six-speed",
        driveline=driveline,
        input_shafts=input_shafts,
        output_shafts=output_shafts,
        gears=tuple(gear(n, sl) for n, sl in zip(range(1, 7), SIX_SPEED_SLEEVES, strict=True)),
        sleeves=tuple(
            Sleeve(name=n, hub_inertia=s.hub_inertia, synchroniser=Synchroniser())
            for n in dict.fromkeys(SIX_SPEED_SLEEVES)
        ),
    )


SIX_SPEED_SLEEVES: tuple[str, ...] = ("S13", "S24", "S13", "S24", "S5", "S6")
"""The sleeve of gears 1-6 (double-acting S13 and S24)."""


def six_speed_clutch(data: SixSpeedData | None = None) -> WetClutch:
    """CL1 and CL2 of the six-speed set: the example's surfaces and friction, the paper's
    actuation (parameters.md s.3)."""
    s = SixSpeedData() if data is None else data
    return WetClutch(
        n_surfaces=s.clutch_surfaces,
        r_outer=s.clutch_outer_radius,
        r_inner=s.clutch_inner_radius,
        mu_dynamic=s.clutch_mu_dynamic,
        mu_static=s.clutch_mu_static,
    )


def six_speed_parameters(data: SixSpeedData | None = None) -> Params:
    """The component parameters of the six-speed set: the example's vehicle mass and clutches,
    the paper's engine map, road load coefficients and synchroniser; its `driveline` is that
    of `six_speed_gearbox` (engine and wheel sides)."""
    s = SixSpeedData() if data is None else data
    clutch = six_speed_clutch(s)
    return Params(
        driveline=six_speed_gearbox(s).driveline,
        vehicle=Vehicle(mass=s.vehicle_mass),
        clutch1=clutch,
        clutch2=clutch,
    )


GEARBOXES = {"paper": paper_gearbox, "six-speed": six_speed_gearbox}
"""Named gearboxes (`named_gearbox`, `dctjax modes --gearbox NAME`)."""


def named_gearbox(name: str) -> Gearbox:
    """The gearbox called `name` (`GEARBOXES`), or the TOML file `name` (ending in .toml,
    `load_gearbox`); ValueError listing the names."""
    if name.endswith(".toml"):
        return load_gearbox(name)
    if name not in GEARBOXES:
        raise ValueError(
            f"gearbox: allowed names {sorted(GEARBOXES)} or a .toml file, got {name!r}"
        )
    return GEARBOXES[name]()
