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

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dctjax._simulate as simulate_module
from dctjax import Params, cruise_scenario, simulate, with_overrides
from dctjax import _output as output
from dctjax._cli import main
from dctjax.analysis._report import run_and_write
from dctjax.hybrid import SimulationError, Status
from dctjax.jobs import _montecarlo as mc
from dctjax.jobs._calibrate import calibrate
from dctjax.jobs._compare_friction import write_friction_bias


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


# --- the command line: a corpus of hostile inputs (no solve) --------------------------------

pytestmark = pytest.mark.xdist_group("short-cruise")  # the few solves share its compile

SHIFT_TOML = 'scenario = "clutch-shift"\nt_end = 0.8\nfit_window = [0.3, 0.8]\n'
GOOD_HEADER = "time [s],output_torque [N m]"


def _measurement(header=GOOD_HEADER, n=41):
    t = np.linspace(0.0, 0.8, n)
    cols = header.count(",")
    rows = "\n".join(",".join([f"{a:.6g}"] + [f"{200 + a:.6g}"] * cols) for a in t)
    return f"{header}\n{rows}\n"


def _files(tmp, spec):
    """Create the user's files: {relative path: text or bytes}."""
    for rel, content in spec.items():
        path = tmp / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)


def _marker(job, state="complete"):
    return json.dumps({"package": "dctjax", "job": job, "state": state, "version": "0"})


USER_OUTPUT = {"mine/metrics.json": '{"mine": true}\n', "mine/notes.txt": "my notes\n"}
EXPERIMENT = {"shift.toml": SHIFT_TOML, "m.csv": _measurement()}
EXP = "shift.toml:m.csv"
CAL = ["calibrate", "--experiment", EXP, "--fit", "K9", "--out", "cal"]

