"""Bad input fails loudly and outputs are never half-written.

Every user error is a clear message: on the command line exit status 2, the parameter, value or
file named on stderr and no traceback; in Python a `ValueError` naming the field and what is
allowed. Most cases fail before any solve (the `no_solve` fixture makes sure of it); the few
that solve share one compiled 50 ms cruise.
"""

import json
import math
import os

import numpy as np
import pytest

import dctjax
import dctjax._simulate as simulate_module
import dctjax.analysis._report as report
from dctjax._cli import main
from dctjax._overrides import parse_assignment, toml_overrides, with_overrides
from dctjax._simulate import (
    MAX_OUTPUT_POINTS,
    Scenario,
    clutch_shift_scenario,
    cruise_scenario,
)
from dctjax.components._clutch import WetClutch
from dctjax.components._control import ShiftSchedule

# The 0.05 s cruise that test_cli and test_events compile too: one worker, one compile.
pytestmark = pytest.mark.xdist_group("short-cruise")

SHORT = ["--scenario", "cruise", "--set", "t_end=0.05"]  # the one compiled structure here


def _cli(capsys, *argv):
    """`main(argv)` in-process: (exit status, stderr); no traceback on either stream."""
    status = main(list(argv))
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err, out + err
    return status, err


@pytest.fixture
def no_solve(monkeypatch):
    """Fail if a solve starts: these errors must be found before it."""

    def refuse(*args, **kwargs):
        raise AssertionError("a solve started before the input was rejected")

    monkeypatch.setattr(simulate_module, "simulate", refuse)


@pytest.fixture
def a_file(tmp_path):
    path = tmp_path / "a_file"
    path.write_text("not a folder\n")
    return path


def _assert_user_error(status, text, words):
    assert status == 2, text
    assert "Traceback" not in text, text
    assert "error:" in text, text
    for word in words:
        assert word in text, (word, text)


# --- command line: --set ----------------------------------------------------------------------

CLI_SET_CASES = [
    (["I3=-1"], ["Driveline.I3", "> 0", "-1"]),  # negative inertia
    (["I13=0"], ["Driveline.I13", "> 0"]),  # zero inertia
    (["K9=0"], ["Driveline.K9", "> 0"]),  # zero stiffness
    (["C9=-0.5"], ["Driveline.C9", ">= 0"]),  # negative damping
    (["clutch1.mu_dynamic=-0.1"], ["WetClutch.mu_dynamic", "(0, 1]"]),  # negative friction
    (["clutch2.mu_static=1.5"], ["WetClutch.mu_static", "(0, 1]", "1.5"]),  # friction > bound
    (["cone_friction=2"], ["Synchroniser.cone_friction", "(0, 1]"]),
    (["chamfer_friction=-0.01"], ["Synchroniser.chamfer_friction", "[0, 1]"]),
    (["discharge_coefficient=1.2"], ["Synchroniser.discharge_coefficient", "(0, 1]"]),
    (["discharge_coefficient=0"], ["Synchroniser.discharge_coefficient", "(0, 1]"]),
    (["vehicle.mass=-1200"], ["Vehicle.mass"]),
    (["state=2.9"], ["Scenario.state", "integer", "2.9"]),
    (["state=true"], ["Scenario.state", "integer", "boolean"]),
    (["state=3"], ["Scenario.state", "1, 2, 4"]),
    (["K9=true"], ["Driveline.K9", "True", "boolean"]),
    (["K9=[1, 2]"], ["Driveline.K9", "[1, 2]", "list"]),
    (["K9={a = 1}"], ["Driveline.K9", "table"]),
    (["K9=abc"], ["Driveline.K9", "'abc'", "string"]),
    (['K9="2e4"'], ["Driveline.K9", "'2e4'", "string"]),
    (["K9=nan"], ["Driveline.K9", "finite"]),
    (["K9=inf"], ["Driveline.K9", "finite"]),
    (["t_end=1e9"], ["Scenario.t_end", "(0, 60]", "1000000000"]),
    (["t_end=-0.1"], ["Scenario.t_end", "(0, 60]"]),
    (["t_end=1e9", "output_interval=1e-12"], ["Scenario.t_end", "(0, 60]"]),
    (["output_interval=1e-12"], ["output points", f"{MAX_OUTPUT_POINTS:.4g}", "output_interval"]),
    (["output_interval=0.3"], ["Scenario.output_interval", "whole number"]),
    (["output_interval=2"], ["Scenario.output_interval", "t_end"]),
    (["max_phases=0"], ["Scenario.max_phases", "[1, 100000]", "got 0"]),
    (["max_phases=-5"], ["Scenario.max_phases", "[1, 100000]", "-5"]),
    (["max_phases=2.5"], ["Scenario.max_phases", "integer", "2.5"]),
    (["name=3"], ["Scenario.name", "string", "3"]),
    (["throttle=1.2"], ["ShiftSchedule.throttle", "[0, 1]"]),
    (["t_torque=0.2"], ["ShiftSchedule", "out of order", "t_torque"]),
    (["K99=1"], ["unknown parameter 'K99'", "did you mean", "K9"]),
    (["params.t_end=0.1"], ["unknown parameter 'params.t_end'"]),
    (
        ["mu_static=0.2"],
        ["ambiguous parameter 'mu_static'", "clutch1.mu_static", "clutch2.mu_static"],
    ),
    (["K9"], ["name=value", "'K9'"]),
    (["K9="], ["--set K9", "no value"]),
    (["=3"], ["name=value", "no name"]),
    (["K9=[1,"], ["--set K9", "cannot read value"]),
]


