"""Calibration inputs: the channels a measurement may hold, the CSV and MDF4 readers (every
column checked, named in errors by file and channel), the experiments (a scenario TOML and a
measurement, resampled onto the model's grid) and the fit specification (`--fit`, `--tie`,
`--nuisance`), resolved against the parameters before any solve."""

from __future__ import annotations

import csv
import math
import os
import re
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._output import write_csv as write_columns
from .._overrides import OverrideNames, is_setting, toml_overrides, with_overrides
from .._simulate import SCENARIOS, Scenario, output_grid
from ..analysis._metrics import output_torque
from ..dct._params import Params
from ..dct._topology import COORDINATES, LOCKS, dct_network

# --------------------------------------------------------------------------------------------
# Channels

_SPRINGS = ("K1", "K2", "K3", "K4", "K5", "K6", "K7", "K8", "K9", "K10", "K11")

CHANNELS: dict[str, str] = {
    **{f"{c}_dot": "rad/s" for c in COORDINATES},
    "output_torque": "N m",
    **{f"shaft_{k}": "N m" for k in _SPRINGS},
    **{f"slip_{c}": "rad/s" for c in LOCKS},
}
"""Channel name -> the unit the model gives it in (as `signals.csv`)."""

UNITS: dict[str, dict[str, float]] = {
    "rad/s": {"rad/s": 1.0, "1/s": 1.0, "rpm": 2.0 * math.pi / 60.0, "1/min": 2.0 * math.pi / 60.0},
    "N m": {"N m": 1.0, "Nm": 1.0, "N*m": 1.0, "N.m": 1.0, "kN m": 1e3, "kNm": 1e3},
    "s": {"s": 1.0, "ms": 1e-3},
}
"""Accepted measured units per model unit and their factor to it (rpm -> rad/s: 2 pi / 60)."""


def _unit_factor(unit: str, expected: str, where: str) -> float:
    norm = " ".join(unit.replace("\u00b7", " ").split())
    table = UNITS[expected]
    if norm in table:
        return table[norm]
    raise ValueError(
        f"{where}: unit {unit!r} is not one of {sorted(table)} (the channel is in {expected})"
    )


def model_channel(result, params: Params, name: str) -> jax.Array:
    """The model's channel `name` (`CHANNELS`) on the output grid, (N,), in its unit."""
    if name == "output_torque":
        return output_torque(result, params)
    if name.endswith("_dot") and name[:-4] in COORDINATES:
        return result.omega[:, COORDINATES.index(name[:-4])]
    if name.startswith("slip_") and name[5:] in LOCKS:
        return result.slip[:, LOCKS.index(name[5:])]
    if name.startswith("shaft_"):
        net = dct_network(params.driveline)
        i = net.spring_names.index(name[6:])
        return (result.theta @ net.spring_weights[i]) * net.stiffness[i] + result.rigid_torque(
            name[6:]
        )
    raise ValueError(f"unknown channel {name!r}; known channels: {', '.join(CHANNELS)}")


# --------------------------------------------------------------------------------------------
# Measurements


class Channel(eqx.Module):
    """One measured channel: `time` (n,) s, strictly increasing; `values` (n,) in the model's
    unit (`CHANNELS`); `source`: the file it came from (for errors and the report)."""

    name: str = eqx.field(static=True)
    time: np.ndarray
    values: np.ndarray
    source: str = eqx.field(static=True)


def _check_channel(source: str, name: str, t, y) -> Channel:
    where = f"{source}, channel {name!r}"
    t, y = np.asarray(t, float), np.asarray(y, float)
    if t.size < 2:
        raise ValueError(f"{where}: needs at least 2 samples, got {t.size}")
    if not np.all(np.isfinite(t)):
        raise ValueError(
            f"{where}: time has {np.sum(~np.isfinite(t))} NaN/inf sample(s), "
            f"the first at row {int(np.flatnonzero(~np.isfinite(t))[0]) + 1}"
        )
    bad = ~np.isfinite(y)
    if bad.any():
        raise ValueError(
            f"{where}: {int(bad.sum())} NaN/inf value(s), the first at t = "
            f"{t[bad][0]:g} s (row {int(np.flatnonzero(bad)[0]) + 1})"
        )
    dt = np.diff(t)
    if np.any(dt == 0):
        i = int(np.flatnonzero(dt == 0)[0])
        raise ValueError(f"{where}: duplicated time {t[i]:g} s (rows {i + 1} and {i + 2})")
    if np.any(dt < 0):
        i = int(np.flatnonzero(dt < 0)[0])
        raise ValueError(
            f"{where}: time not increasing, {t[i]:g} s then {t[i + 1]:g} s "
            f"(rows {i + 1} and {i + 2})"
        )
    return Channel(name, t, y, source)