# (id, the user's files, argv, exit status, words of the message)
CLI_CASES = [
    # simulate
    (
        "simulate-out-is-a-file",
        {"f.txt": "x"},
        ["simulate", "--out", "f.txt"],
        2,
        ["--out f.txt", "not a folder"],
    ),
    (
        "simulate-out-users-metrics-json",
        USER_OUTPUT,
        ["simulate", "--out", "mine"],
        2,
        ["--out mine", "not a dctjax output", "metrics.json"],
    ),
    (
        "simulate-out-users-notes",
        {"mine/notes.txt": "x"},
        ["simulate", "--out", "mine"],
        2,
        ["not a dctjax output", "notes.txt"],
    ),
    (
        "simulate-out-other-jobs-output",
        {"o/.dctjax-output.json": _marker("calibrate"), "o/calibration.json": "{}"},
        ["simulate", "--out", "o"],
        2,
        ["output of dctjax calibrate, not of simulate"],
    ),
    (
        "simulate-out-unfinished-work-marker",
        {"o/.dctjax-output.json": _marker("simulate", "work"), "o/x": ""},
        ["simulate", "--out", "o"],
        2,
        ["(unfinished)"],
    ),
    (
        "simulate-out-garbage-marker",
        {"o/.dctjax-output.json": "\x00garbage", "o/metrics.json": "{}"},
        ["simulate", "--out", "o"],
        2,
        ["not a dctjax output"],
    ),
    (
        "simulate-out-marker-of-another-package",
        {
            "o/.dctjax-output.json": '{"package": "other", "job": "simulate", "state": "complete"}',
            "o/a": "",
        },
        ["simulate", "--out", "o"],
        2,
        ["not a dctjax output"],
    ),
    (
        "simulate-out-symlink-to-users-folder",
        {"mine/notes.txt": "x"},
        ["simulate", "--out", "link"],
        2,
        ["not a dctjax output"],
    ),
    (
        "simulate-config-missing",
        {},
        ["simulate", "--config", "none.toml", "--out", "o"],
        2,
        ["--config none.toml", "cannot read"],
    ),
    (
        "simulate-config-binary",
        {"c.toml": b"\xff\xfe\x00"},
        ["simulate", "--config", "c.toml", "--out", "o"],
        2,
        ["--config c.toml", "UTF-8"],
    ),
    (
        "simulate-config-syntax",
        {"c.toml": "K9 = = 3\n"},
        ["simulate", "--config", "c.toml", "--out", "o"],
        2,
        ["--config c.toml", "TOML syntax"],
    ),
    (
        "simulate-config-unknown-key",
        {"c.toml": "K99 = 3\n"},
        ["simulate", "--config", "c.toml", "--out", "o"],
        2,
        ["unknown parameter 'K99'"],
    ),
    (
        "simulate-config-parameter-set-number",
        {"c.toml": "parameter_set = 3\n"},
        ["simulate", "--config", "c.toml", "--out", "o"],
        2,
        ["parameter_set must be a string"],
    ),
    (
        "simulate-set-text",
        {},
        ["simulate", "--set", "K9=abc", "--out", "o"],
        2,
        ["K9", "expected a number"],
    ),
    ("simulate-set-nan", {}, ["simulate", "--set", "K9=nan", "--out", "o"], 2, ["K9"]),
    (
        "simulate-set-negative",
        {},
        ["simulate", "--set", "K9=-1", "--out", "o"],
        2,
        ["Driveline.K9", "> 0"],
    ),
    (
        "simulate-set-horizon",
        {},
        ["simulate", "--set", "t_end=1e9", "--out", "o"],
        2,
        ["t_end", "(0, 60]"],
    ),
    (
        "simulate-set-max-phases-0",
        {},
        ["simulate", "--set", "max_phases=0", "--out", "o"],
        2,
        ["max_phases", "[1, 100000]"],
    ),
    ("simulate-set-no-equals", {}, ["simulate", "--set", "K9", "--out", "o"], 2, ["K9"]),
    (
        "simulate-scenario-unknown",
        {},
        ["simulate", "--scenario", "nope", "--out", "o"],
        2,
        ["--scenario", "nope"],
    ),
    ("simulate-params-unknown", {}, ["simulate", "--params", "nope", "--out", "o"], 2, ["nope"]),
    (
        "simulate-friction-unknown",
        {},
        ["simulate", "--friction", "sticky", "--out", "o"],
        2,
        ["sticky"],
    ),
    (
        "simulate-rigid-unknown",
        {},
        ["simulate", "--rigid", "K99", "--out", "o"],
        2,
        ["--rigid", "K99"],
    ),
    (
        "simulate-reduce-above-negative",
        {},
        ["simulate", "--reduce-above-hz", "-5", "--out", "o"],
        2,
        ["--rigid/--reduce-above-hz"],
    ),
    (
        "simulate-model-unknown",
        {},
        ["simulate", "--model", "tiny", "--out", "o"],
        2,
        ["--model", "tiny"],
    ),
    (
        "simulate-out-current-folder",
        {"metrics.json": "{}"},
        ["simulate", "--out", "."],
        2,
        ["current folder"],
    ),
    # reproduce and demo
    (
        "reproduce-out-is-a-file",
        {"f.txt": "x"},
        ["reproduce", "--out", "f.txt"],
        2,
        ["not a folder"],
    ),
    (
        "reproduce-users-comparison-md",
        {"r/comparison.md": "my table"},
        ["reproduce", "--out", "r"],
        2,
        ["comparison.md", "not a dctjax reproduce output"],
    ),
    (
        "reproduce-users-study-folder",
        {"r/baseline/data.csv": "1"},
        ["reproduce", "--out", "r"],
        2,
        ["baseline"],
    ),
    (
        "reproduce-into-a-simulate-output",
        {"r/.dctjax-output.json": _marker("simulate"), "r/metrics.json": "{}"},
        ["reproduce", "--out", "r"],
        2,
        ["output of dctjax simulate, not of reproduce"],
    ),
    ("demo-out-is-a-file", {"f.txt": "x"}, ["demo", "--out", "f.txt"], 2, ["not a folder"]),
    (
        "demo-users-cruise-folder",
        {"d/cruise/notes.txt": "x"},
        ["demo", "--out", "d"],
        2,
        ["cruise", "not a dctjax output"],
    ),
    # montecarlo
    *[
        (f"montecarlo-{name}", {}, ["montecarlo", "--out", "mc", "--no-progress", *argv], 2, words)
        for name, argv, words in [
            ("n-0", ["--n", "0"], ["n: allowed an integer 1 to"]),
            ("n-negative", ["--n", "-5"], ["n: allowed"]),
            ("chunk-0", ["--chunk", "0"], ["chunk size"]),
            ("seed-negative", ["--seed", "-1"], ["seed: allowed"]),
            ("sampler", ["--sampler", "halton"], ["sampler: allowed", "halton"]),
            ("horizon", ["--horizon", "later"], ["horizon: allowed", "later"]),
            ("study-unknown", ["--study", "nope"], ["study: allowed names"]),
            ("study-not-a-synchroniser-study", ["--study", "cruise"], ["study: allowed names"]),
            ("vary-no-equals", ["--vary", "K9"], ["--vary expects name=distribution"]),
            ("vary-one-number", ["--vary", "K9=normal(1)"], ["--vary K9", "two numbers"]),
            ("vary-negative-std", ["--vary", "K9=normal(1, -1)"], ["--vary K9", "std > 0"]),
            ("vary-unknown-law", ["--vary", "K9=cauchy(1, 2)"], ["--vary K9", "expected one of"]),
            ("vary-a-setting", ["--vary", "t_end=uniform(0.5, 0.6)"], ["static setting"]),
            ("vary-outside-range", ["--vary", "K9=uniform(-1, 1)"], ["outside", "allowed range"]),
            ("vary-unknown-name", ["--vary", "K99=uniform(0, 1)"], ["unknown parameter"]),
            ("params-unknown", ["--params", "nope"], ["nope"]),
        ]
    ],
    (
        "montecarlo-out-users-folder",
        USER_OUTPUT,
        ["montecarlo", "--out", "mine", "--n", "4", "--no-progress"],
        2,
        ["--out mine", "not a dctjax output"],
    ),
    (
        "montecarlo-users-work-folder-name",
        {".mc.work/notes.txt": "mine"},
        ["montecarlo", "--out", "mc", "--n", "4", "--no-progress"],
        2,
        ["not a dctjax work folder"],
    ),
    (
        "montecarlo-work-folder-of-another-job",
        {".mc.work/.dctjax-output.json": _marker("optimise", "work")},
        ["montecarlo", "--out", "mc", "--n", "4", "--no-progress"],
        2,
        ["work folder of dctjax optimise"],
    ),
    (
        "montecarlo-damaged-manifest",
        {
            ".mc.work/.dctjax-output.json": _marker("montecarlo", "work"),
            ".mc.work/manifest.json": '{"kind": "dctjax monte',
        },
        ["montecarlo", "--out", "mc", "--n", "4", "--no-progress"],
        2,
        ["manifest.json", "cannot be read"],
    ),
    (
        "montecarlo-missing-manifest",
        {".mc.work/.dctjax-output.json": _marker("montecarlo", "work")},
        ["montecarlo", "--out", "mc", "--n", "4", "--no-progress"],
        2,
        ["manifest.json is missing"],
    ),
    (
        "montecarlo-another-runs-work-folder",
        {
            ".mc.work/.dctjax-output.json": _marker("montecarlo", "work"),
            ".mc.work/manifest.json": '{"n": 5}',
        },
        ["montecarlo", "--out", "mc", "--n", "4", "--no-progress"],
        2,
        ["unfinished different montecarlo run", "differs in"],
    ),
    (
        "montecarlo-out-is-a-file",
        {"f.txt": "x"},
        ["montecarlo", "--out", "f.txt", "--n", "4", "--no-progress"],
        2,
        ["not a folder"],
    ),
    # calibrate
    (
        "calibrate-experiment-no-colon",
        EXPERIMENT,
        ["calibrate", "--experiment", "shift.toml", "--fit", "K9", "--out", "cal"],
        2,
        ["expected SCENARIO.toml:MEASURED"],
    ),
    (
        "calibrate-measurement-missing",
        {"shift.toml": SHIFT_TOML},
        ["calibrate", "--experiment", "shift.toml:none.csv", "--fit", "K9", "--out", "cal"],
        2,
        ["none.csv", "cannot read"],
    ),
    (
        "calibrate-scenario-syntax",
        {"shift.toml": "scenario = = 1", "m.csv": _measurement()},
        CAL,
        2,
        ["--experiment shift.toml", "TOML syntax"],
    ),
    (
        "calibrate-scenario-missing",
        {"m.csv": _measurement()},
        CAL,
        2,
        ["--experiment shift.toml", "cannot read"],
    ),
    (
        "calibrate-scenario-unknown",
        {"shift.toml": 'scenario = "nope"\n', "m.csv": _measurement()},
        CAL,
        2,
        ["scenario = must name one of"],
    ),
    (
        "calibrate-duplicate-column",
        {"shift.toml": SHIFT_TOML, "m.csv": _measurement(GOOD_HEADER + ",output_torque [N m]")},
        CAL,
        2,
        ["m.csv", "'output_torque' in columns 2, 3"],
    ),
    (
        "calibrate-bad-header",
        {"shift.toml": SHIFT_TOML, "m.csv": _measurement("time,torque")},
        CAL,
        2,
        ["m.csv", "is not 'NAME [UNIT]'"],
    ),
    (
        "calibrate-empty-measurement",
        {"shift.toml": SHIFT_TOML, "m.csv": ""},
        CAL,
        2,
        ["m.csv: empty file"],
    ),
    (
        "calibrate-binary-measurement",
        {"shift.toml": SHIFT_TOML, "m.csv": b"\xff\xfe\x00\x01"},
        CAL,
        2,
        ["m.csv", "UTF-8"],
    ),
    (
        "calibrate-text-cell",
        {"shift.toml": SHIFT_TOML, "m.csv": GOOD_HEADER + "\n0,1\n0.5,abc\n0.8,2\n"},
        CAL,
        2,
        ["m.csv", "'abc' is not a number"],
    ),
    (
        "calibrate-fit-a-setting",
        EXPERIMENT,
        ["calibrate", "--experiment", EXP, "--fit", "max_phases", "--out", "cal"],
        2,
        ["--fit max_phases", "is a setting"],
    ),
    (
        "calibrate-fit-unknown",
        EXPERIMENT,
        ["calibrate", "--experiment", EXP, "--fit", "K99", "--out", "cal"],
        2,
        ["unknown parameter 'K99'"],
    ),
    (
        "calibrate-fit-empty-bounds",
        EXPERIMENT,
        ["calibrate", "--experiment", EXP, "--fit", "K9:bounded:1:1", "--out", "cal"],
        2,
        ["LO < HI"],
    ),
    (
        "calibrate-fit-twice",
        EXPERIMENT,
        ["calibrate", "--experiment", EXP, "--fit", "K9", "--fit", "driveline.K9", "--out", "cal"],
        2,
        ["fitted twice"],
    ),
    (
        "calibrate-tie-to-unfitted",
        EXPERIMENT,
        ["calibrate", "--experiment", EXP, "--fit", "K9", "--tie", "K11=K10", "--out", "cal"],
        2,
        ["K10 is not fitted"],
    ),
    ("calibrate-noise-no-value", EXPERIMENT, [*CAL, "--noise", "x"], 2, ["expected CHANNEL=SIGMA"]),
    (
        "calibrate-noise-unmeasured",
        EXPERIMENT,
        [*CAL, "--noise", "theta1_dot=1"],
        2,
        ["--noise theta1_dot", "no experiment measures"],
    ),
    (
        "calibrate-channel-twice",
        EXPERIMENT,
        [*CAL, "--channels", "output_torque,output_torque"],
        2,
        ["asked for twice"],
    ),
    (
        "calibrate-out-users-folder",
        {**EXPERIMENT, **USER_OUTPUT},
        ["calibrate", "--experiment", EXP, "--fit", "K9", "--out", "mine"],
        2,
        ["--out mine", "not a dctjax output"],
    ),
    # compare-friction
    (
        "compare-friction-scales-text",
        {},
        ["compare-friction", "--out", "cf", "--scales", "abc"],
        2,
        ["--scales", "abc"],
    ),
    (
        "compare-friction-scale-negative",
        {},
        ["compare-friction", "--out", "cf", "--scales", "-1"],
        2,
        ["--scales/--static-width"],
    ),
    (
        "compare-friction-scenario-unknown",
        {},
        ["compare-friction", "--out", "cf", "--scenarios", "nope"],
        2,
        ["--scenarios", "nope"],
    ),
    (
        "compare-friction-out-users-folder",
        USER_OUTPUT,
        ["compare-friction", "--out", "mine"],
        2,
        ["--out mine", "not a dctjax output"],
    ),
    # optimise (the checks before its study is read)
    ("optimise-no-folder", {}, ["optimise"], 2, ["give --out DIR"]),
    (
        "optimise-resume-and-out-differ",
        {},
        ["optimise", "--resume", "a", "--out", "b"],
        2,
        ["--resume a", "--out b"],
    ),
    ("optimise-steps-negative", {}, ["optimise", "--out", "o", "--steps", "-1"], 2, ["--steps"]),
    ("optimise-verify-negative", {}, ["optimise", "--out", "o", "--verify", "-1"], 2, ["--verify"]),
    (
        "optimise-config-missing",
        {},
        ["optimise", "--config", "none.toml", "--out", "o"],
        2,
        ["none.toml"],
    ),
    (
        "optimise-config-syntax",
        {"s.toml": "study = = 1"},
        ["optimise", "--config", "s.toml", "--out", "o"],
        2,
        ["s.toml", "TOML"],
    ),
]


