"""The hybrid engine: its event root finder (`hybrid.EventRootFinder`), the step
controllers' record of where a phase ended, the check that no output point is left unsaved, the
systems' interface (abstract hooks, final systems) and the private diffrax state the step
controllers rely on."""

import importlib
import inspect
import pathlib
import typing

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import dctjax  # noqa: F401  (enables float64)
from dctjax import hybrid
from dctjax.dct._powertrain import DctPowertrain
from dctjax.hybrid import (
    AbstractSystem,
    EventRootFinder,
    FinitePIDController,
    FixedSteps,
    SolverConfig,
    Status,
    UnrolledBosh3,
    simulate_hybrid,
    unsaved_output,
)
from dctjax.rigs._coupled_clutches import CoupledClutches, coupled_clutches_network, initial_state
from dctjax.rigs._two_synchronisers import TwoSynchroniserRig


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


# In the slow set: two solvers and their gradients compiled (~12 s) for a check that changes
# only with diffrax (pinned: test_diffrax_is_the_tested_minor_version) or `UnrolledBosh3`.
@pytest.mark.slow
def test_unrolled_bosh3_is_diffrax_bosh3():
    """The unrolled stages are the same method as `diffrax.Bosh3`: the same accepted steps on a
    stiffish Van der Pol oscillator (mu = 3), the same dense output to round-off amplified
    over ~1400 steps (measured 6e-15), and the same reverse-mode derivative with respect to mu."""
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
    assert np.all(np.asarray(pair.status == Status.ok))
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
    """`unsaved_output` (which turns an ok run into `Status.unsaved_output`) looks at every
    leaf of the grid from t0 to where the run got, and only there: NaN after the stop (a run
    out of phases) or before t0 is not unsaved output."""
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
    assert "report" in Status[Status.unsaved_output]


# -- the systems' interface -------------------------------------------------------------------

HOOKS = {"forces", "actuator_rates", "smoothing", "stage_guard", "stage_transition"}
SYSTEMS = (DctPowertrain, CoupledClutches, TwoSynchroniserRig)


def test_every_hook_of_a_system_is_abstract_and_the_systems_are_final():
    """`AbstractSystem` implements none of its hooks (the abstract/final pattern): each
    concrete system states every one, overrides no concrete method of an abstract base, and is
    final. A system that leaves a hook out cannot be built."""
    assert set(AbstractSystem.__abstractmethods__) == HOOKS
    for system in SYSTEMS:
        assert getattr(system, "__final__", False), system.__name__
        assert not system.__abstractmethods__, system.__name__
        for hook in HOOKS:
            assert hook in vars(system), (system.__name__, hook)
        for base in system.__mro__[1:]:
            for name, value in vars(base).items():
                if callable(value) and not getattr(value, "__isabstractmethod__", False):
                    if base.__module__.startswith("dctjax.") and not name.startswith("__"):
                        assert name not in vars(system), (system.__name__, base.__name__, name)

    class NoStages(AbstractSystem):
        network: object

        def forces(self, t, y, mode, memory):
            return jnp.zeros(0), (jnp.zeros(0), jnp.zeros(0))

        def actuator_rates(self, t, y, mode, memory):
            return jnp.zeros(0)

        def smoothing(self, mode):
            return None

    with pytest.raises(TypeError, match="abstract"):
        NoStages(coupled_clutches_network())


def test_every_concrete_system_of_the_package_is_listed():
    """`SYSTEMS` holds every concrete `AbstractSystem` of the package (so the test above sees
    each one)."""
    found = set()
    src = pathlib.Path(dctjax.__file__).parent
    for path in sorted(src.rglob("_*.py")):
        if path.name == "__init__.py":
            continue
        module = importlib.import_module(
            "dctjax." + ".".join(path.relative_to(src).with_suffix("").parts)
        )
        for value in vars(module).values():
            if inspect.isclass(value) and issubclass(value, AbstractSystem):
                if value is not AbstractSystem and not inspect.isabstract(value):
                    found.add(value)
    assert found == set(SYSTEMS)


