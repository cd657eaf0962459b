"""The 3rd-to-4th clutch-to-clutch shift: phases, stick-slip, smoothing,
vmap, gradients."""

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests._finite_differences import richardson_fd, schedule_vector

import dctjax
from dctjax._simulate import clutch_shift_scenario, simulate
from dctjax.analysis._metrics import cost_window, scenario_metrics, shift_cost, shift_times
from dctjax.components._clutch import clamp_force
from dctjax.components._control import AbstractController
from dctjax.dct._powertrain import CL1, CL2, DctPowertrain, initial_state, make_powertrain
from dctjax.hybrid import EventKind, SolverConfig, Status, fresh_memory, simulate_hybrid


@pytest.fixture(scope="module")
def shift(params, clutch_shift):
    scenario, result = clutch_shift
    return scenario, result, scenario_metrics(result, params, scenario)


def test_shift_phases_and_lockup(shift, params):
    _, r, m = shift
    print(
        {
            k: m[k]
            for k in (
                "torque_phase_s",
                "inertia_phase_s",
                "cl2_lock_s",
                "engine_speed_after_lockup_radps",
                "engine_speed_4th_ratio_radps",
                "post_shift_frequency_hz",
                "energy_residual_rel",
            )
        }
    )
    assert bool(r.hybrid.status == Status.ok)
    assert 0.040 <= m["torque_phase_s"] <= 0.060
    assert 0.200 <= m["inertia_phase_s"] <= 0.300
    kinds = list(
        zip(np.asarray(r.hybrid.event_coupling), np.asarray(r.hybrid.event_kind), strict=True)
    )
    assert (CL2, EventKind.LOCK) in kinds
    # Engine speed after lock-up, averaged over one shuffle period, on the 4th-gear ratio.
    assert abs(m["engine_speed_after_lockup_radps"] / m["engine_speed_4th_ratio_radps"] - 1) < 0.01
    f4 = dctjax.shuffle_frequency(params, 4)
    assert abs(m["post_shift_frequency_hz"] / f4 - 1) < 0.10


def test_shift_energy_account_includes_clutches(shift):
    _, r, m = shift
    names = list(r.work_names)
    assert float(r.work[-1, names.index("dissipated_CL2")]) > 1000.0  # CL2 slips 76 rad/s
    assert float(r.work[-1, names.index("dissipated_CL1")]) >= 0.0
    assert m["energy_residual_rel"] < 1e-4


class _PressureDip(AbstractController):
    """Test rig's controller: CL1's pressure command dips from 10 bar to `dip` bar and comes
    back; CL2 open, S2 in neutral, the cruise throttle. Given to the powertrain in place of a
    schedule (a controller value, not a subclass of the powertrain)."""

    throttle: jax.Array = eqx.field(default=0.2)
    throttle_lag: jax.Array = eqx.field(default=0.02)
    dip: jax.Array = eqx.field(default=1.8)

    def commands(self, t, t_lock, cl1_slip_pressure):
        def ramp(a, d):
            return jnp.clip((t - a) / d, 0.0, 1.0)

        p1 = 10.0 + (self.dip - 10.0) * ramp(0.05, 0.03) + (10.0 - self.dip) * ramp(0.12, 0.03)
        return jnp.stack([p1, jnp.zeros(()), jnp.asarray(self.throttle), jnp.zeros(())])