@pytest.fixture
def no_solve(monkeypatch):
    """Fail if a solve starts: these inputs must be refused before any."""

    def refuse(*args, **kwargs):
        raise AssertionError("a solve started before the input was refused")

    monkeypatch.setattr(simulate_module, "_simulate", refuse)
    monkeypatch.setattr(mc, "run_batch", refuse)
    monkeypatch.setattr(mc, "prefix_start", refuse)


@pytest.mark.parametrize(
    "files, argv, status, words", [c[1:] for c in CLI_CASES], ids=[c[0] for c in CLI_CASES]
)
def test_cli_refuses_and_changes_nothing(
    tmp_path, monkeypatch, capsys, no_solve, files, argv, status, words
):
    _files(tmp_path, files)
    if "link" in argv:
        os.symlink(tmp_path / "mine", tmp_path / "link")
    monkeypatch.chdir(tmp_path)
    before = _tree(tmp_path)
    listing = sorted(os.listdir(tmp_path))
    assert main(argv) == status
    captured = capsys.readouterr()
    err = captured.err
    assert "Traceback" not in err + captured.out
    assert err.startswith("error: ") and err.count("\n") == 1, err  # one line
    for word in words:
        assert word in err, (word, err)
    assert _tree(tmp_path) == before  # nothing the user had was changed
    assert sorted(os.listdir(tmp_path)) == listing  # and nothing was left behind


