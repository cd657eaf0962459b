"""The complete parameter set of the model, one pytree."""

from __future__ import annotations

import equinox as eqx

from ..components._clutch import WetClutch
from ..components._engine import EngineMap
from ..components._synchroniser import Synchroniser
from ..components._vehicle import Vehicle
from ._driveline import Driveline


class Params(eqx.Module):
    """All physical parameters: `driveline` (Tables 2-3), `vehicle` (eq. 21), `engine` (Fig. 2),
    `clutch1`, `clutch2` (eq. 22; the same values for both, parameters.md section 3),
    `synchroniser` (S2, eqs 26-29, Table 1 and parameters.md section 5).

    A pytree of float64 leaves: `jax.grad` and `jax.vmap` act on any of them. Change a value
    with `eqx.tree_at(lambda p: p.driveline.K9, params, 25e3)` or `dctjax.with_overrides`.
    """

    driveline: Driveline = eqx.field(default_factory=Driveline)
    vehicle: Vehicle = eqx.field(default_factory=Vehicle)
    engine: EngineMap = eqx.field(default_factory=EngineMap)
    clutch1: WetClutch = eqx.field(default_factory=WetClutch)
    clutch2: WetClutch = eqx.field(default_factory=WetClutch)
    synchroniser: Synchroniser = eqx.field(default_factory=Synchroniser)


def paper_parameters() -> Params:
    """The default parameter set: the paper's Tables 1-3, completed with parameters.md where it
    is silent, and the structural shaft damping of `Driveline` (parameters.md section 8)."""
    return Params()


def paper_exact_parameters() -> Params:
    """Table 3 alone: as `paper_parameters` without the structural shaft damping."""
    return Params(driveline=Driveline(shaft_damping_ratio=0.0))


PARAMETER_SETS = {"default": paper_parameters, "paper-exact": paper_exact_parameters}
"""Named parameter sets (`dctjax ... --params NAME`, TOML `parameter_set = "NAME"`)."""


def parameter_set(name: str) -> Params:
    """The parameter set called `name` (`PARAMETER_SETS`); "paper_exact" is accepted too."""
    key = name.replace("_", "-")
    if key not in PARAMETER_SETS:
        raise ValueError(f"parameter set: allowed names {sorted(PARAMETER_SETS)}, got {name!r}")
    return PARAMETER_SETS[key]()
