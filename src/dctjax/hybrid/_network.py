"""Lumped torsional networks: coordinates, springs, dampers, torque sources and lockable couplings.

A network is the paper's modelling language made explicit. It has rotational coordinates with
inertias, and elements that act on *ratio-weighted combinations* of coordinates, `w . theta`:

- a spring stores `K (w . theta)^2 / 2` (a shaft; a gear pair is a ratio inside `w`);
- a damper dissipates `C (w . omega)^2` (a damper to ground has one non-zero weight);
- a torque source `u` contributes the generalised force `w u` (engine, road load);
- a coupling (wet clutch, cone clutch, dog clutch) has slip speed `w . omega`, transmits a friction
  torque `T` as the generalised force `-w T` while it slips, and when locked holds `w . omega = 0`
  exactly, through a Lagrange multiplier: the torque it carries.
- a rigid constraint holds `w . omega = 0` always (a lock that never opens and fires no event):
  a shaft taken as rigid, with the spring's weights, whose multiplier is the torque the shaft
  carries beyond its frozen twist's `K (w . theta)`.

Topology (names, which coordinate a lock eliminates) is static Python structure; every number is
a traced JAX array, so stiffness, damping, inertia and ratios can be differentiated and batched.
Lock flags are array values, not Python branches: one compiled function serves every lock set,
and vmapped lanes may be in different states.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._custom_types import Array, Float


class Network(eqx.Module):
    """A lumped torsional network (see the module docstring).

    **Fields** (n coordinates, ns springs, nd dampers, nq sources, nc couplings):

    - `coordinates`: names of the n rotational coordinates (static).
    - `inertia`: (n,) kg m^2, the inertia lumped on each coordinate (> 0).
    - `spring_weights` (ns, n), `stiffness` (ns,) N m/rad.
    - `damper_weights` (nd, n), `damping` (nd,) N m s/rad.
    - `source_weights` (nq, n): generalised force of unit source torques.
    - `coupling_weights` (nc, n): slip speed of each coupling is `coupling_weights @ omega`.
    - `coupling_eliminates`: for each coupling, the index of the coordinate that locking it
      removes (static; used to build the constrained coordinates of a lock set).
    - `constraint_names` (static), `rigid` (`RigidConstraints`) or None: rigid constraints
      `w . omega = 0`, held in every mode with the locked couplings (None: none, the solve is
      that of the couplings alone).
    - `lock_inverses`: the `lock_inverse_table` of the couplings' lock matrix (with the rigid
      constraints held, `rigid.coupling_schur`, if any), or None above
      `LOCK_TABLE_MAX_COUPLINGS` couplings.

    The derived matrices (`rigid`, `lock_inverses`) are computed by `build` from the inertias and
    weights: a network whose inertia or weights are changed afterwards must be built again.
    """

    coordinates: tuple[str, ...] = eqx.field(static=True)
    spring_names: tuple[str, ...] = eqx.field(static=True)
    damper_names: tuple[str, ...] = eqx.field(static=True)
    source_names: tuple[str, ...] = eqx.field(static=True)
    coupling_names: tuple[str, ...] = eqx.field(static=True)
    coupling_eliminates: tuple[int, ...] = eqx.field(static=True)
    inertia: Float[Array, " n"]
    spring_weights: Float[Array, "ns n"]
    stiffness: Float[Array, " ns"]
    damper_weights: Float[Array, "nd n"]
    damping: Float[Array, " nd"]
    source_weights: Float[Array, "nq n"]
    coupling_weights: Float[Array, "nc n"]
    constraint_names: tuple[str, ...] = eqx.field(static=True, default=())
    rigid: RigidConstraints | None = None
    lock_inverses: Float[Array, "m nc nc"] | None = None

    @property
    def size(self) -> int:
        return len(self.coordinates)

    @property
    def constraint_weights(self) -> Float[Array, "nk n"] | None:
        return None if self.rigid is None else self.rigid.weights


class RigidConstraints(eqx.Module):
    """Rigid constraints `W_k omega = 0` and what the lock solve needs of them, which depends on
    the inertias and weights alone and is therefore computed once (`rigid_constraints`), not in
    every evaluation of the vector field. With `S = W_k M^-1 W_k^T`, the projector
    `P = I - M^-1 W_k^T S^-1 W_k` (the momentum-conserving, M-orthogonal projection of speeds
    onto the constraints), the constrained system's inverse mass `G = P M^-1` (its accelerations
    under a generalised force f are `G f`), the constraint torques `R f`, `R = S^-1 W_k M^-1`,
    and the coupling weights W_c:

    - `weights` W_k (nk, n); `projector` P (n, n);
    - `force_map` `[G; W_c G; R]` (n + nc + nk, n): one product with a force gives the free
      accelerations, the couplings' right-hand side and the free constraint torques;
    - `lock_map` `[G W_c^T; R W_c^T]` (n + nk, nc): what the coupling lock torques take off them;
    - `coupling_schur` `W_c G W_c^T` (nc, nc): the couplings' lock matrix.
    """

    weights: Float[Array, "nk n"]
    projector: Float[Array, "n n"]
    force_map: Float[Array, "m n"]
    lock_map: Float[Array, "k nc"]
    coupling_schur: Float[Array, "nc nc"]


def rigid_constraints(inertia, weights, coupling_weights) -> RigidConstraints:
    """`RigidConstraints` of `weights` (nk, n) on a network with `inertia` (n,) kg m^2 and
    couplings `coupling_weights` (nc, n)."""
    minv = 1.0 / inertia
    schur = (weights * minv) @ weights.T
    s_inv_w = jnp.linalg.solve(schur, weights)  # S^-1 W_k
    projector = jnp.eye(inertia.shape[0]) - (minv[:, None] * weights.T) @ s_inv_w
    inverse_mass = projector * minv
    torque_map = s_inv_w * minv
    wc = coupling_weights
    return RigidConstraints(
        weights,
        projector,
        jnp.concatenate([inverse_mass, wc @ inverse_mass, torque_map]),
        jnp.concatenate([inverse_mass @ wc.T, torque_map @ wc.T]),
        wc @ inverse_mass @ wc.T,
    )


class NetworkBuilder:
    """Declare a network element by element, by coordinate name (plain Python, done once).

    Weights are given as `{coordinate: coefficient}` and may be traced JAX scalars.
    """

    def __init__(self, coordinates: list[tuple[str, object]]):
        self.coordinates = [c for c, _ in coordinates]
        self.inertia = [i for _, i in coordinates]
        if len(set(self.coordinates)) != len(self.coordinates):
            raise ValueError("network coordinates must have distinct names")
        self._springs: list = []
        self._dampers: list = []
        self._sources: list = []
        self._couplings: list = []
        self._constraints: list = []

    def _row(self, weights: dict[str, object]) -> jax.Array:
        row = jnp.zeros(len(self.coordinates))
        for name, w in weights.items():
            if name not in self.coordinates:
                raise ValueError(f"unknown coordinate {name!r}; have {self.coordinates}")
            row = row.at[self.coordinates.index(name)].add(w)
        return row

    def spring(self, name: str, stiffness, weights: dict[str, object]) -> NetworkBuilder:
        self._springs.append((name, stiffness, self._row(weights)))
        return self

    def damper(self, name: str, damping, weights: dict[str, object]) -> NetworkBuilder:
        self._dampers.append((name, damping, self._row(weights)))
        return self

    def parallel_damper(self, name: str, damping, spring: str) -> NetworkBuilder:
        """A damper across the spring named `spring` (same weights): structural damping."""
        rows = {s[0]: s[2] for s in self._springs}
        if spring not in rows:
            raise ValueError(f"unknown spring {spring!r}; have {sorted(rows)}")
        self._dampers.append((name, damping, rows[spring]))
        return self

    def source(self, name: str, weights: dict[str, object]) -> NetworkBuilder:
        self._sources.append((name, self._row(weights)))
        return self

    def coupling(self, name: str, weights: dict[str, object], eliminates: str) -> NetworkBuilder:
        """A lockable coupling with slip speed `sum(w * omega)`; locking it eliminates `eliminates`.

        Write the weights as driving side positive, driven side negative, so that a positive
        friction torque (opposing a positive slip) is transmitted from driving to driven.
        """
        if eliminates not in weights:
            raise ValueError(f"coupling {name}: eliminated coordinate {eliminates} has no weight")
        self._couplings.append((name, self.coordinates.index(eliminates), self._row(weights)))
        return self

    def rigid(self, spring: str) -> NetworkBuilder:
        """Hold the spring named `spring` rigid: a constraint on its weights, named after it."""
        rows = {s[0]: s[2] for s in self._springs}
        if spring not in rows:
            raise ValueError(f"rigid: unknown spring {spring!r}; have {sorted(rows)}")
        if spring in (c[0] for c in self._constraints):
            raise ValueError(f"rigid: spring {spring!r} given twice")
        self._constraints.append((spring, rows[spring]))
        return self

    def build(self) -> Network:
        def stack(rows, width):
            return jnp.stack(rows) if rows else jnp.zeros((0, width))

        n = len(self.coordinates)
        inertia = jnp.stack([jnp.asarray(i, jnp.float64) for i in self.inertia])
        eliminated = [c[1] for c in self._couplings]
        if len(set(eliminated)) != len(eliminated):
            raise ValueError("each coupling must eliminate a different coordinate")
        coupling_weights = stack([c[2] for c in self._couplings], n)
        rigid = (
            rigid_constraints(
                inertia, stack([c[1] for c in self._constraints], n), coupling_weights
            )
            if self._constraints
            else None
        )
        return Network(
            coordinates=tuple(self.coordinates),
            spring_names=tuple(s[0] for s in self._springs),
            damper_names=tuple(d[0] for d in self._dampers),
            source_names=tuple(s[0] for s in self._sources),
            coupling_names=tuple(c[0] for c in self._couplings),
            coupling_eliminates=tuple(eliminated),
            inertia=inertia,
            spring_weights=stack([s[2] for s in self._springs], n),
            stiffness=jnp.stack([jnp.asarray(s[1], jnp.float64) for s in self._springs])
            if self._springs
            else jnp.zeros(0),
            damper_weights=stack([d[2] for d in self._dampers], n),
            damping=jnp.stack([jnp.asarray(d[1], jnp.float64) for d in self._dampers])
            if self._dampers
            else jnp.zeros(0),
            source_weights=stack([s[1] for s in self._sources], n),
            coupling_weights=coupling_weights,
            constraint_names=tuple(c[0] for c in self._constraints),
            rigid=rigid,
            lock_inverses=lock_inverse_table(_lock_matrix(coupling_weights, inertia, rigid)),
        )


def stiffness_matrix(net: Network) -> Float[Array, "n n"]:
    """K = W_s^T diag(k) W_s, in N m/rad (symmetric)."""
    return net.spring_weights.T @ (net.stiffness[:, None] * net.spring_weights)


def damping_matrix(net: Network) -> Float[Array, "n n"]:
    """C = W_d^T diag(c) W_d, in N m s/rad (symmetric)."""
    return net.damper_weights.T @ (net.damping[:, None] * net.damper_weights)


def free_forces(net: Network, theta, omega, source_torques, coupling_torques, locks):
    """Generalised forces of springs, dampers, sources and slipping couplings (N m), shape (n,).

    A locked coupling's friction input is ignored: the lock carries the whole torque.
    """
    spring = net.spring_weights.T @ (net.stiffness * (net.spring_weights @ theta))
    damper = net.damper_weights.T @ (net.damping * (net.damper_weights @ omega))
    slipping_torque = (1.0 - locks) * coupling_torques
    return (
        -spring
        - damper
        + net.source_weights.T @ source_torques
        - net.coupling_weights.T @ slipping_torque
    )


def constrained_accelerations(net: Network, force, locks):
    """Accelerations (rad/s^2) and lock torques (N m) for generalised `force` and `locks`.

    Solves M a = force - W_c^T lam with W_c a = 0 on the locked rows. The Schur complement
    S = W_c M^-1 W_c^T is masked so that unlocked rows read lam = 0: one nc x nc solve serves
    every lock set. The multiplier is the exact torque the lock carries, in the sense of the
    coupling's friction torque (the paper's T_avg, eqs 23-25: with an exact constraint both of
    its estimates coincide).
    """
    accel, lam, _ = constrained_solution(net, force, locks)
    return accel, lam


def constrained_solution(net: Network, force, locks):
    """`constrained_accelerations` with the rigid constraints' torques: `(accelerations (n,),
    lock torques (nc,), constraint torques (nk,))`, N m, each in the sense of its weights (a
    rigid shaft's torque is its spring's `K (w . theta)` plus this)."""
    minv = 1.0 / net.inertia
    if net.rigid is None:
        lam = _lock_solve(net, locks, net.coupling_weights @ (minv * force))
        return minv * (force - net.coupling_weights.T @ lam), lam, jnp.zeros(0)
    # The constrained system's matrices are prepared once (`RigidConstraints`): two products
    # and the nc x nc lock solve, as many operations as without constraints.
    n, nc = net.size, net.coupling_weights.shape[0]
    free = net.rigid.force_map @ force
    lam = _lock_solve(net, locks, free[n : n + nc])
    locked = net.rigid.lock_map @ lam
    return free[:n] - locked[:n], lam, free[n + nc :] - locked[n:]


def _lock_matrix(coupling_weights, inertia, rigid: RigidConstraints | None):
    """The couplings' lock matrix: `W_c M^-1 W_c^T`, or with rigid constraints held
    `W_c G W_c^T` (G the constrained system's inverse mass, `rigid.coupling_schur`)."""
    if rigid is not None:
        return rigid.coupling_schur
    return (coupling_weights / inertia) @ coupling_weights.T


def _lock_solve(net: Network, locks, rhs):
    """Solve `_lock_matrix x = rhs` on the locked couplings, x = 0 on the others: a lookup in
    `net.lock_inverses`, or an LU solve for a network without the table."""
    if net.lock_inverses is not None:
        return _table_lock_solve(net.lock_inverses, locks, rhs)
    lock_matrix = _lock_matrix(net.coupling_weights, net.inertia, net.rigid)
    return _direct_lock_solve(lock_matrix, locks, rhs)


LOCK_TABLE_MAX_COUPLINGS = 8
"""Networks with at most this many couplings get a `lock_inverse_table` (2^nc lock sets, 2 MiB
at nc = 8; a design choice); larger ones solve their lock system in each evaluation."""


def lock_inverse_table(schur: Float[Array, "nc nc"]) -> Float[Array, "m nc nc"] | None:
    """The inverse of the lock matrix `schur` restricted to each lock set, zero outside it:
    `table[k]` for the set whose bit i (`k >> i & 1`) says coupling i is locked, (2^nc, nc, nc).

    The lock matrix depends on the inertias and weights alone, so every lock set's inverse is
    computed once (differentiably) instead of a solve in each evaluation of the model: a LAPACK
    LU with pivoting, two triangular solves and a permutation, about a dozen kernels, traced
    into every guard, transition and step. None above `LOCK_TABLE_MAX_COUPLINGS` couplings.
    """
    nc = schur.shape[0]
    if nc > LOCK_TABLE_MAX_COUPLINGS:
        return None
    sets = jnp.asarray((np.arange(2**nc)[:, None] >> np.arange(nc)) & 1, schur.dtype)

    def inverse(locks):
        return jnp.linalg.inv(_masked(schur, locks)) * locks[:, None] * locks[None, :]

    return jax.vmap(inverse)(sets)


def _masked(schur, locks):
    """The lock matrix on the locked rows and columns (`locks` 0/1 floats), the identity on the
    others: one nc x nc system serves every lock set."""
    return locks[:, None] * schur * locks[None, :] + jnp.diag(1.0 - locks)


def _table_lock_solve(table, locks, rhs):
    """x with `schur x = rhs` on the locked rows, x = 0 on the others, from the
    `lock_inverse_table` of `schur`."""
    code = jnp.sum(jnp.where(jnp.asarray(locks) > 0, 2 ** jnp.arange(locks.shape[0]), 0))
    return table[code] @ rhs


def _direct_lock_solve(schur, locks, rhs):
    """`_table_lock_solve` by an LU solve, for networks without a table."""
    locks = jnp.asarray(locks, jnp.float64)
    return jnp.linalg.solve(_masked(schur, locks), locks * rhs)


def network_accelerations(net: Network, theta, omega, source_torques, coupling_torques, locks):
    """Generalised accelerations (n,) in rad/s^2 and lock torques (nc,) in N m."""
    force = free_forces(net, theta, omega, source_torques, coupling_torques, locks)
    return constrained_accelerations(net, force, locks)


def lock_velocity_reset(net: Network, omega, locks):
    """Momentum-conserving projection of speeds onto the lock set (a plastic impact).

    Returns speeds with `W_c omega = 0` on locked rows and the angular impulse (N m s) each lock
    absorbed. Rows already at zero slip are left unchanged. Rigid constraints are held too
    (their impulses are not returned).
    """
    if net.rigid is not None:
        # Onto the rigid constraints first, then, within them, onto the locks: M-orthogonal
        # projections onto nested subspaces compose.
        omega = net.rigid.projector @ omega
        impulse = _lock_solve(net, locks, net.coupling_weights @ omega)
        return omega - net.rigid.lock_map[: net.size] @ impulse, impulse
    impulse = _lock_solve(net, locks, net.coupling_weights @ omega)
    return omega - (net.coupling_weights.T @ impulse) / net.inertia, impulse


def constrained_basis(net: Network, locked: tuple[int, ...]) -> Float[Array, "n dof"]:
    """Basis N (n, n - m) of the speeds allowed by the (static) lock set `locked`.

    Each locked coupling eliminates its `coupling_eliminates` coordinate, which is solved from
    the lock equations; N is differentiable in the network's values.
    """
    n = net.size
    dep = [net.coupling_eliminates[i] for i in locked]
    ind = [j for j in range(n) if j not in dep]
    if not locked:
        return jnp.eye(n)
    W = net.coupling_weights[np.array(locked)]
    w_dep = W[:, np.array(dep)]
    w_ind = W[:, np.array(ind)]
    solved = -jnp.linalg.solve(w_dep, w_ind)  # theta_dep = solved @ theta_ind
    basis = jnp.zeros((n, len(ind)))
    basis = basis.at[np.array(ind), np.arange(len(ind))].set(1.0)
    basis = basis.at[np.array(dep), :].set(solved)
    return basis


def kinetic_energy(net: Network, omega):
    """Sum of I omega^2 / 2 in J."""
    return 0.5 * jnp.sum(net.inertia * omega**2)


def elastic_energy(net: Network, theta):
    """Sum of K (w . theta)^2 / 2 over springs, in J."""
    return 0.5 * jnp.sum(net.stiffness * (net.spring_weights @ theta) ** 2)


def quasi_static_angles(net: Network, locked: tuple[int, ...], force) -> jax.Array:
    """Angles (rad) at which `force` (at the current speeds) leaves no elastic acceleration.

    With the lock set `locked` (static indices), find theta on the lock manifold such that the
    accelerations lie in the span of the rigid-body modes: every shaft is pre-twisted to carry
    its share of the load, so a run starting there shows no start-up ringing. Solves
    `K_r q + M_r R a = N^T force`, `R^T M_r q = 0` in the constrained coordinates `theta = N q`,
    with R the rigid-body modes (null space of the springs). R is found by an eigen-decomposition
    held constant for differentiation, then projected differentiably onto the exact null space,
    so the angles are differentiable in stiffness, damping, inertia and ratios.
    """
    basis = constrained_basis(net, locked)
    dof = basis.shape[1]
    mass = basis.T @ (net.inertia[:, None] * basis)
    stiff = basis.T @ stiffness_matrix(net) @ basis
    springs = net.spring_weights @ basis
    gram = jax.lax.stop_gradient(springs.T @ springs)
    eigval, eigvec = jnp.linalg.eigh(gram)
    rigid = eigval < 1e-10 * jnp.max(eigval)
    null_projector = jnp.eye(dof) - jnp.linalg.pinv(springs) @ springs
    rigid_modes = null_projector @ (eigvec * rigid)
    system = jnp.block(
        [
            [stiff, mass @ rigid_modes],
            [rigid_modes.T @ mass, jnp.diag(1.0 - rigid.astype(stiff.dtype))],
        ]
    )
    rhs = jnp.concatenate([basis.T @ force, jnp.zeros(dof)])
    q = jnp.linalg.solve(system, rhs)[:dof]
    return basis @ q
