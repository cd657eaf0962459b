"""The S2 synchroniser: eqs 26-29, the stages, the paper's four studies,
failed engagement, gradients and a vmap over chamfer alignment."""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dctjax._simulate import SCENARIOS, simulate, synchroniser_study
from dctjax.analysis._metrics import (
    engagement_time,
    scenario_metrics,
    stage_time,
    sync_lock_impulse,
)
from dctjax.components import _synchroniser as sy
from dctjax.hybrid import SolverConfig, Status, status_code

SYN = sy.Synchroniser()


# -- equations --------------------------------------------------------------------------------


def test_cone_torque_per_newton_matches_table1():
    """eq. 26 line 2: f_C R_C / sin(alpha) = 0.12 * 0.0475 / sin 7 deg = 0.04677 N m/N."""
    assert float(sy.cone_torque(SYN, 1.0)) == pytest.approx(
        0.12 * 0.0475 / math.sin(math.radians(7))
    )
    assert float(sy.cone_torque(SYN, 1.0)) == pytest.approx(0.04677, abs=1e-5)


def test_indexing_torque_eq29_all_four_lines():
    tb, mu, r = math.tan(math.radians(65)), 0.04, 0.060
    f = 450.0
    line1 = f * r * (1 - mu * tb) / (mu + tb)
    line2 = f * r * (1 + mu * tb) / (-mu + tb)
    assert float(sy.indexing_torque(SYN, f, 1.0, 1.0)) == pytest.approx(line1)
    assert float(sy.indexing_torque(SYN, f, 1.0, -1.0)) == pytest.approx(line2)
    assert float(sy.indexing_torque(SYN, f, -1.0, 1.0)) == pytest.approx(-line1)
    assert float(sy.indexing_torque(SYN, f, -1.0, -1.0)) == pytest.approx(-line2)
    assert line1 / f == pytest.approx(0.02511, abs=1e-5)  # parameters.md s.5
    # The split used in the vector field reproduces eq. 29: mean -+ half.
    mean, half = (float(x) for x in sy.chamfer_torque_parts(SYN, f))
    assert mean - half == pytest.approx(line1) and mean + half == pytest.approx(line2)


def test_blocking_margin_and_viscous_drag():
    """parameters.md 7b: T_C / T_I = 1.86 (the ring blocks); eq. 26 line 1 drag 5.4e-4."""
    ratio = float(sy.cone_torque(SYN, 1.0) / sy.indexing_torque(SYN, 1.0, 1.0, 1.0))
    assert ratio == pytest.approx(1.86, abs=0.01)
    assert float(sy.cone_drag_coefficient(SYN)) == pytest.approx(5.4e-4, rel=0.01)


def test_chamber_pressures_free_fly_speed():
    """Quasi-steady orifices: the sleeve force vanishes at ~0.25 m/s (parameters.md s.5)."""
    v = np.linspace(0.0, 0.5, 5001)
    force = np.asarray(sy.sleeve_force(SYN, v, 1.0))
    v_free = v[np.argmin(np.abs(force))]
    assert 0.22 < v_free < 0.27
    p_a, p_b = sy.chamber_pressures(SYN, 0.0, 1.0)
    assert float(p_a) == pytest.approx(20.0) and float(p_b) == pytest.approx(0.0)
    p_a, p_b = sy.chamber_pressures(SYN, 0.2, 1.0)
    assert float(p_a) < 20.0 and float(p_b) > 0.0  # drop in A, back-pressure in B (Fig 4b)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("cone_angle", 95.0, r"Synchroniser.cone_angle: allowed range \(0, 90\]"),
        ("supply_pressure", -1.0, r"Synchroniser.supply_pressure: allowed range > 0"),
        ("dog_contact", 2.0e-3, "sleeve travel out of order"),
        ("cone_static_friction", 0.1, "Synchroniser.cone_static_friction"),
    ],
)
def test_bad_synchroniser_values_raise(field, value, match):
    with pytest.raises(ValueError, match=match):
        sy.Synchroniser(**{field: value})


