"""`dctjax optimise`'s output folder through `_output`: the work folder that holds the
checkpoint while a run goes, the refusals before anything is written (the user's folder,
another job's, a new run over an unfinished one, a resume with nothing to resume or another
study), and an earlier output left byte-identical by a refused, failed or interrupted run.
The default tests stand in for the compiled problem and the loop, so none compiles a solve;
the slow one runs the small study through an interruption to its output."""

import hashlib
import json
import os
import pathlib

import numpy as np
import pytest

from dctjax._cli import main
from dctjax._output import MARKER, OutputFolder, WorkFolder, read_marker, work_path
from dctjax.jobs import _optimise
from dctjax.jobs._optimise import JOB, optimise_shift
from dctjax.jobs._optimise_algorithm import CHECKPOINT, LbfgsState, _save_checkpoint
from dctjax.jobs._optimise_study import study_dict, study_from_dict, study_toml

STUDY = study_from_dict({})
"""The baseline study with the defaults: what `dctjax optimise` runs without --config."""


def _tree(root) -> dict[str, str]:
    """Every file under `root` (hidden ones included) by relative path: its SHA-256."""
    root = pathlib.Path(root)
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _earlier_output(out) -> None:
    """A completed output of dctjax optimise at `out`, as the job's `OutputFolder` leaves it."""
    with OutputFolder(str(out), JOB) as folder:
        pathlib.Path(folder.path, "optimise.json").write_text('{"earlier": true}\n')
        pathlib.Path(folder.path, "best_schedule.toml").write_text("# earlier\n")


def _fake_checkpoint(folder: str, step: int = 1) -> None:
    """A checkpoint of `STUDY` written by the optimiser's writer into `folder`."""
    u = np.linspace(0.0, 1.0, 4)
    _save_checkpoint(
        folder,
        {
            "u": u,
            "state": LbfgsState(),
            "multipliers": {"shift_duration": np.zeros(())},
            "history": [{"step": 0, "objective": 2.0, "x": u.tolist(), "seconds": 1.0}],
            "step": step,
            "seconds": 1.0,
            "u0": u,
            "study": json.loads(json.dumps(study_dict(STUDY))),
        },
    )


def _unfinished_run(out) -> pathlib.Path:
    """The work folder of an interrupted run of `STUDY` into `out` (marker, manifest,
    study.toml, checkpoint)."""
    work = WorkFolder(str(out), JOB, {"study": study_dict(STUDY)})
    pathlib.Path(work.path, "study.toml").write_text(study_toml(STUDY))
    _fake_checkpoint(work.path)
    return pathlib.Path(work.path)


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


@pytest.mark.parametrize("option", ["--out", "--resume"])
@pytest.mark.parametrize(
    "names", [("metrics.json",), ("checkpoint.json", "checkpoint.npz"), ("notes.txt",)]
)
def test_a_folder_of_the_users_is_refused_and_left_untouched(tmp_path, capsys, option, names):
    """A folder without a valid marker is the user's, whatever its files are called (even
    the names the job writes): exit 2 naming it and the option, and nothing under the
    parent changes (no work folder, no partial folder)."""
    out = tmp_path / "mine"
    out.mkdir()
    for name in names:
        (out / name).write_bytes(os.urandom(64))
    (out / MARKER).write_text('{"package": "not dctjax"}')  # an invalid marker is no marker
    before = _tree(tmp_path)
    assert main(["optimise", option, str(out), "--no-progress"]) == 2
    err = _one_line_error(capsys)
    assert f"{option} {out}" in err and "is not a dctjax output" in err and names[0] in err
    assert _tree(tmp_path) == before
    assert sorted(os.listdir(tmp_path)) == ["mine"]


def test_the_output_of_another_job_is_refused(tmp_path, capsys):
    out = tmp_path / "mc"
    with OutputFolder(str(out), "montecarlo") as folder:
        pathlib.Path(folder.path, "summary.json").write_text("{}\n")
    before = _tree(tmp_path)
    assert main(["optimise", "--out", str(out), "--no-progress"]) == 2
    assert "holds the output of dctjax montecarlo, not of optimise" in _one_line_error(capsys)
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("earlier", [False, True])
def test_resume_without_a_work_folder_is_refused_and_writes_nothing(tmp_path, capsys, earlier):
    out = tmp_path / "run"
    if earlier:
        _earlier_output(out)
    before = _tree(tmp_path)
    assert main(["optimise", "--resume", str(out), "--no-progress"]) == 2
    err = _one_line_error(capsys)
    assert "no unfinished optimisation" in err and work_path(str(out)) in err
    assert ("its run completed" in err) == earlier
    assert _tree(tmp_path) == before
    assert os.listdir(tmp_path) == (["run"] if earlier else [])
    # nor is a missing parent created
    assert main(["optimise", "--resume", str(tmp_path / "nowhere" / "run")]) == 2
    assert "no unfinished optimisation" in _one_line_error(capsys)
    assert os.listdir(tmp_path) == (["run"] if earlier else [])


def test_a_new_run_over_an_unfinished_one_is_refused(tmp_path, capsys):
    """`--out DIR` while DIR has an unfinished run: refused, pointing at --resume; the
    checkpoint is kept byte-identical."""
    out = tmp_path / "run"
    _unfinished_run(out)
    before = _tree(tmp_path)
    assert main(["optimise", "--out", str(out), "--no-progress"]) == 2
    err = _one_line_error(capsys)
    assert "an unfinished optimisation" in err and f"--resume {out}" in err
    assert _tree(tmp_path) == before


