"""dctjax calibrate: measurement import, validation and argument errors (no solve: cheap)."""

import os

import numpy as np
import pytest

from dctjax._cli import main
from dctjax.jobs import _calibrate as cal

SHIFT = """scenario = "clutch-shift"
t_end = 0.8
fit_window = [0.3, 0.8]
"""


def _csv(path, text):
    path.write_text(text)
    return str(path)


def _good_csv(path, t_end=0.8, n=41, header="time [s],output_torque [N m],theta1_dot [rad/s]"):
    t = np.linspace(0.0, t_end, n)
    rows = "\n".join(f"{a:.6g},{200 + a:.6g},{300 - a:.6g}" for a in t)
    return _csv(path, f"{header}\n{rows}\n")


@pytest.fixture
def toml(tmp_path):
    return _csv(tmp_path / "shift.toml", SHIFT)


def test_a_good_csv_is_resampled_onto_the_output_grid(tmp_path, toml):
    e = cal.experiment(toml, _good_csv(tmp_path / "m.csv"))
    assert e.channels == ("output_torque", "theta1_dot")
    assert e.ts[0] == pytest.approx(0.3) and e.ts[-1] == pytest.approx(0.8)
    assert e.ts.size == 501  # 1 ms grid over the fit window
    np.testing.assert_allclose(e.measured[0], 200 + e.ts, rtol=1e-12)


def test_units_are_converted(tmp_path, toml):
    path = _good_csv(tmp_path / "m.csv", header="time [ms],output_torque [kN m],theta1_dot [rpm]")
    with pytest.raises(ValueError, match="does not hold the fit window"):
        cal.experiment(toml, path)  # 0..0.8 ms: far short of the window
    t = np.linspace(0, 800, 9)
    rows = "\n".join(f"{a},{0.2},{3000}" for a in t)
    path = _csv(
        tmp_path / "u.csv", "time [ms],output_torque [kN m],theta1_dot [rpm]\n" + rows + "\n"
    )
    e = cal.experiment(toml, path)
    np.testing.assert_allclose(e.measured[0], 200.0)
    np.testing.assert_allclose(e.measured[1], 3000 * 2 * np.pi / 60)


@pytest.mark.parametrize(
    "text, match",
    [
        (
            "time [s],output_torque [N m]\n0,1\n0.5,nan\n0.8,2\n",
            r"m.csv, channel 'output_torque': 1 NaN/inf value\(s\), the first at t = 0.5 s",
        ),
        (
            "time [s],output_torque [N m]\n0,1\n0.5,1\n0.4,1\n0.8,2\n",
            r"m.csv, channel 'output_torque': time not increasing, 0.5 s then 0.4 s",
        ),
        (
            "time [s],output_torque [N m]\n0,1\n0.5,1\n0.5,1\n0.8,2\n",
            r"m.csv, channel 'output_torque': duplicated time 0.5 s",
        ),
        (
            "time [s],output_torque [bar]\n0,1\n0.8,2\n",
            r"m.csv, channel 'output_torque': unit 'bar' is not one of",
        ),
        ("time [s],output_torque\n0,1\n0.8,2\n", r"m.csv: column 2 header 'output_torque' is not"),
        ("t [s],output_torque [N m]\n0,1\n0.8,2\n", r"m.csv: no 'time \[s\]' column"),
        (
            "time [s],output_torque [N m]\n0,1\n0.8,abc\n",
            r"m.csv, channel 'output_torque': row 3: 'abc' is not a number",
        ),
        (
            "time [s],output_torque [N m]\n0,1\n0.1,2\n",
            r"m.csv, channel 'output_torque': covers 0..0.1 s, which does not hold the fit window "
            r"0.3..0.8 s",
        ),
        ("time [s],engine [rad/s]\n0,1\n0.8,2\n", r"m.csv: no known channel"),
    ],
)
def test_bad_measurements_are_clear_errors(tmp_path, toml, text, match):
    with pytest.raises(ValueError, match=match):
        cal.experiment(toml, _csv(tmp_path / "m.csv", text))


def test_a_missing_or_unknown_channel_is_named(tmp_path, toml):
    path = _good_csv(tmp_path / "m.csv")
    with pytest.raises(ValueError, match=r"m.csv, channel 'theta13_dot': missing"):
        cal.experiment(toml, path, channels=["output_torque", "theta13_dot"])
    with pytest.raises(ValueError, match=r"m.csv, channel 'torque': unknown channel"):
        cal.experiment(toml, path, channels=["torque"])