_HEADER = re.compile(r"^\s*([^\[\]]+?)\s*\[\s*([^\[\]]*?)\s*\]\s*$")


def read_csv(path: str, channels: Sequence[str] | None = None) -> dict[str, Channel]:
    """Channels of a CSV file: a header row `time [s], NAME [UNIT], ...` (every column name
    with its unit in brackets; names from `CHANNELS`, units from `UNITS`), then rows of numbers
    (no empty cells). Columns not in `CHANNELS` are ignored unless `channels` names them.
    `channels` (default: every known column) must all be present. `ValueError` naming the
    file, the channel and the problem otherwise."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise ValueError(f"{path}: cannot read the file: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a UTF-8 text file ({e.reason})") from None
    if not rows:
        raise ValueError(f"{path}: empty file; expected a header 'time [s], NAME [UNIT], ...'")
    header = []
    for j, cell in enumerate(rows[0]):
        m = _HEADER.match(cell)
        if not m:
            raise ValueError(
                f"{path}: column {j + 1} header {cell!r} is not 'NAME [UNIT]' "
                "(e.g. 'time [s]', 'output_torque [N m]')"
            )
        header.append((m.group(1), m.group(2)))
    names = [n for n, _ in header]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        cols = {n: [j + 1 for j, m in enumerate(names) if m == n] for n in twice}
        raise ValueError(
            f"{path}: channel(s) given in more than one column, "
            + "; ".join(f"{n!r} in columns {', '.join(map(str, js))}" for n, js in cols.items())
            + " (which one is meant?); keep one column per channel"
        )
    _refuse_repeated(path, channels)
    if "time" not in names:
        raise ValueError(f"{path}: no 'time [s]' column (columns: {', '.join(names)})")
    wanted = [n for n in names if n in CHANNELS] if channels is None else list(channels)
    for c in wanted:
        if c not in CHANNELS:
            raise ValueError(
                f"{path}, channel {c!r}: unknown channel; known channels: {', '.join(CHANNELS)}"
            )
        if c not in names:
            raise ValueError(f"{path}, channel {c!r}: missing (columns: {', '.join(names)})")
    data = np.full((len(rows) - 1, len(header)), np.nan)
    for i, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise ValueError(f"{path}: row {i + 2} has {len(row)} cells, the header {len(header)}")
        for j, cell in enumerate(row):
            try:
                data[i, j] = float(cell)
            except ValueError:
                raise ValueError(
                    f"{path}, channel {names[j]!r}: row {i + 2}: {cell!r} is not a number"
                ) from None
    jt = names.index("time")
    t = data[:, jt] * _unit_factor(header[jt][1], "s", f"{path}, channel 'time'")
    out = {}
    for c in wanted:
        j = names.index(c)
        factor = _unit_factor(header[j][1], CHANNELS[c], f"{path}, channel {c!r}")
        out[c] = _check_channel(path, c, t, data[:, j] * factor)
    return out


def _refuse_repeated(path: str, channels: Sequence[str] | None) -> None:
    """`ValueError` for a channel asked for twice (`--channels a,a`)."""
    twice = sorted({c for c in channels or () if list(channels).count(c) > 1})
    if twice:
        raise ValueError(f"{path}: channel(s) {', '.join(map(repr, twice))} asked for twice")


def read_mdf(path: str, channels: Sequence[str]) -> dict[str, Channel]:
    """Channels of an ASAM MDF file (MDF4, read with asammdf): each channel by its name, its
    own time base (s) and its unit (`UNITS`; an empty unit is refused)."""
    try:
        import asammdf
    except ImportError:
        raise ValueError(f"{path}: reading MDF needs asammdf (pip install 'dctjax[mdf]')") from None
    if not os.path.isfile(path):
        raise ValueError(f"{path}: cannot read the file: no such file")
    try:
        mdf = asammdf.MDF(path)
    except Exception as e:  # asammdf raises many types for a file that is not MDF
        raise ValueError(f"{path}: not a readable MDF file: {e}") from None
    try:
        _refuse_repeated(path, channels)
        present = set(mdf.channels_db)
        out = {}
        for c in channels:
            if c not in CHANNELS:
                raise ValueError(
                    f"{path}, channel {c!r}: unknown channel; known channels: {', '.join(CHANNELS)}"
                )
            if c not in present:
                raise ValueError(
                    f"{path}, channel {c!r}: missing (channels: "
                    f"{', '.join(sorted(n for n in present if n != 't'))})"
                )
            if len(mdf.channels_db[c]) > 1:
                raise ValueError(
                    f"{path}, channel {c!r}: recorded {len(mdf.channels_db[c])} times (groups "
                    f"{', '.join(str(g) for g, _ in mdf.channels_db[c])}; which one is meant?); "
                    "export one occurrence per channel"
                )
            sig = mdf.get(c)
            factor = _unit_factor(str(sig.unit or ""), CHANNELS[c], f"{path}, channel {c!r}")
            out[c] = _check_channel(path, c, sig.timestamps, np.asarray(sig.samples) * factor)
    finally:
        mdf.close()
    return out


def read_measurement(path: str, channels: Sequence[str] | None = None) -> dict[str, Channel]:
    """CSV (`read_csv`) or MDF (`.mf4`/`.mdf`, `read_mdf`; `channels` required) by suffix."""
    if os.path.splitext(path)[1].lower() in (".mf4", ".mdf"):
        if channels is None:
            raise ValueError(f"{path}: an MDF file needs the channels to read (--channels)")
        return read_mdf(path, channels)
    return read_csv(path, channels)


def write_csv(path: str, ts: np.ndarray, channels: dict[str, np.ndarray]) -> None:
    """Write channels in `read_csv`'s format (time in s, channels in their `CHANNELS` unit),
    atomically (the shared CSV writer)."""
    cols = {"time": np.asarray(ts, float)} | {c: np.asarray(v, float) for c, v in channels.items()}
    header = ["time [s]"] + [f"{c} [{CHANNELS[c]}]" for c in channels]
    write_columns(path, cols, digits=9, header=header)


NOISE_FLOOR = 1e-9
"""Smallest noise level (in the channel's unit) an estimate may return (estimate: keeps a
noise-free twin channel from a division by zero; such a channel then dominates the fit)."""


def estimate_noise(values: np.ndarray) -> float:
    """Noise standard deviation of a sampled signal from its second differences (a high-pass:
    for white noise of sigma, `y[i+1] - 2 y[i] + y[i-1]` has a standard deviation of
    sqrt(6) sigma, while a signal smooth on the sampling interval contributes little), taken
    robustly (1.4826 x median absolute deviation). An estimate: it reads high if the sampling
    is too coarse for the signal (shuffle at 7 Hz sampled at 1 kHz adds ~1e-3 of its
    amplitude)."""
    d2 = np.diff(np.asarray(values, float), 2)
    mad = np.median(np.abs(d2 - np.median(d2)))
    return max(1.4826 * mad / math.sqrt(6.0), NOISE_FLOOR)


# --------------------------------------------------------------------------------------------
# Experiments


class Experiment(eqx.Module):
    """A scenario and the channels measured in it, resampled onto the output grid.

    `params`, `scenario`: the experiment's parameters and scenario (TOML overrides applied);
    `channels`: names (static); `measured` (nc, n) in the channel units on the grid points
    `index` (n,) (those in the fit window); `raw`: the channels as read (for the noise
    estimate and the figures); `source`: "scenario.toml:measured.csv".
    """

    name: str = eqx.field(static=True)
    params: Params
    scenario: Scenario
    channels: tuple[str, ...] = eqx.field(static=True)
    index: np.ndarray
    measured: np.ndarray
    raw: dict
    source: str = eqx.field(static=True)

    @property
    def ts(self) -> np.ndarray:
        return output_grid(self.scenario)[self.index]


def read_scenario(path: str, params: Params | None = None) -> tuple[Params, Scenario, tuple, dict]:
    """`(params, scenario, fit_window, overrides)` of a scenario TOML (module docstring)."""
    values, origins = toml_overrides(path, "--experiment")
    base = values.pop("scenario", None)
    origin = origins.pop("scenario", path)
    if not isinstance(base, str) or base not in SCENARIOS:
        raise ValueError(f"{origin}: scenario = must name one of {sorted(SCENARIOS)}, got {base!r}")
    window = values.pop("fit_window", None)
    w_origin = origins.pop("fit_window", path)
    params, scenario = with_overrides(
        Params() if params is None else params, SCENARIOS[base](), values, origins
    )
    if window is None:
        window = [0.0, scenario.t_end]
    if (
        not isinstance(window, list)
        or len(window) != 2
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in window)
        or not 0.0 <= window[0] < window[1] <= scenario.t_end
    ):
        raise ValueError(
            f"{w_origin}: fit_window must be [t0, t1] s with 0 <= t0 < t1 <= t_end "
            f"= {scenario.t_end:g} s, got {window!r}"
        )
    values["scenario"] = base
    return params, scenario, (float(window[0]), float(window[1])), values


def experiment(
    scenario_path: str,
    measured_path: str,
    channels: Sequence[str] | None = None,
    params: Params | None = None,
) -> Experiment:
    """Read and check one experiment; `channels` (default: every known column of a CSV)."""
    p, sc, (t0, t1), _ = read_scenario(scenario_path, params)
    data = read_measurement(measured_path, channels)
    if not data:
        raise ValueError(f"{measured_path}: no known channel (known: {', '.join(CHANNELS)})")
    ts = output_grid(sc)
    index = np.flatnonzero((ts >= t0 - 1e-12) & (ts <= t1 + 1e-12))
    rows = []
    for name, ch in data.items():
        lo, hi = ch.time[0], ch.time[-1]
        tol = 1e-9 + 1e-6 * sc.output_interval
        if lo > t0 + tol or hi < t1 - tol:
            raise ValueError(
                f"{measured_path}, channel {name!r}: covers {lo:g}..{hi:g} s, which "
                f"does not hold the fit window {t0:g}..{t1:g} s of "
                f"{scenario_path} (horizon 0..{sc.t_end:g} s)"
            )
        rows.append(np.interp(ts[index], ch.time, ch.values))
    return Experiment(
        os.path.basename(scenario_path),
        p,
        sc,
        tuple(data),
        index,
        np.array(rows),
        data,
        f"{scenario_path}:{measured_path}",
    )


# --------------------------------------------------------------------------------------------
# What is fitted


class Transform(eqx.Module):
    """Map between a fitted variable x (unconstrained) and a value; `scale` (> 0) relates a
    standard error of x to one of the value's natural size in the verdicts."""

    kind: str = eqx.field(static=True)  # "log", "bounded" or "linear"
    lower: float = eqx.field(static=True, default=0.0)
    upper: float = eqx.field(static=True, default=1.0)
    scale: float = eqx.field(static=True, default=1.0)

    def value(self, x, start):
        if self.kind == "log":
            return start * jnp.exp(x)
        if self.kind == "bounded":
            return self.lower + (self.upper - self.lower) * jax.nn.sigmoid(x)
        return start + self.scale * x

    def start(self, value: float) -> float:
        if self.kind == "bounded":
            u = (value - self.lower) / (self.upper - self.lower)
            return float(np.log(u / (1.0 - u)))
        return 0.0


