"""A single clutch-to-clutch shift of a gearbox as the paper's two-gear powertrain.

A shift from gear `off` (engaged on one input shaft, its clutch driving) to gear `on` (on the
other input shaft, pre-selected by its synchroniser on the idle shaft, then taken over by the
clutch swap) involves one gear per input shaft. `shift_driveline` maps it onto the paper's
Figure 1, whose hybrid system (`DctPowertrain`: synchroniser stage machine, Figure 5 ramps,
events, energy account) then runs unchanged:

- the off-going clutch, input shaft, gear and output shaft take the places of CL1, input shaft
  1, gear 3 (always engaged, its sleeve kept in through the shift) and output shaft 1; the
  on-coming ones those of CL2, input shaft 2, gear 4 with S2 (the sleeve of `on`, its Table 1
  synchroniser) and output shaft 2. The clutches are alike (`Params.clutch1 = clutch2` in the
  sets here) and the drag C2 between the packs is symmetric, so an even-to-odd shift (CL2 to
  CL1) maps as well as an odd-to-even one;
- the gears not involved ride along: their drive and loose wheels (and idlers) are lumped
  on their input shaft's gear coordinate through their ratios, their losses added to its loss
  damper (their stretch of input shaft held rigid), and the hubs of all sleeves of an output
  shaft lumped on that shaft's hub (I6, I9).

What the mapping leaves out: the release of the off-going gear after the shift and the drag of
the free gears' open cones (the full network, `_gearbox_network`, has every gear; its modes are
what `dctjax modes` reports).

Closed-loop shifts (`components._shift_control`) run on the paper's 3/4 slots: the lower gear
(the larger ratio) in the 3rd-gear slot (CL1's place), the higher one in the 4th-gear slot
(CL2's), whatever their shafts (`shift_slots`), so that the shift types' phase orders and
clutch roles hold for any pair; `rescaled_controller` moves the paper calibration's levels and
gains to a gearbox's clutch, its engine torque and gear gap. Skip shifts across the shafts
(6->3, 5->2, 4->1) are single clutch-to-clutch shifts; on one shaft (5->3) they go through a
gear of the other shaft between them (`skip_route`: 5->4->3).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .._custom_types import Scalar
from ..components._clutch import WetClutch, dynamic_torque, kiss_pressure
from ..components._control import ShiftSchedule
from ..components._shift_control import ClutchToClutchShift, LaunchControl
from ._driveline import Driveline
from ._gearbox import Gearbox
from ._gearbox_network import _hub_inertia
from ._params import Params


def _check_shift(gb: Gearbox, off: str, on: str) -> None:
    g_off, g_on = gb.gear(off), gb.gear(on)
    # The pre-selected state, the old gear driving through its clutch with the new one engaged
    # on the idle shaft, must pass the interlock (`Gearbox.check_engagement`).
    gb.check_engagement(
        (f"CL{g_off.input_shaft}",), tuple(n for n in (off, on) if gb.gear(n).sleeve)
    )
    if g_off.input_shaft == g_on.input_shaft:
        raise ValueError(
            f"shift {off}->{on}: both gears are on input shaft {g_on.input_shaft}; a "
            "clutch-to-clutch shift needs the new gear on the other (idle) shaft"
        )
    if not g_on.sleeve:
        raise ValueError(f"shift {off}->{on}: gear {on} has no sleeve to pre-select it with")
    if g_off.output_shaft == g_on.output_shaft:
        raise ValueError(
            f"shift {off}->{on}: both gears drive output shaft {g_on.output_shaft}; the two-gear "
            "powertrain has one output shaft per input shaft (Figure 1)"
        )
    if g_off.reverse or g_on.reverse:
        raise ValueError(f"shift {off}->{on}: a reverse gear is not a clutch-to-clutch shift")


def _line(gb: Gearbox, gear: str):
    """(drive-side inertia kg m^2, loose wheel kg m^2, loss damping N m s/rad) of the line of
    `gear`: the other gears of its input shaft lumped on its drive side."""
    g = gb.gear(gear)
    drive = g.drive_inertia + g.idler_inertia * g.idler_ratio**2
    loss = g.loss_damping
    for name in gb.on_shaft(g.input_shaft):
        if name != gear:
            drive = drive + gb.gear(name).lumped_inertia
            loss = loss + gb.gear(name).loss_damping
    return drive, g.driven_inertia, loss


def shift_driveline(gb: Gearbox, off: str, on: str) -> Driveline:
    """The `Driveline` of the shift `off` -> `on` (module docstring); values traced from `gb`.
    Raises `ValueError` for a pair that is not a clutch-to-clutch shift across the shafts."""
    _check_shift(gb, off, on)
    g_off, g_on = gb.gear(off), gb.gear(on)
    a_off, b_off, c_off = _line(gb, off)
    a_on, b_on, c_on = _line(gb, on)
    o_off, o_on = gb.output_shafts[g_off.output_shaft - 1], gb.output_shafts[g_on.output_shaft - 1]
    d = gb.driveline
    return Driveline(
        **{k: getattr(d, k) for k in _ENDS},
        I4=gb.input_shafts[g_off.input_shaft - 1].plates_inertia,
        I5A=a_off,
        I5B=b_off,
        I6=_hub_inertia(gb, g_off.output_shaft),
        I7=gb.input_shafts[g_on.input_shaft - 1].plates_inertia,
        I8A=a_on,
        I8B=b_on,
        I9=_hub_inertia(gb, g_on.output_shaft),
        I10A=o_off.pinion_inertia,
        I10C=o_on.pinion_inertia,
        K3=g_off.input_stiffness,
        K4=o_off.stiffness,
        K5=g_on.input_stiffness,
        K6=o_on.stiffness,
        C3=c_off,
        C4=c_on,
        C5=o_off.final_drive_damping,
        C6=o_on.final_drive_damping,
        gamma1=g_off.ratio,
        gamma2=g_on.ratio,
        gamma3=o_off.final_drive_ratio,
        gamma4=o_on.final_drive_ratio,
    )


_ENDS = (
    "I1",
    "I2",
    "I3",
    "I10B",
    "I11",
    "I12",
    "I13",
    "I14",
    "I15",
    "K1",
    "K2",
    "K7",
    "K8",
    "K9",
    "K10",
    "K11",
    "C1",
    "C2",
    "C7",
    "C8",
    "C9",
    "C10",
    "shaft_damping_ratio",
    "shaft_damping_frequency",
)
"""`Driveline` fields of the engine and wheel sides, taken from the gearbox's driveline."""