# -- the four studies (one compiled function) ------------------------------------------------


def _stage_order(result):
    h = result.hybrid
    firsts = [float(stage_time(result, k)) for k in range(1, 6)]
    return firsts, int(status_code(h.status))


def test_baseline_stages_in_order_and_timing(studies):
    _, r, m = studies["baseline"]
    firsts, status = _stage_order(r)
    assert status == 0
    # first free fly (from t_sync) -> speed sync -> unblocking -> free fly -> indexing -> locked
    assert 0.70 < firsts[0] < firsts[1] < firsts[2] < firsts[3] < firsts[4] < 1e5
    assert m["sync_outcome"] == "partial clash" and m["contact_flank"] == "positive"
    assert 0.045 <= m["speed_sync_s"] <= 0.075
    assert m["indexing_s"] < 0.010
    assert m["sync_lock_s"] < 0.85
    # The gear reaches indexing with a relative speed: the paper's partial clash.
    assert abs(m["indexing_relative_speed_radps"]) > 0.5
    assert abs(m["sync_lock_impulse_Nms"]) > 0


def test_high_speed_longer_sync_similar_unblocking(studies):
    b, h = studies["baseline"][2], studies["high-speed"][2]
    assert h["sync_outcome"] == "partial clash"
    assert 0.020 <= h["speed_sync_s"] - b["speed_sync_s"] <= 0.050
    assert abs(h["ring_unblock_s"] / b["ring_unblock_s"] - 1) < 0.30


@pytest.mark.xfail(
    strict=True,
    reason=(
        "paper: indexing changes only marginally with speed; here 8.5 ms at 400 rad/s against 6.2 "
        "ms at 300 rad/s (+36 %): the sleeve meets the flank at a different point and with a "
        "smaller relative speed (-2.4 against -2.9 rad/s), and indexing time follows both"
    ),
)
def test_high_speed_indexing_within_30_percent(studies):
    b, h = studies["baseline"][2], studies["high-speed"][2]
    assert abs(h["indexing_s"] / b["indexing_s"] - 1) < 0.30


def test_negative_flank_pushes_sleeve_back(studies):
    b, n = studies["baseline"][2], studies["negative-flank"][2]
    assert n["contact_flank"] == "negative" and b["contact_flank"] == "positive"
    assert n["sleeve_max_backtravel_mm"] > 0.0 and b["sleeve_max_backtravel_mm"] == 0.0
    assert n["sync_engagement_s"] > b["sync_engagement_s"]


# -- short engagement runs: failure outcome, gradients, vmap ---------------------------------


def _engagement(alignment=0.125 * np.pi / 20):
    return dataclasses.replace(
        synchroniser_study("engagement", alignment=alignment), t_end=0.86, max_phases=64
    )


def test_weak_cone_reports_premature_unblocking(params):
    """Cone friction cut until the cone torque cannot hold the ring against the chamfer (on the
    baseline study, whose compiled solve the `studies` fixture has built)."""
    scenario = SCENARIOS["baseline"]()
    weak = eqx.tree_at(lambda p: p.synchroniser.cone_friction, params, jnp.asarray(0.05))
    weak = eqx.tree_at(lambda p: p.synchroniser.cone_static_friction, weak, jnp.asarray(0.06))
    r = simulate(scenario, weak)
    m = scenario_metrics(r, weak, scenario)
    print(m["sync_outcome"], m["indexing_relative_speed_radps"], m["sync_lock_impulse_Nms"])
    assert bool(r.hybrid.status == Status.ok)
    assert m["sync_outcome"] == "clash"
    # The gear meets the dog teeth nearly unsynchronised (~44 rad/s before the shift).
    assert abs(m["indexing_relative_speed_radps"]) > 20.0


