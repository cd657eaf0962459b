"""A shift map: the vehicle speeds at which a gearbox shifts up and down, against throttle.

For each pair of neighbouring gears (n, n+1) the map holds an upshift line (leave n for n+1
once the vehicle is faster) and a downshift line (leave n+1 for n once it is slower), each a
piecewise-linear vehicle speed (m/s) over the map's throttle knots. A downshift line must lie
below its upshift line at every knot (hysteresis): otherwise the gearbox would shift back at
once after an upshift (hunting). The speeds are traced values, so a run driven by the map
(`analysis._gearbox_drive`) differentiates with respect to them.

The defaults are the six-speed set's (`_six_speed`): engine-speed targets (module constants
below, each with its reason) through each gear's overall ratio and the wheel radius.
"""

from __future__ import annotations

import tomllib
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._custom_types import Array, Float, Scalar
from .._overrides import toml_overrides
from .._parameter import Parameters, check_declared, check_value, parameter
from ._six_speed import SixSpeedData

THROTTLE_KNOTS = (0.0, 0.3, 1.0)
"""-: the default map's throttle knots (closed, part load, wide open)."""

UPSHIFT_ENGINE_SPEEDS = (250.0, 300.0, 650.0)
"""rad/s, at `THROTTLE_KNOTS`: the engine speed in the lower gear at which the default map
shifts up. Estimates: at wide-open throttle 650 rad/s, past the engine map's maximum-power
speed (600 rad/s, 105 kW; `EngineMap` full-load row): with its torque at 700 rad/s (140 N m)
every gear of the six-speed set still gives more wheel torque than the next one at the same
road speed (140 x 3.78 > 192 x 2.18 for 1-2, and so on), so the latest shift is the fastest;
50 rad/s below the map's last speed leave room for the ~30 rad/s the engine still gains between
the crossing and the inertia phase. Closed and part throttle: 250 and 300 rad/s (2400 and
2900 rpm), an economy shift well above the 80 rad/s bottom of the map."""

DOWNSHIFT_ENGINE_SPEEDS = (130.0, 150.0, 350.0)
"""rad/s, at `THROTTLE_KNOTS`: the engine speed in the higher gear at which the default map
shifts down. Estimates: above the engine map's bottom (80 rad/s) and, through the largest
ratio step (1-2: 2.18/3.78 = 0.577), below the upshift line's engine speed times that step
(144, 173, 375 rad/s), so every downshift line lies below its upshift line."""

_SOURCE = (
    "estimate: _shift_map.{} engine speeds through the six-speed set's ratios, final drive "
    "3.7 and the 0.3 m wheel radius (v = omega_e r / (gamma_n gamma_f))"
)


def _speeds(engine_speeds, gear_of_pair: int) -> np.ndarray:
    """(5, nk) m/s: `engine_speeds` (nk,) rad/s in the gear `pair + gear_of_pair` of each pair
    (0: the lower gear, for upshifts; 1: the higher, for downshifts)."""
    s = SixSpeedData()
    ratios = [float(getattr(s, f"ratio{n}")) for n in range(1, 7)]
    radius = 0.3  # m, Vehicle.wheel_radius of the six-speed set (six_speed_parameters)
    overall = np.array(ratios[gear_of_pair : gear_of_pair + 5]) * float(s.final_drive_ratio)
    return np.round(np.asarray(engine_speeds)[None, :] * radius / overall[:, None], 3)


