"""The paper's findings on the default parameter set: structural shaft damping and its modes,
CL1 at the slip point, the torque hole, partial clash, and `dctjax reproduce`'s verdicts."""

import numpy as np
import pytest

import dctjax
from dctjax._simulate import SCENARIOS, STUDIES, clutch_shift_scenario
from dctjax.analysis._metrics import (
    PARTIAL_CLASH_SPEED,
    EngagementOutcome,
    engagement_outcome,
    reference_window,
)
from dctjax.analysis._modes import damping_ratios
from dctjax.analysis._reproduce import STATEMENTS, Verdict, comparison_markdown, verdicts
from dctjax.components import _synchroniser as sy
from dctjax.components._clutch import dynamic_torque, static_torque
from dctjax.dct._powertrain import preparation_pressure
from dctjax.hybrid import Status

BASELINE_STEPS_TABLE3 = 67079
"""Solver steps of the baseline study with Table 3's damping alone (`make bench`, the figure the
structural damping is measured against; `paper_exact` gives 67,095 in comparison.md)."""


# -- structural damping and modes (no solve) ------------------------------------------------


@pytest.mark.parametrize("state", [1, 2, 3, 4])
def test_modes_above_the_reference_have_the_configured_damping(params, state):
    d = params.driveline
    ratio, f_ref = float(d.shaft_damping_ratio), float(d.shaft_damping_frequency)
    freq = np.asarray(dctjax.natural_frequencies(params, state)[0])
    zeta = damping_ratios(params, state)
    high = freq > f_ref
    assert high.sum() >= 5
    print(state, np.c_[freq[high], zeta[high]])
    assert np.all(zeta[high] >= 0.9 * ratio)


@pytest.mark.parametrize("state", [1, 2, 3, 4])
def test_shuffle_modes_move_less_than_5_percent_against_paper_exact(params, state):
    exact = dctjax.paper_exact_parameters()
    f0 = np.asarray(dctjax.natural_frequencies(exact, state)[0])
    f1 = np.asarray(dctjax.natural_frequencies(params, state)[0])
    z0, z1 = damping_ratios(exact, state), damping_ratios(params, state)
    shuffle = (f0 > 0) & (f0 < 20.0)  # the 2.3 Hz and 6-12 Hz shuffle modes
    assert shuffle.sum() == 2
    np.testing.assert_allclose(f1[shuffle], f0[shuffle], rtol=0.05)
    np.testing.assert_allclose(z1[shuffle], z0[shuffle], rtol=0.05)
    # And the undamped frequencies are those of Table 3 in every mode: damping adds no stiffness.
    np.testing.assert_allclose(f1, f0, rtol=1e-12, atol=1e-9)


def test_paper_exact_is_table3_alone(params):
    exact = dctjax.paper_exact_parameters()
    assert float(exact.driveline.shaft_damping_ratio) == 0.0
    net0, net1 = dctjax.dct_network(exact.driveline), dctjax.dct_network(params.driveline)
    structural = [i for i, n in enumerate(net1.damper_names) if n.startswith("CK")]
    assert [net1.damper_names[i] for i in structural] == [f"CK{i}" for i in range(1, 8)]
    assert np.all(np.asarray(net0.damping)[structural] == 0.0)
    beta = 2 * 0.02 / (2 * np.pi * 100.0)
    k = {n: float(getattr(params.driveline, n)) for n in ("K1", "K5", "K7")}
    for name, stiffness in k.items():
        assert float(net1.damping[net1.damper_names.index("C" + name)]) == pytest.approx(
            beta * stiffness, rel=1e-12
        )
    assert dctjax.parameter_set("paper_exact").driveline.shaft_damping_ratio == 0.0
    with pytest.raises(ValueError, match="parameter set: allowed names"):
        dctjax.parameter_set("table-4")