def shift_parameters(gb: Gearbox, params: Params, off: str, on: str) -> Params:
    """`params` (engine, vehicle, clutches) with the driveline of the shift `off` -> `on` and
    the synchroniser of `on`'s sleeve."""
    return Params(
        driveline=shift_driveline(gb, off, on),
        vehicle=params.vehicle,
        engine=params.engine,
        clutch1=params.clutch1,
        clutch2=params.clutch2,
        synchroniser=gb.sleeve(gb.gear(on).sleeve).synchroniser,
    )


def same_torque_pressure(reference: WetClutch, clutch: WetClutch, pressure):
    """Pressure (bar) at which `clutch` slides with the torque `reference` has at `pressure`:
    the pressure above the kiss point scaled by the ratio of their torques per unit clamp
    force. Exact to rounding where the kiss-point onset's smoothing (0.02 bar wide) has died
    out, i.e. for the schedule's levels, 2-5 bar above it."""
    ratio = dynamic_torque(reference, pressure) / dynamic_torque(clutch, pressure)
    return kiss_pressure(clutch) + (pressure - kiss_pressure(reference)) * ratio


def rescaled_schedule(schedule: ShiftSchedule, clutch: WetClutch) -> ShiftSchedule:
    """The Figure 5 ramps of `schedule`, written for the paper's clutch (`WetClutch()`), with
    the on-coming clutch's torque-phase and inertia-phase levels moved to the pressures at which
    `clutch` transmits the same torques; CL1's levels (its kiss point and the preparation level,
    set from the engine torque by `make_powertrain`) need no change."""
    reference = WetClutch()
    return dataclasses.replace(
        schedule,
        cl2_torque_pressure=same_torque_pressure(reference, clutch, schedule.cl2_torque_pressure),
        cl2_inertia_pressure=same_torque_pressure(reference, clutch, schedule.cl2_inertia_pressure),
    )


