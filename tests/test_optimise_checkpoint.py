"""The optimiser's checkpoint (JSON + .npz, no pickle) and its refusals, the progress rule
and the refusal of an objective with every weight zero; none of them compiles a solve."""

import hashlib
import json
import os
import pickle
import zipfile

import numpy as np
import pytest

from dctjax._cli import main
from dctjax.jobs._optimise_algorithm import (
    CHECKPOINT,
    CHECKPOINT_ARRAYS,
    LbfgsState,
    _save_checkpoint,
    read_checkpoint,
    stalled,
)
from dctjax.jobs._optimise_study import study_dict, study_from_dict, study_toml

STUDY = study_from_dict({"study": "baseline"})


class _Payload:
    """Pickled, it writes a marker file when unpickled: proof that a loader ran it."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _checkpoint(folder, n=5):
    """A small checkpoint of `STUDY` (two L-BFGS pairs) written by the optimiser's writer,
    with the study file beside it, as an interrupted run leaves them."""
    os.makedirs(folder, exist_ok=True)
    rng = np.random.default_rng(0)
    u = rng.normal(size=n)
    state = LbfgsState(
        ((rng.normal(size=n), rng.normal(size=n)),) * 2, u - 0.1, rng.normal(size=n), True
    )
    history = [{"step": 0, "objective": 2.0, "x": u.tolist(), "seconds": 1.5, "v": float("nan")}]
    ck = {
        "u": u,
        "state": state,
        "multipliers": {"shift_duration": np.zeros(()), "pressure_rate": np.ones(3)},
        "history": history,
        "step": 1,
        "seconds": 1.5,
        "u0": u + 0.2,
        "study": json.loads(json.dumps(study_dict(STUDY))),
    }
    _save_checkpoint(str(folder), ck)
    (folder / "study.toml").write_text(study_toml(STUDY))
    return ck


def test_checkpoint_is_json_and_npz_and_reads_back_exactly(tmp_path):
    ck = _checkpoint(tmp_path)
    meta, arrays = read_checkpoint(str(tmp_path), STUDY)
    assert meta["step"] == 1 and meta["history"][0]["x"] == ck["history"][0]["x"]
    assert meta["history"][0]["v"] is None  # strict JSON: a NaN is written as null
    np.testing.assert_array_equal(arrays["u"], ck["u"])
    np.testing.assert_array_equal(arrays["lbfgs.s"][1], ck["state"].pairs[1][0])
    with zipfile.ZipFile(tmp_path / CHECKPOINT_ARRAYS) as z:
        assert all(name.endswith(".npy") for name in z.namelist())
    # numpy refuses to unpickle anything from the .npz: every array is a plain number array
    with np.load(tmp_path / CHECKPOINT_ARRAYS, allow_pickle=False) as z:
        assert all(z[k].dtype.kind == "f" for k in z.files)


@pytest.mark.parametrize(
    "target", [CHECKPOINT, CHECKPOINT_ARRAYS, "checkpoint.pkl", "state.pickle", "inner npy"]
)
def test_a_pickle_payload_in_the_folder_runs_nothing_on_resume(tmp_path, capsys, target):
    """Wherever a pickle payload is placed (over either checkpoint file, under the old pickle
    name, under another name, or as an object array inside a .npz whose hash checkpoint.json
    is made to match), `--resume` runs nothing of it and, where it replaced a checkpoint file,
    refuses the folder with exit 2 naming the file and the option."""
    folder = tmp_path / "run"
    _checkpoint(folder)
    marker = tmp_path / "payload-ran"
    payload = pickle.dumps(_Payload(marker))
    if target == "inner npy":
        np.savez(folder / CHECKPOINT_ARRAYS, u=np.array([_Payload(marker)], dtype=object))
        meta = json.loads((folder / CHECKPOINT).read_text())
        meta["arrays_sha256"] = hashlib.sha256(
            (folder / CHECKPOINT_ARRAYS).read_bytes()
        ).hexdigest()
        (folder / CHECKPOINT).write_text(json.dumps(meta))
        named = CHECKPOINT_ARRAYS
    else:
        (folder / target).write_bytes(payload)
        named = target if target in (CHECKPOINT, CHECKPOINT_ARRAYS) else None
    if named is None:
        # a stray file is never read: the checkpoint itself still reads
        read_checkpoint(str(folder), STUDY)
    else:
        code = main(["optimise", "--resume", str(folder), "--no-progress"])
        err = capsys.readouterr().err
        assert code == 2, err
        assert named in err and "--resume" in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1
    assert not marker.exists()


@pytest.mark.parametrize(
    "damage, named, message",
    [
        ("truncate json", CHECKPOINT, "unreadable"),
        ("truncate npz", CHECKPOINT_ARRAYS, "not the one"),
        ("garbage json", CHECKPOINT, "unreadable"),
        ("foreign json", CHECKPOINT, "format is not"),
        ("other study", CHECKPOINT, "another study"),
        ("npz missing", CHECKPOINT_ARRAYS, "unreadable"),
        ("no checkpoint", CHECKPOINT, "no checkpoint.json"),
    ],
)
def test_a_damaged_or_foreign_checkpoint_is_exit_2_naming_the_file(
    tmp_path, capsys, damage, named, message
):
    folder = tmp_path / "run"
    _checkpoint(folder)
    js, npz = folder / CHECKPOINT, folder / CHECKPOINT_ARRAYS
    if damage == "truncate json":
        js.write_text(js.read_text()[:40])
    elif damage == "truncate npz":
        npz.write_bytes(npz.read_bytes()[:100])
    elif damage == "garbage json":
        js.write_bytes(os.urandom(300))
    elif damage == "foreign json":
        js.write_text(json.dumps({"format": "something else", "u": [1, 2]}))
    elif damage == "other study":
        meta = json.loads(js.read_text())
        meta["study"]["design"]["knots"] = 5
        js.write_text(json.dumps(meta))
    elif damage == "npz missing":
        npz.unlink()
    else:
        js.unlink()
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    assert main(["optimise", "--resume", str(folder), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert named in err and "--resume" in err and message in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before  # nothing changed


def test_an_objective_with_every_weight_zero_is_refused_naming_the_table():
    zero = {k: 0.0 for k in ("rms_jerk", "vdv", "torque_hole_area", "torque_hole_depth")}
    with pytest.raises(ValueError, match=r"\[objective\] every weight is 0"):
        study_from_dict({"objective": zero})
    study_from_dict({"objective": dict(zero, vdv=1.0)})  # one positive weight is enough


def _steps(objectives, violation=0.0):
    return [{"objective": f, "violation": violation, "clash": False} for f in objectives]


def test_progress_rule_fires_on_a_plateau_and_not_while_descending():
    # 0.1 % a step over a window of 10 is ~1 % in all: at the 1 % threshold's edge
    falling = _steps(2.0 * 0.95 ** np.arange(30))
    assert not stalled(falling, 10, 0.01, 1e-3)
    # a kinked plateau: the objective zig-zags within 0.2 % of its best for 10 steps
    plateau = _steps(list(2.0 * 0.9 ** np.arange(15)) + [0.41, 0.4105, 0.4101] * 4)
    assert stalled(plateau, 10, 0.01, 1e-3)
    # ... but never at an infeasible point, nor before 2 windows of steps
    assert not stalled(plateau[:-1] + _steps([0.41], violation=0.5), 10, 0.01, 1e-3)
    assert not stalled(plateau[:19], 10, 0.01, 1e-3)
    # infeasible steps before the window do not count as progress to beat
    mixed = _steps([0.1] * 10, violation=1.0) + _steps([0.5] * 12)
    assert stalled(mixed, 10, 0.01, 1e-3)