@pytest.mark.parametrize("speed", [300.0, 400.0])
def test_cl1_preparation_holds_the_engine_torque(params, speed):
    """Static capacity = margin x engine torque; the dynamic capacity stays above it."""
    s = dctjax.ShiftSchedule()
    p = preparation_pressure(params, s, speed)
    torque = float(dctjax.engine_torque(params.engine, speed, s.throttle))
    assert float(static_torque(params.clutch1, p)) == pytest.approx(
        float(s.cl1_slip_margin) * torque, rel=1e-9
    )
    assert float(dynamic_torque(params.clutch1, p)) > torque


def test_reference_window_ends_before_any_activity():
    assert reference_window(SCENARIOS["baseline"]().schedule) == pytest.approx((0.5, 0.7))
    assert reference_window(SCENARIOS["late-sync"]().schedule) == pytest.approx((0.7, 0.9))
    assert reference_window(clutch_shift_scenario().schedule) == pytest.approx((0.0, 0.05))


def test_engagement_outcome_classes():
    locked = sy.LOCKED
    assert engagement_outcome(True, True, locked, 2.0) is EngagementOutcome.PARTIAL_CLASH
    assert engagement_outcome(True, True, locked, -2.0) is EngagementOutcome.PARTIAL_CLASH
    assert (
        engagement_outcome(True, True, locked, 0.5 * PARTIAL_CLASH_SPEED) is EngagementOutcome.CLEAN
    )
    assert engagement_outcome(True, False, locked, 40.0) is EngagementOutcome.CLASH
    assert engagement_outcome(False, False, sy.SPEED_SYNC, np.nan) is EngagementOutcome.BLOCK_OUT
    assert engagement_outcome(False, True, sy.INDEXING, np.nan) is EngagementOutcome.NOT_ENGAGED
    assert all(o.message for o in EngagementOutcome)


# -- the four studies --------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["baseline", "negative-flank", "high-speed"])
def test_no_cl1_breakaway_between_sync_lock_and_torque_phase(studies, name):
    m = studies[name][2]
    assert m["sync_lock_s"] < m["t_sync_s"] + 0.2
    assert m["cl1_breaks_lock_to_torque"] == 0


def test_late_sync_cl1_stick_slip_at_about_1s(studies):
    m = studies["late-sync"][2]
    assert any(0.95 <= t <= 1.10 for t in m["cl1_break_times_prep"])


def test_late_sync_deeper_torque_hole_at_the_beginning_of_shifting(studies):
    """The hole from the shift preparation to CL2 lock-up (where the CL1 stick-slip is)."""
    b, late = studies["baseline"][2], studies["late-sync"][2]
    print(b["torque_hole_Nm"], late["torque_hole_Nm"])
    assert late["torque_hole_Nm"] >= 1.1 * b["torque_hole_Nm"]
    assert late["torque_hole_Nm"] == pytest.approx(
        max(late["preparation_dip_Nm"], late["shift_hole_Nm"])
    )


def test_late_sync_larger_torque_hole_area(studies):
    b, late = studies["baseline"][2], studies["late-sync"][2]
    print(b["torque_hole_area_Nms"], late["torque_hole_area_Nms"])
    assert late["torque_hole_area_Nms"] > b["torque_hole_area_Nms"]


@pytest.mark.xfail(
    strict=True,
    reason=(
        "the shift cost is RMS jerk + hole area; the RMS jerk (38.3 of the 121.3 of the baseline, "
        "37.3 in late-sync) is set by the inertia phase and the CL2 lock-up, which the synchroniser "
        "timing does not change, and the hole area (+8 %) is the smaller part: the cost rises by "
        "0.6 %, not the 2 % asked"
    ),
)
def test_late_sync_worsens_the_shift_cost(studies):
    b, late = studies["baseline"][2], studies["late-sync"][2]
    assert late["shift_cost"] >= 1.02 * b["shift_cost"]


