"""Test rigs built from the engine and the components with no change to either: two
synchronisers, each with its own stage slot, engaged one after the other."""

import numpy as np
import pytest

from dctjax.components import _engagement as eg
from dctjax.components import _synchroniser as sy
from dctjax.dct import _powertrain as pt
from dctjax.hybrid import Status
from dctjax.rigs._two_synchronisers import INERTIA, SYNCHRONISERS, simulate_rig, stage_events


@pytest.fixture(scope="module")
def rig():
    return simulate_rig()


def test_rig_runs_both_engagements_through_their_stage_events(rig):
    assert bool(rig.solution.status == Status.ok)
    events = stage_events(rig)
    by_sync = {name: [stage for _, n, stage in events if n == name] for name in SYNCHRONISERS}
    expected = [sy.SPEED_SYNC, sy.RING_UNBLOCK, sy.SECOND_FREE_FLY, sy.INDEXING]
    for name in SYNCHRONISERS:
        stages = by_sync[name]
        assert stages[: len(expected)] == expected, (name, stages)
        assert stages[-1] == sy.LOCKED and stages.count(sy.LOCKED) == 1, (name, stages)
        assert set(stages[len(expected) : -1]) <= {sy.INDEXING}, (name, stages)
    # One after the other: A locks before B's solenoid opens (0.12 s).
    t_lock_a = max(t for t, n, s in events if n == "A" and s == sy.LOCKED)
    t_first_b = min(t for t, n, _ in events if n == "B")
    assert t_lock_a < 0.12 < t_first_b


def test_each_synchroniser_keeps_its_own_stage_and_stage_time(rig):
    sol = rig.solution
    stages = np.asarray(sol.stages)
    assert stages.shape == (sol.ts.shape[0], len(SYNCHRONISERS))
    ts = np.asarray(sol.ts)
    assert np.all(stages[ts < 0.02] == sy.FREE_FLY)
    between = (ts > 0.1) & (ts < 0.12)  # A locked, B not yet moving
    assert np.all(stages[between, 0] == sy.LOCKED) and np.all(stages[between, 1] == sy.FREE_FLY)
    assert np.all(stages[-1] == sy.LOCKED)
    events = stage_events(rig)
    last = [max(t for t, n, _ in events if n == name) for name in SYNCHRONISERS]
    np.testing.assert_array_equal(np.asarray(sol.memory_final.stage_time), last)


def test_locked_rig_turns_as_one_and_conserves_momentum(rig):
    omega = np.asarray(rig.solution.ys.omega)
    hub, gear_a, gear_b = omega[-1, 1], omega[-1, 2], omega[-1, 3]
    assert abs(gear_a - hub) < 1e-9 * abs(hub) and abs(gear_b - hub) < 1e-9 * abs(hub)
    # The chamfer drives and friction act between gear and hub: no torque from outside.
    momentum = omega @ np.asarray(INERTIA)
    np.testing.assert_allclose(momentum, momentum[0], rtol=1e-9)


def test_rig_energy_residual_below_1e_6_of_its_stored_energy(rig):
    residual = np.asarray(rig.energy_residual)
    omega0 = np.asarray(rig.solution.ys.omega)[0]
    stored0 = 0.5 * np.sum(np.asarray(INERTIA) * omega0**2)
    assert np.nanmax(np.abs(residual)) < 1e-6 * stored0
    # The account is not vacuous: the synchronisers dissipated some 4 % of it.
    work = np.asarray(rig.solution.ys.work)[-1]
    assert 0.01 * stored0 < work[2:].sum() < 0.1 * stored0


def test_engagement_slots_have_one_definition():
    """The synchroniser's state slots (`X`, `IMPULSE`, ...) are the component's alone: the
    powertrain holds S2's states as one block (`S2_STATES`) indexed by them and places them
    with the component's offset (`SynchroniserEngagement.slot`), the rig one block per
    synchroniser."""
    slots = ("X", "V", "VALVE", "PSI0", "FLANK", "IMPULSE", "BACK", "SYNC_DIR")
    slots += ("CONTACT_FLANK", "CONTACT_SLIP", "INTERLOCK_SLIP")
    assert [getattr(eg, s) for s in slots] == list(range(len(eg.ENGAGEMENT_STATES)))
    for s in slots:  # the powertrain defines none of its own
        assert vars(pt).get(s, getattr(eg, s)) == getattr(eg, s), s
    assert pt.ACTUATORS[pt.S2_STATES] == eg.ENGAGEMENT_STATES
    assert pt.ACTUATORS[pt.S2_STATES][eg.IMPULSE] == "sync_lock_impulse"
