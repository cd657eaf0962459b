"""The hybrid engine: its event root finder (`hybrid._solve.EventRootFinder`), the step
controllers' record of where a phase ended, and the check that no output point is left unsaved."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import dctjax  # noqa: F401  (enables float64)
from dctjax.hybrid._solve import EventRootFinder


def _root(level, atol, newton_steps):
    """Root of cos(t) - level on [0, 2] (falling through zero, like a guard)."""
    solver = EventRootFinder(rtol=0.0, atol=atol, flip=True, newton_steps=newton_steps)
    sol = optx.root_find(
        lambda t, a: jnp.cos(t) - a,
        solver,
        jnp.asarray(2.0),
        args=level,
        options=dict(lower=0.0, upper=2.0),
        throw=False,
    )
    return sol.value, sol.result


def test_newton_steps_take_a_coarse_bracket_to_round_off():
    """From a 1e-3 bracket, bisection alone is off by up to 5e-4; two Newton steps on a guard
    with g''/g' ~ 0.6 leave (0.3 * 5e-4^2)^2 * 0.3 ~ 1e-15."""
    exact = np.arccos(0.5)
    coarse, _ = _root(jnp.asarray(0.5), 1e-3, 0)
    polished, result = _root(jnp.asarray(0.5), 1e-3, 2)
    assert result == optx.RESULTS.successful
    assert 1e-8 < abs(float(coarse) - exact) < 1e-3
    assert abs(float(polished) - exact) < 1e-14


def test_root_is_smooth_in_the_parameter_and_its_gradient_is_the_implicit_one():
    """The polished root follows the parameter smoothly (finite differences at h = 1e-7 see
    no bisection steps), and jax.grad gives d t*/d a = -1 / sin(t*)."""

    def t_star(a):
        return _root(a, 1e-3, 2)[0]

    a = 0.5
    exact = -1.0 / np.sin(np.arccos(a))
    grad = float(jax.grad(t_star)(jnp.asarray(a)))
    h = 1e-7
    fd = (float(t_star(jnp.asarray(a + h))) - float(t_star(jnp.asarray(a - h)))) / (2 * h)
    assert grad == pytest.approx(exact, rel=1e-12)
    assert fd == pytest.approx(exact, rel=1e-6)


def test_bisection_stops_at_floating_point_resolution():
    """A bracket tolerance below the spacing of floats near the root still terminates
    (optimistix's Bisection would also wait for |g| < atol and could run out of steps)."""
    value, result = _root(jnp.asarray(0.5), 0.0, 0)
    assert result == optx.RESULTS.successful
    assert abs(float(value) - np.arccos(0.5)) < 1e-15


def test_fixed_steps_keep_their_size_when_the_interval_changes():
    """`FixedSteps` steps dt0 from t0 and clips only the last step: the step grid of a phase
    moves with its start, not with its length (diffrax's ConstantStepSize would spread the
    interval over ceil(length / dt0) equal steps)."""
    import diffrax as dfx

    from dctjax.hybrid._solve import FixedSteps

    def grid(t1):
        sol = dfx.diffeqsolve(
            dfx.ODETerm(lambda t, y, a: -y),
            dfx.Bosh3(),
            0.0,
            t1,
            0.3,
            jnp.asarray(1.0),
            stepsize_controller=FixedSteps(),
            saveat=dfx.SaveAt(steps=True),
            max_steps=16,
        )
        ts = np.asarray(sol.ts)
        return ts[np.isfinite(ts)]

    np.testing.assert_allclose(grid(1.0), [0.3, 0.6, 0.9, 1.0], rtol=1e-15)
    np.testing.assert_allclose(grid(1.1), [0.3, 0.6, 0.9, 1.1], rtol=1e-15)


def _van_der_pol(solver, mu, saveat):
    import diffrax as dfx

    def field(t, y, args):
        return jnp.stack([y[1], args * (1 - y[0] ** 2) * y[1] - y[0]])

    return dfx.diffeqsolve(
        dfx.ODETerm(field),
        solver,
        0.0,
        6.0,
        1e-3,
        jnp.array([2.0, 0.0]),
        args=mu,
        saveat=saveat,
        max_steps=20000,
        stepsize_controller=dfx.PIDController(rtol=1e-8, atol=1e-8),
    )