@pytest.mark.parametrize(
    "assignments, words", CLI_SET_CASES, ids=[" ".join(a) for a, _ in CLI_SET_CASES]
)
def test_cli_bad_set_is_a_message_and_status_2(capsys, tmp_path, no_solve, assignments, words):
    argv = ["simulate", "--scenario", "cruise", "--out", str(tmp_path / "o")]
    for a in assignments:
        argv += ["--set", a]
    _assert_user_error(*_cli(capsys, *argv), words)
    assert not (tmp_path / "o").exists()


def test_cli_error_names_the_set_it_came_from(capsys, tmp_path, no_solve):
    status, text = _cli(capsys, "simulate", "--out", str(tmp_path / "o"), "--set", "K9=true")
    _assert_user_error(status, text, ["--set K9=true"])


@pytest.mark.parametrize(
    "argv, words",
    [
        (["simulate", "--scenario", "nope"], ["--scenario", "'nope'", "allowed names", "cruise"]),
        (["frobnicate"], ["invalid choice", "frobnicate"]),
        (["simulate", "--bogus"], ["unrecognized arguments", "--bogus"]),
        (["modes", "--state", "7"], ["--state", "7"]),
        (["modes", "--state", "abc"], ["--state", "invalid int value"]),
    ],
    ids=[
        "unknown scenario",
        "unknown command",
        "unknown option",
        "modes state 7",
        "modes state abc",
    ],
)
def test_cli_bad_command_line(capsys, tmp_path, no_solve, argv, words):
    _assert_user_error(
        *_cli(capsys, *argv, *(["--out", str(tmp_path / "o")] if argv[0] == "simulate" else [])),
        words,
    )


# Values valid only together are accepted in either order and rejected the same in either.
ORDERS = [["t_prep=0.18", "t_torque=0.3"], ["t_torque=0.3", "t_prep=0.18"]]


@pytest.mark.parametrize("pair", ORDERS, ids=["t_prep first", "t_torque first"])
def test_cli_set_order_does_not_matter_valid(capsys, a_file, no_solve, pair):
    # The overrides pass, so the run goes on to the --out check (an existing file) and stops
    # there: the error names --out, not the schedule.
    argv = ["simulate", "--scenario", "clutch-shift", "--out", str(a_file)]
    for a in pair:
        argv += ["--set", a]
    status, text = _cli(capsys, *argv)
    _assert_user_error(status, text, ["--out", "not a folder"])
    assert "out of order" not in text