def test_stick_slip_breakaway_and_relock_exact(params):
    base = make_powertrain(params, dctjax.components._control.cruise_schedule(0.2), 0.0, 300.0)
    cruise = base.schedule
    system = DctPowertrain(
        base.network,
        base.params,
        _PressureDip(throttle=cruise.throttle, throttle_lag=cruise.throttle_lag),
    )
    memory = fresh_memory(3, 14)
    y0, mode0 = initial_state(system, 1, 300.0, 0.0, memory)
    ts = jnp.linspace(0.0, 0.4, 401)
    sol = eqx.filter_jit(simulate_hybrid)(system, y0, mode0, 0.0, 0.4, ts, SolverConfig())
    events = [
        (float(t), int(c), int(k))
        for t, c, k in zip(sol.event_times, sol.event_coupling, sol.event_kind, strict=True)
        if k
    ]
    print(events)
    # Capacity falls below the ~67 N m CL1 carries once the lagged pressure is under 2.3 bar.
    assert events[0][1:] == (CL1, EventKind.BREAK) and 0.05 < events[0][0] < 0.12
    relock = [e for e in events if e[1:] == (CL1, EventKind.LOCK)]
    assert relock and relock[-1][0] > 0.12
    net = system.network
    slip = np.asarray(sol.ys.omega @ net.coupling_weights[CL1])
    locked = np.asarray(sol.locks[:, CL1]) == 1.0
    assert np.max(slip[~locked]) > 1.0  # it really slipped (engine flare)
    # While stuck, the slip is exactly held by the lock, not a small creep.
    assert np.max(np.abs(slip[locked])) < 1e-9


@pytest.fixture(scope="module")
def smoothing_runs(params):
    """Shift metrics at contact smoothing 0.02, 0.01 and 0.005 bar (the `shift` fixture's
    compiled function: the smoothing is a traced parameter)."""
    scenario = clutch_shift_scenario()
    run = functools.partial(simulate, scenario)
    values = []
    for scale in (0.02, 0.01, 0.005):
        p = eqx.tree_at(
            lambda p: (p.clutch1.contact_smoothing, p.clutch2.contact_smoothing),
            params,
            (jnp.asarray(scale), jnp.asarray(scale)),
        )
        values.append(scenario_metrics(run(p), p, scenario))
    for k in values[0]:
        if isinstance(values[0][k], float):
            a, b, c = (v[k] for v in values)
            print(f"{k}: {a:.8g} {b:.8g} {c:.8g}  changes {abs(b - a):.3e} {abs(c - b):.3e}")
    return values


@pytest.mark.parametrize(
    "key",
    ["cl2_lock_s", "shift_duration_s", "torque_hole_area_Nms", "clutch2_energy_J", "shift_cost"],
)
def test_smoothing_scale_converges(smoothing_runs, key):
    a, b, c = (v[key] for v in smoothing_runs)
    assert abs(c - b) < abs(b - a)


@pytest.mark.parametrize("key", ["torque_phase_s", "inertia_phase_s"])
def test_smoothing_scale_converges_phase_split(smoothing_runs, key):
    """With CL2 leading (cl2_torque_pressure) CL1 breaks away once, transversally.

    Measured: the torque phase moves 1.6e-7 s and 1.7e-7 s as the smoothing halves, the
    scatter of the event location (bisection to SolverConfig.event_atol = 1e-6); so the
    check is: successively smaller changes, or both below 1e-6 s.
    """
    a, b, c = (v[key] for v in smoothing_runs)
    assert abs(c - b) < abs(b - a) or max(abs(c - b), abs(b - a)) < 1e-6


def test_smoothed_onset_tends_to_the_sharp_one(params):
    """eq. 22: clamp force A_p (p - p_kiss) above the kiss point, 0 below, as the width -> 0."""
    c = params.clutch2
    sharp = float(c.piston_area) * 1e5 * (2.0 - float(dctjax.components._clutch.kiss_pressure(c)))
    errors = []
    for s in (0.02, 0.01, 0.005):
        cs = eqx.tree_at(lambda c: c.contact_smoothing, c, jnp.asarray(s))
        errors.append(abs(float(clamp_force(cs, 2.0)) - sharp))
        assert float(clamp_force(cs, 0.5)) < 1e-6 * sharp
    assert errors[0] < 1e-6 * sharp


