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
import numbers
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

POSITIVE = (0.0, math.inf, False)  # lower bound excluded
NONNEGATIVE = (0.0, math.inf, True)
FINITE = (-math.inf, math.inf, True)
FRICTION = (0.0, 1.0, False)
"""Coulomb friction coefficients: > 0 and at most 1. The upper bound is an estimate: the pairs
of this model run in ATF (paper-based clutch linings, brass synchroniser cones, steel chamfers)
and have mu ~0.03-0.2; even dry steel on steel stays near 0.6-0.8, so a value above 1 is a
mistyped input (a percentage, a swapped field), not a material."""
FRICTION_NONNEGATIVE = (0.0, 1.0, True)
"""As `FRICTION`, with 0 (frictionless) allowed."""
COEFFICIENT = (0.0, 1.0, False)
"""A ratio of a measured to an ideal quantity, in (0, 1] by definition (e.g. an orifice's
discharge coefficient: actual over Bernoulli flow)."""


def to_float64(x: Any) -> Any:
    # Booleans, strings and anything that is not numeric are left as they are, so that
    # `check_declared` rejects them with the field's name (a bare conversion would turn True
    # into 1.0 silently, or raise a TypeError that names nothing).
    if isinstance(x, (bool, str, np.bool_)) or np.dtype(getattr(x, "dtype", "f8")).kind == "b":
        return x
    if isinstance(x, (list, tuple)) and any(isinstance(v, (bool, str)) for v in _flat(x)):
        return x
    try:
        return jnp.asarray(x, dtype=jnp.float64)
    except (TypeError, ValueError):
        return x


def _flat(x: Any):
    for v in x:
        if isinstance(v, (list, tuple)):
            yield from _flat(v)
        else:
            yield v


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
        converter=to_float64,
        metadata=dict(unit=unit, source=source, bounds=bounds, shape=shape, doc=doc),
    )


def _to_float_setting(x: Any) -> Any:
    # Static settings stay Python scalars (they are hashed into the jit cache key); a real
    # number becomes a float, anything else is left for the check to reject by name.
    if isinstance(x, numbers.Real) and not isinstance(x, bool):
        return float(x)
    return x


def setting(
    default: Any,
    unit: str,
    source: str,
    bounds: tuple[float, float, bool] = POSITIVE,
    kind: type = float,
    doc: str = "",
) -> Any:
    """A static `eqx.field` (a Python `int` or `float` that sets shapes or the horizon of a
    solve, not a traced leaf) with unit, source and allowed range, checked like `parameter`.

    `kind` is `int` (only integers, no booleans) or `float` (any real number, stored as float).
    """
    return eqx.field(
        static=True,
        default=default,
        converter=_to_float_setting if kind is float else None,
        metadata=dict(unit=unit, source=source, bounds=bounds, shape=(), doc=doc, kind=kind),
    )


def describe_bounds(bounds: tuple[float, float, bool]) -> str:
    lo, hi, lo_incl = bounds
    if lo == -math.inf and hi == math.inf:
        return "finite"
    left = "[" if lo_incl else "("
    return (
        f"{left}{lo:g}, {hi:g}]" if hi != math.inf else (f">= {lo:g}" if lo_incl else f"> {lo:g}")
    )


def check_value(
    name: str, value: Any, bounds: tuple[float, float, bool], shape: tuple[int, ...] | None
) -> None:
    """Raise `ValueError` naming `name` if a concrete `value` is outside `bounds` or `shape`."""
    if isinstance(value, jax.core.Tracer):
        return
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(
            f"{name}: expected a number (allowed range {describe_bounds(bounds)}), "
            f"got {value!r} ({type(value).__name__})"
        ) from None
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(
            f"{name}: must be finite (allowed range {describe_bounds(bounds)}), "
            f"got {arr if arr.ndim else value}"
        )
    lo, hi, lo_incl = bounds
    ok = (arr >= lo) if lo_incl else (arr > lo)
    ok = ok & (arr <= hi)
    if not np.all(ok):
        bad = arr[~ok] if arr.ndim else (value if isinstance(value, numbers.Number) else float(arr))
        raise ValueError(f"{name}: allowed range {describe_bounds(bounds)}, got {bad}")


class Parameters(eqx.Module):
    """Base of every parameter module: validates each declared field when built."""

    def __check_init__(self):
        check_declared(self)


def check_declared(module: eqx.Module) -> None:
    """Check every field of `module` declared with `parameter` or `setting` (type, range, shape).

    Raises `ValueError` naming `Class.field`, the value and the allowed range or type.
    """
    for f in dataclasses.fields(module):
        meta = f.metadata
        if "bounds" not in meta:
            continue
        name, value = f"{type(module).__name__}.{f.name}", getattr(module, f.name)
        kind = meta.get("kind")
        if kind is int and not (
            isinstance(value, numbers.Integral) and not isinstance(value, bool)
        ):
            raise ValueError(f"{name}: expected an integer, got {value!r} ({type(value).__name__})")
        if kind is float and not isinstance(value, float):
            raise ValueError(
                f"{name}: expected a real number, got {value!r} ({type(value).__name__})"
            )
        if (
            kind is None
            and not isinstance(value, jax.core.Tracer)
            and not (isinstance(value, jax.Array) and jnp.issubdtype(value.dtype, jnp.floating))
        ):
            raise ValueError(
                f"{name}: expected a real number or an array of them, got "
                f"{value!r} ({type(value).__name__})"
            )
        check_value(name, value, meta["bounds"], meta["shape"])


def parameter_table(module: eqx.Module, prefix: str = "") -> list[dict[str, Any]]:
    """Flatten a (nested) parameter module into rows of name, value, unit, source."""
    rows = []
    for f in dataclasses.fields(module):
        value = getattr(module, f.name)
        name = f"{prefix}{f.name}"
        if isinstance(value, eqx.Module):
            rows.extend(parameter_table(value, prefix=name + "."))
        elif "unit" in f.metadata:
            rows.append(
                dict(
                    name=name,
                    value=np.asarray(value).tolist(),
                    unit=f.metadata["unit"],
                    source=f.metadata["source"],
                    range=describe_bounds(f.metadata["bounds"]),
                )
            )
    return rows


def as_dict(module: eqx.Module) -> dict[str, Any]:
    """Every field of a (nested) module as plain Python values (nested dicts, lists, floats,
    ints, strings): a record of the values a run used, in the form `with_overrides` reads."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(module):
        value = getattr(module, f.name)
        if isinstance(value, eqx.Module):
            out[f.name] = as_dict(value)
        elif isinstance(value, (jax.Array, np.ndarray, np.generic)):
            out[f.name] = np.asarray(value).tolist()
        else:
            out[f.name] = value
    return out
