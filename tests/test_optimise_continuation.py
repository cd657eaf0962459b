"""The continuation through the smoothed CL2 friction law (`[continuation]`): its settings and
their refusals, and its stages on a stand-in problem whose kink a speed scale smooths (no
solve is compiled); in the slow set, a short continuation of the baseline study."""

import json

import numpy as np
import pytest

from dctjax._cli import main
from dctjax.hybrid import NEVER, Status, status_code
from dctjax.jobs._optimise_algorithm import CHECKPOINT, optimise, read_checkpoint
from dctjax.jobs._optimise_study import load_study, study_from_dict, study_toml


@pytest.mark.parametrize(
    "scales",
    [[1.0, 3.0], [1.0, 1.0], [0.0], [-1.0], [200.0], [1e-4], "fast", [True], [1.0] * 17],
)
def test_bad_speed_scales_are_refused_naming_the_key_and_the_range(scales):
    with pytest.raises(ValueError, match=r"\[continuation\] cl2_speed_scales: allowed a list"):
        study_from_dict({"continuation": {"cl2_speed_scales": scales}})


@pytest.mark.parametrize(
    "data, message",
    [
        ({"stage_steps": 0}, "stage_steps: allowed an integer in"),
        ({"static_width": 1.0}, "static_width: allowed a number in"),
        ({"speed": [1.0]}, "unknown key 'speed'"),
    ],
)
def test_bad_continuation_settings_are_refused_by_name(data, message):
    with pytest.raises(ValueError, match=message):
        study_from_dict({"continuation": data})


def test_a_manoeuvre_refuses_the_continuation_by_name():
    with pytest.raises(ValueError, match="cl2_speed_scales: does not apply"):
        study_from_dict({"study": "upshift-power-on", "continuation": {"cl2_speed_scales": [1.0]}})


def test_continuation_reads_back_from_its_toml(tmp_path):
    s = study_from_dict({"continuation": {"cl2_speed_scales": [3, 1.0], "stage_steps": 4}})
    assert s.continuation.cl2_speed_scales == (3.0, 1.0)
    path = tmp_path / "s.toml"
    path.write_text(study_toml(s))
    assert load_study(str(path)) == s
    # empty: today's study, the exact law throughout
    assert study_from_dict({}).continuation.cl2_speed_scales == ()


