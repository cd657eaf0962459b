"""Override any parameter or scenario value by name (CLI `--set name=value`, TOML, Python).

A value is parsed by the type its field declares: an integer setting (`state`, `max_phases`)
takes only integers, a real setting (`t_end`) or a scalar parameter (`K9`) only integers and
reals, an array parameter (`engine.speeds`) also (nested) lists of them, a string (`name`) only
a string. Booleans, strings, lists and tables are never converted to numbers: `state = 2.9` or
`K9 = true` is an error that names the parameter, the value and the expected type, not 2 or 1.0.

All overrides are applied first, then each module they touch is rebuilt and validated once
with all of its new values, so values that are valid only together (a schedule moved as a
whole: `t_prep` and `t_torque`) are accepted in any order.
"""

from __future__ import annotations

import dataclasses
import difflib
import numbers
import re
import tomllib
from collections.abc import Mapping
from typing import Any

import equinox as eqx
import jax
import numpy as np

_WHERE = ("params", "scenario")


@dataclasses.dataclass(frozen=True)
class _Leaf:
    where: str  # "params" or "scenario"
    path: tuple[str, ...]  # field names from the root module to the leaf
    owner: str  # class name of the module that holds the field
    field: dataclasses.Field
    current: Any

    @property
    def label(self) -> str:
        return f"{self.owner}.{self.field.name}"


def _leaves(module: eqx.Module, where: str, prefix: tuple[str, ...] = ()) -> dict[str, _Leaf]:
    out: dict[str, _Leaf] = {}
    for f in dataclasses.fields(module):
        value = getattr(module, f.name)
        path = prefix + (f.name,)
        if isinstance(value, eqx.Module):
            out.update(_leaves(value, where, path))
        else:
            out[".".join(path)] = _Leaf(where, path, type(module).__name__, f, value)
    return out


def _kind(leaf: _Leaf) -> str:
    """The declared type of a leaf: "int", "float", "array" or "str"."""
    meta = leaf.field.metadata
    if "kind" in meta:  # `_parameter.setting`
        return "int" if meta["kind"] is int else "float"
    if "unit" in meta:  # `_parameter.parameter`
        return "float" if meta["shape"] == () else "array"
    annotation = (
        leaf.field.type
        if isinstance(leaf.field.type, str)
        else getattr(leaf.field.type, "__name__", "")
    )
    if annotation in ("int", "float", "str"):
        return annotation
    current = leaf.current
    if isinstance(current, bool) or not isinstance(current, (int, float, str)):
        return "other"
    return type(current).__name__


_EXPECTED = {
    "int": "an integer",
    "float": "a number (integer or real)",
    "array": "a number or a (nested) list of numbers",
    "str": "a string",
}


def _describe(value: Any) -> str:
    """`value` with the name of its type as TOML and Python users know it."""
    if isinstance(value, bool):
        what = "a boolean"
    elif isinstance(value, str):
        what = "a string"
    elif isinstance(value, dict):
        what = "a table"
    elif isinstance(value, (list, tuple)):
        what = "a list"
    elif isinstance(value, numbers.Integral):
        what = "an integer"
    elif isinstance(value, numbers.Real):
        what = "a real number"
    else:
        what = type(value).__name__
    return f"{value!r} ({what})"


def _is_number(x: Any) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, (bool, np.bool_))


def _is_numeric_array(x: Any) -> bool:
    if isinstance(x, jax.core.Tracer):
        return True
    dtype = getattr(x, "dtype", None)
    return dtype is not None and np.dtype(dtype).kind in "iuf"


def _numeric_list(x: Any) -> bool:
    if isinstance(x, (list, tuple)):
        return len(x) > 0 and all(_numeric_list(v) for v in x)
    return _is_number(x)


def _parse(leaf: _Leaf, value: Any) -> Any:
    """`value` as the leaf's declared type; `ValueError` naming both if it is not one."""
    kind = _kind(leaf)
    if kind == "int" and isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return int(value)
    if kind == "float" and _is_number(value):
        return float(value)
    if kind == "float" and _is_numeric_array(value) and leaf.field.metadata.get("unit"):
        return value  # a JAX/NumPy scalar for a traced parameter
    if kind == "array" and (_is_number(value) or _numeric_list(value) or _is_numeric_array(value)):
        return value
    if kind == "str" and isinstance(value, str):
        return value
    expected = _EXPECTED.get(kind, f"a value like {leaf.current!r}")
    raise ValueError(f"{leaf.label}: expected {expected}, got {_describe(value)}")


