"""A whole DCT gearbox as a value: its input and output shafts, gears and synchroniser sleeves,
loadable from TOML, and the interlock that says which engagements are allowed.

Layout (the generalisation of the paper's Figure 1):

- two input shafts, each behind its clutch (CL1 drives input shaft 1, CL2 input shaft 2);
- every gear pair sits on one input shaft (odd gears on CL1's, even gears on CL2's) and drives
  one of the two output shafts; its drive wheel turns with the input shaft, its loose wheel on
  the output shaft at the input speed / ratio;
- a gear's loose wheel is engaged on its output shaft by a synchroniser sleeve; one sleeve may
  serve two gears, one on each side (double-acting: e.g. 1/3, 2/4, 5/7, 6/R); a gear without a
  sleeve is permanently engaged (the paper's 3rd gear, whose S1 stays closed);
- each output shaft drives the final drive (the differential's ring gear) through its own
  pinion and ratio; the engine side (engine, flywheel, clutch drum) and the wheel side
  (differential, half-shafts, tyres and vehicle) are those of `Driveline`.

The gearbox network (`_gearbox_network.gearbox_network`) has one coordinate per gear (its
drive wheel, with its loose wheel and any idler lumped through the mesh ratios, as eqs 4 and 6
lump gear, pinion and synchroniser), joined to its clutch's plates by the stretch of input
shaft between them, and one hub coordinate per output shaft.

A gearbox is read from TOML (`load_gearbox`): every value passes through the project's
override machinery (`_overrides.with_overrides`), so each has the unit, source and range its
field declares here, and a bad value or name is refused naming the file, line and field.
"""

from __future__ import annotations

import abc
import dataclasses
import tomllib
from typing import Any

import equinox as eqx

from .._custom_types import Scalar
from .._overrides import flatten, toml_overrides, with_overrides
from .._parameter import NONNEGATIVE, Parameters, check_declared, parameter, setting
from ..components._synchroniser import Synchroniser
from ._driveline import Driveline

CLUTCHES: tuple[str, ...] = ("CL1", "CL2")
"""The two clutches; CL1 drives input shaft 1 (odd gears), CL2 input shaft 2 (even gears)."""

_DESC = "estimate: as the paper's gears (Table 3)"


class InputShaft(Parameters):
    """An input shaft behind its clutch: the clutch plates' inertia (kg m^2). The shaft's
    stiffness from the plates to each gear is the gear's (`Gear.input_stiffness`)."""

    plates_inertia: Scalar = parameter(0.0072, "kg m^2", "paper Table 3 (I4)")


class OutputShaft(Parameters):
    """An output shaft: its stiffness from the synchroniser hubs to its final-drive pinion
    (N m/rad), the final-drive ratio, the pinion's inertia (kg m^2, lumped on the final drive
    with ratio^2 as eq. 8), the final drive's losses (N m s/rad, applied as ratio * C on the
    final drive, eq. 8 as printed) and the inertia turning with its hubs besides the sleeves'
    (kg m^2: the shaft body; on a shaft whose only gear is always engaged, that gear's
    synchroniser, the paper's S1, I6, lumped on the gear as eq. 4)."""

    stiffness: Scalar = parameter(470000.0, "N m/rad", "paper Table 3 (K6)")
    final_drive_ratio: Scalar = parameter(3.14, "-", "paper Table 2 (gamma4)")
    pinion_inertia: Scalar = parameter(0.16, "kg m^2", "paper Table 3 (I10C)")
    final_drive_damping: Scalar = parameter(0.023, "N m s/rad", "paper Table 3 (C6)", NONNEGATIVE)
    hub_inertia: Scalar = parameter(
        0.0, "kg m^2", "paper Table 3 (none besides I9 on output shaft 2)", NONNEGATIVE
    )