@pytest.mark.parametrize(
    "pair",
    [["t_prep=0.5", "t_torque=0.3"], ["t_torque=0.3", "t_prep=0.5"]],
    ids=["t_prep first", "t_torque first"],
)
def test_cli_set_order_does_not_matter_invalid(capsys, tmp_path, no_solve, pair):
    argv = ["simulate", "--scenario", "clutch-shift", "--out", str(tmp_path / "o")]
    for a in pair:
        argv += ["--set", a]
    _assert_user_error(
        *_cli(capsys, *argv),
        ["out of order", "t_prep + prep_duration = 0.55 s", "t_torque = 0.3 s"],
    )


# --- command line: --config TOML --------------------------------------------------------------

TOML_CASES = [
    ("syntax", "t_end = 0.1\n[driveline\nK9 = 1\n", ["TOML syntax error", "line 2"]),
    ("list", "[driveline]\nK9 = [1, 2]\n", ["line 2", "Driveline.K9", "list"]),
    ("table", "[t_end]\na = 1\n", ["line 2", "Scenario.t_end", "table"]),
    ("inline table", "K9 = {a = 1}\n", ["line 1", "Driveline.K9", "table"]),
    (
        "unknown name",
        "t_end = 0.1\n[driveline]\nK99 = 1\n",
        ["line 3", "unknown parameter 'driveline.K99'"],
    ),
    ("unknown table", "[sync]\nx = 1\n", ["line 2", "unknown parameter 'sync.x'"]),
    ("string for a number", 't_end = "0.1"\n', ["line 1", "Scenario.t_end", "string"]),
    ("bool for an int", "state = true\n", ["line 1", "Scenario.state", "integer"]),
    ("real for an int", "max_phases = 2.9\n", ["line 1", "Scenario.max_phases", "integer"]),
    ("out of range", "[clutch1]\nmu_dynamic = 1.5\n", ["WetClutch.mu_dynamic", "(0, 1]", "line 2"]),
    ("ambiguous", "mu_static = 0.2\n", ["line 1", "ambiguous parameter 'mu_static'"]),
    ("max_phases 0", "max_phases = 0\n", ["Scenario.max_phases", "[1, 100000]", "line 1"]),
    ("datetime", "t_end = 1979-05-27\n", ["Scenario.t_end", "line 1"]),
]


@pytest.mark.parametrize(
    "text, words", [(t, w) for _, t, w in TOML_CASES], ids=[name for name, _, _ in TOML_CASES]
)
def test_cli_bad_toml_names_file_and_line(capsys, tmp_path, no_solve, text, words):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    status, out = _cli(
        capsys,
        "simulate",
        "--scenario",
        "cruise",
        "--config",
        str(cfg),
        "--out",
        str(tmp_path / "o"),
    )
    _assert_user_error(status, out, [str(cfg), *words])


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda p: p / "missing.toml", ["cannot read", "No such file"]),
        (lambda p: p, ["cannot read", "directory"]),
        (
            lambda p: (p / "bin.toml").write_bytes(b"t_end = 0.1\n\xff\xfe\n") and p / "bin.toml",
            ["UTF-8"],
        ),
    ],
    ids=["missing file", "a folder", "not UTF-8"],
)
def test_cli_unreadable_toml(capsys, tmp_path, no_solve, make, words):
    path = make(tmp_path)
    status, out = _cli(capsys, "simulate", "--config", str(path), "--out", str(tmp_path / "o"))
    _assert_user_error(status, out, ["--config", str(path), *words])


def test_cli_set_overrides_the_config_file(capsys, tmp_path, a_file, no_solve):
    cfg = tmp_path / "c.toml"
    cfg.write_text("t_end = 1e9\n")  # invalid alone; the --set replaces it
    status, out = _cli(
        capsys, "simulate", "--config", str(cfg), "--set", "t_end=0.05", "--out", str(a_file)
    )
    _assert_user_error(status, out, ["--out", "not a folder"])