@pytest.mark.parametrize(
    "text, match",
    [
        ('scenario = "nope"\n', r"scenario = must name one of"),
        (
            'scenario = "clutch-shift"\nt_end = 0.8\nfit_window = [0.3, 0.9]\n',
            r"fit_window must be \[t0, t1\] s with 0 <= t0 < t1 <= t_end = 0.8 s",
        ),
        ('scenario = "clutch-shift"\nK99 = 1\n', r"unknown parameter 'K99'"),
    ],
)
def test_bad_scenarios_are_clear_errors(tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        cal.read_scenario(_csv(tmp_path / "s.toml", text))


def test_bad_fit_specifications(tmp_path, toml):
    e = cal.experiment(toml, _good_csv(tmp_path / "m.csv"))
    for fits, ties, nuis, match in [
        (["driveline.K99"], [], [], r"unknown parameter 'driveline.K99'"),
        (["K9"], ["K11=K8"], [], r"--tie K11=K8: K8 is not fitted"),
        (["K9", "driveline.K9"], [], [], r"fitted twice"),
        (["K9"], ["K9=K9"], [], r"already fitted or tied"),
        (["tip_in_step"], [], [], r"a log transform needs a value > 0"),
        (["mu_dynamic"], [], [], r"ambiguous parameter .mu_dynamic.: use one of"),
        (["clutch2.mu_dynamic:bounded:0.2:0.3"], [], [], r"start 0.12 is not inside the bounds"),
        (["K9:cubic"], [], [], r"expected NAME, NAME:log or NAME:bounded:LO:HI"),
        (["K9"], [], ["output_torque:lag"], r"'lag' is not delay, gain or offset"),
        (["K9"], [], ["theta13_dot:delay"], r"no experiment measures 'theta13_dot'"),
    ]:
        with pytest.raises(ValueError, match=match):
            cal.problem([e], fits, ties, nuis)
    with pytest.raises(ValueError, match=r"--noise output_torque: must be a finite number > 0"):
        cal.problem([e], ["K9"], noise={"output_torque": 0.0})
    p = cal.problem(
        [e],
        ["K9", "C9"],
        ["K11=K9", "C10=C9"],
        ["output_torque:delay,offset"],
        noise={"output_torque": 2.0},
    )
    assert p.names == ["K9", "C9", "output_torque.delay", "output_torque.offset"]
    assert p.fits[0].tied[0][2] == ("driveline", "K11")
    assert p.sigma["output_torque"] == 2.0 and p.sigma["theta1_dot"] == cal.NOISE_FLOOR


def test_noise_estimate_from_second_differences():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 2001)
    y = 100 * np.sin(2 * np.pi * 7 * t) + 2.0 * rng.standard_normal(t.size)
    assert cal.estimate_noise(y) == pytest.approx(2.0, rel=0.05)


