"""A `Gearbox` as a `hybrid` network, its lock sets from the engaged configuration, and the
paper's layout as one gearbox (`paper_gearbox`).

Coordinates (rad, rad/s), in this order: `engine`, `flywheel`, `drum` (the clutch drum); for
input shaft 1 then 2, its clutch `plates1`/`plates2` and one coordinate per gear on it,
`gear:NAME` (drive wheel, loose wheel and idler lumped through the mesh ratios, eqs 4 and 6);
`hub1`, `hub2` (an output shaft's synchroniser hubs; absent for a shaft whose one gear is
always engaged, which is then lumped on that gear as the paper lumps S1, eq. 4);
`final_drive` (eq. 8), `differential`, `wheel_hub1`, `tyre1`, `wheel_hub2`, `tyre2`
(eqs 9-13).

Elements, in this order (the paper's names for its configuration in brackets):

- springs `K1`, `K2`; for k = 1, 2: `K_in:NAME` from plates k to each gear of input shaft k
  (K3, K5), then `K_out:k` from hub k (or the always-engaged gear) to the final drive at the
  final-drive ratio (K4, K6); `K7`-`K11`;
- dampers `C1`, `C2` (drag between the clutch packs), `C_loss:NAME` for each gear (C3, C4),
  `C_fd:k` (final-drive losses, ratio * C as eq. 8 prints; C5, C6), `C7`, `C9`, `C10`, and the
  structural dampers `CK1`, `CK2`, `CK_in:NAME`, `CK_out:k`, `CK7` (`Driveline`);
- sources `T_E`, `T_V` (half on each tyre, eqs 11, 13), `T_I:NAME` for each synchronised gear
  (chamfer drive, eq. 29; the paper's `T_I`);
- couplings `CL1`, `CL2` (drum to plates) and one per synchronised gear (loose wheel to hub,
  eq. 28): named after its sleeve when the sleeve serves that gear alone (`S2`), else
  `SLEEVE:NAME`. Locking it eliminates the hub if no other synchronised gear is on that output
  shaft, else the gear's coordinate.

`lock_flags(gearbox, clutches, engaged)` turns a configuration (locked clutches, engaged
gears) into the couplings' lock flags after the interlock check (`Gearbox.check_engagement`):
the DOF is the number of coordinates less the locks, whatever the configuration.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..components._synchroniser import Synchroniser
from ..hybrid import Network, NetworkBuilder
from ._driveline import Driveline
from ._gearbox import CLUTCHES, Gear, Gearbox, InputShaft, OutputShaft, Sleeve

ENGINE_SIDE: tuple[str, ...] = ("engine", "flywheel", "drum")
WHEEL_SIDE: tuple[str, ...] = (
    "final_drive",
    "differential",
    "wheel_hub1",
    "tyre1",
    "wheel_hub2",
    "tyre2",
)


def gear_coordinate(name: str) -> str:
    """Name of gear `name`'s coordinate."""
    return f"gear:{name}"


def _has_hub(gb: Gearbox, shaft: int) -> bool:
    return any(gb.gear(n).output_shaft == shaft for n in gb.synchronised)


def coupling_name(gb: Gearbox, gear: str) -> str:
    """Name of the coupling (dog clutch and cone) that engages the synchronised gear `gear`."""
    g = gb.gear(gear)
    if not g.sleeve:
        raise ValueError(f"gear {gear}: always engaged, it has no synchroniser coupling")
    return g.sleeve if len(gb.served_by(g.sleeve)) == 1 else f"{g.sleeve}:{gear}"


def gearbox_coordinates(gb: Gearbox) -> tuple[str, ...]:
    """The network's coordinate names (module docstring), in order."""
    names = list(ENGINE_SIDE)
    for shaft in (1, 2):
        names.append(f"plates{shaft}")
        names.extend(gear_coordinate(n) for n in gb.on_shaft(shaft))
    names.extend(f"hub{k}" for k in (1, 2) if _has_hub(gb, k))
    return tuple(names) + WHEEL_SIDE