@pytest.mark.slow  # its own compile (vmap / short phases): 50-90 s
def test_vmap_over_inertia_phase_pressure_equals_loop(params):
    """One compiled vmapped call gives the loop's results, to the solver's tolerance.

    Batched lanes do not take bit-identical steps (diffrax#692; here lock-up times agree to
    ~1e-7 s, costs built on jerk to ~1e-6), so the comparison is at the accuracy the solver
    promises (rtol 1e-8 on the states), not at round-off.
    """
    scenario = clutch_shift_scenario()
    pressures = jnp.linspace(4.5, 7.0, 8)
    window = cost_window(scenario)

    def run(p2):
        sc = eqx.tree_at(lambda s: s.schedule.cl2_inertia_pressure, scenario, p2)
        r = simulate(sc, params)
        t_lock = dctjax.analysis._metrics.event_time(r, CL2, EventKind.LOCK)
        return jnp.stack([t_lock, r.omega[-1, 0], shift_cost(r, params, window)])

    batched = jax.jit(jax.vmap(run))(pressures)
    one = jax.jit(run)
    looped = jnp.stack([one(p) for p in pressures])
    np.testing.assert_allclose(batched[:, :2], looped[:, :2], rtol=1e-6)
    np.testing.assert_allclose(batched[:, 2], looped[:, 2], rtol=1e-5)
    assert bool(jnp.all(jnp.diff(batched[:, 0]) < 0))  # more pressure, earlier lock-up


FIXED_STEP = dict(fixed_step=5e-5, n_phases=12, max_steps=20000)
"""The constant-step settings of the two gradient checks of the 0.6 s clutch shift below."""


@pytest.fixture(scope="module")
def fixed_step_shift(params):
    """The 0.6 s clutch shift as functions of the schedule vector x, the cost window and a
    `SolverConfig`: (scenario, its schedule vector x0, names, lower bounds, (cost, lock-up
    time), the same jitted, jitted gradient of the cost). The config is an argument and its tolerances are traced leaves,
    so the two checks that use it (one xdist group, so one worker) share one gradient
    compile, with other event tolerances."""
    scenario = dataclasses.replace(clutch_shift_scenario(), t_end=0.6)
    x0, names, lower, rebuild = schedule_vector(scenario.schedule)

    def cost(x, window, config):
        sc = eqx.tree_at(lambda s: s.schedule, scenario, rebuild(x))
        r = simulate(sc, params, config)
        return shift_cost(r, params, window), shift_times(r, sc.schedule)[2]

    grad = jax.jit(jax.grad(lambda x, w, c: cost(x, w, c)[0]))
    return scenario, x0, names, lower, cost, jax.jit(cost), grad