# --- command line: --out ----------------------------------------------------------------------


def test_cli_out_is_an_existing_file(capsys, a_file, no_solve):
    _assert_user_error(
        *_cli(capsys, "simulate", *SHORT, "--out", str(a_file)), [str(a_file), "not a folder"]
    )
    assert a_file.read_text() == "not a folder\n"


def test_cli_out_below_a_file(capsys, a_file, no_solve):
    _assert_user_error(
        *_cli(capsys, "simulate", *SHORT, "--out", str(a_file / "sub")),
        ["--out", str(a_file), "is a file"],
    )


def test_cli_out_is_a_folder_of_other_files(capsys, tmp_path, no_solve):
    (tmp_path / "notes.txt").write_text("mine\n")
    _assert_user_error(
        *_cli(capsys, "simulate", *SHORT, "--out", str(tmp_path)), ["--out", "not a dctjax output"]
    )
    assert (tmp_path / "notes.txt").read_text() == "mine\n"


def test_cli_out_is_the_current_folder(capsys, tmp_path, monkeypatch, no_solve):
    (tmp_path / "metrics.json").write_text("{}\n")  # an earlier output, run from inside it
    monkeypatch.chdir(tmp_path)
    _assert_user_error(*_cli(capsys, "simulate", *SHORT, "--out", "."), ["current folder"])
    assert os.listdir(tmp_path) == ["metrics.json"]


@pytest.mark.skipif(not os.path.isdir("/sys"), reason="needs a read-only /sys")
def test_cli_out_in_a_read_only_place(capsys, no_solve):
    _assert_user_error(
        *_cli(capsys, "simulate", *SHORT, "--out", "/sys/dctjax-out"),
        ["--out /sys/dctjax-out", "cannot"],
    )


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_cli_out_in_a_folder_without_write_permission(capsys, tmp_path, no_solve):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        _assert_user_error(
            *_cli(capsys, "simulate", *SHORT, "--out", str(locked / "o")),
            ["--out", "cannot write", "ermission"],
        )
    finally:
        locked.chmod(0o700)


@pytest.mark.parametrize("command", ["reproduce", "demo"])
def test_cli_studies_check_out_before_solving(capsys, a_file, no_solve, command):
    _assert_user_error(*_cli(capsys, command, "--out", str(a_file)), ["not a folder"])


# --- Python API: constructors -----------------------------------------------------------------