def _ordered_gears(gb: Gearbox) -> tuple[Gear, ...]:
    """The gears in the order of their coordinates (input shaft 1's, then 2's)."""
    return tuple(gb.gear(n) for shaft in (1, 2) for n in gb.on_shaft(shaft))


def _hub_inertia(gb: Gearbox, shaft: int):
    inertia = gb.output_shafts[shaft - 1].hub_inertia
    sleeves = dict.fromkeys(
        gb.gear(n).sleeve for n in gb.synchronised if gb.gear(n).output_shaft == shaft
    )
    for s in sleeves:
        inertia = inertia + gb.sleeve(s).hub_inertia
    return inertia


def _gear_inertia(gb: Gearbox, g: Gear):
    if g.sleeve:
        return g.lumped_inertia
    # An always-engaged gear carries its output shaft's hub (the paper's S1, I6): eq. 4.
    hub = gb.output_shafts[g.output_shaft - 1].hub_inertia
    inertia = g.drive_inertia + (g.driven_inertia + hub) / g.ratio**2
    return inertia + g.idler_inertia * g.idler_ratio**2


def gearbox_network(gb: Gearbox, rigid: tuple[str, ...] = ()) -> Network:
    """The gearbox as a network (module docstring); values traced from `gb`.

    `rigid`: names of springs held rigid (an exact constraint on each); none by default."""
    d = gb.driveline
    gears = _ordered_gears(gb)
    out = gb.output_shafts
    coordinates = [("engine", d.I1), ("flywheel", d.I2), ("drum", d.I3)]  # eqs 1-3
    for shaft in (1, 2):
        coordinates.append((f"plates{shaft}", gb.input_shafts[shaft - 1].plates_inertia))
        coordinates.extend(
            (gear_coordinate(g.name), _gear_inertia(gb, g)) for g in gears if g.input_shaft == shaft
        )  # eqs 4, 6
    coordinates.extend((f"hub{k}", _hub_inertia(gb, k)) for k in (1, 2) if _has_hub(gb, k))  # eq 7
    final = d.I10B
    for shaft in out:
        final = final + shaft.final_drive_ratio**2 * shaft.pinion_inertia  # eq 8, as printed
    coordinates.append(("final_drive", final))
    coordinates.extend(
        [
            ("differential", d.I11),  # eq 9
            ("wheel_hub1", d.I12),  # eq 10
            ("tyre1", d.I13),  # eq 11
            ("wheel_hub2", d.I14),  # eq 12
            ("tyre2", d.I15),  # eq 13
        ]
    )
    b = NetworkBuilder(coordinates)
    damped = {"K1": d.K1, "K2": d.K2}  # the springs that carry a structural damper
    b.spring("K1", d.K1, {"engine": 1.0, "flywheel": -1.0})  # eqs 1-2
    b.spring("K2", d.K2, {"flywheel": 1.0, "drum": -1.0})  # eqs 2-3
    for shaft in (1, 2):
        for g in gears:
            if g.input_shaft == shaft:  # eqs 3-6: the input shaft from the plates to the gear
                name = f"K_in:{g.name}"
                b.spring(
                    name, g.input_stiffness, {f"plates{shaft}": 1.0, gear_coordinate(g.name): -1.0}
                )
                damped[name] = g.input_stiffness
        o = out[shaft - 1]
        if _has_hub(gb, shaft):  # eqs 7-8
            weights = {f"hub{shaft}": 1.0, "final_drive": -o.final_drive_ratio}
        else:  # eqs 4, 8: the always-engaged gear's loose wheel drives the output shaft
            (fixed,) = [g for g in gears if g.output_shaft == shaft]
            weights = {
                gear_coordinate(fixed.name): fixed.weight,
                "final_drive": -o.final_drive_ratio,
            }
        b.spring(f"K_out:{shaft}", o.stiffness, weights)
        damped[f"K_out:{shaft}"] = o.stiffness
    b.spring("K7", d.K7, {"final_drive": 1.0, "differential": -1.0})  # eqs 8-9
    b.spring("K8", d.K8, {"differential": 1.0, "wheel_hub1": -1.0})  # eqs 9-10
    b.spring("K9", d.K9, {"wheel_hub1": 1.0, "tyre1": -1.0})  # eqs 10-11
    b.spring("K10", d.K10, {"differential": 1.0, "wheel_hub2": -1.0})  # eqs 9, 12
    b.spring("K11", d.K11, {"wheel_hub2": 1.0, "tyre2": -1.0})  # eqs 12-13
    damped["K7"] = d.K7
    b.damper("C1", d.C1, {"flywheel": 1.0, "drum": -1.0})  # eqs 2-3
    b.damper("C2", d.C2, {"plates1": 1.0, "plates2": -1.0})  # eqs 3, 5, 17-19, 25
    for g in gears:
        b.damper(f"C_loss:{g.name}", g.loss_damping, {gear_coordinate(g.name): 1.0})  # eqs 4, 6
    for k, o in enumerate(out, 1):
        b.damper(f"C_fd:{k}", o.final_drive_ratio * o.final_drive_damping, {"final_drive": 1.0})
    b.damper("C7", d.C7, {"final_drive": 1.0, "differential": -1.0})  # eqs 8-9
    b.damper("C9", d.C9, {"wheel_hub1": 1.0, "tyre1": -1.0})  # eqs 10-11
    b.damper("C10", d.C10, {"wheel_hub2": 1.0, "tyre2": -1.0})  # eqs 12-13
    # Structural damping across the engine-side and gearbox shafts (`Driveline`).
    beta = d.shaft_damping_beta
    for spring, stiffness in damped.items():
        b.parallel_damper(f"C{spring}", beta * stiffness, spring)
    b.source("T_E", {"engine": 1.0})  # eq 1
    b.source("T_V", {"tyre1": -0.5, "tyre2": -0.5})  # eqs 11, 13
    synchronised = [g for g in gears if g.sleeve]
    for g in synchronised:  # eq 29, the chamfer drive
        b.source(f"T_I:{g.name}", _sync_weights(g))
    b.coupling("CL1", {"drum": 1.0, "plates1": -1.0}, eliminates="plates1")  # eqs 16-17
    b.coupling("CL2", {"drum": 1.0, "plates2": -1.0}, eliminates="plates2")  # eqs 3, 5, 18
    for g in synchronised:  # eqs 6-7, 28
        alone = sum(h.output_shaft == g.output_shaft for h in synchronised) == 1
        eliminates = f"hub{g.output_shaft}" if alone else gear_coordinate(g.name)
        b.coupling(coupling_name(gb, g.name), _sync_weights(g), eliminates=eliminates)
    for spring in rigid:
        b.rigid(spring)
    return b.build()