def flatten(overrides: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Tables (dicts) into dotted names: `{"driveline": {"K9": 2e4}}` -> `{"driveline.K9": 2e4}`."""
    out: dict[str, Any] = {}
    for k, v in overrides.items():
        if isinstance(v, dict) and v:
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def is_setting(leaf) -> bool:
    """Whether a resolved leaf (`OverrideNames.resolve`) is a setting, which sets the shape or
    horizon of the solve (an integer such as `max_phases`, or a field without a unit), rather
    than a model parameter that can be fitted or sampled."""
    meta = leaf.field.metadata
    return "kind" in meta or "unit" not in meta


class OverrideNames:
    """Resolves an override's name to a leaf of `params` or `scenario`."""

    def __init__(self, params, scenario):
        self.tables = {
            "params": _leaves(params, "params"),
            "scenario": _leaves(scenario, "scenario"),
        }

    def hits(self, name: str) -> list[_Leaf]:
        where = _WHERE
        for w in _WHERE:
            if name.startswith(w + "."):
                where, name = (w,), name.removeprefix(w + ".")
        exact = [leaf for w in where for full, leaf in self.tables[w].items() if full == name]
        if exact or "." in name:
            return exact
        return [
            leaf
            for w in where
            for full, leaf in self.tables[w].items()
            if full.split(".")[-1] == name
        ]

    def is_module(self, name: str) -> bool:
        """Whether `name` (a table in TOML) is a module such as `driveline` or `params`."""
        for w in _WHERE:
            name = name.removeprefix(w + ".") if name != w else ""
        return not name or any(
            ("." + full).find("." + name + ".") >= 0
            for table in self.tables.values()
            for full in table
        )

    def resolve(self, name: str, value: Any) -> _Leaf:
        hits = self.hits(name)
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise ValueError(
                f"ambiguous parameter {name!r}: use one of {['.'.join(h.path) for h in hits]}"
            )
        parts = name.split(".")
        for i in range(len(parts) - 1, 0, -1):  # `t_end = {a = 1}` arrives as `t_end.a`
            head = self.hits(".".join(parts[:i]))
            if len(head) == 1:
                leaf = head[0]
                expected = _EXPECTED.get(_kind(leaf), "a value")
                raise ValueError(
                    f"{leaf.label}: expected {expected}, got a table ({name} = {value!r})"
                )
        known = sorted(set(self.tables["params"]) | set(self.tables["scenario"]))
        last = sorted({k.split(".")[-1] for k in known} | set(known))
        close = difflib.get_close_matches(name, last, n=3)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ValueError(f"unknown parameter {name!r}{hint}; known names: {', '.join(known)}")


def _rebuild(
    module: eqx.Module,
    where: str,
    prefix: tuple[str, ...],
    changes: dict[tuple[str, tuple[str, ...]], dict[str, tuple[Any, str, str]]],
):
    """`module` with every change under `prefix` applied; each module is built (and
    validated) once, with all of its new values, children first."""
    subs = {}
    for f in dataclasses.fields(module):
        child = getattr(module, f.name)
        path = prefix + (f.name,)
        if isinstance(child, eqx.Module) and any(
            w == where and p[: len(path)] == path for w, p in changes
        ):
            subs[f.name] = _rebuild(child, where, path, changes)
    own = changes.get((where, prefix), {})
    if not subs and not own:
        return module
    try:
        return dataclasses.replace(module, **subs, **{k: v for k, (v, _, _) in own.items()})
    except (ValueError, TypeError) as e:
        given = "; ".join(
            f"{name} = {value!r}" + (f" ({origin})" if origin else "")
            for value, name, origin in own.values()
        )
        raise ValueError(f"{e}" + (f" [overrides: {given}]" if given else "")) from None


def with_overrides(
    params, scenario, overrides: Mapping[str, Any], origins: Mapping[str, str] | None = None
):
    """Return `(params, scenario)` with `overrides` applied and validated.

    A name is a dotted path (`driveline.K9`, `schedule.t_torque`, `t_end`, optionally after
    `params.` or `scenario.`) or, when unique across both, the last component alone (`K9`,
    `throttle`); a nested table (`{"driveline": {"K9": 2e4}}`) stands for its dotted names.
    Values are parsed by the declared type of their field (module docstring). Later entries
    win where two names reach one field (a `--set` after the config file's value). Unknown or
    ambiguous names raise `ValueError` listing the candidates; bad values raise `ValueError`
    naming the field, the value and what is allowed.

    `origins` (optional) maps a name of `overrides` (after flattening tables) to where it came
    from (`"run.toml, line 3"`, `"--set"`); errors are prefixed with it.
    """
    names = OverrideNames(params, scenario)
    origins = {} if origins is None else origins
    changes: dict[tuple[str, tuple[str, ...]], dict[str, tuple[Any, str, str]]] = {}
    for name, value in flatten(overrides).items():
        origin = origins.get(name, "")
        if isinstance(value, dict) and not value and names.is_module(name):
            continue  # an empty `[driveline]` table changes nothing
        try:
            leaf = names.resolve(name, value)
            parsed = _parse(leaf, value)
        except ValueError as e:
            raise ValueError(f"{origin}: {e}" if origin else str(e)) from None
        changes.setdefault((leaf.where, leaf.path[:-1]), {})[leaf.path[-1]] = (parsed, name, origin)
    return (_rebuild(params, "params", (), changes), _rebuild(scenario, "scenario", (), changes))


_BARE_WORD = re.compile(r"[A-Za-z_][A-Za-z0-9_\-]*")


def parse_assignment(text: str) -> tuple[str, Any]:
    """Parse `name=value` (value: a TOML value, e.g. 25000, 0.3, "x", [1, 2], true).

    A bare word other than TOML's `true`, `false`, `inf`, `nan` is read as a string (so
    `--set name=demo` works and `--set K9=abc` is refused by K9's type, naming both).
    """
    if "=" not in text:
        raise ValueError(f"--set expects name=value, got {text!r}")
    name, raw = (part.strip() for part in text.split("=", 1))
    if not name:
        raise ValueError(f"--set expects name=value, got {text!r} (no name)")
    if not raw:
        raise ValueError(f"--set {name}: no value after '=' (got {text!r})")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError as e:
        if _BARE_WORD.fullmatch(raw):
            return name, raw
        raise ValueError(
            f"--set {name}: cannot read value {raw!r} as a TOML value "
            f'(number, "string", [list], true/false): {e}'
        ) from None
    return name, value


def _dotted(key: str) -> str:
    return ".".join(part.strip().strip("\"'") for part in key.split("."))


def _key_lines(text: str) -> dict[str, int]:
    """Line number of each dotted key of a TOML text (a scan for error messages only: the
    first line on which a `[table]` header or a `key =` assignment names it)."""
    lines: dict[str, int] = {}
    table = ""
    for n, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        header = re.match(r"\[\[?\s*([^\[\]]+?)\s*\]\]?", s)
        if header:
            table = _dotted(header.group(1))
            lines.setdefault(table, n)
            continue
        key = re.match(r"([A-Za-z0-9_\-.\"' ]+?)\s*=", s)
        if key:
            lines.setdefault(".".join(filter(None, (table, _dotted(key.group(1))))), n)
    return lines


def toml_overrides(path: str, option: str = "--config") -> tuple[dict[str, Any], dict[str, str]]:
    """Read a TOML file of overrides: `(flattened values, where each came from)`.

    The second dict maps each dotted name to `"PATH, line N"` (or `"PATH"`), for the errors of
    `with_overrides`. A file that cannot be read or is not valid TOML raises `ValueError`
    naming the file and the command-line `option` it was given with (and, for a syntax error,
    the line and column tomllib reports).
    """
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise ValueError(f"{option} {path}: cannot read the file: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8")
        data = tomllib.loads(text)
    except UnicodeDecodeError as e:
        raise ValueError(
            f"{option} {path}: not a UTF-8 text file ({e.reason} at byte {e.start})"
        ) from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{option} {path}: TOML syntax error: {e}") from None
    values = flatten(data)
    lines = _key_lines(text)
    origins = {}
    for name in values:
        parts = name.split(".")
        found = next(
            (
                lines[".".join(parts[:i])]
                for i in range(len(parts), 0, -1)
                if ".".join(parts[:i]) in lines
            ),
            None,
        )
        origins[name] = f"{path}, line {found}" if found else path
    return values, origins


def load_toml(path: str) -> dict[str, Any]:
    """Flatten a TOML file's tables into dotted names (`[driveline] K9 = 2e4` -> driveline.K9).

    Raises `ValueError` naming the file if it cannot be read or parsed (`toml_overrides`).
    """
    return toml_overrides(path)[0]