def test_resume_with_another_study_is_refused_naming_the_difference(tmp_path, capsys):
    out = tmp_path / "run"
    _unfinished_run(out)
    config = tmp_path / "other.toml"
    config.write_text('study = "baseline"\n[design]\nknots = 5\n')
    before = _tree(tmp_path)
    assert main(["optimise", "--config", str(config), "--resume", str(out), "--no-progress"]) == 2
    err = _one_line_error(capsys)
    assert f"--resume {out}" in err and "differs in study" in err
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("earlier", [False, True])
def test_a_start_refused_after_the_work_folder_was_made_leaves_none(
    tmp_path, capsys, monkeypatch, earlier
):
    """A study refused when its problem is built (after the work folder was created): exit
    2, no work folder and no partial folder left, an earlier output byte-identical."""
    out = tmp_path / "run"
    if earlier:
        _earlier_output(out)
    before = _tree(tmp_path)

    def refuse(study, params):
        assert os.path.isdir(work_path(str(out)))  # the work folder existed by then
        raise ValueError("design.knots: refused for the test")

    monkeypatch.setattr(_optimise, "Problem", refuse)
    assert main(["optimise", "--out", str(out), "--no-progress"]) == 2
    assert "design.knots: refused for the test" in _one_line_error(capsys)
    assert _tree(tmp_path) == before
    assert os.listdir(tmp_path) == (["run"] if earlier else [])


@pytest.mark.parametrize(
    "failure, code",
    [(FloatingPointError("optimise: the gradient failed"), 1), (KeyboardInterrupt(), 130)],
)
def test_a_failed_or_interrupted_run_keeps_the_earlier_output_and_its_checkpoint(
    tmp_path, capsys, monkeypatch, failure, code
):
    """A run that fails (or is stopped by Ctrl-C) after its first checkpoint: the earlier
    output is byte-identical, the checkpoint stays in the work folder (so --resume can
    continue it), nothing else is left beside them."""
    out = tmp_path / "run"
    _earlier_output(out)
    before = _tree(out)
    seen = {}

    def fail(problem, steps, folder, resume, progress, stop_after):
        seen["folder"] = folder
        _fake_checkpoint(folder)
        raise failure

    monkeypatch.setattr(_optimise, "Problem", lambda study, params: None)
    monkeypatch.setattr(_optimise, "optimise", fail)
    assert main(["optimise", "--out", str(out), "--no-progress"]) == code
    capsys.readouterr()
    assert seen["folder"] == work_path(str(out))
    assert _tree(out) == before and read_marker(str(out))["job"] == JOB
    assert sorted(os.listdir(tmp_path)) == [".run.work", "run"]
    work = tmp_path / ".run.work"
    assert read_marker(str(work))["state"] == "work"
    assert {CHECKPOINT, "checkpoint.npz", "study.toml", "manifest.json"} <= set(os.listdir(work))


def test_an_interrupted_call_writes_no_output(tmp_path, monkeypatch):
    """`stop_after` ends the call as an interruption would: the record comes back, the
    earlier output stays, the work folder keeps the run."""
    out = tmp_path / "run"
    _earlier_output(out)
    before = _tree(out)

    def interrupted(problem, steps, folder, resume, progress, stop_after):
        _fake_checkpoint(folder)
        return {"stop_reason": "interrupted", "history": []}

    monkeypatch.setattr(_optimise, "Problem", lambda study, params: None)
    monkeypatch.setattr(_optimise, "optimise", interrupted)
    record = optimise_shift(STUDY, str(out), progress=False, stop_after=1)
    assert record["stop_reason"] == "interrupted"
    assert _tree(out) == before
    assert os.path.isfile(tmp_path / ".run.work" / CHECKPOINT)


SMALL = {
    "study": "clutch-shift",
    "design": {"knots": 5, "throttle": False, "t_sync": False, "window_length": 0.4},
    "solver": {"horizon": 0.6, "fixed_step": 1e-4},
    "optimiser": {"max_steps": 2},
}
"""`test_optimise.SMALL` (its compiled problem, the `small` fixture) with a cap of 2 steps."""


@pytest.fixture(scope="module")
def small():
    """The compiled `SMALL` problem (its Lagrangian does not read the step cap)."""
    return _optimise.Problem(study_from_dict(SMALL))


@pytest.mark.slow
def test_a_run_interrupted_and_resumed_replaces_the_earlier_output(small, tmp_path):
    """Through `optimise_shift(out=...)` on the small study: interrupted after one step, the
    earlier output is byte-identical and the checkpoint is in the work folder; resumed, the
    run completes, its output replaces the earlier one (marker, manifest, every file) and the
    work folder is removed."""
    out = tmp_path / "run"
    _earlier_output(out)
    before = _tree(out)
    part = optimise_shift(
        SMALL, str(out), progress=False, figures=False, stop_after=1, problem=small
    )
    assert part["stop_reason"] == "interrupted"
    assert _tree(out) == before
    assert os.path.isfile(tmp_path / ".run.work" / CHECKPOINT)
    record = optimise_shift(
        None, str(out), resume=True, progress=False, figures=False, problem=small
    )
    assert record["stop_reason"] != "interrupted" and record["steps"] >= 1
    assert sorted(os.listdir(tmp_path)) == ["run"]
    marker = read_marker(str(out))
    assert marker["job"] == JOB and marker["state"] == "complete"
    files = set(os.listdir(out))
    assert {"optimise.json", "best_schedule.toml", "start_schedule.toml", "study.toml"} <= files
    assert {"metrics.md", "manifest.json", MARKER} <= files and CHECKPOINT not in files
    written = json.loads((out / "optimise.json").read_text())
    assert [h["step"] for h in written["history"]] == [h["step"] for h in record["history"]]
    assert json.loads((out / "manifest.json").read_text()) == {
        "study": json.loads(json.dumps(study_dict(study_from_dict(SMALL))))
    }
