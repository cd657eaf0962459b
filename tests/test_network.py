"""The network's lock solve and its per-phase operator (`_network.lock_operator`)."""

import itertools

import numpy as np

import dctjax
from dctjax._network import constrained_accelerations, lock_operator


def test_lock_operator_equals_the_lock_solve_for_every_lock_set():
    """The precomputed matrices give the accelerations and lock torques of the nc x nc solve
    for all 8 lock sets of CL1, CL2, S2, and the locked slips stay exactly constrained."""
    net = dctjax.dct_network(dctjax.Params().driveline)
    force = np.random.default_rng(0).normal(scale=100.0, size=net.size)
    for locks in itertools.product([0.0, 1.0], repeat=3):
        locks = np.array(locks)
        a, lam = constrained_accelerations(net, force, locks)
        a_op, lam_op = constrained_accelerations(net, force, locks, lock_operator(net, locks))
        np.testing.assert_allclose(a_op, a, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(lam_op, lam, rtol=1e-12, atol=1e-9)
        assert np.all(np.abs(np.asarray(net.coupling_weights @ a_op)[locks > 0]) < 1e-9)
        assert np.all(np.asarray(lam_op)[locks == 0] == 0.0)