def test_the_corpus_is_large_and_covers_every_command():
    commands = {c[2][0] if c[2] else "" for c in CLI_CASES}
    assert {"simulate", "reproduce", "montecarlo", "calibrate", "compare-friction"} <= commands
    assert "optimise" in commands and len(CLI_CASES) >= 60


# --- interrupted and failing runs: the earlier output is kept -------------------------------

SHORT = ["--scenario", "cruise", "--set", "t_end=0.05"]  # test_bad_input's compiled structure
EARLIER = {"metrics.json": '{"earlier": true}\n', "signals.csv": "time\n0\n"}


def _earlier_output(folder, job):
    folder.mkdir()
    for name, text in EARLIER.items():
        (folder / name).write_text(text)
    (folder / output.MARKER).write_text(_marker(job))


def _interrupt(*args, **kwargs):
    raise KeyboardInterrupt


@pytest.mark.parametrize(
    "argv, job",
    [
        (["simulate", *SHORT, "--out", "o"], "simulate"),
        (["montecarlo", "--n", "4", "--chunk", "4", "--no-progress", "--out", "o"], "montecarlo"),
        (["calibrate", "--experiment", EXP, "--fit", "K9", "--out", "o"], "calibrate"),
        (["compare-friction", "--scenarios", "cruise", "--out", "o"], "compare-friction"),
        (["reproduce", "--out", "o"], "reproduce"),
    ],
    ids=lambda v: v if isinstance(v, str) else v[0],
)
def test_ctrl_c_is_one_line_status_130_and_keeps_the_earlier_output(
    tmp_path, monkeypatch, capsys, argv, job
):
    _files(tmp_path, EXPERIMENT)
    _earlier_output(tmp_path / "o", job)
    monkeypatch.setattr(simulate_module, "_simulate", _interrupt)
    monkeypatch.setattr(mc, "prefix_start", _interrupt)
    monkeypatch.chdir(tmp_path)
    before = _tree(tmp_path / "o")
    assert main(argv) == 130
    captured = capsys.readouterr()
    assert captured.err.startswith("interrupted") and captured.err.count("\n") == 1
    assert "Traceback" not in captured.err
    assert _tree(tmp_path / "o") == before
    # Nothing partial is left: only a resumable job's work folder may stay.
    left = set(os.listdir(tmp_path)) - {"o", *EXPERIMENT}
    assert left <= ({".o.work"} if job == "montecarlo" else set()), left