def test_cli_bad_inputs_exit_2_and_write_nothing(tmp_path, toml, capsys):
    bad = _csv(tmp_path / "bad.csv", "time [s],output_torque [N m]\n0,1\n0.5,1\n0.5,1\n0.8,2\n")
    out = tmp_path / "out"
    cases = [
        (["--experiment", f"{toml}:{bad}", "--fit", "K9"], "duplicated time 0.5 s"),
        (
            ["--experiment", f"{toml}:{_good_csv(tmp_path / 'g.csv')}", "--fit", "K99"],
            "unknown parameter 'K99'",
        ),
        (["--experiment", f"{toml}", "--fit", "K9"], "expected SCENARIO.toml:MEASURED"),
        (
            ["--experiment", f"{toml}:{tmp_path / 'none.csv'}", "--fit", "K9"],
            "none.csv: cannot read the file",
        ),
        (
            ["--experiment", f"{toml}:{tmp_path / 'g.csv'}", "--fit", "K9", "--noise", "x"],
            "expected CHANNEL=SIGMA",
        ),
    ]
    for args, match in cases:
        assert main(["calibrate", *args, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert match in err and "Traceback" not in err
        assert not out.exists()
        assert [p for p in os.listdir(tmp_path) if p.startswith(".out")] == []


def test_cli_help(capsys):
    assert main(["calibrate", "--help"]) == 0
    text = capsys.readouterr().out
    assert "--experiment" in text and "--nuisance" in text and "time [s]" in text


def test_mdf4_round_trip(tmp_path, toml):
    asammdf = pytest.importorskip(
        "asammdf",
        reason="asammdf not installed (pip install 'dctjax[mdf]'): the MDF import cannot be tested",
    )
    t = np.linspace(0.0, 0.8, 401)
    mdf = asammdf.MDF(version="4.10")
    mdf.append(
        [
            asammdf.Signal(200 + t, t, name="output_torque", unit="N m"),
            asammdf.Signal(np.full(t.size, 3000.0), t, name="theta1_dot", unit="rpm"),
        ]
    )
    path = str(tmp_path / "m.mf4")
    mdf.save(path, overwrite=True)
    mdf.close()
    e = cal.experiment(toml, path, channels=["output_torque", "theta1_dot"])
    np.testing.assert_allclose(e.measured[0], 200 + e.ts, rtol=1e-12)
    np.testing.assert_allclose(e.measured[1], 100 * np.pi)
    with pytest.raises(ValueError, match=r"m.mf4, channel 'theta13_dot': missing"):
        cal.experiment(toml, path, channels=["theta13_dot"])
    with pytest.raises(ValueError, match=r"an MDF file needs the channels"):
        cal.experiment(toml, path)


def test_report_verdicts_and_calibrated_toml_without_a_solve(tmp_path, toml):
    """`analyse` on a made-up Jacobian: a zero column (a parameter no channel sees) is not
    identifiable and its standard error is 0 on the pseudo-inverse; calibrated.toml holds
    only names `with_overrides` accepts, ties included."""
    import tomllib

    from dctjax._overrides import with_overrides
    from dctjax._simulate import clutch_shift_scenario
    from dctjax.dct._params import Params

    e = cal.experiment(toml, _good_csv(tmp_path / "m.csv"), channels=["output_torque"])
    p = cal.problem([e], ["K9", "C9", "C8"], ["K11=K9"], noise={"output_torque": 2.0})
    m = e.index.size
    rng = np.random.default_rng(0)
    jac = np.column_stack([50 * rng.standard_normal(m), 0.2 * rng.standard_normal(m), np.zeros(m)])
    res = rng.standard_normal(m)
    x = np.array([0.1, -0.2, 0.0])
    report = cal.analyse(p, x, jac, res)
    v = {k: r["verdict"] for k, r in report["parameters"].items()}
    assert v == {"K9": "identifiable", "C9": "weakly identifiable", "C8": "not identifiable"}
    assert report["parameters"]["K9"]["estimate"] == pytest.approx(20000 * np.exp(0.1))
    assert report["condition_number"] == float("inf")
    assert np.isfinite(report["condition_number_without_null"])
    assert report["parameters"]["K9"]["fisher_share_by_channel"] == {"output_torque": 1.0}
    # Standard errors: s2 (J^T J)^-1 on the columns the data see, s2 on m - rank = m - 2
    # degrees of freedom (the null column fits nothing), then the delta method (log: value).
    s2 = float(res @ res) / (m - 2)
    assert report["residual_variance"] == pytest.approx(s2, rel=1e-12)
    se_x = np.sqrt(np.diag(s2 * np.linalg.inv(jac[:, :2].T @ jac[:, :2])))
    for j, k in enumerate(("K9", "C9")):
        r = report["parameters"][k]
        assert r["std_error"] == pytest.approx(r["estimate"] * se_x[j], rel=1e-9), k
    assert report["parameters"]["C8"]["std_error"] == 0.0
    text = cal._toml(p, report, cal.calibrated_overrides(p, report))
    params, _ = with_overrides(Params(), clutch_shift_scenario(), tomllib.loads(text))
    assert float(params.driveline.K11) == pytest.approx(20000 * np.exp(0.1))
    assert "not identifiable" in text


def test_a_channel_in_two_columns_is_refused_naming_both(tmp_path, toml):
    path = _good_csv(
        tmp_path / "twice.csv", header="time [s],output_torque [N m],output_torque [N m]"
    )
    with pytest.raises(ValueError) as e:
        cal.read_csv(path)
    assert "twice.csv" in str(e.value) and "'output_torque' in columns 2, 3" in str(e.value)
    with pytest.raises(ValueError, match="'time' in columns 1, 3"):
        cal.read_csv(_good_csv(tmp_path / "t.csv", header="time [s],output_torque [N m],time [s]"))
    with pytest.raises(ValueError, match="'output_torque' asked for twice"):
        cal.read_csv(_good_csv(tmp_path / "g.csv"), ["output_torque", "output_torque"])


def test_an_mdf_channel_recorded_twice_is_refused(tmp_path):
    asammdf = pytest.importorskip("asammdf", reason="asammdf not installed")
    t = np.linspace(0.0, 0.8, 81)
    mdf = asammdf.MDF(version="4.10")
    mdf.append([asammdf.Signal(200 + t, t, name="output_torque", unit="N m")])
    mdf.append([asammdf.Signal(300 + t, t, name="output_torque", unit="N m")])
    path = str(tmp_path / "twice.mf4")
    mdf.save(path, overwrite=True)
    mdf.close()
    with pytest.raises(ValueError, match=r"twice.mf4, channel 'output_torque': recorded 2 times"):
        cal.read_mdf(path, ["output_torque"])
    with pytest.raises(ValueError, match="asked for twice"):
        cal.read_mdf(path, ["output_torque", "output_torque"])


@pytest.mark.parametrize("name", ["max_phases", "t_end", "output_interval"])
def test_a_fit_of_a_setting_is_refused(name):
    from dctjax import Params, clutch_shift_scenario

    with pytest.raises(ValueError, match=f"--fit {name}: .* is a setting"):
        cal.fit_parameters(Params(), clutch_shift_scenario(), [name])
    with pytest.raises(ValueError, match=f"--fit {name}: .* is a setting"):
        cal.fit_parameters(Params(), clutch_shift_scenario(), ["K9"], [f"K11={name}"])