class FitParameter(eqx.Module):
    """A fitted model parameter: `name` as given, `where` ("params"/"scenario") and `path`
    (field names) from `_overrides`, `start` (its value in the first experiment), the
    transform, and `tied` (names of further parameters set to the same value)."""

    name: str = eqx.field(static=True)
    where: str = eqx.field(static=True)
    path: tuple[str, ...] = eqx.field(static=True)
    start: float = eqx.field(static=True)
    transform: Transform
    tied: tuple[tuple[str, str, tuple[str, ...]], ...] = eqx.field(static=True, default=())


class Nuisance(eqx.Module):
    """A sensor parameter of a channel: `kind` "delay" (s), "gain" (-) or "offset" (channel
    unit); `name` = "CHANNEL.KIND"."""

    channel: str = eqx.field(static=True)
    kind: str = eqx.field(static=True)
    transform: Transform

    @property
    def name(self) -> str:
        return f"{self.channel}.{self.kind}"

    @property
    def start(self) -> float:
        return 1.0 if self.kind == "gain" else 0.0


DELAY_SCALE = 1e-3
"""s per unit of a delay's fitted variable (estimate: sensor delays are ms; it keeps the
Jacobian's columns of similar size)."""


def parse_fit(text: str) -> tuple[str, Transform]:
    """`NAME`, `NAME:log` or `NAME:bounded:LO:HI` (a CLI `--fit`)."""
    parts = text.split(":")
    name = parts[0].strip()
    if not name:
        raise ValueError(f"--fit {text!r}: no parameter name")
    if len(parts) == 1 or parts[1:] == ["log"]:
        return name, Transform("log")
    if parts[1] == "bounded" and len(parts) == 4:
        try:
            lo, hi = float(parts[2]), float(parts[3])
        except ValueError:
            raise ValueError(f"--fit {text!r}: bounds must be numbers") from None
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ValueError(f"--fit {text!r}: bounds must be finite with LO < HI")
        return name, Transform("bounded", lo, hi)
    raise ValueError(f"--fit {text!r}: expected NAME, NAME:log or NAME:bounded:LO:HI")