def test_cli_bad_speed_scales_is_exit_2_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[continuation]\ncl2_speed_scales = [0.1, 1.0]\n")
    assert main(["optimise", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "cl2_speed_scales: allowed" in err and "Traceback" not in err


class _Design:
    def __init__(self, n):
        self.n = n

    def scales(self):
        return np.ones(self.n)


class SmoothedKink:
    """A stand-in `Problem`: the objective sum_i |u_i - c_i| (a kink at its minimum, as the
    exact law's lock-up) is sum_i sqrt((u_i - c_i)^2 + v^2) under a speed scale v, with one
    constraint u_0 <= 0.6 that binds (c_0 = 1). Counts which law each gradient ran under."""

    def __init__(self, study):
        self.study = study
        self.c = np.array([1.0, -0.5, 0.25])
        self.u0 = np.zeros(3)
        self.design = _Design(3)
        self.laws = []
        self.trial_laws = []

    def project(self, u):
        return np.clip(np.asarray(u, float), -2.0, 2.0)

    def _parts(self, u, v):
        d = np.asarray(u, float) - self.c
        f = np.sum(np.abs(d)) if v is None else np.sum(np.sqrt(d**2 + v**2))
        df = np.sign(d) if v is None else d / np.sqrt(d**2 + v**2)
        return f, df, {"c": np.asarray(u[0] - 0.6)}

    def _al(self, u, mult, penalty, v):
        f, df, g = self._parts(u, v)
        lam, gk = float(mult["c"]), float(g["c"]) / 0.1
        active = max(0.0, lam + penalty * gk)
        al = f + (active**2 - lam**2) / (2.0 * penalty)
        grad = df + np.array([active / 0.1, 0.0, 0.0])
        lanes = {
            "status": np.array([status_code(Status.ok)]),
            "t_s2_lock": np.array([NEVER]),
            "ring_unblocked": np.array([True]),
            "t_lock": np.array([1.0]),
        }
        return al, (f, {"rms_jerk": f}, g, lanes), grad

    def value_and_grad(self, u, mult, penalty, cl2_speed_scale=None):
        self.laws.append(cl2_speed_scale)
        al, aux, grad = self._al(u, mult, penalty, cl2_speed_scale)
        return (al, aux), grad

    def lagrangian(self, u, mult, penalty, cl2_speed_scale=None):
        self.trial_laws.append(cl2_speed_scale)
        return self._al(u, mult, penalty, cl2_speed_scale)[:2]

    def initial_multipliers(self):
        return {"c": np.zeros(())}

    def update_multipliers(self, mult, g, penalty):
        return {"c": np.maximum(0.0, mult["c"] + penalty * np.asarray(g["c"]) / 0.1)}

    def violation(self, g):
        return float(max(float(g["c"]) / 0.1, 0.0))


def _study(scales, steps=40, stage_steps=6):
    return study_from_dict(
        {
            "optimiser": {"max_steps": steps, "window": 3, "multiplier_interval": 2},
            "continuation": {"cl2_speed_scales": scales, "stage_steps": stage_steps},
        }
    )


def test_stages_run_in_order_and_the_polish_starts_where_the_last_ended(tmp_path):
    problem = SmoothedKink(_study([0.3, 0.1]))
    record = optimise(problem, folder=str(tmp_path), progress=False)
    h = record["history"]
    stages = record["stages"]
    assert [s["cl2_speed_scale"] for s in stages] == [0.3, 0.1, None]
    assert [s["stage"] for s in stages] == [0, 1, 2]
    # Each smoothed stage ends by its own rule, within its step budget, and the next starts
    # at the next step from the same design (the exact-law polish from the smoothed one's).
    for a, b in zip(stages, stages[1:], strict=False):
        assert a["end"] in ("stage steps", "no progress", "converged", "line search failed")
        assert a["last_step"] - a["first_step"] <= 6
        assert b["first_step"] == a["last_step"] + 1
        assert h[b["first_step"]]["x"] == h[a["last_step"]]["x"]
    # Every gradient ran under its stage's law, in order, and so did every line-search trial.
    assert problem.laws == [r["cl2_speed_scale"] for r in h]
    order = [
        v for i, v in enumerate(problem.trial_laws) if i == 0 or v != problem.trial_laws[i - 1]
    ]
    assert order == [0.3, 0.1, None][: len(order)] and len(order) >= 2
    # The result is a point of the exact law: the best record is an exact-stage one.
    assert record["best"]["cl2_speed_scale"] is None
    assert record["best"]["objective"] == min(
        r["objective"] for r in h if r["cl2_speed_scale"] is None and r["violation"] <= 1e-3
    )
    # The multipliers carry across the stages: the binding constraint keeps its price.
    first_exact = h[stages[-1]["first_step"]]
    assert first_exact["multipliers"]["c"] > 0.0


def test_without_a_continuation_every_record_is_exact():
    problem = SmoothedKink(_study([], steps=5))
    record = optimise(problem, progress=False)
    assert set(problem.laws) == {None}
    assert [s["cl2_speed_scale"] for s in record["stages"]] == [None]


def test_the_stage_is_in_the_checkpoint_and_a_resumed_run_ends_as_an_uninterrupted_one(tmp_path):
    study = _study([0.3, 0.1])
    whole = optimise(SmoothedKink(study), progress=False)
    folder = tmp_path / "w"
    folder.mkdir()
    cut = whole["stages"][1]["first_step"] + 1  # inside the second smoothed stage
    part = optimise(SmoothedKink(study), folder=str(folder), progress=False, stop_after=cut)
    assert part["stop_reason"] == "interrupted"
    meta, _ = read_checkpoint(str(folder), study)
    assert meta["stage"] == 1 and meta["stage_start"] == whole["stages"][1]["first_step"]
    resumed = SmoothedKink(study)
    rest = optimise(resumed, folder=str(folder), resume=True, progress=False)
    assert resumed.laws[0] == 0.1  # resumed under the stage it was in
    assert rest["best"]["x"] == whole["best"]["x"]
    assert [r["x"] for r in rest["history"]] == [r["x"] for r in whole["history"]]
    assert rest["stop_reason"] == whole["stop_reason"]


def test_a_checkpoint_with_a_stage_outside_the_study_is_refused(tmp_path):
    study = _study([0.3])
    optimise(SmoothedKink(study), folder=str(tmp_path), progress=False, stop_after=2)
    path = tmp_path / CHECKPOINT
    meta = json.loads(path.read_text())
    meta["stage"] = 5
    path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="continuation stage is not one of this study's"):
        read_checkpoint(str(tmp_path), study)
