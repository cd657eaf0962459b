"""Model reduction: shafts held rigid, so that the solver's step is no longer set by their modes.

In an event-free stretch the adaptive step is limited by the stability of the stiffest shaft
modes (1.5-2 kHz: the CL2 plates against gear 2 on K5, the S2 hub on K6), far above the
3-100 Hz the paper studies. A reduced model holds chosen springs rigid: each becomes an exact
constraint `w . omega = 0` of the network (`NetworkBuilder.rigid`), held with the locked
couplings in one solve, so the shaft keeps the twist it starts with and the constraint's
multiplier is the torque it carries beyond that twist's `K (w . theta)`
(`Result.rigid_torque`; the shaft signals and the output torque include it). The start is the
full model's quasi-static one, which already satisfies the constraints (its accelerations are a
rigid-body motion), so the two models start from the same state.

Shafts are chosen by name (`ModelReduction(rigid=("K5", "K6"))`) or by a frequency cut
(`reduce_above_hz`): while the highest mode of any of the four powertrain states is above the
cut, the elastic shaft with the largest share of that mode's strain energy is made rigid. The
full model stays the default; `REDUCTIONS` names the presets.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import numpy as np
import scipy.linalg

from ..hybrid import Network, stiffness_matrix
from ._driveline import Driveline
from ._topology import STATE_LOCKS, dct_network, driveline_of

MIN_CUT_HZ = 100.0
"""Hz: the lowest `reduce_above_hz` accepted, the top of the paper's band of interest (3-100 Hz):
a lower cut would remove modes the paper's figures show."""


def _spring_names(params) -> tuple[str, ...]:
    return dct_network(driveline_of(params)).spring_names


def reduced_modes(net: Network, locked: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Undamped modes of `net` with the couplings `locked` (static indices) held and its rigid
    constraints: `(frequencies_hz (dof,), shapes (n, dof))`, ascending, rigid-body modes as 0 Hz
    (numpy, concrete values; the basis is the numerical null space of the held rows)."""
    rows = [np.asarray(net.coupling_weights)[list(locked)]]
    if net.constraint_weights is not None:
        rows.append(np.asarray(net.constraint_weights))
    held = np.concatenate(rows) if rows else np.zeros((0, net.size))
    basis = scipy.linalg.null_space(held) if held.shape[0] else np.eye(net.size)
    mass = basis.T @ (np.asarray(net.inertia)[:, None] * basis)
    stiff = basis.T @ np.asarray(stiffness_matrix(net)) @ basis
    eigval, eigvec = scipy.linalg.eigh(stiff, mass)
    eigval = np.where(eigval < 1e-9 * np.max(np.abs(eigval)), 0.0, eigval)
    return np.sqrt(eigval) / (2 * math.pi), basis @ eigvec


def _state_locked(state: int) -> tuple[int, ...]:
    return tuple(int(i) for i in np.flatnonzero(np.array(STATE_LOCKS[state])))


def highest_mode(params, rigid: tuple[str, ...] = ()) -> tuple[float, int]:
    """(frequency in Hz, state) of the highest mode over the powertrain states 1-4 with the
    shafts `rigid` held rigid."""
    net = dct_network(driveline_of(params), tuple(rigid))
    best = (0.0, 1)
    for state in STATE_LOCKS:
        freq, _ = reduced_modes(net, _state_locked(state))
        best = max(best, (float(freq[-1]), state))
    return best


def shafts_above(params, cut_hz: float) -> tuple[str, ...]:
    """The shafts to hold rigid so that no mode of states 1-4 is above `cut_hz` (Hz): one at a
    time, the elastic shaft with the largest share of the strain energy of the highest mode.
    Returned in the network's spring order."""
    _check_cut(cut_hz)
    d = driveline_of(params)
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(d)):
        raise ValueError(
            "reduce_above_hz: needs concrete parameter values to find the modes; under jit, "
            "vmap or grad give the shafts by name (ModelReduction(rigid=...), e.g. from "
            "shafts_above(nominal_params, cut))"
        )
    names = _spring_names(d)
    rigid: list[str] = []
    while True:
        net = dct_network(d, tuple(rigid))
        top = (0.0, None)
        for state in STATE_LOCKS:
            freq, shapes = reduced_modes(net, _state_locked(state))
            top = max(top, (float(freq[-1]), state), key=lambda x: x[0])
            if top[1] == state:
                shape = shapes[:, -1]
        if top[0] <= cut_hz:
            break
        strain = np.asarray(net.stiffness) * (np.asarray(net.spring_weights) @ shape) ** 2
        strain[[names.index(r) for r in rigid]] = -1.0
        rigid.append(names[int(np.argmax(strain))])
    return tuple(n for n in names if n in rigid)


