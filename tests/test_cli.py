"""The command line writes what it promises and rejects bad input with a clear message."""

import csv
import json
import subprocess
import sys

import dctjax


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "dctjax._cli", *args], capture_output=True,
                          text=True)


def test_simulate_cruise_writes_metrics_csv_and_figures(tmp_path):
    out = tmp_path / "cruise"
    r = _cli("simulate", "--scenario", "cruise", "--out", str(out), "--set", "t_end=0.2",
             "--set", "K9=25000")
    assert r.returncode == 0, r.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "ok" and metrics["t_end_s"] == 0.2
    assert metrics["energy_residual_rel"] < 1e-6
    with open(out / "signals.csv") as f:
        header = next(csv.reader(f))
    for name in dctjax.COORDINATES:
        assert name in header and f"{name}_dot" in header
    for name in ("time", "lock_CL1", "T_E", "T_C1", "T_C2", "T_S2", "T_V", "lock_torque_CL1"):
        assert name in header
    for png in ("speeds.png", "shaft_torques.png", "energy.png"):
        assert (out / png).stat().st_size > 10_000


def test_bad_override_is_a_clear_error(tmp_path):
    r = _cli("simulate", "--scenario", "cruise", "--out", str(tmp_path), "--set", "I3=-1")
    assert r.returncode == 2 and "Driveline.I3" in r.stderr and "> 0" in r.stderr
    r = _cli("simulate", "--scenario", "nope", "--out", str(tmp_path))
    assert r.returncode == 2 and "allowed names" in r.stderr


def test_toml_config(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("t_end = 0.1\n[driveline]\nK9 = 30000.0\n")
    r = _cli("simulate", "--scenario", "cruise", "--out", str(tmp_path / "o"), "--config",
             str(cfg))
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "o" / "metrics.json").read_text())["t_end_s"] == 0.1
