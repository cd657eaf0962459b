"""`_optimise_manoeuvre` (dctjax optimise on a closed-loop manoeuvre): which study keys apply,
the design vector and its box, the feedforward offsets of the controller, the CLI's refusals;
in the slow set the gradient of the compiled problem against central differences and a short
run that lowers the objective."""

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from dctjax._cli import main
from dctjax._overrides import toml_overrides, with_overrides
from dctjax._simulate import SCENARIOS
from dctjax.components._control import Feedback
from dctjax.components._shift_control import ClutchToClutchShift, ShiftType
from dctjax.dct._params import parameter_set
from dctjax.jobs._optimise import Problem
from dctjax.jobs._optimise_manoeuvre import (
    CONSTRAINTS,
    ManoeuvreDesign,
    ManoeuvreProblem,
    controller_toml,
    optimise_manoeuvre,
)
from dctjax.jobs._optimise_study import (
    MANOEUVRE_STUDIES,
    load_study,
    study_from_dict,
    study_toml,
)

# --- study keys (no solve) -------------------------------------------------------------------


def test_the_four_shift_types_are_the_manoeuvre_studies():
    types = {SCENARIOS[n]().schedule.shift_type for n in MANOEUVRE_STUDIES}
    assert types == set(ShiftType)


@pytest.mark.parametrize(
    "data, message",
    [
        (
            {"study": "downshift-power-on", "design": {"t_sync": True}},
            r"\[design\] t_sync: does not apply to the closed-loop manoeuvre 'downshift-power-on'",
        ),
        (
            {"study": "downshift-power-on", "design": {"window_length": 0.3, "placement": "even"}},
            r"\[design\] window_length, placement: do not apply",
        ),
        (
            {"study": "upshift-coast", "constraints": {"sync_margin": 0.01}},
            r"\[constraints\] sync_margin: does not apply",
        ),
        (
            {"study": "upshift-power-on", "constraints": {"cl1_energy_limit": 1.0}},
            r"\[constraints\] cl1_energy_limit: does not apply",
        ),
        (
            {"study": "baseline", "design": {"gains": False}},
            r"\[design\] gains: does not apply to the open-loop study 'baseline'",
        ),
        (
            {"study": "late-sync", "robust": {"friction_spread": 0.2}},
            r"\[robust\] friction_spread: does not apply to the open-loop study",
        ),
        ({"study": "launch-3rd"}, "study: allowed"),
        ({"study": "tip-in-3rd"}, "study: allowed"),
        ({"study": "downshift-power-on", "design": {"gains": 1}}, "gains: allowed true or false"),
    ],
)
def test_keys_that_do_not_apply_are_refused_by_name(data, message):
    with pytest.raises(ValueError, match=message):
        study_from_dict(data)


def test_a_manoeuvre_study_reads_back_from_its_toml(tmp_path):
    s = study_from_dict(
        {"study": "downshift-power-on", "design": {"knots": 5, "intervention": False}}
    )
    path = tmp_path / "s.toml"
    path.write_text(study_toml(s))
    assert "t_sync" not in path.read_text()
    assert load_study(str(path)) == s
    assert load_study("optimise/downshift.toml").study == "downshift-power-on"


def test_the_open_loop_problem_refuses_a_manoeuvre_by_name():
    with pytest.raises(ValueError, match="closed-loop manoeuvre: its problem is .*ManoeuvreProb"):
        Problem(study_from_dict({"study": "downshift-power-on"}))
    with pytest.raises(ValueError, match="a manoeuvre study is one of"):
        ManoeuvreProblem(study_from_dict({"study": "baseline"}))