class Gear(Parameters):
    """A gear pair: its ratio (input speed / output-shaft speed, > 0), the input shaft it sits
    on (1: CL1's, 2: CL2's) and the output shaft it drives (1 or 2), the sleeve that engages
    it (`sleeve`, a name in `Gearbox.sleeves`; "" for a permanently engaged gear), the drive
    wheel's and loose wheel's inertias (kg m^2), the input shaft's stiffness from the clutch
    plates to the drive wheel (N m/rad), the gear's losses to ground (N m s/rad, on the drive
    wheel as C3 and C4 of eqs 4 and 6), and an idler (inertia kg m^2 and its speed as a
    multiple of the drive wheel's; `reverse` = 1 when the idler reverses the output)."""

    name: str = eqx.field(static=True, default="")
    ratio: Scalar = parameter(1.0, "-", "gearbox description (no default gear)")
    input_shaft: int = setting(1, "-", "DCT layout: 1 odd gears (CL1), 2 even", (1, 2, True), int)
    output_shaft: int = setting(1, "-", "gearbox description: 1 or 2", (1, 2, True), int)
    sleeve: str = eqx.field(static=True, default="")
    drive_inertia: Scalar = parameter(0.0094, "kg m^2", _DESC + " (I8A)")
    driven_inertia: Scalar = parameter(0.0013, "kg m^2", _DESC + " (I8B)")
    input_stiffness: Scalar = parameter(870000.0, "N m/rad", _DESC + " (K5)")
    loss_damping: Scalar = parameter(0.0052, "N m s/rad", _DESC + " (C4)", NONNEGATIVE)
    idler_inertia: Scalar = parameter(0.0, "kg m^2", "gearbox description (none)", NONNEGATIVE)
    idler_ratio: Scalar = parameter(1.0, "-", "gearbox description (idler / drive wheel speed)")
    reverse: int = setting(0, "-", "gearbox description: 1 reverse gear", (0, 1, True), int)

    def __check_init__(self):
        check_declared(self)
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Gear.name: expected a non-empty string, got {self.name!r}")
        if not isinstance(self.sleeve, str):
            raise ValueError(f"Gear {self.name}: sleeve: expected a string, got {self.sleeve!r}")

    @property
    def weight(self) -> Scalar:
        """Speed of the loose wheel per unit drive-wheel speed (-): +-1/ratio."""
        return (-1.0 if self.reverse else 1.0) / self.ratio

    @property
    def lumped_inertia(self) -> Scalar:
        """kg m^2 of the gear's coordinate: drive wheel, loose wheel and idler, lumped through
        the mesh ratios (eq. 6: I8A + I8B / gamma2^2)."""
        inertia = self.drive_inertia + self.driven_inertia / self.ratio**2
        return inertia + self.idler_inertia * self.idler_ratio**2


class Sleeve(Parameters):
    """A synchroniser sleeve on an output shaft: its hub's inertia (kg m^2, on the output shaft's
    hub coordinate) and its synchroniser (cone, chamfers, actuator: eqs 26-29, Table 1). It
    serves the one or two gears (double-acting) that name it."""

    name: str = eqx.field(static=True, default="")
    hub_inertia: Scalar = parameter(0.005, "kg m^2", "paper Table 3 (I9)")
    synchroniser: Synchroniser = eqx.field(default_factory=Synchroniser)

    def __check_init__(self):
        check_declared(self)
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Sleeve.name: expected a non-empty string, got {self.name!r}")


class InterlockError(ValueError):
    """An engagement that the gearbox cannot take: two gears on one input shaft, both sides of
    a sleeve, or both clutches closed on engaged gears (a tie-up)."""


class AbstractGearbox(eqx.Module):
    """What the network builder and the controller ask of a gearbox."""

    @abc.abstractmethod
    def gear(self, name: str) -> Gear:
        """The gear called `name`; ValueError listing the names."""

    @abc.abstractmethod
    def check_engagement(self, clutches: tuple[str, ...], engaged: tuple[str, ...]) -> None:
        """Raise `InterlockError` if the clutches `clutches` locked with the gears `engaged`
        is not a state the gearbox can take."""