class ShiftMap(Parameters):
    """Up- and downshift vehicle-speed lines of a gearbox against throttle.

    - `gears`: (ng,) names of the forward gears in order (static), e.g. ("1", ..., "6").
    - `throttles`: (nk,) throttle knots, 0..1, strictly increasing, at least 2.
    - `upshift`: (ng - 1, nk) m/s; row i: leave gear i for gear i + 1 above this speed.
    - `downshift`: (ng - 1, nk) m/s; row i: leave gear i + 1 for gear i below this speed;
      below row i of `upshift` at every knot (hysteresis).

    Between knots the lines are linear in throttle, beyond them constant.
    """

    gears: tuple[str, ...] = eqx.field(static=True, default=("1", "2", "3", "4", "5", "6"))
    throttles: Float[Array, " nk"] = parameter(
        list(THROTTLE_KNOTS),
        "-",
        "estimate: closed, part and wide-open throttle (_shift_map.THROTTLE_KNOTS)",
        (0.0, 1.0, True),
        shape=None,
    )
    upshift: Float[Array, "pairs nk"] = parameter(
        _speeds(UPSHIFT_ENGINE_SPEEDS, 0).tolist(),
        "m/s",
        _SOURCE.format("UPSHIFT_ENGINE_SPEEDS"),
        (0.0, 150.0, False),
        shape=None,
    )
    downshift: Float[Array, "pairs nk"] = parameter(
        _speeds(DOWNSHIFT_ENGINE_SPEEDS, 1).tolist(),
        "m/s",
        _SOURCE.format("DOWNSHIFT_ENGINE_SPEEDS"),
        (0.0, 150.0, False),
        shape=None,
    )

    def __check_init__(self):
        check_declared(self)
        gears = self.gears
        if (
            not isinstance(gears, tuple)
            or len(gears) < 2
            or not all(isinstance(g, str) and g for g in gears)
            or len(set(gears)) != len(gears)
        ):
            raise ValueError(f"ShiftMap.gears: expected >= 2 distinct gear names, got {gears!r}")
        if any(isinstance(x, jax.core.Tracer) for x in (self.throttles, self.upshift)):
            return
        k = self.throttles
        if k.ndim != 1 or k.shape[0] < 2 or not bool(jnp.all(jnp.diff(k) > 0)):
            raise ValueError(
                f"ShiftMap.throttles: must be a 1-D strictly increasing grid of >= 2 knots "
                f"in [0, 1], got {np.asarray(k)}"
            )
        shape = (len(gears) - 1, k.shape[0])
        check_value("ShiftMap.upshift", self.upshift, (0.0, 150.0, False), shape)
        check_value("ShiftMap.downshift", self.downshift, (0.0, 150.0, False), shape)
        if isinstance(self.downshift, jax.core.Tracer):
            return
        up, down = np.asarray(self.upshift), np.asarray(self.downshift)
        for i in range(shape[0]):
            for j in range(shape[1]):
                if down[i, j] >= up[i, j]:
                    raise ValueError(
                        f"ShiftMap: the downshift {gears[i + 1]}->{gears[i]} at throttle "
                        f"{float(k[j]):g} is at {down[i, j]:g} m/s, at or above the upshift "
                        f"{gears[i]}->{gears[i + 1]} at {up[i, j]:g} m/s; a downshift line "
                        "must lie below its upshift line (hysteresis)"
                    )

    def index(self, gear: str) -> int:
        """Position of `gear` in `gears`; ValueError listing them."""
        if gear not in self.gears:
            raise ValueError(f"gear: allowed names {list(self.gears)}, got {gear!r}")
        return self.gears.index(gear)

    def upshift_speed(self, gear: str, throttle) -> Scalar:
        """m/s: the vehicle speed above which `gear` shifts up at `throttle`; +inf for the top
        gear."""
        i = self.index(gear)
        if i == len(self.gears) - 1:
            return jnp.asarray(jnp.inf)
        return jnp.interp(throttle, self.throttles, self.upshift[i])

    def downshift_speed(self, gear: str, throttle) -> Scalar:
        """m/s: the vehicle speed below which `gear` shifts down at `throttle`; 0 for the
        first gear (it never does)."""
        i = self.index(gear)
        if i == 0:
            return jnp.asarray(0.0)
        return jnp.interp(throttle, self.throttles, self.downshift[i - 1])


