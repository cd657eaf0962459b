"""Forward speed: the step profile of a run, and the reduced model (shafts held rigid)."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import dctjax
from dctjax._simulate import SCENARIOS, STUDIES, simulate
from dctjax.analysis._metrics import scenario_metrics, shift_times, torque_hole, vehicle_jerk
from dctjax.analysis._report import events
from dctjax.dct._reduction import (
    ModelReduction,
    highest_mode,
    reduced_modes,
    reduction,
    shafts_above,
)
from dctjax.hybrid import (
    INTEGRAL_CONTROLLER,
    SolverConfig,
    constrained_solution,
    lock_velocity_reset,
)

# The clutch shift (torque phase, CL1 break-away, inertia phase, CL2 lock-up, 4th gear) is the
# session's `clutch_shift` run, which tests/test_shift.py reads too: one worker, one compile.


def test_step_profile_accounts_for_every_step_and_event(clutch_shift):
    scenario, r = clutch_shift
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


def test_step_profile_splits_a_measured_time_by_steps(clutch_shift):
    _, r = clutch_shift
    profile = r.step_profile(forward_s=0.25)
    est = [p.wall_ms_estimate for p in profile.phases]
    assert sum(est) == pytest.approx(250.0, rel=1e-12)
    table = profile.table()
    assert "estimate" in table and len(table.splitlines()) >= len(profile.phases) + 2
    record = profile.to_dict()
    assert record["accepted"] == profile.accepted and len(record["phases"]) == len(est)
    assert r.step_profile().to_dict()["wall_time"] == "not measured"


# -- model reduction: shafts held rigid -------------------------------------------------------


def _kkt(net, force, locked_rows):
    """Accelerations and multipliers of M a = f - W^T x, W a = 0, by a dense KKT solve."""
    m = np.diag(np.asarray(net.inertia))
    w = np.concatenate([np.asarray(net.coupling_weights)[locked_rows], net.constraint_weights])
    k = w.shape[0]
    system = np.block([[m, w.T], [w, np.zeros((k, k))]])
    x = np.linalg.solve(system, np.concatenate([np.asarray(force), np.zeros(k)]))
    return x[: net.size], x[net.size :]


@pytest.mark.parametrize("state", [1, 2, 3, 4])
def test_rigid_constraints_solve_the_constrained_equations_of_motion(params, state):
    net = dctjax.dct_network(params.driveline, ("K3", "K5", "K6"))
    locks = np.array(dctjax.STATE_LOCKS[state])
    rows = list(np.flatnonzero(locks))
    force = np.random.default_rng(state).normal(size=net.size) * 100.0
    accel, lam, mu = constrained_solution(net, jnp.asarray(force), jnp.asarray(locks))
    accel_ref, x_ref = _kkt(net, force, rows)
    np.testing.assert_allclose(accel, accel_ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(accel_ref)))
    np.testing.assert_allclose(np.asarray(lam)[rows], x_ref[: len(rows)], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(mu, x_ref[len(rows) :], rtol=1e-9, atol=1e-9)
    assert np.all(np.asarray(lam)[locks == 0] == 0.0)
    # A momentum-conserving projection onto locks and constraints: it satisfies both, and the
    # change of momentum is a combination of the held rows (the impulses).
    omega = np.random.default_rng(10 + state).normal(size=net.size)
    new, _ = lock_velocity_reset(net, jnp.asarray(omega), jnp.asarray(locks))
    held = np.concatenate([np.asarray(net.coupling_weights)[rows], net.constraint_weights])
    np.testing.assert_allclose(held @ np.asarray(new), 0.0, atol=1e-12)
    momentum = np.asarray(net.inertia) * (np.asarray(new) - omega)
    impulses, *_ = np.linalg.lstsq(held.T, momentum, rcond=None)
    np.testing.assert_allclose(held.T @ impulses, momentum, atol=1e-12)


def test_a_rigid_shaft_is_the_limit_of_a_stiff_one(params):
    # The reduced model's modes are those of the elastic model as the shaft's stiffness grows.
    locked = (0, 2)  # State 2: CL1, S2
    reduced, _ = reduced_modes(dctjax.dct_network(params.driveline, ("K5",)), locked)
    stiff = dataclasses.replace(params.driveline, K5=params.driveline.K5 * 300.0)
    elastic, _ = reduced_modes(dctjax.dct_network(stiff), locked)
    np.testing.assert_allclose(elastic[:-1], reduced, rtol=1e-3)
    assert elastic[-1] > 10 * reduced[-1]


def test_frequency_cut_removes_every_mode_above_it(params):
    full, _ = highest_mode(params)
    assert full > 1900.0
    for cut in (300.0, 1500.0):
        rigid = shafts_above(params, cut)
        assert rigid and highest_mode(params, rigid)[0] <= cut
    assert ModelReduction(reduce_above_hz=1500.0).shafts(params) == shafts_above(params, 1500.0)
    assert ModelReduction(rigid=("K6", "K5")).shafts(params) == ("K5", "K6")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"reduce_above_hz": 50.0}, "reduce_above_hz: allowed a finite frequency >= 100"),
        ({"reduce_above_hz": float("nan")}, "reduce_above_hz: allowed"),
        ({"rigid": ("K12",)}, "rigid: allowed spring names"),
        ({"rigid": ("K5", "K5")}, "each spring at most once"),
        ({"rigid": "K5"}, "ModelReduction.rigid: allowed a tuple"),
    ],
)
def test_bad_reduction_is_a_clear_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ModelReduction(**kwargs)
    with pytest.raises(ValueError, match="reduction: allowed names"):
        reduction("fast")


@pytest.fixture(scope="module")
def shift_batch(params, clutch_shift):
    """The clutch shift with the "batch" model reduction."""
    scenario, _ = clutch_shift
    return simulate(scenario, params, reduction="batch")


def test_batch_reduction_holds_its_shafts_rigid_and_closes_the_energy(
    params, clutch_shift, shift_batch
):
    _, full = clutch_shift
    r = shift_batch
    rigid = reduction("batch").shafts(params)
    assert r.rigid_shafts == rigid and len(rigid) >= 1
    net = dctjax.dct_network(params.driveline, rigid)
    # Each rigid shaft keeps its twist: zero twist rate, constant twist along the run.
    rates = np.asarray(r.omega) @ np.asarray(net.constraint_weights).T
    twist = np.asarray(r.theta) @ np.asarray(net.constraint_weights).T
    assert np.max(np.abs(rates)) < 1e-8
    assert np.max(np.abs(twist - twist[0])) < 1e-10
    # The constraint does no work: the energy account closes as tightly as the full model's.
    engine = float(r.work[-1, r.work_names.index("work_T_E")])
    assert abs(float(r.energy_residual[-1])) < 1e-7 * engine
    assert int(np.sum(r.hybrid.num_steps)) < int(np.sum(full.hybrid.num_steps))


def test_batch_reduction_reports_the_rigid_shafts_torque(params, clutch_shift, shift_batch):
    # A rigid shaft's torque is its frozen twist's K (w . theta) plus the lock torque: on the
    # 3-100 Hz scale it is the torque the elastic shaft carries (means over 20 ms windows, in
    # the steady start, through the torque phase and in 4th gear).
    _, full = clutch_shift
    r = shift_batch
    for spring in r.rigid_shafts:
        w = np.asarray(dctjax.dct_network(params.driveline).spring_weights)[
            dctjax.dct_network(params.driveline).spring_names.index(spring)
        ]
        k = float(getattr(params.driveline, spring))
        elastic = k * (np.asarray(full.theta) @ w)
        rigid = k * (np.asarray(r.theta) @ w) + np.asarray(r.rigid_torque(spring))
        ts = np.asarray(r.ts)
        for start in (0.0, 0.3, 0.55):
            sel = (ts >= start) & (ts < start + 0.02)
            scale = max(abs(np.mean(elastic[sel])), 10.0)
            assert abs(np.mean(rigid[sel]) - np.mean(elastic[sel])) < 0.01 * scale, (spring, start)


def test_batch_reduction_keeps_the_shift_metrics(params, clutch_shift, shift_batch):
    # The phase and event times within 2 ms, the torque hole (depth and
    # area) and the RMS jerk of the torque phase within 2 %.
    scenario, full = clutch_shift
    s = scenario.schedule
    times = [np.asarray(shift_times(r, s)) for r in (full, shift_batch)]
    assert np.all(times[0] < 1.0) and np.max(np.abs(times[1] - times[0])) <= 2e-3
    holes = [np.asarray(torque_hole(r, params, s)) for r in (full, shift_batch)]
    np.testing.assert_allclose(holes[1], holes[0], rtol=0.02)
    ts = np.asarray(full.ts)
    window = (ts >= float(s.t_torque)) & (ts <= float(times[0][2]))
    jerk = [
        np.sqrt(np.mean(np.asarray(vehicle_jerk(r, params))[window] ** 2))
        for r in (full, shift_batch)
    ]
    assert abs(jerk[1] - jerk[0]) <= 0.02 * jerk[0]


@pytest.fixture(scope="module")
def batch_against_full(params):
    """{scenario name: comparison of `scenario_metrics`, full model against "batch"}, the four
    studies and the clutch shift (`benchmarks.reduction.compare`)."""
    from benchmarks.reduction import compare

    out = {}
    for name in (*STUDIES, "clutch-shift"):
        scenario = SCENARIOS[name]()
        full = scenario_metrics(simulate(scenario, params), params, scenario)
        red = scenario_metrics(simulate(scenario, params, reduction="batch"), params, scenario)
        out[name] = compare(full, red)
    return out


# The two checks of `batch_against_full` share one worker, so its ten runs are solved once.
@pytest.mark.slow
@pytest.mark.xdist_group("speed-batch-against-full")
def test_batch_reduction_keeps_every_time_within_2_ms(batch_against_full):
    for name, cmp in batch_against_full.items():
        times = {k: v for k, v in cmp.items() if k.endswith("_s")}
        assert len(times) >= 4, name
        assert all(v["ok"] for v in times.values()), (name, times)


@pytest.mark.slow
@pytest.mark.xdist_group("speed-batch-against-full")
@pytest.mark.xfail(
    strict=True,
    reason="not met: the S2 lock impulse is 19 % larger with K5 rigid in every study, and the "
    "late-sync study's shift hole and CL1 energy move by 3-5 % (benchmarks/README.md)",
)
def test_batch_reduction_keeps_every_metric_within_2_percent(batch_against_full):
    misses = {
        n: sorted(k for k, v in c.items() if not v["ok"]) for n, c in batch_against_full.items()
    }
    assert not any(misses.values()), misses


# -- step-size controller --------------------------------------------------------------------


def test_pid_coefficients_are_validated():
    with pytest.raises(ValueError, match=r"SolverConfig.pcoeff: allowed a value in \[0, 1\]"):
        SolverConfig(pcoeff=1.5)
    with pytest.raises(ValueError, match=r"SolverConfig.icoeff: allowed a value in \[0, 1\]"):
        SolverConfig(icoeff=-0.1)


def test_default_pi_controller_rejects_fewer_steps_than_the_integral_one(params, clutch_shift):
    # At the stability limit the integral controller alternates accepts and rejects; the
    # default PI controller keeps the step steadier. The solution stays within the
    # tolerance's reach.
    scenario, pid = clutch_shift
    config = SolverConfig(n_phases=scenario.max_phases, **INTEGRAL_CONTROLLER)
    integral = simulate(scenario, params, config)
    assert int(np.sum(pid.hybrid.num_rejected_steps)) < 0.7 * int(
        np.sum(integral.hybrid.num_rejected_steps)
    )
    s = scenario.schedule
    np.testing.assert_allclose(shift_times(pid, s), shift_times(integral, s), atol=1e-5)
    np.testing.assert_allclose(
        pid.omega, integral.omega, atol=1e-3 * np.max(np.abs(integral.omega))
    )
