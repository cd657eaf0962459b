"""Forward speed: the step profile of a run."""

import dataclasses

import numpy as np
import pytest

from dctjax._simulate import clutch_shift_scenario, simulate
from dctjax.analysis._report import events

pytestmark = pytest.mark.xdist_group("speed")


@pytest.fixture(scope="module")
def short_shift(params):
    """The clutch shift to 0.6 s (torque phase, CL1 break-away and CL2 lock-up inside)."""
    scenario = dataclasses.replace(clutch_shift_scenario(), t_end=0.6)
    return scenario, simulate(scenario, params)


def test_step_profile_accounts_for_every_step_and_event(short_shift):
    scenario, r = short_shift
    profile = r.step_profile()
    h = r.hybrid
    assert profile.steps == int(np.sum(h.num_steps)) > 0
    assert profile.rejected == int(np.sum(h.num_rejected_steps))
    assert all(0 <= p.rejected <= p.accepted + p.rejected for p in profile.phases)
    # The phases tile the run: each starts where the one before ended, from 0 to t_end.
    spans = [(p.t_start, p.t_end) for p in profile.phases]
    assert spans[0][0] == 0.0 and spans[-1][1] == scenario.t_end
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:], strict=False))
    assert profile.phases[-1].ended == "end of run"
    # Every event of the run appears once, in order, as a phase's end or its start's settling.
    named = [n for p in profile.phases for n in (*p.settled, p.ended) if n in _event_names(r)]
    assert named == [e["name"] for e in events(r)]
    assert {"CL1 break-away", "CL2 lock"} <= set(named)


def _event_names(r):
    return {e["name"] for e in events(r)}


def test_step_profile_splits_a_measured_time_by_steps(short_shift):
    _, r = short_shift
    profile = r.step_profile(forward_s=0.25)
    est = [p.wall_ms_estimate for p in profile.phases]
    assert sum(est) == pytest.approx(250.0, rel=1e-12)
    table = profile.table()
    assert "estimate" in table and len(table.splitlines()) >= len(profile.phases) + 2
    record = profile.to_dict()
    assert record["accepted"] == profile.accepted and len(record["phases"]) == len(est)
    assert r.step_profile().to_dict()["wall_time"] == "not measured"
