"""Override any parameter or scenario value by name (CLI `--set name=value`, TOML, Python)."""

from __future__ import annotations

import dataclasses
import tomllib
from typing import Any

import equinox as eqx
import jax.numpy as jnp


def _leaf_paths(module: eqx.Module, prefix: str = "") -> dict[str, tuple[str, ...]]:
    paths: dict[str, tuple[str, ...]] = {}
    for f in dataclasses.fields(module):
        value = getattr(module, f.name)
        path = prefix + f.name
        if isinstance(value, eqx.Module):
            paths.update({k: (f.name,) + v for k, v in _leaf_paths(value, path + ".").items()})
        else:
            paths[path] = (f.name,)
    return paths


def _replace_path(module: eqx.Module, path: tuple[str, ...], value: Any) -> eqx.Module:
    head, *rest = path
    if rest:
        return dataclasses.replace(module, **{head: _replace_path(getattr(module, head),
                                                                   tuple(rest), value)})
    old = getattr(module, head)
    if isinstance(old, (int, float, str)) and not isinstance(old, bool):
        value = type(old)(value)
    elif hasattr(old, "shape"):
        value = jnp.asarray(value, jnp.float64)
    return dataclasses.replace(module, **{head: value})


def with_overrides(params, scenario, overrides: dict[str, Any]):
    """Return `(params, scenario)` with `overrides` applied and validated.

    A name is a dotted path (`driveline.K9`, `schedule.t_torque`, `t_end`) or, when unique
    across both, the last component alone (`K9`, `throttle`). Unknown or ambiguous names raise
    `ValueError` listing the candidates; new values are validated as at construction.
    """
    tables = {"params": _leaf_paths(params), "scenario": _leaf_paths(scenario)}
    for name, value in overrides.items():
        name = name.removeprefix("params.").removeprefix("scenario.")
        hits = [(k, p) for k, paths in tables.items() for full, p in paths.items()
                if full == name or full.split(".")[-1] == name]
        exact = [(k, p) for k, paths in tables.items() for full, p in paths.items()
                 if full == name]
        hits = exact or hits
        if not hits:
            known = sorted(set(tables["params"]) | set(tables["scenario"]))
            raise ValueError(f"unknown parameter {name!r}; known names: {', '.join(known)}")
        if len(hits) > 1:
            raise ValueError(f"ambiguous parameter {name!r}: use one of "
                             f"{['.'.join(p) for _, p in hits]}")
        (where, path), = hits
        if where == "params":
            params = _replace_path(params, path, value)
        else:
            scenario = _replace_path(scenario, path, value)
    return params, scenario


def parse_assignment(text: str) -> tuple[str, Any]:
    """Parse `name=value` (value: a TOML value, e.g. 25000, 0.3, "x", [1, 2])."""
    if "=" not in text:
        raise ValueError(f"--set expects name=value, got {text!r}")
    name, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"--set {name}: cannot read value {raw!r}: {e}") from None
    return name.strip(), value


def load_toml(path: str) -> dict[str, Any]:
    """Flatten a TOML file's tables into dotted names (`[driveline] K9 = 2e4` -> driveline.K9)."""
    with open(path, "rb") as f:
        data = tomllib.load(f)

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            if isinstance(v, dict):
                out.update(flat(v, prefix + k + "."))
            else:
                out[prefix + k] = v
        return out
    return flat(data)
