"""The command line writes what it promises and rejects bad input with a clear message.

The commands run in-process through `main([...])`: a subprocess would import JAX and compile
again for every call. The cruise runs share one horizon, so they share one compiled solve.
"""

import csv
import json
from types import SimpleNamespace

import pytest

import dctjax
from dctjax._cli import main

# The 0.05 s cruise that test_bad_input and test_events compile too: one worker, one compile.
pytestmark = pytest.mark.xdist_group("short-cruise")


@pytest.fixture
def _cli(capsys):
    def run(*args):
        code = main(list(args))
        out, err = capsys.readouterr()
        return SimpleNamespace(returncode=code, stdout=out, stderr=err)

    return run


def test_simulate_cruise_writes_metrics_csv_and_figures(tmp_path, _cli):
    out = tmp_path / "cruise"
    r = _cli(
        "simulate",
        "--scenario",
        "cruise",
        "--out",
        str(out),
        "--set",
        "t_end=0.05",
        "--set",
        "K9=25000",
    )
    assert r.returncode == 0, r.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "ok" and metrics["t_end_s"] == 0.05
    assert metrics["energy_residual_rel"] < 1e-6
    with open(out / "signals.csv") as f:
        header = next(csv.reader(f))
    for name in dctjax.COORDINATES:
        assert name in header and f"{name}_dot" in header
    for name in ("time", "lock_CL1", "T_E", "T_C1", "T_C2", "T_S2", "T_V", "lock_torque_CL1"):
        assert name in header
    for png in ("speeds.png", "shaft_torques.png", "energy.png"):
        assert (out / png).stat().st_size > 10_000


def test_simulate_profile_prints_the_step_profile(tmp_path, _cli):
    r = _cli(
        "simulate",
        "--scenario",
        "cruise",
        "--out",
        str(tmp_path / "c"),
        "--set",
        "t_end=0.05",
        "--profile",
    )
    assert r.returncode == 0, r.stderr
    assert "accepted" in r.stdout and "end of run" in r.stdout and "estimate" in r.stdout


# In the slow set: a subprocess that compiles the reduced model (~25 s) for the option's path
# through the command line; the reduction itself is checked in the default set (tests/test_speed.py).
@pytest.mark.slow
def test_simulate_reduced_model_records_its_rigid_shafts(tmp_path, _cli):
    out = tmp_path / "c"
    r = _cli(
        "simulate",
        "--scenario",
        "cruise",
        "--out",
        str(out),
        "--set",
        "t_end=0.05",
        "--reduce-above-hz",
        "1500",
    )
    assert r.returncode == 0, r.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["rigid_shafts"] == ["K5", "K6"]
    assert metrics["energy_residual_rel"] < 1e-6


@pytest.mark.parametrize(
    "args, match",
    [
        (("--reduce-above-hz", "50"), "--rigid/--reduce-above-hz: reduce_above_hz: allowed"),
        (("--reduce-above-hz", "nan"), "reduce_above_hz: allowed a finite frequency"),
        (("--rigid", "K5,K99"), "rigid: allowed spring names"),
        (("--model", "fast"), "--model: reduction: allowed names"),
    ],
)
def test_bad_reduction_option_is_exit_2(tmp_path, _cli, args, match):
    r = _cli("simulate", "--scenario", "cruise", "--out", str(tmp_path / "c"), *args)
    assert r.returncode == 2 and match in r.stderr and "Traceback" not in r.stderr


def test_bad_override_is_a_clear_error(tmp_path, _cli):
    r = _cli("simulate", "--scenario", "cruise", "--out", str(tmp_path), "--set", "I3=-1")
    assert r.returncode == 2 and "Driveline.I3" in r.stderr and "> 0" in r.stderr
    r = _cli("simulate", "--scenario", "nope", "--out", str(tmp_path))
    assert r.returncode == 2 and "allowed names" in r.stderr


def test_toml_config(tmp_path, _cli):
    cfg = tmp_path / "c.toml"
    cfg.write_text("t_end = 0.05\n[driveline]\nK9 = 30000.0\n")
    r = _cli("simulate", "--scenario", "cruise", "--out", str(tmp_path / "o"), "--config", str(cfg))
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "o" / "metrics.json").read_text())["t_end_s"] == 0.05


def test_parameter_set_from_toml_and_command_line(tmp_path, _cli):
    """`parameter_set` in the TOML file selects the set, `--params` wins over it; the set
    is recorded in metrics.json's provenance."""
    cfg = tmp_path / "c.toml"
    cfg.write_text('parameter_set = "paper-exact"\nt_end = 0.05\n')
    r = _cli("simulate", "--scenario", "cruise", "--out", str(tmp_path / "a"), "--config", str(cfg))
    assert r.returncode == 0, r.stderr
    prov = json.loads((tmp_path / "a" / "metrics.json").read_text())["provenance"]
    assert prov["parameters"]["driveline"]["shaft_damping_ratio"] == 0.0
    r = _cli(
        "simulate",
        "--scenario",
        "cruise",
        "--out",
        str(tmp_path / "b"),
        "--config",
        str(cfg),
        "--params",
        "default",
    )
    assert r.returncode == 0, r.stderr
    prov = json.loads((tmp_path / "b" / "metrics.json").read_text())["provenance"]
    assert prov["parameters"]["driveline"]["shaft_damping_ratio"] == 0.02


@pytest.mark.parametrize(
    "args, match",
    [
        (("simulate", "--params", "table-4"), "parameter set: allowed names"),
        (("modes", "--state", "2", "--params", "table-4"), "parameter set: allowed names"),
        (("params", "--params", "nope"), "parameter set: allowed names"),
    ],
)
def test_bad_parameter_set_is_exit_2(tmp_path, _cli, args, match):
    r = _cli(*args, "--out", str(tmp_path / "o")) if args[0] == "simulate" else _cli(*args)
    assert r.returncode == 2 and match in r.stderr and "Traceback" not in r.stderr + r.stdout


def test_toml_parameter_set_must_be_a_string(tmp_path, _cli):
    cfg = tmp_path / "c.toml"
    cfg.write_text("parameter_set = 3\n")
    r = _cli("simulate", "--scenario", "cruise", "--out", str(tmp_path / "o"), "--config", str(cfg))
    assert r.returncode == 2 and "parameter_set must be a string" in r.stderr
    assert str(cfg) in r.stderr


def test_modes_prints_damping_ratios(_cli):
    r = _cli("modes", "--state", "2", "--json")
    assert r.returncode == 0
    data = json.loads(r.stdout)
    assert len(data["damping_ratios"]) == len(data["frequencies_hz"]) == data["dof"]
    assert data["damping_ratios"][0] is None  # the rigid-body mode
    high = [
        z for f, z in zip(data["frequencies_hz"], data["damping_ratios"], strict=True) if f > 100.0
    ]
    assert min(high) >= 0.018
    r = _cli("modes", "--state", "2", "--params", "paper-exact")
    assert r.returncode == 0 and "paper-exact" in r.stdout and "damping ratio" in r.stdout
