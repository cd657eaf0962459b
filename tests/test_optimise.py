"""`_optimise` (dctjax optimise, optimise_shift): study validation, the knot profiles and their
projection, the schedule TOML, the CLI; in the slow set the gradient against finite
differences and an interrupted run resumed."""

import copy
import dataclasses
import json
import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dctjax
from dctjax import ProfileSchedule, ShiftSchedule
from dctjax._cli import main
from dctjax._overrides import toml_overrides, with_overrides
from dctjax.components._control import (
    clutch1_command,
    clutch2_base_command,
    profile_commands,
    throttle_base_command,
)
from dctjax.hybrid import NEVER
from dctjax.jobs._optimise import (
    Optimiser,
    Problem,
    knot_grids,
    load_study,
    optimise,
    profile_scenario,
    project_chain,
    project_schedule,
    schedule_toml,
    study_from_dict,
    study_toml,
)
from dctjax.jobs._optimise_algorithm import (
    SAMPLE_RADIUS,
    LbfgsState,
    _lbfgs_step,
    _two_loop,
    min_norm_element,
    read_checkpoint,
)
from dctjax.jobs._optimise_study import Constraints, Continuation

# --- study validation (no solve) -----------------------------------------------------------


@pytest.mark.parametrize(
    "data, message",
    [
        ({"studdy": "baseline"}, "unknown key 'studdy'"),
        ({"study": "cruise"}, "study: allowed"),
        ({"parameter_set": "nope"}, "parameter_set: allowed"),
        ({"desing": {}}, r"unknown table \[desing\]"),
        ({"design": {"knot": 8}}, r"\[design\] unknown key 'knot'; allowed: knots"),
        ({"design": {"knots": 1}}, r"\[design\] knots: allowed an integer in \[2, 64\]"),
        ({"design": {"knots": 8.5}}, r"\[design\] knots: allowed an integer"),
        ({"design": {"throttle": 1}}, r"\[design\] throttle: allowed true or false"),
        ({"design": {"placement": "random"}}, r"\[design\] placement: allowed 'schedule', 'even'"),
        ({"design": {"t_sync_min": 0.9, "t_sync_max": 0.8}}, "t_sync_min = 0.9 s must be <="),
        (
            {"optimiser": {"learning_rate": 2.0}},
            r"\[optimiser\] learning_rate: allowed a number "
            r"in \[1e-06, 1\]",
        ),
        ({"optimiser": {"max_steps": "many"}}, r"\[optimiser\] max_steps: allowed an integer"),
        ({"optimiser": {"method": "bfgs"}}, r"\[optimiser\] method: allowed 'lbfgs', 'adam'"),
        ({"optimiser": {"backtracks": 0}}, r"\[optimiser\] backtracks: allowed an integer"),
        ({"constraints": {"cl2_energy_allowance": -0.1}}, r"cl2_energy_allowance: allowed"),
        ({"robust": {"quantile": 1.5}}, r"\[robust\] quantile: allowed a number in \[0, 1\]"),
        ({"solver": {"fixed_step": 1e-3}}, r"\[solver\] fixed_step: allowed"),
    ],
)
def test_study_errors_name_the_key_and_the_allowed_range(data, message):
    with pytest.raises(ValueError, match=message):
        study_from_dict(data, "s.toml")


def test_study_toml_round_trip(tmp_path):
    study = study_from_dict(
        {
            "study": "late-sync",
            "design": {"knots": 6, "throttle": False},
            "objective": {"vdv": 0.5},
            "robust": {"alignments": 4},
        }
    )
    path = tmp_path / "s.toml"
    path.write_text(study_toml(study))
    assert load_study(str(path)) == study


def test_shipped_studies_load():
    folder = os.path.join(os.path.dirname(__file__), "..", "optimise")
    names = sorted(f for f in os.listdir(folder) if f.endswith(".toml"))
    assert {"baseline.toml", "late_sync.toml", "robust.toml"} <= set(names)
    for name in names:
        load_study(os.path.join(folder, name))