def next_gear(shift_map: ShiftMap, gear: str, vehicle_speed: float, throttle: float) -> str:
    """The gear the map selects from `gear` at `vehicle_speed` (m/s) and `throttle`: one up
    above the upshift line, one down below the downshift line, else `gear` (a concrete
    decision: single steps, the map's hysteresis keeping it from hunting)."""
    i = shift_map.index(gear)
    if vehicle_speed > float(shift_map.upshift_speed(gear, throttle)):
        return shift_map.gears[i + 1]
    if vehicle_speed < float(shift_map.downshift_speed(gear, throttle)):
        return shift_map.gears[i - 1]
    return gear


_TABLES = ("name", "gears", "throttles", "upshift", "downshift")


def load_shift_map(path: str) -> ShiftMap:
    """Read a shift map from the TOML file `path`.

    Keys: `gears` (list of names), `throttles` (list, -), `[upshift]` and `[downshift]` tables
    with one key per gear pair, `"1-2" = [m/s at each throttle knot]` for the upshift from 1
    to 2 and `"2-1"` for the downshift back (every pair of neighbouring gears, each once);
    `name` optional. Raises `ValueError` naming the file (and the line, pair or value) for an
    unreadable file, a missing or unknown key, a wrong length or a value out of range, and a
    downshift line at or above its upshift line.
    """
    toml_overrides(path, option="shift map")  # unreadable or not TOML: its clear error
    with open(path, "rb") as f:
        data: dict[str, Any] = tomllib.load(f)
    try:
        return shift_map_from_toml(data)
    except ValueError as e:
        raise ValueError(f"shift map {path}: {e}") from None


def shift_map_from_toml(data: dict[str, Any]) -> ShiftMap:
    """A `ShiftMap` from a parsed TOML table (`load_shift_map`'s layout)."""
    unknown = sorted(set(data) - set(_TABLES))
    if unknown:
        raise ValueError(f"unknown keys {unknown}; allowed {list(_TABLES)}")
    for key in ("gears", "throttles", "upshift", "downshift"):
        if key not in data:
            raise ValueError(f"missing key {key!r}")
    gears = data["gears"]
    if not isinstance(gears, list) or not all(isinstance(g, str) for g in gears):
        raise ValueError(f"gears: expected a list of gear names, got {gears!r}")
    gears = tuple(gears)
    rows = {}
    for table in ("upshift", "downshift"):
        lines = data[table]
        if not isinstance(lines, dict):
            raise ValueError(f"[{table}]: expected a table of gear pairs, got {lines!r}")
        pairs = pairs_of(gears, table)
        extra = sorted(set(lines) - set(pairs))
        missing = [p for p in pairs if p not in lines]
        if extra or missing:
            raise ValueError(
                f"[{table}]: expected the pairs {pairs}, missing {missing}, unknown {extra}"
            )
        rows[table] = [_numbers(f"[{table}] {p}", lines[p]) for p in pairs]
    knots = _numbers("throttles", data["throttles"])
    for table, values in rows.items():
        for p, row in zip(pairs_of(gears, table), values, strict=True):
            if len(row) != len(knots):
                raise ValueError(
                    f"[{table}] {p}: expected one speed per throttle knot ({len(knots)}), "
                    f"got {len(row)}"
                )
    return ShiftMap(
        gears=gears,
        throttles=np.asarray(knots),
        upshift=np.asarray(rows["upshift"]),
        downshift=np.asarray(rows["downshift"]),
    )


def pairs_of(gears: tuple[str, ...], table: str) -> list[str]:
    """The keys of a shift-map table: "1-2", ... for "upshift", "2-1", ... for "downshift"."""
    up = table == "upshift"
    return [f"{a}-{b}" if up else f"{b}-{a}" for a, b in zip(gears[:-1], gears[1:], strict=True)]


def _numbers(what: str, value) -> list[float]:
    if not isinstance(value, list) or not all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in value
    ):
        raise ValueError(f"{what}: expected a list of numbers, got {value!r}")
    return [float(x) for x in value]
