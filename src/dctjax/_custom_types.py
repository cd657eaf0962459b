"""Array aliases used in signatures (jaxtyping), one place for the whole package."""

from jaxtyping import Array, ArrayLike, Bool, Float, Int

Scalar = Float[Array, ""]
ScalarLike = Float[ArrayLike, ""]
Angles = Float[Array, " n_coord"]
Speeds = Float[Array, " n_coord"]
Torques = Float[Array, " n_input"]
LockFlags = Float[Array, " n_lock"]

__all__ = [
    "Array",
    "ArrayLike",
    "Bool",
    "Float",
    "Int",
    "Scalar",
    "ScalarLike",
    "Angles",
    "Speeds",
    "Torques",
    "LockFlags",
]