def test_the_studies_readme_lists_every_key_with_its_default():
    """optimise/README.md's key table is the study's settings: every key of every table,
    once, with its default."""
    import pathlib

    from dctjax.jobs._optimise_study import _TABLES, Study

    text = (pathlib.Path(__file__).resolve().parents[1] / "optimise" / "README.md").read_text()
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and (cells[0].startswith("[") or cells[0] == "(top)"):
            assert (cells[0], cells[1]) not in rows, cells
            rows[(cells[0], cells[1])] = cells[2]
    study = Study()
    expected = {("(top)", "study"): study.study, ("(top)", "parameter_set"): study.parameter_set}
    for table in _TABLES:
        m = getattr(study, table)
        for f in dataclasses.fields(m):
            expected[(f"[{table}]", f.name)] = getattr(m, f.name)
    assert set(rows) == set(expected)
    for key, default in expected.items():
        shown = rows[key].strip('"')
        if isinstance(default, bool):
            assert shown == str(default).lower(), key
        elif isinstance(default, str):
            assert shown == default, key
        elif isinstance(default, tuple):
            assert json.loads(shown) == list(default), key
        else:
            assert float(shown) == pytest.approx(float(default)), key


def test_cli_bad_config_is_exit_2_without_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('study = "baseline"\n[optimiser]\nlearning_rate = -1\n')
    assert main(["optimise", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "learning_rate: allowed" in err and "Traceback" not in err
    assert (
        main(["optimise", "--config", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")])
        == 2
    )
    assert "cannot read the file" in capsys.readouterr().err
    assert main(["optimise", "--resume", str(tmp_path)]) == 2  # no checkpoint, no study
    assert main(["optimise", "--steps", "-1", "--out", str(tmp_path / "o")]) == 2


def test_cli_help_from_another_folder(tmp_path):
    env = dict(os.environ)
    src = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src")
    env["PYTHONPATH"] = os.pathsep.join([src, env.get("PYTHONPATH", "")])
    out = subprocess.run(
        [sys.executable, "-m", "dctjax._cli", "optimise", "--help"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "--resume" in out.stdout and "best_schedule.toml" in out.stdout


# --- knot profiles (no solve) --------------------------------------------------------------


def _profile(**kw):
    base = {f.name: getattr(ShiftSchedule(), f.name) for f in dataclasses.fields(ShiftSchedule)}
    knots = dict(
        cl1_times=[1.0, 1.1],
        cl1_knots=[10.0, 0.0],
        cl2_times=[1.0, 1.1],
        cl2_knots=[0.0, 5.0],
        throttle_times=[1.0, 1.1],
        throttle_knots=[0.2, 0.0],
    )
    return ProfileSchedule(**(base | knots | kw))


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(cl1_knots=[10.0, 0.0, 1.0]), "cl1_knots: expected 2 values"),
        (dict(cl2_times=[1.1, 1.0]), "cl2_times: must be strictly increasing"),
        (dict(cl2_knots=[0.0, 11.0]), r"cl2_knots: allowed range \[0, 10\]"),
        (dict(throttle_knots=[0.2, 1.5]), "throttle_knots: allowed range"),
        (dict(cl1_times=[1.0]), "cl1_times: expected a list of at least 2"),
    ],
)
def test_profile_schedule_rejects_bad_knots(kw, message):
    with pytest.raises(ValueError, match=message):
        _profile(**kw)


def test_profile_meets_its_knots_and_holds_outside():
    s = _profile(cl1_times=[1.0, 1.05, 1.1], cl1_knots=[10.0, 3.0, 0.5])
    for t, v in ((0.5, 10.0), (1.0, 10.0), (1.05, 3.0), (1.1, 0.5), (2.0, 0.5)):
        assert float(profile_commands(s, t, NEVER)[0]) == pytest.approx(v, abs=1e-12)
    # monotone between knots (a smootherstep), no overshoot
    ts = jnp.linspace(1.0, 1.1, 201)
    p = np.asarray(jax.vmap(lambda t: profile_commands(s, t, NEVER)[0])(ts))
    assert np.all(np.diff(p) <= 1e-12)


def test_projection_of_the_paper_schedule_is_exact_at_the_breakpoint_knots():
    """With knots at the ramp schedule's breakpoints the projected commands equal the ramp
    commands before lock-up (to round-off) over the whole window: every ramp of Figure 5
    spans exactly one knot interval."""
    study = study_from_dict({"study": "baseline"})
    ramp = dctjax.baseline_scenario().schedule
    grids = knot_grids(study, ramp)
    assert all(len(g) == 8 for g in grids.values())
    slip = 2.6723
    prof = project_schedule(ramp, grids, slip)
    ts = jnp.linspace(0.0, 1.8, 3601)
    c = np.asarray(jax.vmap(lambda t: profile_commands(prof, t, NEVER))(ts))
    ref = np.asarray(
        jax.vmap(
            lambda t: jnp.stack(
                [
                    clutch1_command(ramp, t, slip),
                    clutch2_base_command(ramp, t),
                    throttle_base_command(ramp, t),
                ]
            )
        )(ts)
    )
    assert np.max(np.abs(c[:, :3] - ref)) < 1e-9


def test_even_placement_cannot_carry_the_paper_schedule():
    """The projection error is reported, not hidden: with 8 even knots the fit misses the
    50 ms torque phase by bars."""
    study = study_from_dict({"study": "baseline", "design": {"placement": "even"}})
    ramp = dctjax.baseline_scenario().schedule
    prof = project_schedule(ramp, knot_grids(study, ramp), 2.6723)
    ts = jnp.linspace(0.95, 1.45, 501)
    err = np.max(
        np.abs(
            np.asarray(
                jax.vmap(lambda t: profile_commands(prof, t, NEVER)[1])(ts)
                - jax.vmap(lambda t: clutch2_base_command(ramp, t))(ts)
            )
        )
    )
    assert err > 0.5


def _chain_problem(seed):
    rng = np.random.default_rng(seed)
    n = 7
    reach = rng.uniform(0.05, 0.6, n)
    lower, upper = np.zeros(n), np.full(n, 1.2)
    first = float(rng.uniform(0.0, 1.2))
    x = rng.uniform(-0.5, 1.8, n)
    return x, first, lower, upper, reach


def _in_chain(v, first, lower, upper, reach, tol=1e-9):
    steps = np.abs(np.diff(np.concatenate([[first], v])))
    return bool(
        np.all(v >= lower - tol) and np.all(v <= upper + tol) and np.all(steps <= reach + tol)
    )


@pytest.mark.parametrize("seed", range(6))
def test_projection_onto_box_and_rate_limit_is_the_nearest_feasible_point(seed):
    """`project_chain` against an independent solution of the same quadratic programme
    (scipy's SLSQP on |v - x|^2 under the box and the rate limit): feasible, the same point,
    a fixed point on feasible input, and no nearer than the QP's optimum."""
    from scipy.optimize import minimize

    x, first, lower, upper, reach = _chain_problem(seed)
    v = project_chain(x, first, lower, upper, reach)
    assert _in_chain(v, first, lower, upper, reach)

    def diffs(z):
        return np.diff(np.concatenate([[first], z]))

    cons = [
        {"type": "ineq", "fun": lambda z: reach - diffs(z)},
        {"type": "ineq", "fun": lambda z: reach + diffs(z)},
    ]
    ref = minimize(
        lambda z: float(np.sum((z - x) ** 2)),
        np.full_like(x, first),
        jac=lambda z: 2 * (z - x),
        bounds=list(zip(lower, upper, strict=True)),
        constraints=cons,
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert ref.success, ref.message
    np.testing.assert_allclose(v, ref.x, rtol=0, atol=1e-6)
    np.testing.assert_allclose(project_chain(v, first, lower, upper, reach), v, rtol=0, atol=1e-10)
    # Optimality on its own terms: v - x is normal to the feasible set at v, so no feasible
    # point (here: random convex combinations of v and feasible points) is nearer to x.
    rng = np.random.default_rng(seed + 100)
    for _ in range(50):
        w = project_chain(rng.uniform(0, 1.2, x.size), first, lower, upper, reach)
        z = v + rng.uniform(0, 1) * (w - v)
        assert np.sum((z - x) ** 2) >= np.sum((v - x) ** 2) - 1e-12


def test_projection_rejects_an_unreachable_first_value():
    with pytest.raises(ValueError, match="more than reach"):
        project_chain(np.zeros(3), 5.0, np.zeros(3), np.ones(3), np.full(3, 0.1))


def test_two_loop_direction_meets_the_secant_equation_and_descends():
    """On a quadratic with Hessian A: the L-BFGS matrix H maps the newest pair's y to its s
    (the secant equation), -H g is a descent direction for any g, and with A's eigenvectors
    as steps (A-conjugate, as exact line searches would give) H is A^-1 itself."""
    rng = np.random.default_rng(7)
    n = 5
    m = rng.normal(size=(n, n))
    a = m @ m.T + n * np.eye(n)
    pairs = [(s, a @ s) for s in rng.normal(size=(n, n))]
    s_new, y_new = pairs[-1]
    np.testing.assert_allclose(_two_loop(y_new, pairs), -s_new, rtol=1e-10)
    for g in rng.normal(size=(20, n)):
        assert float(np.dot(g, _two_loop(g, pairs))) < 0.0
    _, vectors = np.linalg.eigh(a)
    eigen_pairs = [(v, a @ v) for v in vectors.T]
    g = rng.normal(size=n)
    np.testing.assert_allclose(_two_loop(g, eigen_pairs), -np.linalg.solve(a, g), rtol=1e-10)


def test_min_norm_element_is_the_shortest_point_of_the_hull():
    """Against a dense sampling of the simplex: no convex combination of the gradients is
    shorter than the element returned, which is itself a convex combination (it lies in the
    hull: each constraint x . n <= max_i g_i . n holds for random directions n)."""
    rng = np.random.default_rng(3)
    for m, n in [(2, 3), (3, 5), (4, 6), (4, 2)]:
        g = rng.normal(size=(m, n)) + rng.normal(size=n)
        v = min_norm_element(g)
        w = rng.dirichlet(np.ones(m), size=20000)
        assert np.linalg.norm(v) <= np.min(np.linalg.norm(w @ g, axis=1)) + 1e-12
        for d in rng.normal(size=(50, n)):
            assert float(v @ d) <= float(np.max(g @ d)) + 1e-12
    # The hull of +-e1 (plus e2) is the segment through (0, 1): the kink's common descent.
    np.testing.assert_allclose(
        min_norm_element([[10.0, 1.0], [-10.0, 1.0]]), [0.0, 1.0], atol=1e-12
    )


def _kink_problem(f, grad):
    """A stand-in `Problem` of the L-BFGS step: box-free projection, Lagrangian `f`."""
    from types import SimpleNamespace

    opt = SimpleNamespace(initial_step=0.1, backtracks=10, armijo=1e-4, penalty=10.0)
    return SimpleNamespace(
        study=SimpleNamespace(optimiser=opt),
        project=lambda u: np.asarray(u, float),
        lagrangian=lambda u, mult, penalty, v=None: (f(np.asarray(u)), None),
        value_and_grad=lambda u, mult, penalty, v=None: (
            (f(np.asarray(u)), None),
            grad(np.asarray(u)),
        ),
    )


def test_line_search_crosses_a_kink_by_sampled_gradients():
    """f = 10 |x| + y just right of the kink x = 0: the steepest descent (-10, -1) crosses the
    kink at every trial the line search can take (1e-4 to 0.1 design units), so f rises along
    it; the gradients sampled within SAMPLE_RADIUS on both sides span (0, 1), the common
    descent along y (the draw seeded by step 7 falls on both sides), and the step takes it.
    Deterministic in the step number (resume)."""

    def f(u):
        return 10.0 * abs(u[0]) + u[1]

    def grad(u):
        return np.array([10.0 * np.sign(u[0]), 1.0])

    problem = _kink_problem(f, grad)
    u = np.array([1e-4 * SAMPLE_RADIUS, 0.0])
    new, state, search = _lbfgs_step(problem, u, f(u), grad(u), {}, LbfgsState(), 7)
    assert search["kind"] == "sampled" and search["sampled_gradients"] == 3
    assert f(new) < f(u) - 1e-3 and abs(new[0]) <= abs(u[0]) + SAMPLE_RADIUS
    again = _lbfgs_step(problem, u, f(u), grad(u), {}, LbfgsState(), 7)[0]
    np.testing.assert_array_equal(new, again)
    # Away from the kink the steepest descent is taken and nothing is sampled.
    u = np.array([1.0, 0.0])
    new, _, search = _lbfgs_step(problem, u, f(u), grad(u), {}, LbfgsState(), 7)
    assert search["kind"] == "steepest" and search["sampled_gradients"] == 0 and f(new) < f(u)


def test_a_failed_check_in_the_compiled_gradient_is_a_clear_error():
    """A run-time check that fails inside the compiled value-and-gradient (here a stand-in
    problem whose gradient raises as XLA does) ends the run with a FloatingPointError that
    names the step and the check's message (the CLI prints it and exits 1)."""
    from types import SimpleNamespace

    from dctjax.jobs._optimise import Study
    from dctjax.jobs._optimise_algorithm import _runtime_reason

    message = (
        "INTERNAL: CpuCallback error calling callback: Traceback (most recent call last):\n"
        "_EquinoxRuntimeError: A linear solver received non-finite (NaN or inf) input and "
        "cannot determine a\nsolution.\n\nThis means that you have a bug upstream"
    )

    def failing(u, mult, penalty, cl2_speed_scale=None):
        raise jax.errors.JaxRuntimeError(message)

    problem = SimpleNamespace(
        study=Study(), u0=np.zeros(2), initial_multipliers=dict, value_and_grad=failing
    )
    with pytest.raises(FloatingPointError, match=r"step 0 failed inside the compiled solve"):
        optimise(problem, steps=3, progress=False)
    assert _runtime_reason(jax.errors.JaxRuntimeError(message)) == (
        "A linear solver received non-finite (NaN or inf) input and cannot determine a solution."
    )


def test_schedule_toml_runs_with_simulate_config(tmp_path):
    """The written schedule loads through `dctjax simulate --config`'s path into the same
    ProfileSchedule (`profile_scenario` then `with_overrides`)."""
    study = study_from_dict({"study": "baseline"})
    sc = dctjax.baseline_scenario()
    prof = project_schedule(sc.schedule, knot_grids(study, sc.schedule), 2.6723)
    prof = dataclasses.replace(prof, t_sync=0.6543)
    path = tmp_path / "best.toml"
    path.write_text(schedule_toml(study, sc, prof))
    overrides, origins = toml_overrides(str(path))
    overrides.pop("parameter_set")
    _, loaded = with_overrides(dctjax.Params(), profile_scenario(sc, overrides), overrides, origins)
    assert isinstance(loaded.schedule, ProfileSchedule)
    for f in dataclasses.fields(prof):
        assert np.allclose(
            np.asarray(getattr(loaded.schedule, f.name)),
            np.asarray(getattr(prof, f.name)),
            rtol=1e-11,
        ), f.name
    with pytest.raises(ValueError, match="missing cl2_times"):
        profile_scenario(sc, {"schedule.cl1_times": [1.0, 1.1], "schedule.cl1_knots": [1, 2]})


# --- slow: one small problem, compiled once ------------------------------------------------

SMALL = {
    "study": "clutch-shift",
    "design": {"knots": 5, "throttle": False, "t_sync": False, "window_length": 0.4},
    "solver": {"horizon": 0.6, "fixed_step": 1e-4},
    "optimiser": {"max_steps": 3},
}
"""The clutch shift (S2 engaged, so no t_sync) to 0.6 s, CL1 and CL2 knots only, constant
steps of 1e-4 s (the cost is then smooth to round-off: `SolverConfig.fixed_step`)."""


@pytest.fixture(scope="module")
def small():
    """The compiled `SMALL` problem (~50 s to build): the slow tests that use it share one
    xdist group, so that it is built once."""
    return Problem(study_from_dict(SMALL))


@pytest.mark.slow
@pytest.mark.xdist_group("optimise-small")
def test_gradient_matches_central_differences(small):
    """jax.grad of the augmented Lagrangian (objective, plus the penalty of the constraints
    with multipliers 1) matches Richardson-extrapolated central differences for a CL1 knot
    in the torque phase, a CL2 knot of the inertia phase and the CL2 torque-phase knot."""
    mult = {k: np.ones_like(v) for k, v in small.initial_multipliers().items()}
    names = small.design.names()
    u0 = small.u0.copy()
    (al, _), grad = small.value_and_grad(u0, mult, 10.0)
    grad = np.asarray(grad)

    def f(u):
        al, (_, _, _, lanes) = small.lagrangian(u, mult, 10.0)
        return float(al), float(lanes["t_lock"][0])

    def richardson(i, h):
        d, moved = [], 0.0
        for step in (h, h / 2):
            e = np.zeros_like(u0)
            e[i] = step
            (fp, tp), (fm, tm) = f(u0 + e), f(u0 - e)
            d.append((fp - fm) / (2 * step))
            moved = max(moved, abs(tp - tm) / 2)
        return (4 * d[1] - d[0]) / 3, moved

    checked = []
    for name in ("cl1_knots[2]", "cl2_knots[3]", "cl2_knots[4]"):
        i = names.index(name)
        # As in test_shift: jerk is sampled on the 1 ms grid, so the cost wiggles as the
        # lock-up clunk moves through a grid interval; the step is shrunk until the lock-up
        # moves by at most 2 us (at 20 us the differences of the CL2 knots were still
        # 0.1-0.4 % off; they reach the gradient to 1e-6 as the step falls to 1e-6).
        fd, moved = richardson(i, 1e-3)
        if moved > 2e-6:
            fd, moved = richardson(i, 1e-3 * 2e-6 / moved)
        print(f"{name}: grad {grad[i]:+.8e} fd {fd:+.8e} (lock-up moved {moved:.1e} s)")
        checked.append((name, grad[i], fd))
    assert np.isfinite(float(al))
    for name, g, fd in checked:
        assert abs(g - fd) <= 2e-3 * abs(fd) + 1e-6, (name, g, fd)


@pytest.mark.slow
@pytest.mark.xdist_group("optimise-small")
def test_the_cl1_energy_limit_reads_the_lanes_cl1_friction_energy(small):
    """`[constraints] cl1_energy_limit` L (J) is g = max over lanes of CL1's friction energy
    / L - 1, priced in units of 10 % of L; with L = 0 (no limit) it is -1 and leaves the
    Lagrangian as it was."""
    lanes = small.evaluate(small.u0)
    e1 = float(np.max(lanes["cl1_energy"]))
    assert e1 > 0.0  # the clutch shift's CL1 slips as it hands over
    mult = small.initial_multipliers()
    assert set(mult) >= {"cl1_energy"} and float(mult["cl1_energy"]) == 0.0

    def with_limit(limit):
        other = copy.copy(small)
        c = dataclasses.replace(small.study.constraints, cl1_energy_limit=limit)
        other.study = eqx.tree_at(lambda s: s.constraints, small.study, c)
        _, g, _ = other._evaluate(jnp.asarray(small.u0), lanes)
        al = other._lagrangian(jnp.asarray(small.u0), mult, 10.0, None, lanes)[0]
        return float(g["cl1_energy"]), float(al)

    g_off, al_off = with_limit(0.0)
    g_loose, al_loose = with_limit(2.0 * e1)
    g_tight, al_tight = with_limit(0.5 * e1)
    assert g_off == -1.0
    assert g_loose == pytest.approx(-0.5, rel=1e-12)
    assert g_tight == pytest.approx(1.0, rel=1e-12)
    assert al_loose == al_off  # inactive and unpriced: no term
    # violated by g = 1 (10 units of 10 % of L) with multiplier 0: rho (g/0.1)^2 / 2
    assert al_tight - al_off == pytest.approx(10.0 * (1.0 / 0.1) ** 2 / 2.0, rel=1e-9)
    assert Constraints().cl1_energy_limit == 0.0


def _with_method(problem, method):
    """The same compiled problem with another optimiser (the Lagrangian does not read it)."""
    other = copy.copy(problem)
    other.study = eqx.tree_at(
        lambda s: s.optimiser, problem.study, Optimiser(method=method, max_steps=3)
    )
    return other


def _resumed_equals_whole(problem, folder):
    os.makedirs(folder / "a")
    os.makedirs(folder / "b")
    whole = optimise(problem, steps=3, folder=str(folder / "a"), progress=False)
    part = optimise(problem, steps=3, folder=str(folder / "b"), progress=False, stop_after=1)
    assert part["stop_reason"] == "interrupted" and len(part["history"]) == 1
    resumed = optimise(problem, steps=3, folder=str(folder / "b"), resume=True, progress=False)
    assert [h["step"] for h in resumed["history"]] == [h["step"] for h in whole["history"]]
    for a, b in zip(whole["history"], resumed["history"], strict=True):
        assert a["x"] == b["x"]
        assert a["lagrangian"] == b["lagrangian"]
        assert a["multipliers"] == b["multipliers"]
    assert resumed["best"]["x"] == whole["best"]["x"]
    return whole


@pytest.mark.slow
@pytest.mark.xdist_group("optimise-small")
def test_interrupted_run_resumed_ends_as_an_uninterrupted_one(small, tmp_path):
    """For both methods (one compiled problem): a run stopped after one step and resumed from
    its checkpoint records the same steps, points, Lagrangians and multipliers as a run that
    was never stopped."""
    whole = _resumed_equals_whole(small, tmp_path / "lbfgs")
    print([(h["objective"], h["violation"], h["line_search"]) for h in whole["history"][:-1]])
    # The start is the ramp schedule projected onto the pressure-rate limit, and every
    # iterate keeps it (the ramp schedule's 2 ms edges exceed it).
    assert all(h["constraints"]["pressure_rate"] <= 1e-9 for h in whole["history"])
    # L-BFGS accepts a step only on sufficient decrease: with the multipliers unchanged
    # (multiplier_interval 5 > 3 steps) the Lagrangian falls at every accepted step, and each
    # step's line search ran at least one forward solve.
    lag = [h["lagrangian"] for h in whole["history"]]
    for h, before, after in zip(whole["history"], lag, lag[1:], strict=False):
        assert h["forward_evaluations"] >= 1
        if h["line_search"]["kind"] != "none":
            assert after < before
    adam = _resumed_equals_whole(_with_method(small, "adam"), tmp_path / "adam")
    assert all(h["forward_evaluations"] == 0 for h in adam["history"])
    assert all(h["constraints"]["pressure_rate"] <= 1e-9 for h in adam["history"])


@pytest.mark.slow
@pytest.mark.xdist_group("optimise-small")
def test_cmaes_runs_on_the_same_objective(small, monkeypatch):
    """CMA-ES sees the gradient method's objective: at the start it is the sum of the weights
    (each term over its start value), with the start's violation; its best-so-far curve counts
    one simulation a candidate and never rises; a clash is never its best (as for the
    gradient run's accepted points)."""
    pytest.importorskip("cmaes", reason="the CMA-ES comparison needs the cmaes extra")
    from dctjax.jobs import _compare
    from dctjax.jobs._compare import penalised, run_cmaes

    cost, f, v, clashed = penalised(small, small.u0)
    assert not clashed
    assert f == pytest.approx(2.0, rel=1e-12)
    assert v == pytest.approx(
        small.violation(
            small._evaluate(
                jnp.asarray(small.u0), small._lanes_jit(jnp.asarray(small.u0), small.windows)
            )[1]
        )
    )
    run = run_cmaes(small, 8, population=4, progress=False)
    assert run["simulations"] == 8 and [n for n, _ in run["curve"]] == list(range(1, 9))
    best = [b for _, b in run["curve"]]
    assert all(b2 <= b1 for b1, b2 in zip(best, best[1:], strict=False))
    # Every candidate a clash: none is best, and each pays the clash penalty.
    monkeypatch.setattr(_compare, "clash", lambda lanes: True)
    assert penalised(small, small.u0)[0] == pytest.approx(cost + _compare.EXACT_PENALTY)
    run = run_cmaes(small, 4, population=4, progress=False)
    assert run["best_objective"] == float("inf")


@pytest.mark.slow
@pytest.mark.xdist_group("optimise-small")
def test_a_continuation_polishes_from_the_smoothed_stage_and_checkpoints_it(small, tmp_path):
    """One smoothed CL2 stage (3 rad/s, one step) then the exact law, on the compiled small
    problem with Adam (no forward runs: one more compile, the smoothed gradient): the
    smoothed law is another function of the design, whose gradient matches central
    differences; the exact polish starts at the design the smoothed stage ended at; an
    interruption in the smoothed stage leaves that stage in the checkpoint."""
    other = _with_method(small, "adam")
    other.study = eqx.tree_at(
        lambda s: s.continuation,
        other.study,
        Continuation(cl2_speed_scales=(3.0,), stage_steps=1),
    )
    mult = {k: np.ones_like(v) for k, v in small.initial_multipliers().items()}
    u0 = small.u0.copy()
    i = small.design.names().index("cl2_knots[3]")
    e = np.zeros_like(u0)
    e[i] = 1e-4

    def value(u, v=None):
        return float(other.value_and_grad(u, mult, 10.0, v)[0][0])

    (al_s, _), grad = other.value_and_grad(u0, mult, 10.0, 3.0)
    fd = (value(u0 + e, 3.0) - value(u0 - e, 3.0)) / 2e-4
    print(f"smoothed: grad {float(grad[i]):+.6e} fd {fd:+.6e}")
    assert abs(float(grad[i]) - fd) <= 1e-3 * abs(fd) + 1e-6
    assert value(u0) != float(al_s)
    record = optimise(other, steps=2, folder=str(tmp_path), progress=False)
    h = record["history"]
    assert [r["cl2_speed_scale"] for r in h] == [3.0, 3.0, None]
    assert h[1]["stage_end"] == "stage steps" and h[2]["x"] == h[1]["x"]
    assert record["best"]["cl2_speed_scale"] is None
    assert [s["cl2_speed_scale"] for s in record["stages"]] == [3.0, None]
    folder = tmp_path / "cut"
    folder.mkdir()
    optimise(other, steps=2, folder=str(folder), progress=False, stop_after=1)
    meta, _ = read_checkpoint(str(folder), other.study)
    assert meta["stage"] == 0 and meta["step"] == 1