def _check_cut(cut_hz) -> None:
    if not (
        isinstance(cut_hz, (int, float))
        and not isinstance(cut_hz, bool)
        and math.isfinite(cut_hz)
        and cut_hz >= MIN_CUT_HZ
    ):
        raise ValueError(
            f"reduce_above_hz: allowed a finite frequency >= {MIN_CUT_HZ:g} Hz "
            f"(the paper's band of interest ends at 100 Hz), got {cut_hz!r}"
        )


class ModelReduction(eqx.Module):
    """Which shafts a run holds rigid: `rigid` by name (springs "K1"-"K11") and/or every shaft
    `shafts_above(params, reduce_above_hz)` picks (Hz, >= `MIN_CUT_HZ`; None: no cut). Both
    empty is the full model. Static: each reduction is a compiled structure of its own."""

    rigid: tuple[str, ...] = eqx.field(static=True, default=())
    reduce_above_hz: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if isinstance(self.rigid, str) or not isinstance(self.rigid, tuple):
            raise ValueError(
                f"ModelReduction.rigid: allowed a tuple of spring names, got {self.rigid!r}"
            )
        names = _spring_names_default()
        for r in self.rigid:
            if r not in names:
                raise ValueError(f"rigid: allowed spring names {list(names)}, got {r!r}")
        if len(set(self.rigid)) != len(self.rigid):
            raise ValueError(f"rigid: each spring at most once, got {self.rigid!r}")
        if self.reduce_above_hz is not None:
            _check_cut(self.reduce_above_hz)

    def shafts(self, params) -> tuple[str, ...]:
        """The rigid shafts for `params`, in the network's spring order."""
        names = _spring_names(params)
        chosen = set(self.rigid)
        if self.reduce_above_hz is not None:
            chosen |= set(shafts_above(params, self.reduce_above_hz))
        return tuple(n for n in names if n in chosen)


@functools.cache
def _spring_names_default() -> tuple[str, ...]:
    # The names are static: traced abstractly (~20 ms) rather than built eagerly, which is a
    # compile of each small op (seconds at import, where `REDUCTIONS` is checked).
    return jax.eval_shape(_network_of, Driveline()).spring_names


def _network_of(d: Driveline):
    return dct_network(driveline_of(d))


REDUCTIONS: dict[str, ModelReduction] = {
    "full": ModelReduction(),
    "batch": ModelReduction(rigid=("K5",)),
}
"""Named model reductions (`reduction`): "full", every shaft elastic (the default); "batch",
K5 rigid (the CL2 plates - gear 2 shaft, whose 1.96 kHz mode is the highest): the setting for
batch work, measured on the four studies and the clutch shift (benchmarks/README.md, "Reduced
model"): stage, phase and event times within 0.17 ms of the full model and 20-30 % fewer steps;
the S2 lock impulse is 19 % larger (the dog teeth engage against the CL2 plates too), and in the
late-sync study, whose CL1 stick-slips, the shift hole and CL1 energy move by 3-5 %."""


def reduction(name: str) -> ModelReduction:
    """The named `ModelReduction` (`REDUCTIONS`); ValueError listing the names."""
    if name not in REDUCTIONS:
        raise ValueError(f"reduction: allowed names {sorted(REDUCTIONS)}, got {name!r}")
    return REDUCTIONS[name]