def test_high_speed_less_vibration_after_synchronisation(studies):
    b, h = studies["baseline"][2], studies["high-speed"][2]
    print(b["post_sync_vibration_rms_Nm"], h["post_sync_vibration_rms_Nm"])
    assert h["post_sync_vibration_rms_Nm"] < b["post_sync_vibration_rms_Nm"]


@pytest.mark.xfail(
    strict=True,
    reason=(
        "the post-shift shuffle is set off by the step of the CL2 torque at lock-up (230 N m "
        "sliding to ~116 N m locked within 10 ms at both speeds: the schedule sets it, not the "
        "speed); the paper's cause, clutch damping that grows with speed, is in none of eqs 1-25. "
        "Amplitude 3.77 rad/s at 400 rad/s against 3.35 rad/s"
    ),
)
def test_high_speed_smaller_post_shift_shuffle(studies):
    b, h = studies["baseline"][2], studies["high-speed"][2]
    assert h["post_shift_amplitude_radps"] < b["post_shift_amplitude_radps"]


def test_baseline_steps_three_times_fewer_than_with_table3_alone(studies):
    """Solver steps are a count, not a timing: the ringing gearbox and CL1 chatter cost steps."""
    steps = studies["baseline"][2]["solver_steps"]
    print(steps)
    assert steps * 3 <= BASELINE_STEPS_TABLE3


def test_baseline_is_a_partial_clash(studies):
    m = studies["baseline"][2]
    assert m["sync_outcome"] == "partial clash"
    assert abs(m["interlock_relative_speed_radps"]) > PARTIAL_CLASH_SPEED
    assert abs(m["sync_lock_impulse_Nms"]) > 1e-3


def test_negative_flank_opposes_the_relative_speed(studies):
    """Back-travel, a later engagement, and psi' driven through zero by the flank torque."""
    b, n = studies["baseline"][2], studies["negative-flank"][2]
    assert n["contact_flank"] == "negative"
    assert n["sleeve_max_backtravel_mm"] > 0.0
    assert n["sync_lock_s"] > b["sync_lock_s"]
    v0, v1 = n["indexing_relative_speed_radps"], n["interlock_relative_speed_radps"]
    assert v0 * v1 < 0  # the opposing torque reverses psi'
    # The positive flank drives psi' on in its own sense (the paper's 'aids indexing').
    w0, w1 = b["indexing_relative_speed_radps"], b["interlock_relative_speed_radps"]
    assert w0 * w1 > 0 and abs(w1) > abs(w0)


@pytest.mark.parametrize("name", STUDIES)
def test_energy_residual_below_1e_6_of_engine_work(studies, name):
    r, m = studies[name][1], studies[name][2]
    assert bool(r.hybrid.status == Status.ok)
    assert m["energy_residual_rel"] < 1e-6
    # The structural dampers' dissipation is in the account.
    assert m["energy_residual_rel"] >= 0.0
    work = dict(zip(r.work_names, np.asarray(r.work[-1]), strict=True))
    assert sum(work[f"dissipated_CK{i}"] for i in range(1, 8)) > 0.0


def test_verdicts_for_every_statement(studies):
    metrics = {k: v[2] for k, v in studies.items()}
    checked = verdicts(metrics)
    assert len(checked) == len(STATEMENTS)
    for st, verdict, figure, reason in checked:
        assert isinstance(verdict, Verdict) and figure
        if verdict is not Verdict.REPRODUCED:
            assert reason, st.paper  # every miss says why
    stats = {
        k: {
            "steps": 1,
            "forward_s": 0.1,
            "lock": 0,
            "break-away": 0,
            "slip reversal": 0,
            "stage": 5,
        }
        for k in metrics
    }
    text = comparison_markdown({"default": (metrics, stats)})
    assert "default: verdict" in text and text.count("\n| ") > len(STATEMENTS)


# `reproduce` end to end (both parameter sets, every study, the overlays, comparison.md, and
# Table 3's CL1 chatter) is run by notebooks/01_paper_reproduction.ipynb, which checks what it
# wrote (slow set): one run of it in the suite, not two.