OVERFLOW = ["--set", "K9=1e300"]  # in K9's range (> 0); the state overflows in the first step


def test_a_run_that_does_not_finish_keeps_the_earlier_output(tmp_path, monkeypatch, capsys):
    """A real failure (no stand-in for the solver): exit 1, the reason on one line, and the
    earlier output byte-identical; into a new folder the failed run's record is written."""
    _earlier_output(tmp_path / "o", "simulate")
    monkeypatch.chdir(tmp_path)
    before = _tree(tmp_path / "o")
    assert main(["simulate", *SHORT, *OVERFLOW, "--out", "o"]) == 1
    err = capsys.readouterr().err
    assert "did not finish" in err and "non-finite" in err and "keeps its earlier output" in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert _tree(tmp_path / "o") == before and sorted(os.listdir(tmp_path)) == ["o"]
    assert main(["simulate", *SHORT, *OVERFLOW, "--out", "new"]) == 1
    assert "holds the run up to there" in capsys.readouterr().err
    record = json.loads((tmp_path / "new" / "metrics.json").read_text())
    assert "non-finite" in record["status"]
    assert output.read_marker(str(tmp_path / "new"))["job"] == "simulate"


def test_simulation_error_names_the_scenario():

    params, scenario = with_overrides(
        Params(), cruise_scenario(), {"t_end": 0.05, "K9": 1e300, "name": "my-run"}
    )
    with pytest.raises(SimulationError) as e:
        simulate(scenario, params)
    assert "simulation of 'my-run' failed" in str(e.value) and "non-finite" in str(e.value)
    assert e.value.t == 0.0