class Gearbox(AbstractGearbox):
    """A DCT gearbox (module docstring): `name`, the `driveline` that supplies the engine side
    (I1-I3, K1, K2, C1, the clutch-pack drag C2), the wheel side (I10B, I11-I15, K7-K11, C7,
    C9, C10) and the structural shaft damping (`Driveline.shaft_damping_ratio`) - its gear
    train fields (I4-I9, I10A, I10C, K3-K6, C3-C6, gamma1-4) are not read -, the two input and
    two output shafts, the gears (in the order of their coordinates) and the sleeves.

    Checked when built: gear and sleeve names unique, every named sleeve exists, a sleeve
    serves one or two gears, all on its output shaft and none twice on one side; a numbered
    gear's input shaft matches its parity (odd on CL1's); a permanently engaged gear is the
    only gear of its output shaft. Each violation raises `ValueError` naming the gear or sleeve.
    """

    name: str = eqx.field(static=True, default="gearbox")
    driveline: Driveline = eqx.field(default_factory=Driveline)
    input_shafts: tuple[InputShaft, InputShaft] = (InputShaft(), InputShaft())
    output_shafts: tuple[OutputShaft, OutputShaft] = (OutputShaft(), OutputShaft())
    gears: tuple[Gear, ...] = ()
    sleeves: tuple[Sleeve, ...] = ()

    def __check_init__(self):
        if len(self.input_shafts) != 2 or len(self.output_shafts) != 2:
            raise ValueError("Gearbox: expected two input shafts and two output shafts")
        names = [g.name for g in self.gears]
        if not names:
            raise ValueError(f"Gearbox {self.name}: no gears")
        if len(set(names)) != len(names):
            raise ValueError(f"Gearbox {self.name}: gear names must be distinct, got {names}")
        sleeves = [s.name for s in self.sleeves]
        if len(set(sleeves)) != len(sleeves):
            raise ValueError(f"Gearbox {self.name}: sleeve names must be distinct, got {sleeves}")
        for g in self.gears:
            if g.name.isdigit() and int(g.name) % 2 != g.input_shaft % 2:
                shaft = 1 if int(g.name) % 2 else 2
                raise ValueError(
                    f"Gear {g.name}.input_shaft: gear {g.name} sits on input shaft {shaft} "
                    f"(odd gears on CL1's, even on CL2's), got {g.input_shaft}"
                )
            if g.sleeve and g.sleeve not in sleeves:
                raise ValueError(
                    f"Gear {g.name}.sleeve: allowed names {sleeves} or '' (always engaged), "
                    f"got {g.sleeve!r}"
                )
            if not g.sleeve:
                others = [h.name for h in self.gears if h.output_shaft == g.output_shaft]
                if others != [g.name]:
                    raise ValueError(
                        f"Gear {g.name}: a gear without a sleeve (always engaged) must be the "
                        f"only gear of output shaft {g.output_shaft}, which carries {others}"
                    )
        for s in self.sleeves:
            served = self.served_by(s.name)
            if not 1 <= len(served) <= 2:
                raise ValueError(
                    f"Sleeve {s.name}: serves one gear or two (double-acting), got {served}"
                )
            shafts = {self.gear(n).output_shaft for n in served}
            if len(shafts) != 1:
                raise ValueError(
                    f"Sleeve {s.name}: its gears {served} must be on one output shaft, "
                    f"got shafts {sorted(shafts)}"
                )

    def gear(self, name: str) -> Gear:
        for g in self.gears:
            if g.name == name:
                return g
        raise ValueError(f"gear: allowed names {[g.name for g in self.gears]}, got {name!r}")

    def sleeve(self, name: str) -> Sleeve:
        """The sleeve called `name`; ValueError listing the names."""
        for s in self.sleeves:
            if s.name == name:
                return s
        raise ValueError(f"sleeve: allowed names {[s.name for s in self.sleeves]}, got {name!r}")

    def served_by(self, sleeve: str) -> tuple[str, ...]:
        """Names of the gears that sleeve `sleeve` engages (one, or two if double-acting)."""
        return tuple(g.name for g in self.gears if g.sleeve == sleeve)

    @property
    def synchronised(self) -> tuple[str, ...]:
        """Names of the gears engaged by a sleeve (the others are always engaged)."""
        return tuple(g.name for g in self.gears if g.sleeve)

    @property
    def fixed(self) -> tuple[str, ...]:
        """Names of the permanently engaged gears."""
        return tuple(g.name for g in self.gears if not g.sleeve)

    def on_shaft(self, input_shaft: int) -> tuple[str, ...]:
        """Names of the gears on input shaft 1 (CL1's) or 2 (CL2's)."""
        return tuple(g.name for g in self.gears if g.input_shaft == input_shaft)

    def check_engagement(self, clutches: tuple[str, ...], engaged: tuple[str, ...]) -> None:
        """The interlock. Allowed: each clutch locked or open; per input shaft at most one
        gear engaged (two would drive one shaft at two ratios, a tie-up), so at most one side
        of each sleeve; both clutches locked only if no gear is engaged on one of the shafts.
        A permanently engaged gear counts as engaged whether listed or not."""
        for c in clutches:
            if c not in CLUTCHES:
                raise InterlockError(f"clutches: allowed names {list(CLUTCHES)}, got {c!r}")
        for name in engaged:
            self.gear(name)
        if len(set(engaged)) != len(engaged):
            raise InterlockError(f"engaged gears: each gear at most once, got {list(engaged)}")
        every = set(engaged) | set(self.fixed)
        for s in self.sleeves:
            sides = [n for n in self.served_by(s.name) if n in every]
            if len(sides) > 1:
                raise InterlockError(
                    f"interlock: sleeve {s.name} cannot engage both of its gears {sides}"
                )
        for shaft in (1, 2):
            on = [n for n in self.on_shaft(shaft) if n in every]
            if len(on) > 1:
                raise InterlockError(
                    f"interlock: gears {on} are all on input shaft {shaft} "
                    f"({CLUTCHES[shaft - 1]}'s); at most one of them may be engaged"
                )
        if set(clutches) == set(CLUTCHES) and all(
            any(n in every for n in self.on_shaft(shaft)) for shaft in (1, 2)
        ):
            raise InterlockError(
                "interlock: CL1 and CL2 both locked with a gear engaged on each input shaft "
                "is a tie-up of the two ratios; open one clutch or disengage one gear"
            )


