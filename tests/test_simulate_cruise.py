"""The first simulation: State 1 cruise in 3rd gear."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import dctjax
from dctjax._simulate import simulate
from dctjax.hybrid import SolverConfig, Status


def test_cruise_runs_and_energy_balances(cruise):
    _, r = cruise
    assert bool(r.hybrid.status == Status.ok)
    assert not np.any(np.asarray(r.hybrid.event_kind))  # no state change in a cruise
    engine_work = float(r.work[-1, 0])
    assert engine_work > 1e4
    assert np.nanmax(np.abs(np.asarray(r.energy_residual))) < 1e-6 * engine_work


def test_locks_hold_exactly(cruise):
    _, r = cruise
    # CL1 locked: drum and CL1 plates turn together, not a creeping slip.
    assert np.max(np.abs(np.asarray(r.slip[:, 0]))) < 1e-9
    assert np.all(np.asarray(r.locks[:, 0]) == 1.0)


def _rigid_body_engine_speed(params, throttle, w0, t_end):
    """Independent estimate: one rigid body, net power over total inertia reflected to the engine.

    The free-wheeling CL2 line is held at its viscous balance C2/(C2 + C4) of the drum speed.
    """
    d, v = params.driveline, params.vehicle
    g1, g2, g3, g4 = (float(x) for x in (d.gamma1, d.gamma2, d.gamma3, d.gamma4))
    wheel = 1 / (g1 * g3)
    free = float(d.C2 / (d.C2 + d.C4))
    inertia = (
        float(d.I1 + d.I2 + d.I3 + d.I4)
        + float(d.I5A + (d.I5B + d.I6) / g1**2)
        + float(d.I9) * (g4 * wheel) ** 2
        + float(d.I10B + g3**2 * d.I10A + g4**2 * d.I10C) * wheel**2
        + float(d.I11 + d.I12 + d.I13 + d.I14 + d.I15) * wheel**2
    )
    damping = (
        float(d.C2) * (1 - free) ** 2
        + float(d.C4) * free**2
        + float(d.C3)
        + (g3 * float(d.C5) + g4 * float(d.C6)) * wheel**2
    )

    def rhs(t, w):
        t_e = float(dctjax.engine_torque(params.engine, w[0], throttle))
        t_v = float(dctjax.road_load(v, w[0] * wheel))
        return [(t_e - damping * w[0] - t_v * wheel) / inertia]

    return solve_ivp(rhs, (0, t_end), [w0], rtol=1e-10, atol=1e-10).y[0, -1]


def test_engine_speed_matches_rigid_body_estimate(cruise, params):
    scenario, r = cruise
    estimate = _rigid_body_engine_speed(params, 0.2, 300.0, scenario.t_end)
    final = float(r.omega[-1, 0])
    assert final - 300.0 > 3.0  # the car accelerates (about +5 rad/s, parameters.md)
    assert abs(final / estimate - 1) < 0.01


@pytest.mark.slow  # its own compile (a gradient / rtol 1e-10): 50-150 s
def test_no_startup_ringing(cruise, params):
    """The quasi-static initial state starts every shaft at its share of the load.

    Run at rtol = atol = 1e-10: at the default 1e-8 the nearly undamped free-wheel line K5
    (zeta ~ 3e-4) carries a numerical ringing of ~0.01 N m, the size of this test's bound
    (measured 0.0096 N m with diffrax's Bosh3 and 0.0103 N m with `UnrolledBosh3`, round-off
    apart; 0.0002 N m at 1e-10, none at 1e-12), which would make the check one of round-off.
    """
    scenario, _ = cruise
    r = simulate(scenario, params, SolverConfig(rtol=1e-10, atol=1e-10))
    from dctjax.analysis._report import spring_torques

    net = dctjax.dct_network(params.driveline)
    # Start-up ringing shows in the first 0.2 s; over the whole second the free-wheel line's
    # lagged response to the accelerating engine (time constant ~0.4 s) is not a quadratic.
    first = np.asarray(r.ts) <= 0.2
    tq = spring_torques(net, r.theta)[first]
    t = np.asarray(r.ts)[first]
    for name, col in zip(net.spring_names, tq.T, strict=True):
        trend = np.polyval(np.polyfit(t, col, 2), t)
        # A start away from equilibrium rings at 6-2000 Hz with amplitudes of the load itself
        # (70-290 N m here); the 5 N m floor covers the lightly loaded free-wheel shaft K5.
        level = max(np.abs(col).mean(), 5.0)
        assert np.max(np.abs(col - trend)) < 2e-3 * level, name


def _final_vehicle_speed(params, scenario, config=None):
    r = simulate(scenario, params, config)
    return params.vehicle.wheel_radius * 0.5 * (r.omega[-1, 11] + r.omega[-1, 13])


# A cruise has no events: one phase suffices, which keeps the reverse pass small.
ONE_PHASE = SolverConfig(n_phases=1)


@pytest.fixture(scope="module")
def speed_of(params, short_cruise):
    """Final vehicle speed (m/s) as a jitted function of (K9, C9, throttle).

    The throttle is evaluated at 0.25, between the map's knots: at a knot (0.2) the C1 map has
    a jump in curvature and a central difference is only first-order accurate.
    """

    def f(x):
        k9, c9, th = x
        p = eqx.tree_at(lambda p: (p.driveline.K9, p.driveline.C9), params, (k9, c9))
        sc = eqx.tree_at(lambda s: s.schedule.throttle, short_cruise, th)
        return _final_vehicle_speed(p, sc, ONE_PHASE)

    return jax.jit(f), jax.jit(jax.grad(f))


@pytest.mark.slow  # its own compile (a gradient / rtol 1e-10): 50-150 s
def test_grad_final_vehicle_speed_matches_finite_differences(params, speed_of):
    f, grad = speed_of
    x0 = jnp.array([float(params.driveline.K9), float(params.driveline.C9), 0.25])
    g = np.asarray(grad(x0))
    for i, name in enumerate(("K9", "C9", "throttle")):
        h = 1e-3 * float(x0[i])
        e = jnp.zeros(3).at[i].set(h)
        fd = (float(f(x0 + e)) - float(f(x0 - e))) / (2 * h)
        print(name, g[i], fd)
        assert np.isfinite(g[i]) and g[i] != 0.0
        assert g[i] == pytest.approx(fd, rel=1e-5), name


@pytest.mark.slow  # two compiles (vmap and single): ~100 s; vmap lanes against single runs are
# also checked in the default run by the batch tests of tests/test_hybrid.py
def test_vmap_over_throttle_equals_loop(params, short_cruise):
    throttles = jnp.linspace(0.1, 0.45, 8)

    def f(th):
        return _final_vehicle_speed(
            params, eqx.tree_at(lambda s: s.schedule.throttle, short_cruise, th), ONE_PHASE
        )

    batched = jax.jit(jax.vmap(f))(throttles)
    one = jax.jit(f)
    looped = jnp.stack([one(th) for th in throttles])
    np.testing.assert_allclose(batched, looped, rtol=1e-10)
    assert bool(jnp.all(jnp.diff(batched) > 0))


def _compiles(caplog, fn):
    """Names of the functions XLA compiled while `fn()` ran (`jax.log_compiles`)."""
    import logging

    caplog.clear()
    with caplog.at_level(logging.DEBUG), jax.log_compiles(True):
        fn()
    return [r.getMessage() for r in caplog.records if "ompil" in r.getMessage()]


def test_a_tolerance_change_reuses_the_compiled_solve(cruise, params, caplog):
    """rtol, atol, dt0, the event tolerances and the step-size controller's coefficients are
    traced: the cruise at other settings runs in the program the `cruise` fixture compiled. The log capture is checked on a probe
    whose Python-float argument is static, which does recompile."""

    @eqx.filter_jit
    def _probe(x, scale):
        return x * scale

    _probe(jnp.ones(2), 2.0)
    assert any("_probe" in m for m in _compiles(caplog, lambda: _probe(jnp.ones(2), 3.0)))
    scenario, r_default = cruise
    config = SolverConfig(rtol=1e-7, atol=1e-7, dt0=2e-4, event_rtol=1e-11, event_atol=1e-6)
    msgs = _compiles(caplog, lambda: simulate(scenario, params, config))
    assert not any("_simulate" in m for m in msgs), msgs
    # and the tolerance did reach the solver: fewer steps at the looser tolerance
    r_loose = simulate(scenario, params, config)
    assert int(np.sum(r_loose.hybrid.num_steps)) < int(np.sum(r_default.hybrid.num_steps))
    pid = SolverConfig(pcoeff=0.2, icoeff=0.5)
    msgs = _compiles(caplog, lambda: simulate(scenario, params, pid))
    assert not any("_simulate" in m for m in msgs), msgs
    # and the coefficients reached the controller: another step sequence
    r_pid = simulate(scenario, params, pid)
    assert int(np.sum(r_pid.hybrid.num_steps)) != int(np.sum(r_default.hybrid.num_steps))