# About 3 min (one gradient compile, 2 x 88 forward runs of 0.6 s): in the slow set.
@pytest.mark.slow
@pytest.mark.xdist_group("shift-fixed-step")
def test_grad_of_shift_cost_matches_fd_for_every_schedule_parameter(fixed_step_shift):
    """jax.grad of RMS jerk + torque-hole area matches finite differences to 1e-3 relative,
    for every schedule parameter, including those that move the CL1 break-away and the CL2
    lock-up.

    Constant steps (`SolverConfig.fixed_step`, 5e-5 s) make the cost a smooth function of
    every parameter: the step grid moves with each phase's traced start, and the event times
    are Newton-polished roots (`EventRootFinder`), so nothing in the run is piecewise constant
    in the parameters. (With adaptive steps the accepted step sequence jumps as a parameter
    moves, which puts noise of ~rtol on the cost; see the next test.) FD: Richardson-
    extrapolated central differences at h = 1e-3 max(|x|, 0.01), shrunk where the lock-up
    would move by more than 20 us (jerk is sampled on the 1 ms grid, so the cost wiggles on
    the scale of a grid interval as the lock-up clunk moves through it). Measured: plain
    central differences at h = 1e-3 |x| are off by up to 1e-2 from curvature, at 1e-5 |x| by
    5e-4 from round-off; the cost's round-off is ~1e-10 N m s.

    Two schedules. The default one (preparation at 0.05 s, torque phase at 0.2 s): there
    t_prep, prep_duration and max_pressure act only through the tail of CL1's 10 ms pressure
    lag 100 ms later, their whole effect on the cost is < 1e-9 of it, below what differences
    of a double-precision cost resolve, so they are checked on the second schedule, whose
    preparation ends 5 ms before the torque phase (t_prep = 0.145 s): there all are
    checked. Parameters that have no effect on the run (t_sync with S2 engaged from the start,
    the fill pulse's duration when its pressure equals the kiss pressure, the lock-up ramp of a
    locked CL2) must give exactly zero from both.
    """
    scenario, x_default, names, lower, _, cost_jit, grad_jit = fixed_step_shift
    config = SolverConfig(**FIXED_STEP)
    close = eqx.tree_at(lambda s: s.t_prep, scenario.schedule, jnp.asarray(0.145))
    x_close = schedule_vector(close)[0]
    # The window (from the nominal preparation start) is an argument, not differentiated, so
    # that both schedules share one compiled cost and gradient.
    weak = {"t_prep", "prep_duration", "max_pressure"}
    failed = []
    for label, x0, skip in (("default", x_default, weak), ("t_prep 0.145 s", x_close, set())):
        window = jnp.array([x0[names.index("t_prep")], scenario.t_end])
        grad = np.asarray(grad_jit(x0, window, config))

        def f(x, window=window):
            return cost_jit(x, window, config)

        fd = np.empty(len(names))
        for i in range(len(names)):
            h = 1e-3 * max(abs(float(x0[i])), 1e-2)
            fd[i], moved = richardson_fd(f, x0, i, h, lower[i])
            if moved > 2e-5:
                fd[i], _ = richardson_fd(f, x0, i, h * 2e-5 / moved, lower[i])
        rel = np.abs(grad - fd) / np.maximum(np.abs(fd), 1e-300)
        print(f"schedule {label}: cost {float(f(x0)[0]):.6f}")
        for n, g, d, r in zip(names, grad, fd, rel, strict=True):
            print(
                f"  {n:24s} grad {g:+.8e}  fd {d:+.8e}  rel {r:.1e}"
                + ("  (not checked here)" if n in skip else "")
            )
        assert np.all(np.isfinite(grad))
        failed += [
            f"{label}: {n}"
            for n, g, d in zip(names, grad, fd, strict=True)
            if n not in skip and not abs(g - d) <= 1e-3 * abs(d)
        ]
        for n in ("t_sync", "fill_pulse_duration", "lockup_ramp"):
            i = names.index(n)
            assert grad[i] == 0.0 and fd[i] == 0.0, n
    assert not failed