@pytest.mark.slow  # jacrev at rtol 1e-10, its own compile: ~130 s
def test_gradients_of_engagement_match_fd(params):
    """d(engagement time, lock impulse)/d(t_sync, supply pressure) against central FD.

    At rtol 1e-10: the lock impulse follows the relative speed at the lock, on which the K5
    ringing (1.96 kHz) rides, and at rtol 1e-8 its FD scatter by 5 % with the step.
    d/d(t_sync) of both is nearly 0 (a later start shifts the whole engagement; what remains is
    the slow drift of the vehicle), below what FD can resolve; the engagement one is checked
    on the scale of the function (1e-2 of it per second), the impulse one only for being
    small, and d(lock time)/d(t_sync) ~ 1 to 1e-2.
    """
    scenario = _engagement()
    config = SolverConfig(rtol=1e-10, atol=1e-10, n_phases=scenario.max_phases)

    def f(x):
        sc = eqx.tree_at(lambda s: s.schedule.t_sync, scenario, x[0])
        p = eqx.tree_at(lambda p: p.synchroniser.supply_pressure, params, x[1])
        r = simulate(sc, p, config)
        return jnp.stack(
            [engagement_time(r, sc.schedule), sync_lock_impulse(r), stage_time(r, sy.LOCKED)]
        )

    x0 = jnp.asarray([0.70, 20.0])
    jac = np.asarray(jax.jit(jax.jacrev(f))(x0))
    fj = jax.jit(f)
    steps = np.array([1e-4, 1e-3])
    fd = np.stack(
        [
            (np.asarray(fj(x0.at[i].add(steps[i]))) - np.asarray(fj(x0.at[i].add(-steps[i]))))
            / (2 * steps[i])
            for i in range(2)
        ],
        axis=1,
    )
    value = np.asarray(fj(x0))
    print("value", value, "jacobian", jac, "fd", fd, sep="\n")
    assert np.all(np.isfinite(jac))
    # Supply pressure: relative 1e-2.
    np.testing.assert_allclose(jac[:2, 1], fd[:2, 1], rtol=1e-2)
    # Start time: the lock time moves with it one for one.
    np.testing.assert_allclose(jac[2, 0], fd[2, 0], rtol=1e-2)
    assert abs(jac[2, 0] - 1.0) < 1e-2
    # d(engagement)/d(t_sync): on the scale of the engagement time (1e-2 of it per second).
    assert abs(jac[0, 0] - fd[0, 0]) <= 1e-2 * abs(value[0]) / 1.0
    # d(impulse)/d(t_sync) is not resolvable by FD: with h from 1e-7 to 1e-4 s its FD ranged
    # from -0.23 to +0.32 (the impulse rides on the K5 ringing at the lock). Only checked to be
    # small, both, next to the impulse (10 % of it per second of delay).
    assert max(abs(jac[1, 0]), abs(fd[1, 0])) <= 0.1 * abs(value[1]) / 1.0


@pytest.mark.slow
def test_vmap_over_16_alignments_shows_both_flanks(params):
    scenario = _engagement()
    pitch = 2 * np.pi / 40
    alignments = jnp.linspace(-0.5, 0.5, 17)[:-1] * pitch

    def run(a):
        r = simulate(eqx.tree_at(lambda s: s.chamfer_alignment, scenario, a), params)
        return (
            r.actuators[-1, 11],
            r.actuators[-1, 9],
            stage_time(r, sy.LOCKED),
            status_code(r.hybrid.status),
        )

    flank, back, t_lock, status = (np.asarray(x) for x in jax.jit(jax.vmap(run))(alignments))
    print(np.c_[np.asarray(alignments) / pitch, flank, back, t_lock])
    assert np.all(status == 0) and np.all(t_lock < 0.86)
    assert (flank > 0).any() and (flank < 0).any()
    assert np.all(back[flank > 0] == 0) and np.all(back[flank < 0] > 0)