GEARBOX_MARK = " gearbox: "
"""What the name of a gearbox manoeuvre's scenario holds after the gearbox's name
("six-speed gearbox: power-on downshift 4->3"), so that its metrics name the model."""


def shift_slots(gb: Gearbox, off: str, on: str) -> tuple[str, str]:
    """(gear in the paper's 3rd-gear slot, gear in its 4th-gear slot) of a closed-loop shift
    between `off` and `on`: the lower gear (the larger ratio) first, so that an upshift runs
    from the CL1 slot to the CL2 slot and a downshift back, as the shift types of
    `components._shift_control` assume. Raises `ValueError` as `shift_driveline` does."""
    lower, higher = (off, on) if float(gb.gear(off).ratio) > float(gb.gear(on).ratio) else (on, off)
    if float(gb.gear(lower).ratio) == float(gb.gear(higher).ratio):
        raise ValueError(f"shift {off}->{on}: both gears have the ratio {gb.gear(on).ratio}")
    _check_shift(gb, lower, higher)
    return lower, higher


def slot_clutches(gb: Gearbox, off: str, on: str) -> tuple[str, str]:
    """The gearbox's clutch names ("CL1", "CL2") in the CL1 and CL2 slots of the closed-loop
    shift between `off` and `on` (`shift_slots`): for 2->3 the gearbox's CL2 takes CL1's slot."""
    return tuple(f"CL{gb.gear(g).input_shaft}" for g in shift_slots(gb, off, on))


def closed_loop_shift_parameters(gb: Gearbox, params: Params, off: str, on: str) -> Params:
    """`shift_parameters` of the closed-loop shift between `off` and `on` on the slots of
    `shift_slots` (the lower gear in the 3rd-gear slot)."""
    return shift_parameters(gb, params, *shift_slots(gb, off, on))


def gear_gap(gb: Gearbox, off: str, on: str, engine_speed) -> Scalar:
    """rad/s: |engine speed in `on` - in `off`| at the vehicle speed where the engine turns at
    `engine_speed` (rad/s) in `off`."""
    return engine_speed * jnp.abs(gb.gear(on).ratio / gb.gear(off).ratio - 1.0)


def torque_pressure(reference: WetClutch, clutch: WetClutch, pressure, scale=1.0):
    """Pressure (bar) at which `clutch` slides with `scale` times the torque `reference` has
    at `pressure` (`same_torque_pressure` for `scale` 1; the same exactness)."""
    ratio = dynamic_torque(reference, pressure) / dynamic_torque(clutch, pressure)
    return kiss_pressure(clutch) + (pressure - kiss_pressure(reference)) * ratio * scale


def _gain_ratio(reference: WetClutch, clutch: WetClutch):
    """(N m/bar of `reference`) / (N m/bar of `clutch`) above the kiss point: the factor that
    gives a pressure gain of `reference` the same torque gain on `clutch`."""
    p = kiss_pressure(reference) + 3.0  # in the linear range (see same_torque_pressure)
    return dynamic_torque(reference, p) / dynamic_torque(clutch, p)