def test_cli_refuses_a_key_that_does_not_apply_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('study = "downshift-power-on"\n[design]\nt_sync = false\n')
    assert main(["optimise", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "t_sync" in err and "Traceback" not in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


# --- the design (no solve) -------------------------------------------------------------------


def _design(gains=True, intervention=True, knots=4):
    c = SCENARIOS["downshift-power-on"]().schedule
    c = dataclasses.replace(c, feedforward_offsets=np.zeros(knots))
    return ManoeuvreDesign(c, gains, intervention)


def test_design_vector_round_trips_and_its_box_holds_the_start():
    d = _design()
    u = d.vector(d.start)
    assert d.names()[:4] == [f"feedforward_offsets[{i}]" for i in range(4)]
    assert {"kp", "ki", "intervention", "intervention_delay", "inertia_duration"} <= set(d.names())
    lo, hi = d.bounds()
    assert np.all(lo <= u) and np.all(u <= hi) and np.all(lo < hi)
    u2 = u + 0.01 * np.arange(u.size)
    back = d.vector(d.schedule(jnp.asarray(u2)))
    np.testing.assert_allclose(back, u2, rtol=0, atol=1e-12)
    # throttle + intervention stays in [0, 1] over the box.
    k = d.names().index("intervention")
    assert lo[k] * d.scales()[k] == pytest.approx(-float(d.start.throttle))
    assert hi[k] * d.scales()[k] == pytest.approx(1.0 - float(d.start.throttle))
    # Without gains and intervention those variables are fixed.
    small = _design(gains=False, intervention=False)
    assert not {"kp", "ki", "intervention"} & set(small.names())


def test_feedforward_offsets_act_in_the_inertia_phase_only():
    """The offsets add to the controlled clutch's command inside the planned inertia phase
    (a constant offset: exactly, once the release ramp is done) and nowhere else."""
    c0 = SCENARIOS["downshift-power-on"]().schedule
    c1 = dataclasses.replace(c0, feedforward_offsets=np.array([0.5, 0.5, 0.5]))
    ctl = c0.shift_type.controlled
    fb = Feedback(jnp.asarray(200.0), jnp.array([-40.0, 5.0, 0.0]), jnp.full(3, 1e9))
    # (one compile for both calibrations, same structure: eager ops cost seconds here)
    desired = eqx.filter_jit(lambda c, t: c.desired(t, fb, jnp.zeros(3))[0])
    for t, expected in ((0.02, 0.0), (0.3, 0.5), (0.6, 0.5), (0.9, 0.0)):
        zero = desired(c0, jnp.asarray(t))
        moved = desired(c1, jnp.asarray(t))
        assert float(moved[ctl] - zero[ctl]) == pytest.approx(expected, abs=1e-12)
        assert float(moved[1 - ctl]) == float(zero[1 - ctl])


def test_feedforward_offsets_of_a_bad_shape_are_refused_by_name():
    with pytest.raises(ValueError, match="feedforward_offsets: expected a list of at least 2"):
        ClutchToClutchShift(feedforward_offsets=np.array([1.0]))


def test_controller_toml_runs_with_simulate_config(tmp_path):
    """The written calibration is a `dctjax simulate --config` file: it parses into the
    scenario's controller with every value (no solve)."""
    s = study_from_dict({"study": "downshift-power-on"})
    sc = SCENARIOS["downshift-power-on"]()
    c = dataclasses.replace(sc.schedule, kp=0.7, feedforward_offsets=np.array([0.1, -0.2, 0.3]))
    path = tmp_path / "c.toml"
    path.write_text(controller_toml(s, sc, c, "test"))
    overrides, origins = toml_overrides(str(path))
    overrides.pop("parameter_set")
    origins.pop("parameter_set")
    _, got = with_overrides(parameter_set("default"), sc, overrides, origins)
    assert float(got.schedule.kp) == 0.7
    np.testing.assert_array_equal(np.asarray(got.schedule.feedforward_offsets), [0.1, -0.2, 0.3])


# --- the compiled problem (slow) -------------------------------------------------------------


@pytest.mark.slow
def test_manoeuvre_gradient_matches_central_differences_and_a_short_run_improves(tmp_path):
    """The Lagrangian's gradient at the start matches central differences of its forward
    runs to 1e-3 in three design directions, and two L-BFGS steps lower the augmented
    Lagrangian; the output folder holds the calibrations and the table. Fixed steps (as the
    controller's gradient test in test_shift_types): with adaptive ones the step selection
    moves the differences (0.6 % measured in feedforward_offsets[1])."""
    study = study_from_dict(
        {
            "study": "downshift-power-on",
            "design": {"knots": 3},
            "solver": {"horizon": 0.9, "output_interval": 1e-3, "fixed_step": 5e-5},
        }
    )
    problem = ManoeuvreProblem(study)
    mult = {k: np.zeros(()) for k in CONSTRAINTS}
    (_, _), grad = problem.value_and_grad(problem.u0, mult, 10.0)
    grad = np.asarray(grad)
    names = problem.design.names()
    for name in ("feedforward_offsets[1]", "kp", "intervention"):
        i = names.index(name)
        h = 1e-4
        e = np.zeros_like(problem.u0)
        e[i] = h
        fp = float(problem.lagrangian(problem.u0 + e, mult, 10.0)[0])
        fm = float(problem.lagrangian(problem.u0 - e, mult, 10.0)[0])
        fd = (fp - fm) / (2 * h)
        print(f"{name:24s} grad {grad[i]:+.6e} fd {fd:+.6e}")
        assert abs(grad[i] - fd) <= 1e-3 * max(abs(fd), 1e-6)
    record = optimise_manoeuvre(
        study, str(tmp_path / "o"), steps=2, progress=False, figures=False, problem=problem
    )
    # Two steps do not reach a feasible point here (the best's CL1 slips again after its
    # lock-up: normalised violation 0.035 at the budget time, measured), so they are held to
    # the line search's contract: an accepted step lowers the augmented Lagrangian.
    h = record["history"]
    assert len(h) >= 2 and all(np.isfinite(r["lagrangian"]) and not r["clash"] for r in h)
    assert min(r["lagrangian"] for r in h[1:]) < h[0]["lagrangian"]
    for f in ("optimise.json", "best_controller.toml", "start_controller.toml", "metrics.md"):
        assert (tmp_path / "o" / f).is_file()
