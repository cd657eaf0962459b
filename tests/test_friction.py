"""The friction law as a choice: the smoothed law's shape, its parsing, and what a clutch shift
under it does (no clutch events, the friction dissipation closing the energy account)."""

import numpy as np
import pytest

from dctjax._cli import main
from dctjax._simulate import clutch_shift_scenario, simulate
from dctjax.analysis._metrics import scenario_metrics
from dctjax.dct._friction import FrictionLaws, friction_laws
from dctjax.dct._powertrain import CL1, CL2
from dctjax.hybrid import (
    EventKind,
    Exact,
    Mode,
    Smoothed,
    SolverConfig,
    parse_friction_law,
    regularised_torque,
)

DYN, STAT = 100.0, 120.0  # N m: capacities with the default clutches' mu_S / mu_D = 1.17


@pytest.mark.parametrize("width", [0.0, 20.0])
def test_regularised_torque_is_odd_dissipative_bounded_and_tends_to_dynamic(width):
    v = 0.1
    s = np.linspace(-50.0, 50.0, 20001)  # rad/s
    torque = np.asarray(regularised_torque(DYN, STAT, s, v, width))
    np.testing.assert_allclose(torque, -torque[::-1], atol=1e-12)  # odd
    assert np.all(torque * s >= 0.0)  # opposes the slip: dissipates
    assert np.all(np.abs(torque) <= STAT * (1 + 1e-12))
    far = np.abs(s) >= 20.0  # 200 speed scales, 10 static widths: 1 - tanh(10) = 4e-9
    np.testing.assert_allclose(np.abs(torque[far]), DYN, rtol=1e-6)


def test_static_width_holds_nearly_the_static_capacity_near_zero_slip():
    v, w = 0.1, 20.0
    s = np.linspace(0.0, 2.0, 200001)
    torque = np.asarray(regularised_torque(DYN, STAT, s, v, w))
    peak = int(np.argmax(torque))
    # Peak T_st (1 - O(1/w)) within a few speed scales; without the width T_dyn is the limit.
    assert torque[peak] >= 0.97 * STAT
    assert s[peak] <= 5 * v
    assert float(np.max(regularised_torque(DYN, STAT, s, v, 0.0))) <= DYN


def test_smoothed_torque_converges_to_coulomb_as_the_scale_shrinks():
    errors = [
        abs(float(regularised_torque(DYN, STAT, 0.5, v, 20.0)) - DYN) for v in (0.1, 0.01, 0.001)
    ]
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 1e-3 * DYN


def test_parse_and_describe():
    law = parse_friction_law("smoothed:0.1")
    assert isinstance(law, Smoothed) and float(law.speed_scale) == 0.1
    assert law.static_width is None
    assert parse_friction_law("Smoothed:0.05:20").describe() == "smoothed:0.05:20"
    assert isinstance(parse_friction_law("exact"), Exact)
    laws = friction_laws("cl2=smoothed:0.1,cone=smoothed:0.2")
    assert isinstance(laws.cl1, Exact) and float(laws.cone.speed_scale) == 0.2
    assert laws.describe() == "cl1=exact,cl2=smoothed:0.1,cone=smoothed:0.2"
    assert friction_laws(None).is_exact and friction_laws("exact").is_exact
    assert friction_laws(Smoothed(0.1)) == FrictionLaws.every(Smoothed(0.1))


@pytest.mark.parametrize(
    "text, names",
    [
        ("smoothed:-1", "speed_scale"),
        ("smoothed:0", "speed_scale"),
        ("smoothed:nan", "speed_scale"),
        ("smoothed:0.1:0.5", "static_width"),
        ("smoothed:x", "allowed 'exact'"),
        ("tanh", "allowed 'exact'"),
        ("cl3=exact", "allowed contacts"),
    ],
)
def test_bad_friction_is_a_clear_error(text, names):
    with pytest.raises(ValueError, match="friction") as e:
        friction_laws(text)
    assert names in str(e.value)


def test_cli_bad_friction_exits_2_without_traceback(capsys):
    status = main(["simulate", "--scenario", "cruise", "--friction", "smoothed:-1"])
    out, err = capsys.readouterr()
    assert status == 2
    assert "Traceback" not in out + err
    assert "friction" in err and "speed_scale" in err


SCALE = 0.1  # rad/s: cheap with the explicit solver (stiffness ~ 1/scale), and enough here


@pytest.fixture(scope="module")
def smoothed_shift(params):
    """The clutch-to-clutch shift with CL1 and CL2 smoothed (the cone is not engaged here)."""
    scenario = clutch_shift_scenario()
    law = Smoothed(SCALE, 20.0)
    # The explicit solver (not the law's preset, Kvaerno3): forward only, and cheaper here.
    return scenario, simulate(
        scenario, params, SolverConfig(n_phases=scenario.max_phases), friction=law
    )