def test_the_phase_budget_is_named_as_the_user_sets_it():

    assert "max_phases" in simulate_module._describe(Status.out_of_phases)
    assert "n_phases" in simulate_module._describe(Status.out_of_phases, config_given=True)


@pytest.mark.slow  # a reverse-mode compile of the solve: minutes on two cores
def test_a_failing_run_under_grad_raises_simulation_error():
    """Under `jax.grad` the status is concrete but the stop time is traced: the failure is a
    `SimulationError` naming the scenario, not a tracer error from inside its message."""
    params, scenario = with_overrides(Params(), cruise_scenario(), {"t_end": 0.05})

    def final_speed(k9):
        p = eqx.tree_at(lambda m: m.driveline.K9, params, k9)
        return simulate(scenario, p).omega[-1, 0]

    with pytest.raises(SimulationError, match="simulation of 'cruise' failed"):
        jax.grad(final_speed)(jnp.asarray(1e300))


# --- the Python API: hostile inputs to the jobs (no solve) ----------------------------------


def test_api_jobs_refuse_a_users_folder_and_change_nothing(tmp_path, no_solve):

    _files(tmp_path, {**USER_OUTPUT, **EXPERIMENT})
    before = _tree(tmp_path)
    mine = str(tmp_path / "mine")
    with pytest.raises(output.OutputError, match="not a dctjax output"):
        run_and_write(cruise_scenario(), Params(), mine)
    with pytest.raises(output.OutputError, match="not a dctjax output"):
        mc.monte_carlo("baseline", 4, out=mine, progress=False)
    exp = (str(tmp_path / "shift.toml"), str(tmp_path / "m.csv"))
    with pytest.raises(output.OutputError, match="not a dctjax output"):
        calibrate([exp], ["K9"], out=mine, progress=False)
    with pytest.raises(output.OutputError, match="not a dctjax output"):
        write_friction_bias({}, mine)
    assert _tree(tmp_path) == before
