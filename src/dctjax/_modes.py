"""Undamped natural frequencies and mode shapes of a network in a lock set."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, Float
from ._dct import STATE_LOCKS, _driveline_of, dct_network
from ._network import Network, constrained_basis, stiffness_matrix

RIGID_TOLERANCE = 1e-9
"""Eigenvalues below this fraction of the largest are rigid-body modes (reported as 0 Hz)."""


def network_modes(net: Network, locked: tuple[int, ...]):
    """Modes of `net` with the couplings `locked` (static indices) held.

    **Returns:** `(frequencies_hz (dof,), shapes (n, dof), rigid (dof,) bool)`, ascending, with
    the shapes mass-normalised (shapes^T M shapes = I) in the full coordinates.
    """
    basis = constrained_basis(net, locked)
    mass = basis.T @ (net.inertia[:, None] * basis)
    stiff = basis.T @ stiffness_matrix(net) @ basis
    chol = jnp.linalg.cholesky(mass)
    half = jnp.linalg.solve(chol, jnp.linalg.solve(chol, stiff).T).T  # L^-1 K L^-T
    eigval, eigvec = jnp.linalg.eigh(0.5 * (half + half.T))
    rigid = eigval < RIGID_TOLERANCE * jnp.max(jnp.abs(eigval))
    safe = jnp.where(rigid, 1.0, eigval)
    freq = jnp.where(rigid, 0.0, jnp.sqrt(safe) / (2 * jnp.pi))
    shapes = basis @ jnp.linalg.solve(chol.T, eigvec)
    return freq, shapes, rigid


def natural_frequencies(params, state: int) -> tuple[Float[Array, " dof"], Float[Array, "14 dof"]]:
    """Undamped natural frequencies (Hz, rigid-body modes as 0) and mode shapes of State 1-4.

    `params` is a `Params` or `Driveline`. The shapes are columns in `COORDINATES` order,
    mass-normalised. Differentiable in the driveline values.
    """
    if state not in STATE_LOCKS:
        raise ValueError(f"state: allowed values 1, 2, 3, 4, got {state!r}")
    locked = tuple(int(i) for i in np.flatnonzero(np.array(STATE_LOCKS[state])))
    freq, shapes, _ = network_modes(dct_network(_driveline_of(params)), locked)
    return freq, shapes


def shuffle_frequency(params, state: int) -> float:
    """Frequency (Hz) of the shuffle mode of State 1-4: the elastic mode in which the two
    tyre-and-half-vehicle inertias (theta13, theta15) swing most in phase. The 2.31 Hz mode, in
    which they swing in anti-phase, is excluded by that measure."""
    freq, shapes = (np.asarray(x) for x in natural_frequencies(params, state))
    in_phase = np.where(freq > 0, (shapes[11] + shapes[13]) ** 2, 0.0)
    return float(freq[np.argmax(in_phase)])
