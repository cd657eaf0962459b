"""Declared, validated parameter fields.

Every physical value of the model is declared with `parameter(...)`: its default, unit, source and
allowed range live in one place, next to the field. Modules that derive from `Parameters` check
their fields when built, so bad input fails at construction with a `ValueError` that names the field
and the allowed range, never later as a NaN inside a solve.

Checks run on concrete values only. Inside `jit`/`vmap`/`grad` the leaves are tracers and the
module is rebuilt by pytree unflattening, which does not call `__init__`; values there are the
caller's responsibility, exactly as for any JAX function.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

POSITIVE = (0.0, math.inf, False)  # lower bound excluded
NONNEGATIVE = (0.0, math.inf, True)
FINITE = (-math.inf, math.inf, True)


def _to_float64(x: Any) -> jax.Array:
    return jnp.asarray(x, dtype=jnp.float64)


def parameter(
    default: Any,
    unit: str,
    source: str,
    bounds: tuple[float, float, bool] = POSITIVE,
    shape: tuple[int, ...] | None = (),
    doc: str = "",
) -> Any:
    """An `eqx.field` for a physical value with unit, source and allowed range.

    `bounds` is `(lower, upper, lower_inclusive)`; the upper bound is always inclusive.
    `shape=None` accepts any shape (checked by the owning module's `__check_init__`).
    """
    if isinstance(default, list):  # dataclass defaults must be immutable
        default = tuple(tuple(r) if isinstance(r, list) else r for r in default)
    return eqx.field(
        default=default,
        converter=_to_float64,
        metadata=dict(unit=unit, source=source, bounds=bounds, shape=shape, doc=doc),
    )


def describe_bounds(bounds: tuple[float, float, bool]) -> str:
    lo, hi, lo_incl = bounds
    if lo == -math.inf and hi == math.inf:
        return "finite"
    left = "[" if lo_incl else "("
    return f"{left}{lo:g}, {hi:g}]" if hi != math.inf else (
        f">= {lo:g}" if lo_incl else f"> {lo:g}")


def check_value(name: str, value: Any, bounds: tuple[float, float, bool],
                shape: tuple[int, ...] | None) -> None:
    """Raise `ValueError` naming `name` if a concrete `value` is outside `bounds` or `shape`."""
    if isinstance(value, jax.core.Tracer):
        return
    arr = np.asarray(value)
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite (allowed range {describe_bounds(bounds)}), "
                         f"got {arr if arr.ndim else float(arr)}")
    lo, hi, lo_incl = bounds
    ok = (arr >= lo) if lo_incl else (arr > lo)
    ok = ok & (arr <= hi)
    if not np.all(ok):
        bad = arr[~ok] if arr.ndim else float(arr)
        raise ValueError(f"{name}: allowed range {describe_bounds(bounds)}, got {bad}")


class Parameters(eqx.Module):
    """Base of every parameter module: validates each declared field when built."""

    def __check_init__(self):
        for f in dataclasses.fields(self):
            meta = f.metadata
            if "bounds" in meta:
                check_value(f"{type(self).__name__}.{f.name}", getattr(self, f.name),
                            meta["bounds"], meta["shape"])


def parameter_table(module: eqx.Module, prefix: str = "") -> list[dict[str, Any]]:
    """Flatten a (nested) parameter module into rows of name, value, unit, source."""
    rows = []
    for f in dataclasses.fields(module):
        value = getattr(module, f.name)
        name = f"{prefix}{f.name}"
        if isinstance(value, eqx.Module):
            rows.extend(parameter_table(value, prefix=name + "."))
        elif "unit" in f.metadata:
            rows.append(dict(name=name, value=np.asarray(value).tolist(),
                             unit=f.metadata["unit"], source=f.metadata["source"],
                             range=describe_bounds(f.metadata["bounds"])))
    return rows