def _sync_weights(g: Gear) -> dict[str, object]:
    """Slip of gear `g`'s synchroniser: its loose wheel minus its hub (eq. 28)."""
    return {gear_coordinate(g.name): g.weight, f"hub{g.output_shaft}": -1.0}


def coupling_names(gb: Gearbox) -> tuple[str, ...]:
    """The network's coupling names, in order: CL1, CL2, then one per synchronised gear."""
    return CLUTCHES + tuple(coupling_name(gb, g.name) for g in _ordered_gears(gb) if g.sleeve)


def lock_flags(gb: Gearbox, clutches: tuple[str, ...], engaged: tuple[str, ...]) -> jnp.ndarray:
    """Lock flags (float64, in the network's coupling order) of the configuration with the
    clutches `clutches` locked and the synchronised gears `engaged` engaged; raises
    `InterlockError` (before anything is built or solved) if the gearbox cannot take it."""
    gb.check_engagement(tuple(clutches), tuple(engaged))
    names = coupling_names(gb)
    wanted = set(clutches) | {coupling_name(gb, n) for n in engaged if gb.gear(n).sleeve}
    return jnp.asarray([1.0 if c in wanted else 0.0 for c in names], jnp.float64)


def locked_couplings(gb: Gearbox, clutches, engaged) -> tuple[int, ...]:
    """Indices of the locked couplings of a configuration (as `lock_flags`)."""
    return tuple(int(i) for i in np.flatnonzero(np.asarray(lock_flags(gb, clutches, engaged))))


