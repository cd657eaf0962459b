"""optimise/anytime.py, the anytime comparison's script: its curves (the best feasible
objective by wall-clock second, the gradient run's counting only records under the exact law)
and its output folder (a folder that is not its output is refused before anything runs, and
left as it was), and what it writes (the curves and each method's best design), with stand-ins
for the compiled problem and the two methods: no test here compiles a solve."""

import pathlib

import numpy as np
import pytest

from dctjax._output import read_json, read_marker
from optimise import anytime


def _record(seconds, objective, scale=None, violation=0.0, clash=False):
    return {
        "seconds": seconds,
        "objective": objective,
        "cl2_speed_scale": scale,
        "violation": violation,
        "clash": clash,
    }


def test_best_at_is_the_best_up_to_the_time():
    curve = [(10.0, 2.0), (20.0, 1.5), (30.0, 1.5)]
    assert anytime.best_at(curve, 5.0) == float("inf")
    assert anytime.best_at(curve, 10.0) == 2.0
    assert anytime.best_at(curve, 25.0) == 1.5


def test_the_gradient_curve_counts_only_exact_feasible_records():
    history = [
        _record(1.0, 0.5, scale=1.0),  # smoothed stage: another model, never counted
        _record(2.0, 0.9),
        _record(3.0, 0.4, violation=0.1),  # infeasible
        _record(4.0, 0.3, clash=True),  # a synchroniser clash
        _record(5.0, 0.8),
    ]
    curve = anytime.exact_feasible_curve(history, setup=10.0, tol=1e-3)
    assert curve == [
        (11.0, float("inf")),
        (12.0, 0.9),
        (13.0, 0.9),
        (14.0, 0.9),
        (15.0, 0.8),
    ]


def test_a_folder_of_the_users_is_refused_before_anything_runs(tmp_path, capsys):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "comparison.json").write_text("the user's own\n")
    with pytest.raises(SystemExit) as e:
        anytime.main(["--out", str(user), "--minutes", "1", "--seeds", "1"])
    assert e.value.code == 2
    assert "not a dctjax output" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]
    assert [p.name for p in user.iterdir()] == ["comparison.json"]
    assert (user / "comparison.json").read_text() == "the user's own\n"


@pytest.mark.parametrize(
    "argv",
    [["--studies", "nowhere"], ["--minutes", "0"], ["--seeds", "0"]],
)
def test_bad_settings_are_refused(tmp_path, argv, capsys):
    with pytest.raises(SystemExit) as e:
        anytime.main(["--out", str(tmp_path / "new"), *argv])
    assert e.value.code == 2
    assert "--studies from" in capsys.readouterr().err
    assert not pathlib.Path(tmp_path / "new").exists()


class _Design:
    def names(self):
        return ["cl1_knots[1]", "t_sync"]

    def scales(self):
        return np.array([10.0, 0.1])


class _Problem:
    """Stands in for the compiled `Problem`: the script's bookkeeping, no solve."""

    def __init__(self, study):
        self.design = _Design()


def _optimise(problem, steps, progress, seconds):
    history = [
        _record(1.0, 1.5, scale=1.0),
        _record(2.0, 0.9) | {"x": [9.0, 0.09]},
        _record(3.0, 0.7) | {"x": [8.0, 0.08]},
    ]
    return {"history": history, "stop_reason": "no progress", "steps": 2, "best": history[2]}


def _run_cmaes(problem, simulations, seed, population, progress, seconds, sigma):
    return {
        "times": [1.0, 2.0],
        "curve": [(8, 1.2), (16, 0.8 - 0.1 * seed)],
        "simulations": 16,
        "best_x": [0.5, 2.0],
    }


def test_the_comparison_writes_every_curve_and_the_best_designs(tmp_path, monkeypatch):
    monkeypatch.setattr(anytime, "Problem", _Problem)
    monkeypatch.setattr(anytime, "optimise", _optimise)
    monkeypatch.setattr(anytime, "run_cmaes", _run_cmaes)
    out = tmp_path / "any"
    assert anytime.main(["--out", str(out), "--studies", "baseline", "--minutes", "1"]) == 0
    assert read_marker(str(out))["job"] == anytime.JOB
    assert sorted(p.name for p in tmp_path.iterdir()) == ["any"]  # the partial file is gone
    r = read_json(str(out / "comparison.json"))["studies"]["baseline"]
    assert r["dctjax"] == [0.7]  # the smoothed record's 1.5 is not counted
    assert r["cmaes_median"] == pytest.approx([0.7]) and r["cmaes_best"] == pytest.approx([0.6])
    assert r["runs"]["dctjax"]["best_x"] == [8.0, 0.08]
    assert r["runs"]["cmaes"][0]["best_x"] == [5.0, 0.2]  # in the design's units
    assert (out / "comparison.png").stat().st_size > 0


def test_a_run_that_fails_keeps_the_finished_runs_and_leaves_no_temporary_folder(
    tmp_path, monkeypatch
):
    """The second CMA-ES seed raises: the gradient run and the first seed stay in the partial
    file beside --out; no output folder and no staged temporary folder are left."""

    def failing(problem, simulations, seed, population, progress, seconds, sigma):
        if seed == 1:
            raise FloatingPointError("a stand-in failure")
        return _run_cmaes(problem, simulations, seed, population, progress, seconds, sigma)

    monkeypatch.setattr(anytime, "Problem", _Problem)
    monkeypatch.setattr(anytime, "optimise", _optimise)
    monkeypatch.setattr(anytime, "run_cmaes", failing)
    out = tmp_path / "any"
    with pytest.raises(FloatingPointError, match="stand-in"):
        anytime.main(["--out", str(out), "--studies", "baseline", "--minutes", "1"])
    assert sorted(p.name for p in tmp_path.iterdir()) == [".any.partial.json"]
    runs = read_json(str(tmp_path / ".any.partial.json"))["studies"]["baseline"]["runs"]
    assert runs["dctjax"]["best_x"] == [8.0, 0.08] and len(runs["cmaes"]) == 1
