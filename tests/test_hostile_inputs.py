"""Hostile and unlucky inputs: what a user may hand the package, and what it must do with it.

Each case asserts the exit status (or the exception), that the message names what the user
gave, that no traceback is printed, and that nothing the user had was changed (the files of
the folders involved are hashed before and after). Most cases fail before any solve; the few
that need one share a short compiled run.

The first part is the contract of the shared output module (`dctjax._output`) that every job
writes through: the marker, the atomic folders and the work folders of resumable jobs.
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np
import pytest

from dctjax import _output as output


def _tree(folder) -> dict[str, str]:
    """Every file under `folder` (hidden ones too) -> its SHA-256."""
    digest = {}
    for root, _, files in os.walk(folder):
        for name in files:
            path = os.path.join(root, name)
            with open(path, "rb") as f:
                digest[os.path.relpath(path, folder)] = hashlib.sha256(f.read()).hexdigest()
    return digest


# --- the marker ------------------------------------------------------------------------------


def test_marker_records_package_version_job_and_command(tmp_path):
    with output.recorded_command(["dctjax", "simulate", "--out", "x"]):
        with output.OutputFolder(str(tmp_path / "o"), "simulate") as folder:
            (tmp_path / "x").write_text("")  # the body may do anything
            open(os.path.join(folder.path, "a.txt"), "w").close()
    marker = json.loads((tmp_path / "o" / output.MARKER).read_text())
    assert marker["package"] == "dctjax" and marker["job"] == "simulate"
    assert marker["state"] == "complete" and marker["version"] == output.package_version()
    assert marker["command"] == ["dctjax", "simulate", "--out", "x"] and marker["utc"]
    assert output.read_marker(str(tmp_path / "o")) == marker


@pytest.mark.parametrize(
    "text",
    [
        "",
        "not json",
        "[]",
        '{"package": "other", "job": "simulate", "state": "complete"}',
        '{"package": "dctjax", "job": 3, "state": "complete"}',
        '{"package": "dctjax", "job": "simulate", "state": "done"}',
        '{"package": "dctjax", "job": "simulate", "state": "complete", "x": NaN}',
    ],
)
def test_a_bad_marker_makes_no_dctjax_output(tmp_path, text):
    (tmp_path / output.MARKER).write_text(text)
    (tmp_path / "metrics.json").write_text("{}\n")
    before = _tree(tmp_path)
    assert output.read_marker(str(tmp_path)) is None
    with pytest.raises(output.OutputError, match="not a dctjax output"):
        output.OutputFolder(str(tmp_path), "simulate")
    assert _tree(tmp_path) == before


def test_a_folder_of_the_users_files_named_like_outputs_is_refused(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "metrics.json").write_text('{"mine": true}\n')
    (out / "signals.csv").write_text("time\n0\n")
    before = _tree(out)
    with pytest.raises(output.OutputError) as e:
        output.OutputFolder(str(out), "simulate")
    assert str(out) in str(e.value) and "metrics.json" in str(e.value)
    assert _tree(out) == before and os.listdir(tmp_path) == ["mine"]


def test_another_jobs_output_is_not_replaced(tmp_path):
    with output.OutputFolder(str(tmp_path / "o"), "calibrate"):
        pass
    with pytest.raises(output.OutputError, match="output of dctjax calibrate, not of simulate"):
        output.OutputFolder(str(tmp_path / "o"), "simulate")


# --- atomic output folders -------------------------------------------------------------------


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_a_failed_run_leaves_the_earlier_output_byte_identical(tmp_path, exc):
    out = tmp_path / "o"
    with output.OutputFolder(str(out), "simulate") as folder:
        output.write_json(os.path.join(folder.path, "metrics.json"), {"run": 1})
    before = _tree(out)
    with pytest.raises(exc):
        with output.OutputFolder(str(out), "simulate") as folder:
            output.write_json(os.path.join(folder.path, "metrics.json"), {"run": 2})
            raise exc("interrupted")
    assert _tree(out) == before and os.listdir(tmp_path) == ["o"]
    with output.OutputFolder(str(out), "simulate") as folder:  # a good run replaces it
        output.write_json(os.path.join(folder.path, "metrics.json"), {"run": 3})
    assert json.loads((out / "metrics.json").read_text()) == {"run": 3}
    assert os.listdir(tmp_path) == ["o"]


def test_a_folder_that_appears_during_the_run_is_not_replaced(tmp_path):
    out = tmp_path / "o"
    with pytest.raises(output.OutputError, match="not a dctjax output"):
        with output.OutputFolder(str(out), "simulate"):
            out.mkdir()
            (out / "notes.txt").write_text("mine")
    assert os.listdir(out) == ["notes.txt"]
    assert sorted(os.listdir(tmp_path)) == ["o"]


def test_container_owns_only_its_entries(tmp_path):
    out = tmp_path / "studies"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with output.OutputContainer(str(out), "reproduce", ("a", "t.md")) as staging:
        output.write_text(os.path.join(staging.folder("a"), "x.txt"), "1")
        output.write_text(os.path.join(staging.path, "t.md"), "table")
    assert sorted(os.listdir(out)) == [output.MARKER, "a", "notes.txt", "t.md"]
    assert (out / "notes.txt").read_text() == "mine"
    before = _tree(out)
    with pytest.raises(KeyboardInterrupt):
        with output.OutputContainer(str(out), "reproduce", ("a", "t.md")) as staging:
            output.write_text(os.path.join(staging.path, "t.md"), "other")
            raise KeyboardInterrupt
    assert _tree(out) == before
    user = tmp_path / "user"
    user.mkdir()
    (user / "t.md").write_text("my table")
    with pytest.raises(output.OutputError, match="t.md"):
        output.OutputContainer(str(user), "reproduce", ("a", "t.md"))
    assert os.listdir(user) == ["t.md"]


# --- work folders of resumable jobs ---------------------------------------------------------


def test_work_folder_resumes_the_same_run_and_refuses_another(tmp_path):
    out = str(tmp_path / "run")
    work = output.WorkFolder(out, "montecarlo", {"n": 4, "seed": 1})
    assert not work.resumed and os.path.isdir(work.path) and not os.path.exists(out)
    output.save_npz(work.piece("chunks", "c0.npz"), {"x": np.arange(3.0)})
    again = output.WorkFolder(out, "montecarlo", {"n": 4, "seed": 1})
    assert again.resumed and again.path == work.path
    before = _tree(work.path)
    with pytest.raises(output.OutputError, match="differs in seed"):
        output.WorkFolder(out, "montecarlo", {"n": 4, "seed": 2})
    assert _tree(work.path) == before
    again.finish(lambda folder: output.write_text(os.path.join(folder, "done.txt"), "ok"))
    assert not os.path.exists(work.path)
    assert sorted(os.listdir(out)) == sorted([output.MARKER, output.MANIFEST, "done.txt"])
    assert output.WorkFolder(out, "montecarlo", {"n": 4, "seed": 1}).earlier_output_matches()


def test_a_damaged_manifest_is_refused_naming_it(tmp_path):
    out = str(tmp_path / "run")
    work = output.WorkFolder(out, "montecarlo", {"n": 4})
    manifest = os.path.join(work.path, output.MANIFEST)
    with open(manifest, "w") as f:
        f.write('{"n": 4')  # truncated
    with pytest.raises(output.DamagedFileError) as e:
        output.WorkFolder(out, "montecarlo", {"n": 4})
    assert manifest in str(e.value) and "--out" in str(e.value)


def test_a_foreign_work_folder_is_refused(tmp_path):
    (tmp_path / ".run.work").mkdir()
    (tmp_path / ".run.work" / "x").write_text("mine")
    with pytest.raises(output.OutputError, match="not a dctjax work folder"):
        output.WorkFolder(str(tmp_path / "run"), "montecarlo", {})
    assert os.listdir(tmp_path / ".run.work") == ["x"]


# --- readers that run no code ---------------------------------------------------------------


class _Payload:
    def __reduce__(self):
        return (os.system, ("touch PWNED",))


@pytest.mark.parametrize(
    "content",
    [b"", b"garbage", b"PK\x03\x04truncated", b"\x93NUMPY\x01\x00v\x00", "npy", "pickle"],
    ids=["empty", "garbage", "truncated-zip", "truncated-npy", "plain-npy", "pickled-object"],
)
def test_npz_reader_names_a_damaged_file_and_runs_nothing(tmp_path, monkeypatch, content):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "chunk.npz"
    if content == "pickle":
        np.savez(path, x=np.array([_Payload()], dtype=object))
    elif content == "npy":
        with open(path, "wb") as f:
            np.save(f, np.arange(3))
    else:
        path.write_bytes(content)
    with pytest.raises(output.DamagedFileError) as e:
        output.load_npz(str(path), "chunk 0")
    assert str(path) in str(e.value) and "chunk 0" in str(e.value)
    assert not (tmp_path / "PWNED").exists()


def test_npz_round_trip_and_object_arrays_refused(tmp_path):
    path = str(tmp_path / "a.npz")
    output.save_npz(path, {"x": np.arange(3.0), "k": np.arange(3)})
    back = output.load_npz(path)
    np.testing.assert_array_equal(back["x"], np.arange(3.0))
    assert back["k"].dtype == np.arange(3).dtype
    with pytest.raises(ValueError, match="dtype object"):
        output.save_npz(path, {"x": np.array([None], dtype=object)})


@pytest.mark.parametrize("text", ["", "{", '{"a": NaN}', "\xff"])
def test_json_reader_is_strict_and_names_the_file(tmp_path, text):
    path = tmp_path / "m.json"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(output.DamagedFileError, match="m.json"):
        output.read_json(str(path))


def test_csv_writer_formats_by_type(tmp_path):
    path = tmp_path / "t.csv"
    output.write_csv(
        str(path),
        {"i": np.arange(2), "x": np.array([0.1, 1e-20]), "s": ["a", "b"], "b": [True, False]},
        digits=6,
    )
    assert path.read_text().splitlines() == ["i,x,s,b", "0,0.1,a,1", "1,1e-20,b,0"]


def test_provenance_records_version_flags_and_inputs(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_test")
    record = output.provenance(experiments=["a.csv"])
    assert record["dctjax_version"] == output.package_version()
    assert record["xla_flags"] == "--xla_test" and record["experiments"] == ["a.csv"]