API_CASES = [
    (dctjax.Driveline, dict(I3=-1.0), "Driveline.I3", "> 0"),
    (dctjax.Driveline, dict(K9=0.0), "Driveline.K9", "> 0"),
    (dctjax.Driveline, dict(C9=-1.0), "Driveline.C9", ">= 0"),
    (dctjax.Driveline, dict(K9=True), "Driveline.K9", "real number"),
    (dctjax.Driveline, dict(K9="2e4"), "Driveline.K9", "real number"),
    (dctjax.Driveline, dict(K9=np.array(True)), "Driveline.K9", "real number"),
    (dctjax.Vehicle, dict(mass=0.0), "Vehicle.mass", "> 0"),
    (WetClutch, dict(mu_dynamic=-0.1), "WetClutch.mu_dynamic", "(0, 1]"),
    (WetClutch, dict(mu_dynamic=1.5, mu_static=1.6), "WetClutch.mu_dynamic", "(0, 1]"),
    (WetClutch, dict(mu_static=1.01), "WetClutch.mu_static", "(0, 1]"),
    (WetClutch, dict(r_outer="big"), "WetClutch.r_outer", "real number"),
    (dctjax.Synchroniser, dict(cone_friction=1.2), "Synchroniser.cone_friction", "(0, 1]"),
    (
        dctjax.Synchroniser,
        dict(cone_static_friction=1.5),
        "Synchroniser.cone_static_friction",
        "(0, 1]",
    ),
    (dctjax.Synchroniser, dict(chamfer_friction=-0.01), "Synchroniser.chamfer_friction", "[0, 1]"),
    (
        dctjax.Synchroniser,
        dict(discharge_coefficient=1.2),
        "Synchroniser.discharge_coefficient",
        "(0, 1]",
    ),
    (
        dctjax.Synchroniser,
        dict(discharge_coefficient=0.0),
        "Synchroniser.discharge_coefficient",
        "(0, 1]",
    ),
    (ShiftSchedule, dict(throttle=1.5), "ShiftSchedule.throttle", "[0, 1]"),
    (ShiftSchedule, dict(t_prep="soon"), "ShiftSchedule.t_prep", "real number"),
    (Scenario, dict(max_phases=0), "Scenario.max_phases", "[1, 100000]"),
    (Scenario, dict(max_phases=-5), "Scenario.max_phases", "[1, 100000]"),
    (Scenario, dict(max_phases=2.5), "Scenario.max_phases", "integer"),
    (Scenario, dict(max_phases=100_001), "Scenario.max_phases", "[1, 100000]"),
    (Scenario, dict(state=2.9), "Scenario.state", "integer"),
    (Scenario, dict(state=True), "Scenario.state", "integer"),
    (Scenario, dict(t_end=1e9), "Scenario.t_end", "(0, 60]"),
    (Scenario, dict(t_end=0.0), "Scenario.t_end", "(0, 60]"),
    (Scenario, dict(t_end=math.inf), "Scenario.t_end", "finite"),
    (Scenario, dict(t_end="1"), "Scenario.t_end", "real number"),
    (Scenario, dict(t_end=1.0, output_interval=1e-12), "output points", "MAX_OUTPUT_POINTS"),
    (Scenario, dict(t_end=50.0, output_interval=1e-5), "output points", "MAX_OUTPUT_POINTS"),
    (Scenario, dict(output_interval=0.3), "Scenario.output_interval", "whole number"),
    (Scenario, dict(output_interval=2.0), "Scenario.output_interval", "t_end"),
    (Scenario, dict(output_interval=-1e-3), "Scenario.output_interval", "> 0"),
    (Scenario, dict(name=3), "Scenario.name", "string"),
    (Scenario, dict(engine_speed=-1.0), "Scenario.engine_speed", "> 0"),
]


@pytest.mark.parametrize(
    "cls, kwargs, field, allowed", API_CASES, ids=[f"{c.__name__}({k})" for c, k, _, _ in API_CASES]
)
def test_constructor_rejects_with_field_and_range(cls, kwargs, field, allowed):
    with pytest.raises(ValueError) as e:
        cls(**kwargs)
    assert field in str(e.value) and allowed in str(e.value), str(e.value)


def test_t_end_1e9_with_output_interval_1e12_names_the_horizon():
    with pytest.raises(ValueError, match=r"Scenario\.t_end: allowed range \(0, 60\]"):
        Scenario(t_end=1e9, output_interval=1e-12)


# --- Python API: with_overrides ---------------------------------------------------------------

OVERRIDE_CASES = [
    ({"state": 2.9}, "Scenario.state: expected an integer, got 2.9"),
    ({"K9": True}, "Driveline.K9: expected a number (integer or real), got True (a boolean)"),
    ({"K9": [1.0, 2.0]}, "Driveline.K9: expected a number (integer or real), got [1.0, 2.0]"),
    ({"K9": {"a": 1}}, "Driveline.K9: expected a number (integer or real), got a table"),
    ({"t_end": "1"}, "Scenario.t_end: expected a number (integer or real), got '1'"),
    ({"max_phases": 0}, "Scenario.max_phases: allowed range [1, 100000], got 0"),
    ({"max_phases": -5}, "Scenario.max_phases: allowed range [1, 100000], got -5"),
    ({"engine.speeds": [True] * 14}, "EngineMap.speeds: expected a number or a (nested) list"),
    ({"name": 1}, "Scenario.name: expected a string"),
    ({"K99": 1.0}, "unknown parameter 'K99'"),
    ({"scenario.K9": 1.0}, "unknown parameter 'scenario.K9'"),
    ({"mu_dynamic": 0.1}, "ambiguous parameter 'mu_dynamic'"),
    ({"I3": -1.0}, "Driveline.I3: allowed range > 0"),
]