def paper_shafts(
    d: Driveline, final_drive_ratios: tuple, hub_inertia=0.0
) -> tuple[tuple[InputShaft, InputShaft], tuple[OutputShaft, OutputShaft]]:
    """(input shafts, output shafts) of the paper's layout (Figure 1) with the values of `d`:
    the clutch plates I4 and I7 on input shafts 1 and 2; output shafts 1 and 2 with the
    stiffnesses, pinions and final-drive losses of Table 3 (K4, I10A, C5; K6, I10C, C6), the
    final-drive ratios `final_drive_ratios` (-, shafts 1 and 2) and output shaft 1's
    `hub_inertia` (kg m^2: the paper's I6 where gear 3 is always engaged; 0 on shaft 2)."""
    inputs = (InputShaft(plates_inertia=d.I4), InputShaft(plates_inertia=d.I7))
    outputs = (
        OutputShaft(
            stiffness=d.K4,
            final_drive_ratio=final_drive_ratios[0],
            pinion_inertia=d.I10A,
            final_drive_damping=d.C5,
            hub_inertia=hub_inertia,
        ),
        OutputShaft(
            stiffness=d.K6,
            final_drive_ratio=final_drive_ratios[1],
            pinion_inertia=d.I10C,
            final_drive_damping=d.C6,
            hub_inertia=0.0,
        ),
    )
    return inputs, outputs


def paper_gearbox(d: Driveline | None = None, synchroniser: Synchroniser | None = None) -> Gearbox:
    """The paper's layout (Figure 1) as a gearbox, with the values of `d` (Tables 2-3) and S2's
    `synchroniser` (Table 1): gear 3 on input shaft 1 always engaged (S1 closed; its I6 on
    output shaft 1), gear 4 on input shaft 2 engaged by the sleeve S2 (hub I9)."""
    d = Driveline() if d is None else d
    synchroniser = Synchroniser() if synchroniser is None else synchroniser
    input_shafts, output_shafts = paper_shafts(d, (d.gamma3, d.gamma4), d.I6)
    return Gearbox(
        name="paper",
        driveline=d,
        input_shafts=input_shafts,
        output_shafts=output_shafts,
        gears=(
            Gear(
                name="3",
                ratio=d.gamma1,
                input_shaft=1,
                output_shaft=1,
                sleeve="",
                drive_inertia=d.I5A,
                driven_inertia=d.I5B,
                input_stiffness=d.K3,
                loss_damping=d.C3,
            ),
            Gear(
                name="4",
                ratio=d.gamma2,
                input_shaft=2,
                output_shaft=2,
                sleeve="S2",
                drive_inertia=d.I8A,
                driven_inertia=d.I8B,
                input_stiffness=d.K5,
                loss_damping=d.C4,
            ),
        ),
        sleeves=(Sleeve(name="S2", hub_inertia=d.I9, synchroniser=synchroniser),),
    )


PAPER_STATES: dict[int, tuple[tuple[str, ...], tuple[str, ...]]] = {
    1: (("CL1",), ()),
    2: (("CL1",), ("4",)),
    3: ((), ("4",)),
    4: (("CL2",), ("4",)),
}
"""The paper's States 1-4 as configurations of `paper_gearbox`: (locked clutches, engaged
synchronised gears); gear 3 is always engaged."""
