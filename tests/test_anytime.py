"""optimise/anytime.py, the anytime comparison's script: its curves (the best feasible
objective by wall-clock second, the gradient run's counting only records under the exact law)
and its output folder (a folder that is not its output is refused before anything runs, and
left as it was). No test here compiles a solve."""

import pathlib

import pytest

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