@pytest.mark.parametrize(
    "overrides, message", OVERRIDE_CASES, ids=[str(o) for o, _ in OVERRIDE_CASES]
)
def test_with_overrides_rejects(overrides, message):
    with pytest.raises(ValueError) as e:
        with_overrides(dctjax.Params(), cruise_scenario(), overrides)
    assert message in str(e.value), str(e.value)


def test_with_overrides_parses_by_declared_type():
    p, s = with_overrides(
        dctjax.Params(), cruise_scenario(), {"state": 2, "t_end": 1, "K9": 25000, "name": "x"}
    )
    assert type(s.state) is int and s.state == 2
    assert type(s.t_end) is float and s.t_end == 1.0
    assert p.driveline.K9.dtype == np.float64 and float(p.driveline.K9) == 25000.0
    assert s.name == "x"
    speeds = [float(x) for x in range(100, 1500, 100)]
    p, _ = with_overrides(dctjax.Params(), cruise_scenario(), {"engine.speeds": speeds})
    assert np.asarray(p.engine.speeds).tolist() == speeds


@pytest.mark.parametrize("order", [("t_prep", "t_torque"), ("t_torque", "t_prep")])
def test_with_overrides_validates_all_values_together(order):
    values = {"t_prep": 0.18, "t_torque": 0.3}  # t_prep alone would be out of order
    _, s = with_overrides(dctjax.Params(), clutch_shift_scenario(), {k: values[k] for k in order})
    assert float(s.schedule.t_prep) == 0.18 and float(s.schedule.t_torque) == 0.3
    with pytest.raises(ValueError, match="out of order"):
        with_overrides(dctjax.Params(), clutch_shift_scenario(), {"t_prep": 0.18})


def test_toml_tables_and_precedence(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        "[params.driveline]\nK9 = 30000\n[schedule]\nt_torque = 0.3\nt_prep = 0.18\n[vehicle]\n"
    )
    values, origins = toml_overrides(str(cfg))
    assert origins["params.driveline.K9"] == f"{cfg}, line 2"
    values["K9"] = 31000.0  # a later entry (a --set) wins
    p, s = with_overrides(dctjax.Params(), clutch_shift_scenario(), values, origins)
    assert float(p.driveline.K9) == 31000.0 and float(s.schedule.t_prep) == 0.18


def test_parse_assignment_values():
    assert parse_assignment("K9=2.5e4") == ("K9", 2.5e4)
    assert parse_assignment("K9=true") == ("K9", True)  # refused later, by K9's type
    assert parse_assignment("name=demo") == ("name", "demo")
    assert parse_assignment("speeds=[1, 2]") == ("speeds", [1, 2])


# --- strict JSON and atomic files (no solve) --------------------------------------------------


def _strict_loads(text):
    def refuse(constant):
        raise ValueError(f"non-strict JSON constant {constant}")

    return json.loads(text, parse_constant=refuse)


def test_write_json_is_strict_and_lists_non_finite_keys(tmp_path):
    data = {
        "a": math.nan,
        "b": [1.0, math.inf],
        "c": {"d": np.float64(-np.inf)},
        "e": "ok",
        "f": np.arange(2),
    }
    path = tmp_path / "m.json"
    assert report.write_json(str(path), data) == ["a", "b[1]", "c.d"]
    loaded = _strict_loads(path.read_text())
    assert loaded["a"] is None and loaded["b"] == [1.0, None] and loaded["c"]["d"] is None
    assert loaded["non_finite_keys"] == ["a", "b[1]", "c.d"] and loaded["f"] == [0, 1]


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_replace_file_keeps_the_previous_file_on_failure(tmp_path, exc):
    path = tmp_path / "comparison.md"
    path.write_text("previous\n")

    def failing(tmp):
        with open(tmp, "w") as f:
            f.write("half")
        raise exc("killed while writing")

    with pytest.raises(exc):
        report.replace_file(str(path), failing)
    assert path.read_text() == "previous\n"
    assert os.listdir(tmp_path) == ["comparison.md"]