def test_unrolled_bosh3_is_diffrax_bosh3():
    """The unrolled stages are the same method as `diffrax.Bosh3`: the same accepted steps on a
    stiffish Van der Pol oscillator (mu = 3), the same dense output to round-off amplified
    over ~1400 steps (measured 6e-15), and the same reverse-mode derivative with respect to mu."""
    import diffrax as dfx

    from dctjax.hybrid._solvers import UnrolledBosh3

    saveat = dfx.SaveAt(ts=jnp.linspace(0.0, 6.0, 61))
    ours = _van_der_pol(UnrolledBosh3(), jnp.asarray(3.0), saveat)
    ref = _van_der_pol(dfx.Bosh3(), jnp.asarray(3.0), saveat)
    assert int(ours.stats["num_accepted_steps"]) == int(ref.stats["num_accepted_steps"]) > 500
    assert int(ours.stats["num_rejected_steps"]) == int(ref.stats["num_rejected_steps"])
    np.testing.assert_allclose(np.asarray(ours.ys), np.asarray(ref.ys), rtol=0, atol=1e-12)

    def end(solver):
        return jax.grad(lambda mu: _van_der_pol(solver, mu, dfx.SaveAt(t1=True)).ys[0, 0])(
            jnp.asarray(3.0)
        )

    assert float(end(UnrolledBosh3())) == pytest.approx(float(end(dfx.Bosh3())), rel=1e-11)


@pytest.mark.slow
def test_a_lane_ends_its_phases_where_its_solver_stopped_whatever_the_other_lanes_do():
    """Under vmap a lane's run does not depend on the other lanes' events: diffrax root-finds
    every lane once one lane's event fires, and gives a lane without an event the end of its
    last attempted step, past where it stopped if that step was rejected (phases cut at
    `max_steps` are common). `simulate_hybrid` takes such a lane's end from the step
    controller (`_solve._record_end`), so a lane run beside another equals the same lane run
    beside its twin, bit for bit, and its output grid has no unsaved (inf) points.

    The pair is the MSL coupled clutches at two torque amplitudes whose lock-ups fall in
    different phases; before the fix the first lane's grid had an unsaved (inf) point at 0.904 s."""
    from dctjax.hybrid._solve import SolverConfig, simulate_hybrid
    from dctjax.rigs._coupled_clutches import (
        CoupledClutches,
        coupled_clutches_network,
        initial_state,
    )

    net = coupled_clutches_network()
    config = SolverConfig(rtol=1e-8, atol=1e-8, n_phases=400, max_steps=10, save_window=32)
    ts = jnp.linspace(0.0, 1.0, 1001)

    def run(amplitude):
        system = CoupledClutches(net, torque_amplitude=amplitude)
        y0, mode0 = initial_state(system)
        return simulate_hybrid(system, y0, mode0, 0.0, 1.0, ts, config)

    batch = jax.jit(jax.vmap(run))
    a = 8.0 + 24.0 / 7.0
    pair = batch(jnp.asarray([a, 12.0]))
    twin = batch(jnp.asarray([a, a]))
    assert np.all(np.asarray(pair.status) == 0)
    assert np.all(np.isfinite(np.asarray(pair.ys.omega)))
    assert int(np.sum(np.asarray(pair.event_kind[1]) != 0)) > 0  # the other lane has events
    for field in ("omega", "theta", "work"):
        np.testing.assert_array_equal(
            np.asarray(getattr(pair.ys, field)[0]), np.asarray(getattr(twin.ys, field)[0])
        )
    for field in ("event_times", "phase_end", "t_final"):
        np.testing.assert_array_equal(
            np.asarray(getattr(pair, field)[0]), np.asarray(getattr(twin, field)[0])
        )


def test_an_unsaved_output_point_between_start_and_stop_is_found():
    """`unsaved_output` (which turns an ok run into `Status.UNSAVED_OUTPUT`) looks at every
    leaf of the grid from t0 to where the run got, and only there: NaN after the stop (a run
    out of phases) or before t0 is not unsaved output."""
    from dctjax.hybrid._solve import Status, unsaved_output

    ts = jnp.linspace(0.0, 1.0, 11)
    grid = {"omega": jnp.ones((11, 3)), "work": jnp.ones(11)}
    assert not bool(unsaved_output(ts, 0.0, 1.0, grid))
    for leaf, index, value in (("omega", (4, 2), jnp.inf), ("work", 7, jnp.nan)):
        bad = dict(grid, **{leaf: grid[leaf].at[index].set(value)})
        assert bool(unsaved_output(ts, 0.0, 1.0, bad)), (leaf, index)
        t_bad = float(ts[index if leaf == "work" else index[0]])
        # Past where the run got, or before its start, a non-finite point is not looked at.
        assert not bool(unsaved_output(ts, 0.0, t_bad - 0.05, bad))
        assert not bool(unsaved_output(ts, t_bad + 0.05, 1.0, bad))
        assert bool(unsaved_output(ts, t_bad, t_bad, bad))  # the ends are inside
    batched = jax.vmap(unsaved_output, in_axes=(None, None, 0, None))
    late = dict(grid, work=grid["work"].at[9].set(jnp.nan))
    np.testing.assert_array_equal(batched(ts, 0.0, jnp.asarray([0.5, 1.0]), late), [False, True])
    assert "report" in Status.UNSAVED_OUTPUT.message
