"""The benchmark script runs end to end with tiny sizes (its figures come from `make bench`)."""

import json

import equinox as eqx
import jax
import pytest

from benchmarks.run import main
from dctjax import ShiftSchedule


# About 4-5 min on the 2-core CI machine (it compiles forward, scipy's RHS, the gradient, vmap
# and two tolerances), which took the default run to 13 min; run it with -m slow.
@pytest.mark.slow
def test_benchmarks_quick(tmp_path):
    out = tmp_path / "results.json"
    res = main(["--quick", "--out", str(out)])
    saved = json.loads(out.read_text())
    assert saved["forward_steps"] == res["forward_steps"] > 0
    # The scipy trajectory of the same hybrid model must agree, or its timing means nothing.
    assert res["scipy"]["max_engine_speed_deviation_radps"] < 1e-3
    # The gradient is with respect to every traced value of the schedule.
    n_schedule = len(jax.tree.leaves(eqx.filter(ShiftSchedule(), eqx.is_inexact_array)))
    assert res["gradient"]["parameters"] == n_schedule
    assert all(w["status"] == 0 for w in res["work_precision"])