# About 3 min (gradient compile at rtol 1e-10 and 44 forward runs): in the slow set, which CI
# runs after the default one.
@pytest.mark.slow
def test_grad_with_adaptive_steps_matches_fd_where_fd_resolves_it(params):
    """jax.grad of RMS jerk + torque-hole area with the adaptive solver (what a user gets by
    default) against finite differences of the same, every schedule parameter. The exact
    check of every parameter at 1e-3 is the constant-step test above; here FD is limited by
    the noise the step-size controller puts on the cost.

    Settings: rtol = atol = 1e-10 and event_atol 1e-8 on a 0.6 s horizon (the lock-up at
    0.506 s and 0.1 s of its clunk are inside); at the defaults the event location alone puts
    ~1e-6 of noise on the cost. FD: central, h = 1e-3 |x|, shrunk where the lock-up would move
    by more than 20 us (jerk is sampled on the 1 ms grid, so the cost has a kink each time the
    lock-up crosses a grid point); a parameter at the lower end of its range (inertia_throttle
    = 0) gets the second-order forward difference, since x - h is not a valid schedule there.
    Tolerance: 1e-3 relative, or FD's own error bound 3 noise / h where that is larger. The
    noise is measured as the cost change from max_pressure, t_prep and prep_duration, which
    act on the run only through the step-size controller (CL1 is locked while they act), and
    diffrax does not differentiate step sizes. The test prints which parameters FD resolves
    to 1e-3.
    """
    scenario = dataclasses.replace(clutch_shift_scenario(), t_end=0.6)
    config = SolverConfig(rtol=1e-10, atol=1e-10, event_atol=1e-8)
    window = cost_window(scenario)
    x0, names, lower, rebuild = schedule_vector(scenario.schedule)

    def run(x):
        sc = eqx.tree_at(lambda s: s.schedule, scenario, rebuild(x))
        r = simulate(sc, params, config)
        return shift_cost(r, params, window), shift_times(r, sc.schedule)[2]

    f = jax.jit(run)
    grad = np.asarray(jax.jit(jax.grad(lambda x: run(x)[0]))(x0))
    c0, _ = (float(v) for v in f(x0))
    x = np.asarray(x0)

    def difference(i, h):
        if x[i] - h < lower[i]:
            (c1, t1), (c2, t2) = f(x0.at[i].add(h)), f(x0.at[i].add(2 * h))
            return (-3 * c0 + 4 * float(c1) - float(c2)) / (2 * h), abs(float(t1 - t2))
        (cp, tp), (cm, tm) = f(x0.at[i].add(h)), f(x0.at[i].add(-h))
        return (float(cp) - float(cm)) / (2 * h), abs(float(tp - tm)) / 2

    steps = 1e-3 * np.maximum(np.abs(x), 1e-2)
    fd = np.empty_like(x)
    for i in range(x.size):
        fd[i], moved = difference(i, steps[i])
        if moved > 2e-5:
            steps[i] *= 2e-5 / moved
            fd[i], _ = difference(i, steps[i])
    quiet = [names.index(n) for n in ("max_pressure", "t_prep", "prep_duration")]
    noise = max(abs(fd[i]) * 2 * steps[i] for i in quiet)
    bound = np.maximum(1e-3 * np.abs(fd), 3 * noise / steps)
    print(f"cost {c0:.6f}, FD noise {noise:.1e}")
    for n, g, d, b in zip(names, grad, fd, bound, strict=True):
        print(
            f"{n:24s} grad {g:+.6e}  fd {d:+.6e}  diff {abs(g - d):.1e}  bound {b:.1e}"
            + ("  (1e-3 relative)" if b == 1e-3 * abs(d) else "  (FD error bound)")
        )
    assert np.all(np.isfinite(grad))
    assert noise < 1e-8 * abs(c0)
    assert np.all(np.abs(grad - fd) <= bound)
    # The parameters that move the lock-up time are checked to 1e-3 relative.
    for n in ("cl2_inertia_pressure", "inertia_throttle", "t_torque", "torque_duration"):
        i = names.index(n)
        assert bound[i] == 1e-3 * abs(fd[i])


@pytest.mark.slow  # its own compile (vmap / short phases): 50-90 s
def test_short_phases_give_the_same_shift(shift, params):
    """Phases cut after 400 steps or 32 output points (as in Monte-Carlo batches) restart the
    solver in the same mode, so they give the default run's shift to the solver tolerance
    (rtol 1e-8): same events, within 1e-6 s; speeds within 1e-3 rad/s; metrics to 1e-5."""
    scenario, r0, m0 = shift
    r1 = simulate(scenario, params, SolverConfig(n_phases=80, max_steps=400, save_window=32))
    m1 = scenario_metrics(r1, params, scenario)
    steps = np.asarray(r1.hybrid.num_steps)
    assert bool(r1.hybrid.status == Status.ok)
    assert np.sum(steps > 0) > 30  # the run really was cut into short phases
    assert steps.max() <= 400
    e0, e1 = (np.asarray(r.hybrid.event_times) for r in (r0, r1))
    e0, e1 = e0[e0 < 1e5], e1[e1 < 1e5]
    assert e0.shape == e1.shape and np.max(np.abs(e0 - e1)) < 1e-6
    assert np.max(np.abs(np.asarray(r0.omega) - np.asarray(r1.omega))) < 1e-3
    for k in (
        "torque_phase_s",
        "inertia_phase_s",
        "torque_hole_area_Nms",
        "rms_jerk_mps3",
        "shift_cost",
    ):
        assert m1[k] == pytest.approx(m0[k], rel=1e-5), k