def rescaled_controller(
    controller: ClutchToClutchShift, clutch: WetClutch, torque_scale=1.0, gap_scale=1.0
) -> ClutchToClutchShift:
    """`controller`, calibrated for the paper's clutch (`WetClutch()`) on the paper's 3/4
    model, moved to another shift: its feedforward levels (torque phase, inertia phase) to
    the pressures at which `clutch` carries `torque_scale` times their torques (the clutch
    torques of a shift are engine-side: `torque_scale` is the ratio of the engine torques at
    the two shifts' start), its slip-loop gains and acceleration feedforward (bar per rad/s,
    bar per rad, bar per rad/s^2) to the same torque per unit on `clutch`, and its inertia
    phase lengthened by `gap_scale` (the ratio of the gear gaps, `gear_gap`), so that the
    target slip, and the engine's acceleration with it, has the calibrated rate."""
    reference = WetClutch()
    gain = _gain_ratio(reference, clutch)
    return dataclasses.replace(
        controller,
        oc_torque_pressure=torque_pressure(
            reference, clutch, controller.oc_torque_pressure, torque_scale
        ),
        inertia_pressure=torque_pressure(
            reference, clutch, controller.inertia_pressure, torque_scale
        ),
        kiss_pressure=kiss_pressure(clutch) + controller.kiss_pressure - kiss_pressure(reference),
        kp=controller.kp * gain,
        ki=controller.ki * gain,
        acceleration_feedforward=controller.acceleration_feedforward * gain,
        inertia_duration=controller.inertia_duration * gap_scale,
    )


def rescaled_launch(launch: LaunchControl, clutch: WetClutch) -> LaunchControl:
    """`launch`, calibrated for the paper's clutch, with its feedforward level at the pressure
    at which `clutch` carries the same torque and its engine-speed loop's gains at the same
    torque per rad/s (the launch clutch's torques are engine-side, the same in any gear)."""
    reference = WetClutch()
    gain = _gain_ratio(reference, clutch)
    return dataclasses.replace(
        launch,
        feedforward_pressure=same_torque_pressure(reference, clutch, launch.feedforward_pressure),
        kiss_pressure=kiss_pressure(clutch) + launch.kiss_pressure - kiss_pressure(reference),
        kp=launch.kp * gain,
        ki=launch.ki * gain,
    )


def skip_route(gb: Gearbox, off: str, on: str) -> tuple[tuple[str, str], ...]:
    """The clutch-to-clutch shifts that take the gearbox from `off` to `on`: the one shift
    itself where the gears are on different input shafts (a skip shift across the shafts,
    6->3), else two shifts through the gear of the other input shaft whose ratio lies between
    theirs and nearest `on`'s (5->3: 5->4->3), so that the engine speed moves one way. Raises
    `ValueError` naming the gears where no such gear exists, or where a step is refused
    (`shift_driveline`'s checks)."""
    g_off, g_on = gb.gear(off), gb.gear(on)
    if off == on:
        raise ValueError(f"shift {off}->{on}: the gear is already engaged")
    if g_off.input_shaft != g_on.input_shaft:
        shift_slots(gb, off, on)
        return ((off, on),)
    lo, hi = sorted((float(g_off.ratio), float(g_on.ratio)))
    between = [
        n
        for n in gb.on_shaft(3 - g_on.input_shaft)
        if lo < float(gb.gear(n).ratio) < hi and not gb.gear(n).reverse
    ]
    if not between:
        raise ValueError(
            f"shift {off}->{on}: both gears are on input shaft {g_on.input_shaft} and no gear "
            f"of input shaft {3 - g_on.input_shaft} has a ratio between theirs ({lo:g}, "
            f"{hi:g}) to shift through; a clutch-to-clutch shift needs the new gear on the "
            "other shaft"
        )
    via = min(between, key=lambda n: abs(float(gb.gear(n).ratio) - float(g_on.ratio)))
    shift_slots(gb, off, via)
    shift_slots(gb, via, on)
    return ((off, via), (via, on))