# -- the private diffrax state the step controllers read ---------------------------------------


def test_diffrax_is_the_tested_minor_version():
    """`FixedSteps` and `FinitePIDController` read diffrax's private controller state
    (below); pyproject pins diffrax to the minor version whose state they were written for.
    On an upgrade, check the tests below against the new diffrax, then move the pin."""
    major, minor = (int(x) for x in dfx.__version__.split(".")[:2])
    assert (major, minor) == (0, 7), dfx.__version__


def test_diffrax_controller_interfaces_are_the_ones_the_controllers_extend():
    """The arguments of the methods the controllers override, in diffrax's order."""
    init = ["self", "terms", "t0", "t1", "y0", "dt0", "args", "func", "error_order"]
    adapt = [
        "self",
        "t0",
        "t1",
        "y0",
        "y1_candidate",
        "args",
        "y_error",
        "error_order",
        "controller_state",
    ]
    for cls in (dfx.ConstantStepSize, dfx.PIDController):
        assert list(inspect.signature(cls.init).parameters) == init, cls
        assert list(inspect.signature(cls.adapt_step_size).parameters) == adapt, cls


def test_constant_step_size_state_adds_dt0_on_the_minus_one_marker():
    """`FixedSteps.init` builds `ConstantStepSize`'s state tuple `(steps_completed,
    num_steps, t0, t1_or_dt0)` with `num_steps = -1`, diffrax's marker for "add dt0 each
    step"; `adapt_step_size` returns `(keep, next_t0, next_t1, made_jump, state, result)`."""
    t0, t1, dt0 = 0.0, 0.25, 0.1
    tnext, state = FixedSteps().init(None, t0, 1.0, None, dt0, None, None, None)
    (inner, t_rec, y_rec) = state
    assert float(tnext) == t0 + dt0 and float(t_rec) == t0 and y_rec is None
    assert len(inner) == 4 and int(inner[1]) == -1
    y = jnp.ones(2)
    out = dfx.ConstantStepSize().adapt_step_size(t0, t1, y, y, None, None, None, inner)
    keep, next_t0, next_t1, made_jump, new_state, result = out
    assert bool(keep) and float(next_t0) == t1 and not bool(made_jump)
    assert float(next_t1) == pytest.approx(t1 + dt0, rel=1e-15)
    assert len(new_state) == 4 and int(new_state[0]) == 2 and int(new_state[1]) == -1
    assert bool(result == dfx.RESULTS.successful)


@pytest.mark.parametrize("controller", [FixedSteps(), FinitePIDController(rtol=1e-6, atol=1e-6)])
def test_the_controllers_record_where_the_solve_ended(controller):
    """`SaveAt(controller_state=True)` returns the controllers' `(state, t, y)`: the time and
    state where diffrax's loop stopped (`_record_end`), which `simulate_hybrid` ends a phase
    at. Checked against the solve's own t1 output."""
    sol = dfx.diffeqsolve(
        dfx.ODETerm(lambda t, y, a: -y),
        dfx.Bosh3(),
        0.0,
        1.05,
        0.1,
        jnp.asarray([1.0, 2.0]),
        stepsize_controller=controller,
        saveat=dfx.SaveAt(t1=True, controller_state=True),
        max_steps=64,
    )
    _, t_reached, y_reached = sol.controller_state
    assert float(t_reached) == 1.05
    np.testing.assert_array_equal(np.asarray(y_reached), np.asarray(sol.ys[-1]))


def test_status_codes_are_read_from_equinox_items():
    """`status_code` reads an item's index from equinox's `EnumerationItem._value`."""
    assert hasattr(Status.ok, "_value") and int(Status.ok._value) == 0
    assert int(hybrid.status_code(Status.unsaved_output)) == len(Status) - 1
    assert typing.get_type_hints(hybrid.HybridSolution)["status"] is Status
