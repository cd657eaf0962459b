"""Natural frequencies, mode shapes and damping ratios of a network in a lock set."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._custom_types import Array, Float
from ..dct._topology import COORDINATE_INDEX, STATE_LOCKS, _driveline_of, dct_network
from ..hybrid import Network, constrained_basis, damping_matrix, stiffness_matrix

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


def network_damping_ratios(net: Network, locked: tuple[int, ...]) -> np.ndarray:
    """Damping ratio of each undamped mode of `network_modes(net, locked)` (numpy, (dof,)).

    From the complex eigenvalues `lam` of the damped linear model `M q'' + C q' + K q = 0` in
    the constrained coordinates: zeta = -Re(lam) / |lam| for each oscillatory pair. Each
    undamped elastic mode takes the damped mode whose shape is closest to its own (largest
    modal assurance criterion, mass weighted), so the order is that of `network_modes`.
    Rigid-body modes and modes that damping made non-oscillatory (zeta >= 1) read NaN.
    """
    freq, _, rigid = (np.asarray(x) for x in network_modes(net, locked))
    basis = np.asarray(constrained_basis(net, locked))
    mass = basis.T @ (np.asarray(net.inertia)[:, None] * basis)
    stiff = basis.T @ np.asarray(stiffness_matrix(net)) @ basis
    damp = basis.T @ np.asarray(damping_matrix(net)) @ basis
    n = mass.shape[0]
    state = np.block(
        [
            [np.zeros((n, n)), np.eye(n)],
            [-np.linalg.solve(mass, stiff), -np.linalg.solve(mass, damp)],
        ]
    )
    lam, vec = np.linalg.eig(state)
    osc = lam.imag > 1e-9 * np.max(np.abs(lam))
    lam, shapes = lam[osc], vec[:n, osc]
    zeta = -lam.real / np.abs(lam)
    chol = np.linalg.cholesky(mass)
    half = np.linalg.solve(chol, np.linalg.solve(chol, stiff).T).T
    _, undamped = np.linalg.eigh(0.5 * (half + half.T))
    undamped = np.linalg.solve(chol.T, undamped)  # ascending, as network_modes
    cross = np.abs(undamped.T @ mass @ shapes) ** 2
    norm_u = np.einsum("ij,ik,kj->j", undamped, mass, undamped)
    norm_d = np.real(np.einsum("ij,ik,kj->j", shapes.conj(), mass, shapes))
    mac = cross / np.outer(norm_u, norm_d)
    out = np.full(n, np.nan)
    taken: set[int] = set()
    for i in np.argsort(-mac.max(axis=1)):  # best-matched modes first
        if rigid[i]:
            continue
        for j in np.argsort(-mac[i]):
            if j not in taken:
                out[i] = zeta[j]
                taken.add(int(j))
                break
    del freq
    return out


def damping_ratios(params, state: int) -> np.ndarray:
    """Damping ratio (-) of each mode of `natural_frequencies(params, state)`, same order;
    NaN for rigid-body modes. Includes Table 3's dampers and the structural shaft damping."""
    if state not in STATE_LOCKS:
        raise ValueError(f"state: allowed values 1, 2, 3, 4, got {state!r}")
    locked = tuple(int(i) for i in np.flatnonzero(np.array(STATE_LOCKS[state])))
    return network_damping_ratios(dct_network(_driveline_of(params)), locked)


def shuffle_frequency(params, state: int) -> float:
    """Frequency (Hz) of the shuffle mode of State 1-4: the elastic mode in which the two
    tyre-and-half-vehicle inertias (theta13, theta15) swing most in phase. The 2.31 Hz mode, in
    which they swing in anti-phase, is excluded by that measure."""
    freq, shapes = (np.asarray(x) for x in natural_frequencies(params, state))
    tyres = shapes[COORDINATE_INDEX["theta13"]] + shapes[COORDINATE_INDEX["theta15"]]
    in_phase = np.where(freq > 0, tyres**2, 0.0)
    return float(freq[np.argmax(in_phase)])