def test_smoothed_shift_has_no_clutch_events_and_no_lock(smoothed_shift):
    _, r = smoothed_shift
    h = r.hybrid
    kinds = np.asarray(h.event_kind)
    couplings = np.asarray(h.event_coupling)
    clutch = (couplings == CL1) | (couplings == CL2)
    for kind in (EventKind.LOCK, EventKind.BREAK, EventKind.REVERSE):
        assert not np.any(clutch & (kinds == kind)), kind
    valid = np.asarray(r.valid)
    assert np.all(np.asarray(r.locks)[valid][:, [CL1, CL2]] == 0.0)
    # What the controller and the metrics need is detected: CL1 slipping, CL2 synchronised.
    assert np.any((couplings == CL1) & (kinds == EventKind.SLIP))
    assert np.any((couplings == CL2) & (kinds == EventKind.SYNC))


def test_smoothed_shift_closes_the_energy_account(smoothed_shift, params):
    scenario, r = smoothed_shift
    work = dict(zip(r.work_names, np.asarray(r.work)[-1], strict=True))
    engine = abs(work["work_T_E"])
    residual = float(np.nanmax(np.abs(np.asarray(r.energy_residual))))
    assert residual < 1e-6 * engine, (residual, engine)
    # The accumulated clutch dissipation is the friction power T(s) s: checked against the
    # output grid's own torque and slip (trapezoid on 1 ms; the creep of the stuck CL1 and the
    # CL2 slip of the inertia phase).
    ts = np.asarray(r.ts)
    for name, i in (("CL1", CL1), ("CL2", CL2)):
        power = np.asarray(r.coupling_torques)[:, i] * np.asarray(r.slip)[:, i]
        assert np.all(power >= -1e-9)
        grid = float(np.trapezoid(power, ts))
        np.testing.assert_allclose(work[f"dissipated_{name}"], grid, rtol=2e-3)
    m = scenario_metrics(r, params, scenario)
    assert m["clutch2_energy_J"] > 1e3 and m["clutch1_energy_J"] > 0.0


def test_exact_is_the_default_and_compiles_without_smoothing(params):
    """The exact law is the reference: `friction=None`, "exact" and `Exact()` all hand the
    powertrain no smoothing, so the reference program is the one without smoothed friction."""
    from dctjax.dct._powertrain import make_powertrain

    sc = clutch_shift_scenario()
    for spec in (None, "exact", Exact(), FrictionLaws()):
        laws = friction_laws(spec)
        assert laws.is_exact
        system = make_powertrain(
            params, sc.schedule, 0.0, sc.engine_speed, None if laws.is_exact else laws
        )
        assert system.smoothing(None) is None
    smoothed = make_powertrain(
        params, sc.schedule, 0.0, sc.engine_speed, friction_laws("smoothed:0.1")
    )
    assert smoothed.smoothing(Mode(np.zeros(3), np.ones(3), np.asarray(5))) is not None


GRADIENT_SCALE = 1.0
"""rad/s: the smoothed law's speed scale of the adaptive-step gradient check. At rtol 1e-12 the
explicit solver's step there is set by accuracy, not by the stuck contact's stability (T_static
/ v across it); at 0.1 rad/s it is stability-limited and the gradient is not usable (see the
check's docstring)."""


def test_a_run_without_a_config_gets_the_preset_of_its_friction_law():
    """No config: the exact law gets Bosh3, any smoothed contact the implicit Kvaerno3 (an
    explicit solver is held at the stuck contact's stability limit), both with the scenario's
    phases."""
    from dctjax import SOLVER_PRESETS, default_config

    sc = clutch_shift_scenario()
    for spec in (None, "exact", Exact()):
        config = default_config(sc, spec)
        assert config.solver == SOLVER_PRESETS["exact"].solver == "Bosh3"
        assert config.n_phases == sc.max_phases
    for spec in ("smoothed:0.01", "cl2=smoothed:0.003", Smoothed(0.1)):
        config = default_config(sc, spec)
        assert config.solver == SOLVER_PRESETS["smoothed"].solver == "Kvaerno3"
        assert config.n_phases == sc.max_phases
        assert float(config.rtol) == float(SOLVER_PRESETS["smoothed"].rtol)
        # Kvaerno3 keeps diffrax's integral controller: the default PI one took 2.5x its steps.
        assert (float(config.pcoeff), float(config.icoeff)) == (0.0, 1.0)