def _resolve(names: OverrideNames, name: str):
    leaf = names.resolve(name, None)
    if is_setting(leaf):
        raise ValueError(
            f"--fit {name}: {leaf.label} is a setting (it sets the shape or horizon of the "
            "solve), not a model parameter; nothing of it can be fitted"
        )
    if leaf.field.metadata.get("shape", None) != ():
        raise ValueError(
            f"--fit {name}: {leaf.label} is not a scalar parameter (only scalar "
            "parameters declared with a unit can be fitted)"
        )
    return leaf


def fit_parameters(
    params: Params,
    scenario: Scenario,
    fits: Sequence[str | tuple[str, Transform]],
    ties: Sequence[str] = (),
) -> tuple[FitParameter, ...]:
    """Resolve `fits` (`parse_fit` strings or `(name, Transform)`) and `ties` (`"K11=K9"`)
    against `params` and `scenario`. `ValueError` for unknown or ambiguous names, a tie to a
    parameter not fitted, a parameter fitted or tied twice, or a log transform of a value
    that is not > 0, or a start outside the bounds."""
    names = OverrideNames(params, scenario)
    parsed = [parse_fit(f) if isinstance(f, str) else f for f in fits]
    seen: dict[tuple[str, tuple[str, ...]], str] = {}
    out, tied_to = [], {}
    for text in ties:
        if "=" not in text:
            raise ValueError(f"--tie {text!r}: expected NAME=FITTED (e.g. K11=K9)")
        a, b = (s.strip() for s in text.split("=", 1))
        tied_to.setdefault(b, []).append(a)
    resolved = {}
    for name, _ in parsed:
        leaf = _resolve(names, name)
        key = (leaf.where, leaf.path)
        if key in seen:
            raise ValueError(
                f"--fit {name}: {'.'.join(leaf.path)} is fitted twice (also as {seen[key]})"
            )
        seen[key] = name
        resolved[name] = leaf
    by_path = {(leaf.where, leaf.path): n for n, leaf in resolved.items()}
    ties_of: dict[str, list[str]] = {}
    for b, tied in tied_to.items():
        target = _resolve(names, b)
        hit = by_path.get((target.where, target.path))
        if hit is None:
            raise ValueError(f"--tie {tied[0]}={b}: {b} is not fitted (add --fit {b})")
        ties_of.setdefault(hit, []).extend(tied)
    tied_to = ties_of
    for name, tr in parsed:
        leaf = resolved[name]
        start = float(np.asarray(leaf.current))
        if tr.kind == "log" and not start > 0:
            raise ValueError(
                f"--fit {name}: a log transform needs a value > 0, "
                f"{'.'.join(leaf.path)} = {start:g}; use "
                f"{name}:bounded:LO:HI"
            )
        if tr.kind == "bounded" and not tr.lower < start < tr.upper:
            raise ValueError(
                f"--fit {name}: start {start:g} is not inside the bounds "
                f"({tr.lower:g}, {tr.upper:g})"
            )
        tied = []
        for t in tied_to.get(name, []):
            tl = _resolve(names, t)
            key = (tl.where, tl.path)
            if key in seen:
                raise ValueError(
                    f"--tie {t}={name}: {'.'.join(tl.path)} is already fitted or "
                    f"tied (as {seen[key]})"
                )
            seen[key] = t
            tied.append((t, tl.where, tl.path))
        out.append(FitParameter(name, leaf.where, leaf.path, start, tr, tuple(tied)))
    return tuple(out)


def parse_nuisance(text: str) -> tuple[Nuisance, ...]:
    """`CHANNEL:delay,gain,offset` (any of the three; a CLI `--nuisance`)."""
    if ":" not in text:
        raise ValueError(f"--nuisance {text!r}: expected CHANNEL:delay,gain,offset")
    channel, kinds = (s.strip() for s in text.split(":", 1))
    if channel not in CHANNELS:
        raise ValueError(
            f"--nuisance {text!r}: unknown channel {channel!r}; known channels: "
            f"{', '.join(CHANNELS)}"
        )
    out = []
    for k in (s.strip() for s in kinds.split(",")):
        if k == "delay":
            out.append(Nuisance(channel, k, Transform("linear", scale=DELAY_SCALE)))
        elif k == "gain":
            out.append(Nuisance(channel, k, Transform("log")))
        elif k == "offset":
            out.append(Nuisance(channel, k, Transform("linear")))  # scaled by sigma later
        else:
            raise ValueError(f"--nuisance {text!r}: {k!r} is not delay, gain or offset")
    return tuple(out)


def _set(module, path, value):
    return eqx.tree_at(lambda m: _get(m, path), module, value)


def _get(module, path):
    for p in path:
        module = getattr(module, p)
    return module
