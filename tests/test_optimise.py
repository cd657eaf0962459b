"""optimise/optimise_shift.py: projected Adam on the shift schedule."""

import json

import numpy as np
import pytest

from optimise import optimise_shift as opt


# About 2 min (gradient compile, 4 gradient evaluations, the figure): slow set.
@pytest.mark.slow
def test_three_adam_steps_lower_the_shift_cost(tmp_path):
    result = opt.run(steps=3, learning_rate=0.03, out=tmp_path, horizon=0.7)
    costs = [h["cost"] for h in result["history"]]
    print(costs)
    assert costs[-1] < costs[0]
    assert result["best"]["cost"] <= min(costs)
    lo, hi = opt._bounds(opt.make_cost(horizon=0.7)[1].schedule)
    for h in result["history"]:
        assert np.all(np.array(h["x"]) >= lo) and np.all(np.array(h["x"]) <= hi)
        assert np.all(np.isfinite(h["grad"]))
    saved = json.loads((tmp_path / "optimise.json").read_text())
    assert saved["history"][0]["cost"] == costs[0]
    assert (tmp_path / "optimise.png").stat().st_size > 10_000


def test_bad_arguments_are_rejected():
    with pytest.raises(SystemExit):
        opt.main(["--steps", "-1"])
    with pytest.raises(SystemExit):
        opt.main(["--learning-rate", "2"])