# Slow: a forward and a gradient compile (~45 s) and ~130 forward runs of 0.13 s.
@pytest.mark.slow
def test_smoothed_law_grad_with_adaptive_steps_matches_fd_for_every_schedule_parameter():
    """Under the smoothed law on CL1 and CL2, `jax.grad` of RMS jerk + torque-hole area with the
    adaptive solver matches finite differences of the same to 1e-4 relative for every schedule
    parameter; a parameter with no effect gives exactly zero from both.

    Settings: `Smoothed(1 rad/s, static_width=20)`, Tsit5 at rtol = atol = 1e-12 (the FD noise
    the step-size controller puts on the cost is then ~1e-11 of it), event_atol 1e-9, the
    0.6 s clutch shift (`benchmarks.friction_gradient.gradient_check`, which runs the same
    check at other scales and solvers). With no clutch events the cost is smooth except where
    the CL2 lock-up detection (the start of the lock-up ramp) crosses a point of the 1 ms jerk
    grid, so FD is that of the exact law's check: Richardson-extrapolated central differences
    at h = 1e-3 max(|x|, 0.01), shrunk where the lock-up would move by more than 20 us. The throttle
    (0.2) sits on a knot of the engine map, whose PCHIP is C1 there: its central difference is
    off by O(h) (measured 1.6e-4 at h = 1e-3 x), so it gets the one-sided difference.

    The speed scale matters for the solver, not for the check: at 0.1 rad/s Tsit5 at 1e-10 is
    held at the stuck CL1's stability limit (39 k steps on 0.6 s) and the reverse pass, which
    holds the step sizes fixed, multiplies the tangent of that mode by a stability factor just
    above 1 at each step: d omega / d throttle came out at 1e20 after 0.25 s. The L-stable
    implicit Kvaerno3 has no such growth (at 0.1 rad/s and rtol 1e-8 its gradient agrees with
    FD to 6e-5 wherever FD resolves it: benchmarks/README.md). It is the "smoothed" preset, and
    what `simulate` uses for a smoothed law when no config is given.
    """
    from benchmarks.friction_gradient import gradient_check

    out = gradient_check(GRADIENT_SCALE, "Tsit5", tol=1e-12)
    names = [r["parameter"] for r in out["rows"]]
    grad = np.array([r["grad"] for r in out["rows"]])
    fd = np.array([r["fd"] for r in out["rows"]])
    for r in out["rows"]:
        print(f"{r['parameter']:24s} grad {r['grad']:+.8e}  fd {r['fd']:+.8e}  rel {r['rel']:.1e}")
    assert len(names) == 25 and np.all(np.isfinite(grad))
    zero = (grad == 0.0) & (fd == 0.0)
    failed = [
        r["parameter"]
        for r, z in zip(out["rows"], zero, strict=True)
        if not (z or r["rel"] <= 1e-4)
    ]
    assert not failed, failed
    # Under the smoothed law CL1 creeps while "stuck", so the preparation's parameters act on
    # the run (under the exact law they act only through the step-size controller).
    for n in ("t_prep", "prep_duration", "max_pressure"):
        assert grad[names.index(n)] != 0.0, n


# The bias of the smoothed law against the exact one (it shrinks from v = 0.01 to 0.003 rad/s,
# and at 0.003 rad/s every metric of the clutch shift but CL1's creep energy is within 2 % /
# 2 ms) is checked in notebooks/05_friction_law.ipynb, which runs `friction_bias` on every
# study and the clutch shift: one run of it in the slow set, not two.


@pytest.mark.parametrize(
    "argv, names",
    [
        (["--scales", "0.1,-1"], "speed_scale"),
        (["--scales", "0.1,x"], "--scales"),
        (["--scenarios", "nope"], "--scenarios"),
        (["--static-width", "0.5"], "static_width"),
    ],
)
def test_compare_friction_cli_refuses_bad_input_before_any_solve(capsys, tmp_path, argv, names):
    status = main(["compare-friction", "--out", str(tmp_path / "out"), *argv])
    out, err = capsys.readouterr()
    assert status == 2
    assert "Traceback" not in out + err
    assert names in err


def _small_report():
    """A `friction_bias` report of one scenario, one scale and one metric (no solve)."""
    run = {"status": 0, "steps": 10, "energy_residual_rel": 1e-9, "wall_s": 0.1}
    return {
        "scales_radps": [0.01],
        "static_width": 20.0,
        "exact_solver": "Bosh3",
        "smoothed_solver": "Kvaerno3",
        "smoothed_config": {"newton_kappa": 0.1},
        "time_tolerance_ms": 2.0,
        "relative_tolerance_pct": 2.0,
        "runs": {"clutch-shift": {"exact": run, "0.01": run}},
        "rows": [
            {
                "scenario": "clutch-shift",
                "metric": "rms_jerk_mps3",
                "unit": "%",
                "exact": 37.8,
                "smoothed": {"0.01": 37.7},
                "bias": {"0.01": -0.27},
                "within": {"0.01": True},
            }
        ],
        "all_within_at_smallest_scale": True,
        "outside_at_smallest_scale": [],
    }


def test_compare_friction_output_is_written_whole_and_replaces_only_a_dctjax_output(tmp_path):
    from dctjax.jobs._compare_friction import write_friction_bias

    out = tmp_path / "bias"
    paths = write_friction_bias(_small_report(), str(out))
    assert [p.rsplit("/", 1)[1] for p in paths] == [
        "friction_bias.json",
        "friction_bias.md",
        "friction_bias.png",
    ]
    assert all((out / p.rsplit("/", 1)[1]).is_file() for p in paths)
    assert "Newton kappa 0.1" in (out / "friction_bias.md").read_text()
    write_friction_bias(_small_report(), str(out))  # a dctjax output: replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bias"]  # no partial folder left
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a dctjax output"):
        write_friction_bias(_small_report(), str(other))
    assert (other / "keep.txt").read_text() == "mine"
    # The CLI finds such an --out before any solve.
    assert main(["compare-friction", "--out", str(other), "--scenarios", "clutch-shift"]) == 2
