"""Checks of traced parameter values inside a jit-compiled run.

The constructors of `Parameters` modules check concrete values (`_parameter.check_value`), but a
module changed with `eqx.tree_at`, rebuilt from traced leaves inside `jit`/`vmap`/`grad`, or
unflattened from a pytree is not checked: a NaN or out-of-range stiffness would then reach the
solver, which fails only after many steps or not at all. `checked` re-applies each field's
declared bounds (`parameter(..., bounds=...)` metadata) to the traced leaves with
`equinox.branched_error_if`, which raises at run time, also under `jit`, naming the first bad
field; it is transparent to `jax.grad` and `jax.vmap` (under vmap it raises if any lane fails).
Cross-field checks of `__check_init__` (orderings, table shapes) are not repeated.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._parameter import describe_bounds


def _declared(module, prefix: str = ""):
    """`(name, bounds, value)` of every declared parameter field of a (nested) module."""
    if not dataclasses.is_dataclass(module):
        return
    prefix = prefix or type(module).__name__
    for f in dataclasses.fields(module):
        value = getattr(module, f.name, None)
        name = f"{prefix}.{f.name}"
        if isinstance(value, eqx.Module):
            yield from _declared(value, name)
        elif "bounds" in f.metadata and eqx.is_array_like(value):
            yield name, f.metadata["bounds"], value


def checked(tree, *modules_and_prefixes):
    """`tree` unchanged, with a run-time error if a declared field of a module is out of bounds.

    `modules_and_prefixes`: `(module, prefix)` pairs whose declared fields are checked: a field
    is bad when any element is non-finite or outside its `bounds` (`(lower, upper,
    lower_inclusive)`; the upper bound inclusive). The error names the first bad field
    (`"Params.driveline.K9"`; `prefix` replaces the class name) in the order of the pairs and
    their fields. Works on concrete and traced leaves alike. Use the returned `tree`
    downstream: an unused result would let the check be compiled away.

    Every element of every field is checked in one vectorised comparison against its field's
    bounds (one check per field would be a compiled kernel per field, over a hundred in each
    program that simulates).
    """
    values, lower, upper, inclusive, owner, messages = [], [], [], [], [], []
    for module, prefix in modules_and_prefixes:
        for name, bounds, value in _declared(module, prefix):
            lo, hi, lo_incl = bounds
            x = jnp.ravel(jnp.asarray(value, jnp.float64))
            values.append(x)
            lower.append(np.full(x.shape, lo, np.float64))
            upper.append(np.full(x.shape, hi, np.float64))
            inclusive.append(np.full(x.shape, bool(lo_incl)))
            owner.append(np.full(x.shape, len(messages), np.int32))
            messages.append(
                f"{name}: must be finite and in the allowed range {describe_bounds(bounds)} (a "
                "value set without its constructor, e.g. by eqx.tree_at, bypasses that check)"
            )
    if not values:
        return tree
    x = jnp.concatenate(values)
    lo, hi = np.concatenate(lower), np.concatenate(upper)
    above = jnp.where(np.concatenate(inclusive), x >= lo, x > lo)
    bad = ~(jnp.isfinite(x) & above & (x <= hi))
    field = jnp.asarray(np.concatenate(owner))[jnp.argmax(bad)]
    return eqx.branched_error_if(tree, jnp.any(bad), field, tuple(messages))