# --- runs: atomic output folder, provenance, solver failure (one compiled cruise) -------------


def _short_cruise():
    return with_overrides(dctjax.Params(), cruise_scenario(), {"t_end": 0.05, "K9": 25000})


def _snapshot(folder):
    return {name: (folder / name).read_bytes() for name in sorted(os.listdir(folder))}


@pytest.mark.parametrize(
    "where, exc", [("write_csv", RuntimeError), ("plot_common", KeyboardInterrupt)]
)
def test_failing_writer_leaves_previous_output_or_none(tmp_path, monkeypatch, where, exc):
    params, scenario = _short_cruise()
    out = tmp_path / "run"
    report.run_and_write(scenario, params, str(out))
    previous = _snapshot(out)
    real = getattr(report, where)

    def failing(folder_or_path, *args, **kwargs):
        real(folder_or_path, *args, **kwargs)  # write something, then die mid-way
        raise exc("killed while writing")

    monkeypatch.setattr(report, where, failing)
    with pytest.raises(exc):
        report.run_and_write(scenario, params, str(out))
    assert _snapshot(out) == previous  # the previous complete output
    assert os.listdir(tmp_path) == ["run"]  # and no temporary folder
    fresh = tmp_path / "fresh"
    with pytest.raises(exc):
        report.run_and_write(scenario, params, str(fresh))
    assert not fresh.exists() and os.listdir(tmp_path) == ["run"]


def test_cli_metrics_json_is_strict_and_records_its_inputs(capsys, tmp_path):
    out = tmp_path / "o"
    status, text = _cli(capsys, "simulate", *SHORT, "--set", "K9=25000", "--out", str(out))
    assert status == 0, text
    metrics = _strict_loads((out / "metrics.json").read_text())
    prov = metrics["provenance"]
    assert prov["dctjax_version"]
    assert prov["overrides"] == {"t_end": 0.05, "K9": 25000}
    assert prov["parameters"]["driveline"]["K9"] == 25000.0
    assert prov["scenario"]["t_end"] == 0.05 and prov["scenario"]["name"] == "cruise"
    assert prov["solver_config"]["n_phases"] == 24 and prov["solver_config"]["solver"]
    assert metrics["status"] == "ok"
    assert all(f.startswith(str(out)) and os.path.isfile(f) for f in metrics["figures"])
    assert [n for n in os.listdir(tmp_path) if n != "o"] == []
    # The record is complete: it rebuilds the run's parameters and scenario.
    p, s = with_overrides(
        dctjax.Params(), Scenario(), {"params": prov["parameters"], "scenario": prov["scenario"]}
    )
    params, scenario = _short_cruise()
    assert dctjax.parameter_table(p) == dctjax.parameter_table(params)
    assert s.t_end == scenario.t_end and s.name == "cruise"


def test_cli_solver_failure_is_status_1_with_a_message(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(
        report, "status_text", lambda result: "stopped at t = 0.01 s: all 24 phases used"
    )
    status, text = _cli(capsys, "simulate", *SHORT, "--out", str(tmp_path / "o"))
    assert status == 1
    assert "error: the solve did not finish: stopped at t = 0.01 s" in text
    assert _strict_loads((tmp_path / "o" / "metrics.json").read_text())["status"].startswith(
        "stopped"
    )


@pytest.mark.parametrize(
    "field, value",
    [
        ("n_phases", 0),
        ("n_phases", -5),
        ("n_phases", 2.5),
        ("max_steps", 0),
        ("rtol", 0.0),
        ("atol", -1e-8),
        ("dt0", float("nan")),
        ("save_window", 1),
        ("event_sweeps", 0),
        ("adjoint", "sideways"),
        ("solver", "Euler4"),
    ],
)
def test_bad_solver_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"SolverConfig.{field}|solver"):
        dctjax.SolverConfig(**{field: value})
