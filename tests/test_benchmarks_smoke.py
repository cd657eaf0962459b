"""The benchmark script runs end to end with tiny sizes (its figures come from `make bench`):
as a user runs it (`python -m benchmarks.run --quick --only SECTION ...`), each run in its own
process, so that a failure names its sections, a crash of the process is a test failure with
its traceback, and the runs spread over workers. Each section runs alone except the gradient
and friction sections, which run together as in `make bench`: they share the exact law's
compiled shift-cost programs (`benchmarks.friction_cost.shift_cost_programs`), which that
run also checks."""

import json
import pathlib
import subprocess
import sys

import equinox as eqx
import jax
import pytest

from benchmarks.run import SECTIONS
from dctjax import ShiftSchedule

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _check_forward(res):
    assert res["forward_steps"] > 0
    assert res["forward_stablehlo_lines"] > 0
    # The scipy trajectory of the same hybrid model must agree, or its timing means nothing.
    assert res["scipy"]["max_engine_speed_deviation_radps"] < 1e-3
    assert res["forward_unrolled_bosh3"]["max_engine_speed_deviation_radps"] < 1e-3


def _check_gradient(res):
    # The gradient is with respect to every traced value of the schedule.
    n_schedule = len(jax.tree.leaves(eqx.filter(ShiftSchedule(), eqx.is_inexact_array)))
    assert res["gradient"]["parameters"] == n_schedule
    assert res["gradient_short_phases"]["max_difference_to_default_rel_to_max"] < 1e-3
    assert res["gradient_forward_mode"]["max_difference_to_reverse_rel_to_max"] < 1e-3


def _check_monte_carlo(res):
    mc = res["monte_carlo"]
    assert all(m["all_ok"] for n, m in mc.items() if n != "config")


def _check_work_precision(res):
    wp = res["work_precision"]
    assert all(w["status"] == 0 for w in wp)
    # The tighter tolerance is the more accurate.
    assert wp[-1]["max_speed_error_radps"] < wp[0]["max_speed_error_radps"]


def _check_friction(res):
    f = res["friction"]
    assert f["exact"]["steps"] > 0 and f["smoothed"]["steps"] > 0
    # In a run with the gradient section, the exact law's gradient program is that section's,
    # compiled there once.
    assert f["exact"]["grad_compiled_by_another_section"] == ("gradient" in res)
    assert not f["smoothed"]["grad_compiled_by_another_section"]
    sweep = f["sweep"]
    assert len(sweep["exact"]["grad"]) == len(sweep["cl2_inertia_pressure_bar"])


def _check_drive(res):
    d = res["drive"]
    assert d["pieces"] > 0 and d["solver_steps"] > 0
    assert d["energy_residual_rel"] < 1e-6


CHECKS = {
    "forward": _check_forward,
    "gradient": _check_gradient,
    "monte-carlo": _check_monte_carlo,
    "work-precision": _check_work_precision,
    "friction": _check_friction,
    "drive": _check_drive,
}


RUNS = (
    ("forward",),
    ("gradient", "friction"),
    ("monte-carlo",),
    ("work-precision",),
    ("drive",),
)
"""The smoke runs, each a process: sections that share compiled programs run together."""


def test_every_section_has_its_check_and_one_smoke_run():
    assert tuple(CHECKS) == tuple(SECTIONS)
    assert sorted(s for run in RUNS for s in run) == sorted(SECTIONS)


# Several minutes a run on the 2-core CI machine (each compiles its forward, gradient or batch
# programs); run with -m slow.
@pytest.mark.slow
@pytest.mark.parametrize("sections", RUNS, ids="+".join)
def test_benchmark_sections_quick(tmp_path, sections):
    out = tmp_path / "results.json"
    cmd = [sys.executable, "-X", "faulthandler", "-m", "benchmarks.run", "--quick"]
    for section in sections:
        cmd += ["--only", section]
    run = subprocess.run(
        cmd + ["--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=1800
    )
    assert run.returncode == 0, f"exit {run.returncode}\n{run.stdout[-4000:]}\n{run.stderr[-8000:]}"
    saved = json.loads(out.read_text())
    assert saved["sections"] == list(sections)
    assert not (tmp_path / "results.json.tmp").exists()
    for section in sections:
        assert f"-- {section} (" in run.stdout
        CHECKS[section](saved)