class _NoScenario(eqx.Module):
    """Nothing: the scenario side of `with_overrides` when a gearbox part is read."""


def _overridden(default, table: dict[str, Any], origins: dict[str, str], prefix: str, what: str):
    """`default` with the values of TOML `table` (keys below `prefix`) applied and checked."""
    values = {k: v for k, v in flatten(table).items()}
    where = {k: origins.get(f"{prefix}.{k}", origins.get(prefix, "")) for k in values}
    try:
        module, _ = with_overrides(default, _NoScenario(), values, where)
    except ValueError as e:
        raise ValueError(f"{what}: {e}") from None
    return module


_TOP_LEVEL = ("name", "driveline", "input_shaft", "output_shaft", "gear", "sleeve")


def gearbox_from_toml(data: dict[str, Any], origins: dict[str, str], path: str) -> Gearbox:
    """A `Gearbox` from parsed TOML `data` (see `load_gearbox`); `origins` maps dotted keys to
    `"PATH, line N"` for the errors."""
    unknown = sorted(set(data) - set(_TOP_LEVEL))
    if unknown:
        raise ValueError(f"{path}: unknown tables {unknown}; allowed {list(_TOP_LEVEL)}")
    name = data.get("name", "gearbox")
    if not isinstance(name, str):
        raise ValueError(f"{path}: name: expected a string, got {name!r}")
    driveline = _overridden(
        Driveline(), data.get("driveline", {}), origins, "driveline", f"{path} [driveline]"
    )

    def shafts(key, cls):
        table = data.get(key, {})
        extra = sorted(set(table) - {"1", "2"})
        if extra:
            raise ValueError(f"{path} [{key}]: allowed sub-tables '1' and '2', got {extra}")
        return tuple(
            _overridden(cls(), table.get(k, {}), origins, f"{key}.{k}", f"{path} [{key}.{k}]")
            for k in ("1", "2")
        )

    gears = []
    for gear_name, table in data.get("gear", {}).items():
        if not isinstance(table, dict):
            raise ValueError(f"{path} [gear.{gear_name}]: expected a table, got {table!r}")
        gear = _overridden(
            Gear(name=gear_name),
            table,
            origins,
            f"gear.{gear_name}",
            f"{path} [gear.{gear_name}]",
        )
        gears.append(gear)
    sleeves = []
    for sleeve_name, table in data.get("sleeve", {}).items():
        if not isinstance(table, dict):
            raise ValueError(f"{path} [sleeve.{sleeve_name}]: expected a table, got {table!r}")
        sleeves.append(
            _overridden(
                Sleeve(name=sleeve_name),
                table,
                origins,
                f"sleeve.{sleeve_name}",
                f"{path} [sleeve.{sleeve_name}]",
            )
        )
    try:
        return Gearbox(
            name=name,
            driveline=driveline,
            input_shafts=shafts("input_shaft", InputShaft),
            output_shafts=shafts("output_shaft", OutputShaft),
            gears=tuple(gears),
            sleeves=tuple(sleeves),
        )
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def load_gearbox(path: str) -> Gearbox:
    """Read a gearbox from the TOML file `path`.

    Tables: `name` (string); `[driveline]` (any `Driveline` field: the engine and wheel sides);
    `[input_shaft.1]`, `[input_shaft.2]` (`InputShaft`); `[output_shaft.1]`,
    `[output_shaft.2]` (`OutputShaft`); `[gear.NAME]` (`Gear`, in the order of the file);
    `[sleeve.NAME]` (`Sleeve`, with `[sleeve.NAME.synchroniser]` for `Synchroniser` values).
    A field not given keeps its declared default (with that default's source). Raises
    `ValueError` naming the file, line and field for an unreadable file, an unknown name or a
    value outside its range.
    """
    values, origins = toml_overrides(path)
    del values
    with open(path, "rb") as f:
        data = tomllib.load(f)
    return gearbox_from_toml(data, origins, path)


def replace_gear(gearbox: Gearbox, name: str, **changes) -> Gearbox:
    """`gearbox` with the gear `name` rebuilt with `changes` (checked)."""
    gearbox.gear(name)
    gears = tuple(dataclasses.replace(g, **changes) if g.name == name else g for g in gearbox.gears)
    return dataclasses.replace(gearbox, gears=gears)