def test_solver_config_rejects_bad_values():
    with pytest.raises(ValueError, match="save_window"):
        SolverConfig(save_window=1)
    with pytest.raises(ValueError, match="fixed_step"):
        SolverConfig(fixed_step=0.0)
    with pytest.raises(ValueError, match="adjoint"):
        SolverConfig(adjoint="backsolve")
    with pytest.raises(ValueError, match="SolverConfig.solver.*UnrolledBosh3"):
        SolverConfig(solver="Bosh4")
    with pytest.raises(ValueError, match="newton_kappa.*implicit solver.*'Bosh3'"):
        SolverConfig(newton_kappa=0.1)
    for kappa in (0.0, -0.1, 1.5, float("nan"), True):
        with pytest.raises(ValueError, match=r"newton_kappa: allowed a number in \(0, 1\]"):
            SolverConfig(solver="Kvaerno3", newton_kappa=kappa)


def test_newton_kappa_reaches_the_implicit_solvers_newton_iteration():
    from dctjax.hybrid import make_solver

    assert make_solver("Kvaerno3", 0.1).root_finder.kappa == 0.1
    assert make_solver("Kvaerno3").root_finder.kappa == 1e-2  # diffrax's default
    assert dctjax.SOLVER_PRESETS["smoothed"].newton_kappa == 0.1


# About 2 min (a forward-mode compile; the reverse mode's is the FD check's): in the slow set.
@pytest.mark.slow
@pytest.mark.xdist_group("shift-fixed-step")
def test_forward_and_reverse_mode_gradients_agree_with_constant_steps(fixed_step_shift):
    """With constant steps the solution is a smooth function of every schedule parameter, and
    jax.jacfwd (diffrax ForwardMode) and jax.grad (recursive checkpointing, through the event
    times by the implicit function theorem) are two independent computations of its exact
    derivative: they agree to 1e-8 relative for all the schedule's parameters (measured 1e-11; exact zeros
    for the parameters with no effect on the 0.6 s run)."""
    scenario, x0, _, _, cost, _, grad = fixed_step_shift
    window = jnp.asarray(cost_window(scenario))
    kw = FIXED_STEP | dict(event_atol=1e-9, event_rtol=1e-15)
    forward_config = SolverConfig(adjoint="forward", **kw)
    forward = np.asarray(jax.jit(jax.jacfwd(lambda x: cost(x, window, forward_config)[0]))(x0))
    reverse = np.asarray(grad(x0, window, SolverConfig(**kw)))
    assert np.all(np.isfinite(reverse)) and np.count_nonzero(reverse) >= 15
    scale = np.maximum(np.abs(forward), np.abs(reverse))
    assert np.all(np.abs(forward - reverse) <= 1e-8 * scale)


# In the slow set: a compile of its own (n_phases is static, ~21 s); the default set keeps a
# real failed run in tests/test_events.py (the stuck guard, in Python and on the command line).
@pytest.mark.slow
def test_run_out_of_phases_keeps_what_it_did(shift, params):
    """Too few phases stop the run early: `simulate` raises; with check=False the status says
    where, and the result holds the run up to there (equal to the full run) and NaN after."""
    from dctjax.analysis._report import status_text
    from dctjax.hybrid import SimulationError

    scenario, full, _ = shift
    with pytest.raises(SimulationError, match="n_phases"):
        simulate(scenario, params, SolverConfig(n_phases=3))
    r = simulate(scenario, params, SolverConfig(n_phases=3), check=False)
    t_final = float(r.hybrid.t_final)
    assert bool(r.hybrid.status == Status.out_of_phases)
    assert 0.0 < t_final < scenario.t_end
    assert f"t = {t_final:.6f} s" in status_text(r) and "max_phases" in status_text(r)
    assert "n_phases" in status_text(r, config_given=True)  # the setting of a given config
    ts = np.asarray(r.ts)
    kept = ts < t_final
    assert kept.sum() > 10
    np.testing.assert_allclose(
        np.asarray(r.omega)[kept], np.asarray(full.omega)[kept], rtol=0, atol=1e-9
    )
    assert np.all(np.isnan(np.asarray(r.omega)[ts > t_final]))
