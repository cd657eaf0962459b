"""The network's lock solve (`hybrid._network`): the table of lock-set inverses against a
direct solve, its derivative, and the fallback for many couplings."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np

import dctjax
from dctjax.hybrid import LOCK_TABLE_MAX_COUPLINGS, lock_inverse_table
from dctjax.hybrid._network import _direct_lock_solve, _table_lock_solve


def _schur(net, inertia=None):
    inertia = net.inertia if inertia is None else inertia
    return (net.coupling_weights / inertia) @ net.coupling_weights.T


def _direct(schur, locks, rhs):
    """x = S_LL^-1 rhs_L on the locked rows, 0 elsewhere, by numpy."""
    schur, locks, rhs = np.asarray(schur), np.asarray(locks) > 0, np.asarray(rhs)
    x = np.zeros_like(rhs)
    if locks.any():
        x[locks] = np.linalg.solve(schur[np.ix_(locks, locks)], rhs[locks])
    return x


def test_table_solves_every_lock_set_of_the_dct():
    net = dctjax.dct_network(dctjax.Params().driveline)
    schur = _schur(net)
    nc = schur.shape[0]
    assert net.lock_inverses.shape == (2**nc, nc, nc)
    rhs = jnp.asarray([3.0, -1.5, 0.25])[:nc]
    for bits in itertools.product((0.0, 1.0), repeat=nc):
        locks = jnp.asarray(bits)
        got = np.asarray(_table_lock_solve(net.lock_inverses, locks, rhs))
        want = _direct(schur, locks, rhs)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max(initial=1))
        assert np.all(got[np.asarray(bits) == 0] == 0.0)


def test_table_solve_is_differentiable_like_the_direct_solve():
    """d/d(inertia) of a lock torque: the table (built from the inertias) against `lu`."""
    net = dctjax.dct_network(dctjax.Params().driveline)
    locks = jnp.asarray([1.0, 1.0, 0.0])
    rhs = jnp.asarray([2.0, -1.0, 0.5])

    def by_table(inertia):
        schur = _schur(net, inertia)
        return _table_lock_solve(lock_inverse_table(schur), locks, rhs)[1]

    def by_lu(inertia):
        return _direct_lock_solve(_schur(net, inertia), locks, rhs)[1]

    g_table = np.asarray(jax.grad(by_table)(net.inertia))
    g_lu = np.asarray(jax.grad(by_lu)(net.inertia))
    assert np.any(g_lu != 0)
    np.testing.assert_allclose(g_table, g_lu, rtol=1e-10, atol=1e-12 * np.abs(g_lu).max())


def test_many_couplings_solve_directly():
    nc = LOCK_TABLE_MAX_COUPLINGS + 1
    rng = np.random.default_rng(0)
    a = rng.normal(size=(nc, nc + 2))
    schur = jnp.asarray(a @ a.T + nc * np.eye(nc))
    assert lock_inverse_table(schur) is None
    locks = jnp.asarray(rng.integers(0, 2, nc).astype(float))
    rhs = jnp.asarray(rng.normal(size=nc))
    got = np.asarray(_direct_lock_solve(schur, locks, rhs))
    np.testing.assert_allclose(got, _direct(schur, locks, rhs), rtol=1e-12, atol=1e-12)
