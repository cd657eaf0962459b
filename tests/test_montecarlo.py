"""Monte-Carlo over the chamfer alignment: sampling, chunking, resume, sharding, outputs.

The batch tests share one short study (the synchroniser from 0.1 s, engagement horizon to
0.3 s) and one chunk shape (8 samples), so they compile once; the multi-device and
multi-process runs start their own processes and are in the slow set.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import re
import socket
import subprocess
import sys
import textwrap

import equinox as eqx
import numpy as np
import pytest

from dctjax._cli import main
from dctjax._output import MARKER, DamagedFileError, OutputError, work_path
from dctjax._simulate import SCENARIOS, simulate, synchroniser_study
from dctjax.analysis._metrics import manoeuvre_metrics
from dctjax.dct._params import Params
from dctjax.hybrid import BATCH_CONFIG
from dctjax.jobs import _montecarlo as mc
from dctjax.jobs._montecarlo_manoeuvre import METRICS, manoeuvre_monte_carlo

N, CHUNK = 16, 8
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _study():
    return synchroniser_study("short", t_sync=0.1)


# The slow tests that read the `run16` fixture run on one worker, one after the other, so the
# fixture's batch is solved once for all of them, not once per worker they land on.
RUN16_GROUP = pytest.mark.xdist_group("montecarlo-run16")


@pytest.fixture(scope="module")
def run16(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("mc") / "run")
    return mc.monte_carlo(_study(), N, seed=3, chunk_size=CHUNK, out=out, progress=False)


SOLVER_RTOL, SOLVER_ATOL = 1e-5, 1e-7
"""Agreement of runs whose compiled programs differ (sharded, a single run against a batch, a
warm start against a cold one): the solver's accuracy, not round-off. Measured: 1.6e-8 s in the
speed-synchronisation time sharded over 2 devices, 2.6e-8 s in the ring unblocking of a single
run (rtol, atol 1e-8)."""

SOLVER_ATOL_MM = 1e3 * float(BATCH_CONFIG.atol)
"""The same for the lengths in mm (the sleeve's back-travel): the solver's absolute tolerance
on the sleeve position (m), in mm. Measured: 4.0e-7 mm between a warm and a cold start."""


def _atol(column, atol):
    return max(atol, SOLVER_ATOL_MM) if atol and column.endswith("_mm") else atol


def _same(a, b, rtol=0.0, atol=0.0):
    """Every column of `a` equals `b`'s to `rtol` and `atol` (in the column's unit; lengths in mm
    at least to `SOLVER_ATOL_MM` when `atol` is not zero)."""
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=rtol, atol=_atol(k, atol), err_msg=k)


# --- no compile ---------------------------------------------------------------------------


@pytest.mark.parametrize("sampler", mc.SAMPLERS)
def test_uniforms_are_reproducible_and_cover_the_cube(sampler):
    u = mc.uniforms(256, 3, seed=5, sampler=sampler)
    assert u.shape == (256, 3) and np.all((u >= 0) & (u < 1))
    np.testing.assert_array_equal(u, mc.uniforms(256, 3, seed=5, sampler=sampler))
    assert not np.array_equal(u, mc.uniforms(256, 3, seed=6, sampler=sampler))
    # Every eighth of each axis is hit about 32 times (low discrepancy: within ~20 %).
    counts = np.stack([np.bincount((u[:, j] * 8).astype(int), minlength=8) for j in range(3)])
    assert counts.min() >= (25 if sampler != "random" else 15)


def test_distributions_parse_and_sample():
    d = mc.parse_distribution("normal(0.12, 0.01)")
    assert isinstance(d, mc.Normal) and d.text() == "normal(0.12, 0.01)"
    x = d.ppf(mc.uniforms(4096, 1, 0, "sobol")[:, 0])
    assert abs(x.mean() - 0.12) < 1e-4 and abs(x.std() - 0.01) < 2e-4
    u = mc.parse_distribution(" uniform(1,3) ")
    np.testing.assert_allclose(u.ppf(np.array([0.0, 0.5])), [1.0, 2.0])
    for bad in ("normal(0.1)", "gauss(0, 1)", "uniform(2, 1)", "normal(0, -1)", "uniform(a,b)"):
        with pytest.raises(ValueError):
            mc.parse_distribution(bad)


def test_wilson_interval():
    lo, hi = mc.wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-4)
    lo, hi = mc.wilson_interval(10, 20)
    assert lo == pytest.approx(0.2993, abs=1e-4) and hi == pytest.approx(0.7007, abs=1e-4)


def test_alignment_default_covers_one_pitch():
    from dctjax.dct._params import Params

    inputs = mc.resolve_inputs(Params(), _study(), {"cone_friction": "uniform(0.11, 0.13)"})
    assert [i.name for i in inputs] == ["chamfer_alignment", "synchroniser.cone_friction"]
    x = mc.draw(inputs, 64, 0, "sobol", mc.sy.pitch(Params().synchroniser))
    pitch = 2 * np.pi / 40
    assert np.all(np.abs(x[:, 0]) <= pitch / 2) and np.ptp(x[:, 0]) > 0.9 * pitch
    assert np.all((x[:, 1] >= 0.11) & (x[:, 1] < 0.13))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--n", "0"], "n: allowed an integer 1"),
        (["--study", "cruise"], "study: allowed names"),
        (["--vary", "K9"], "--vary expects name=distribution"),
        (["--vary", "cone_friction=normal(0.12)"], "expected two numbers"),
        (["--vary", "cone_friction=normal(0.12, 0.5)"], "outside the allowed range"),
        (["--vary", "cone_friction=uniform(0.1, 0.2)"], "not a valid model"),
        (["--vary", "t_end=uniform(0.5, 0.6)"], "static setting"),
        (["--vary", "no_such=uniform(0, 1)"], "unknown parameter"),
        (["--horizon", "later"], "horizon: allowed"),
        (["--sampler", "halton"], "sampler: allowed"),
        (["--chunk", "0"], "chunk size"),
    ],
)
def test_bad_input_is_exit_2_with_a_message(argv, message, tmp_path, capsys):
    out = tmp_path / "mc"
    assert main(["montecarlo", "--out", str(out), "--no-progress", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists()  # refused before anything was written


def test_a_folder_of_something_else_is_refused(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["montecarlo", "--out", str(tmp_path), "--n", "4", "--no-progress"]) == 2
    assert "not a dctjax output" in capsys.readouterr().err
    assert os.listdir(tmp_path) == ["notes.txt"]


# --- one compiled chunk shape -------------------------------------------------------------


def test_run_has_no_nan_and_writes_its_outputs(run16):
    t = run16.table
    assert run16.complete and len(t["sample"]) == N
    np.testing.assert_array_equal(t["sample"], np.arange(N))
    assert np.all(t["status"] == 0)
    for k in mc.METRICS:
        assert np.all(np.isfinite(t[k])), k  # every lane locked: every metric is defined
    assert set(np.unique(t["contact_flank"])) <= {-1.0, 0.0, 1.0}
    out = run16.out
    for name in (
        "samples.csv",
        "summary.json",
        "manifest.json",
        "engagement_distribution.png",
        "times_vs_alignment.png",
        "outcome_vs_alignment.png",
    ):
        assert os.path.isfile(os.path.join(out, name)), name
    assert sorted(os.listdir(os.path.join(out, "chunks"))) == ["chunk_00000.npz", "chunk_00001.npz"]
    with open(os.path.join(out, "summary.json")) as f:
        s = json.loads(f.read(), parse_constant=lambda c: pytest.fail(f"non-strict {c}"))
    assert s["n"] == N and s["solver_ok"] == N
    p = s["probabilities"]
    assert sum(p[o.value]["count"] for o in mc.OUTCOMES) == N
    for v in p.values():
        assert v["ci95"][0] <= v["p"] <= v["ci95"][1]
    e = s["metrics"]["sync_engagement_s"]
    assert e["q05"] <= e["q50"] <= e["q95"] and 0.08 < e["mean"] < 0.2
    with open(os.path.join(out, "samples.csv")) as f:
        header = f.readline().strip().split(",")
        rows = f.readlines()
    assert header[:2] == ["sample", "chamfer_alignment"] and len(rows) == N
    assert set(header) >= set(mc.METRICS)


def test_non_finite_count_counts_each_metric_value_and_not_the_inputs(run16):
    """The count the run reports (summary.json, the CLI, the benchmark) is computed from the
    table's metric columns: 0 on the run, and each value made non-finite in a copy counts."""
    t = run16.table
    assert mc.non_finite_counts(t) == {
        "total": 0,
        "samples": 0,
        "by_metric": {k: 0 for k in mc.METRICS},
    }
    with open(os.path.join(run16.out, "summary.json")) as f:
        assert json.load(f)["non_finite"]["total"] == 0
    bad = {k: np.array(v, copy=True) for k, v in t.items()}
    bad["sync_engagement_s"][5] = np.nan
    c = mc.non_finite_counts(bad)
    assert c["total"] == 1 and c["samples"] == 1 and c["by_metric"]["sync_engagement_s"] == 1
    bad["sync_lock_impulse_Nms"][5] = np.inf  # the same sample: 2 values, 1 sample
    bad["indexing_s"][11] = -np.inf
    c = mc.non_finite_counts(bad)
    assert (c["total"], c["samples"]) == (3, 2)
    bad["chamfer_alignment"][0] = np.nan  # an input, not a metric
    assert mc.non_finite_counts(bad)["total"] == 3
    assert mc.summarise(bad)["non_finite"]["total"] == 3


def test_cli_prints_the_non_finite_count(run16, tmp_path, monkeypatch, capsys):
    """The command prints the summary's count (here of a table with one NaN put in: the
    run itself is the one of the fixture, not solved again)."""
    bad = {k: np.array(v, copy=True) for k, v in run16.table.items()}
    bad["interlock_relative_speed_radps"][3] = np.nan
    monkeypatch.setattr(
        mc,
        "monte_carlo",
        lambda *a, **k: mc.MonteCarloResult(bad, mc.summarise(bad), True, str(tmp_path)),
    )
    assert main(["montecarlo", "--out", str(tmp_path / "x"), "--no-progress"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["non_finite_metric_values"] == 1
    assert printed["samples_with_non_finite_metrics"] == 1


def test_parquet_table_round_trips(run16):
    """samples.parquet holds the same columns, in the same order, as samples.csv, with the
    in-memory table's values (float64 exactly; outcome and flank as the CSV's text)."""
    import pyarrow.parquet as pq

    table = pq.read_table(os.path.join(run16.out, "samples.parquet"))
    with open(os.path.join(run16.out, "samples.csv")) as f:
        header = f.readline().strip().split(",")
        rows = [line.rstrip("\n").split(",") for line in f]
    assert table.column_names == header == list(run16.table)
    assert table.num_rows == len(rows) == N
    for j, k in enumerate(header):
        col = table.column(k).to_numpy(zero_copy_only=False)
        csv_col = [r[j] for r in rows]
        if k == "outcome":
            expected = [mc.OUTCOMES[int(c)].value for c in run16.table[k]]
            assert list(col) == csv_col == expected
        elif k == "contact_flank":
            expected = [mc.FLANKS[float(c)] for c in run16.table[k]]
            assert list(col) == csv_col == expected
        else:
            np.testing.assert_array_equal(col, run16.table[k], err_msg=k)
            assert col.dtype == run16.table[k].dtype, k
            np.testing.assert_allclose(np.array(csv_col, float), col, rtol=1e-11, atol=0, err_msg=k)


def test_same_seed_same_samples_and_results(run16):
    again = mc.monte_carlo(_study(), N, seed=3, chunk_size=CHUNK, progress=False)
    _same(run16.table, again.table)
    other = mc.uniforms(N, 1, 4)
    assert not np.allclose(other, mc.uniforms(N, 1, 3))


def _interrupted_after_chunk_0(out):
    def interrupt(k, n_chunks):
        if k == 0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        mc.monte_carlo(
            _study(), N, seed=3, chunk_size=CHUNK, out=out, progress=False, on_chunk=interrupt
        )


def test_resume_after_an_interrupted_run(run16, tmp_path):
    """An interrupted run leaves its chunks in the work folder and no output; a rerun takes
    them up; another run is refused while the work folder is there; the finished output
    replaces the earlier one and the work folder is removed."""
    out = str(tmp_path / "run")
    _interrupted_after_chunk_0(out)
    work = work_path(out)
    assert not os.path.exists(out)  # no partial output
    assert os.listdir(os.path.join(work, "chunks")) == ["chunk_00000.npz"]
    before = _tree(work)
    # The same folder with another seed is another run: refused, nothing changed.
    with pytest.raises(OutputError, match="different montecarlo run"):
        mc.monte_carlo(_study(), N, seed=4, chunk_size=CHUNK, out=out, progress=False)
    assert _tree(work) == before
    done = []
    resumed = mc.monte_carlo(
        _study(),
        N,
        seed=3,
        chunk_size=CHUNK,
        out=out,
        progress=False,
        on_chunk=lambda k, n: done.append(k),
    )
    assert done == [1]  # chunk 0 was taken from the work folder
    _same(run16.table, resumed.table)
    assert not os.path.exists(work) and os.path.isfile(os.path.join(out, MARKER))
    assert resumed.summary["provenance"]["dctjax_version"]
    # A rerun of the finished run reads its chunks from the output: nothing is solved.
    done.clear()
    again = mc.monte_carlo(
        _study(),
        N,
        seed=3,
        chunk_size=CHUNK,
        out=out,
        progress=False,
        on_chunk=lambda k, n: done.append(k),
    )
    assert done == [] and not os.path.exists(work)
    _same(run16.table, again.table)


def _tree(folder):
    return {
        os.path.relpath(os.path.join(r, f), folder): pathlib.Path(r, f).read_bytes()
        for r, _, files in os.walk(folder)
        for f in files
    }


@pytest.mark.parametrize(
    "damage", ["truncated", "other-samples"]
)  # (empty and garbage files: test_hostile_inputs, on the reader)
def test_resume_with_a_damaged_chunk_recomputes_it(run16, tmp_path, damage):
    """A chunk that cannot be read (empty, garbage, truncated) or holds other samples is
    computed again: the resumed run finishes with the samples of an uninterrupted one."""
    out = str(tmp_path / "run")
    _interrupted_after_chunk_0(out)
    chunk = os.path.join(work_path(out), "chunks", "chunk_00000.npz")
    if damage == "truncated":
        with open(chunk, "rb") as f:
            data = f.read()
        with open(chunk, "wb") as f:
            f.write(data[: len(data) // 2])
    elif damage == "other-samples":
        np.savez(chunk, sample=np.arange(100, 100 + CHUNK))
    else:
        with open(chunk, "wb") as f:
            f.write(damage)
    with pytest.raises(DamagedFileError):
        mc._load_chunk(chunk, np.arange(CHUNK), ["sample"] + list(mc.METRICS))
    done = []
    with pytest.warns(UserWarning, match="chunk_00000.npz"):
        resumed = mc.monte_carlo(
            _study(),
            N,
            seed=3,
            chunk_size=CHUNK,
            out=out,
            progress=False,
            on_chunk=lambda k, n: done.append(k),
        )
    assert done == [0, 1]
    _same(run16.table, resumed.table)


def test_split_by_process_index_and_merge(run16, tmp_path):
    """The file-based split: process i of 2 takes every other chunk; the merge finds all."""
    out = str(tmp_path / "run")
    first = mc.monte_carlo(
        _study(),
        N,
        seed=3,
        chunk_size=CHUNK,
        out=out,
        progress=False,
        process_index=1,
        process_count=2,
        figures=False,
    )
    assert not first.complete and list(first.table["sample"]) == list(range(8, 16))
    merged = mc.monte_carlo(
        _study(),
        N,
        seed=3,
        chunk_size=CHUNK,
        out=out,
        progress=False,
        process_index=0,
        process_count=2,
        figures=False,
    )
    assert merged.complete
    _same(run16.table, merged.table)


@pytest.mark.slow  # a prefix with another input set: another ~40 s compile
def test_warm_start_only_where_the_inputs_do_not_reach_before_t_sync():
    from dctjax.dct._params import Params

    params, scenario = Params(), mc.horizon_scenario(_study())
    for vary, warm in (
        ({"cone_friction": "uniform(0.11, 0.13)"}, True),
        ({"engine_speed": "uniform(290, 310)"}, False),
    ):
        inputs = mc.resolve_inputs(params, scenario, vary)
        values = mc.draw(inputs, 8, 0, "sobol", 2 * np.pi / 40)
        start = mc.prefix_start(params, scenario, inputs, values)
        assert (start is not None) == warm, vary
        if warm:
            assert float(start.t0) == pytest.approx(0.1)


@pytest.mark.slow  # the cold batch: another ~60 s compile
@RUN16_GROUP
def test_warm_start_equals_cold_start(run16):
    assert np.all(run16.table["warm_start"] == 1)
    cold = mc.monte_carlo(_study(), N, seed=3, chunk_size=CHUNK, progress=False, warm_start=False)
    assert np.all(cold.table["warm_start"] == 0)
    assert np.all(cold.table["solver_steps"] > run16.table["solver_steps"])
    skip = ("warm_start", "solver_steps")
    # The adaptive steps restart at t_sync: the same to the solver's accuracy.
    _same(
        {k: v for k, v in run16.table.items() if k not in skip},
        {k: v for k, v in cold.table.items() if k not in skip},
        rtol=SOLVER_RTOL,
        atol=SOLVER_ATOL,
    )
    np.testing.assert_array_equal(run16.table["outcome"], cold.table["outcome"])


@pytest.mark.slow  # a second batch shape: another ~60 s compile
@RUN16_GROUP
def test_chunked_equals_unchunked(run16):
    whole = mc.monte_carlo(_study(), N, seed=3, chunk_size=N, progress=False)
    # One batch of 16 against two of 8: XLA may vectorise differently, so to round-off.
    _same(run16.table, whole.table, rtol=1e-9)


# --- other processes ----------------------------------------------------------------------

_CHILD = textwrap.dedent("""
    import os, sys, json
    import numpy as np
    {setup}
    from dctjax.jobs import _montecarlo as mc
    from dctjax._simulate import synchroniser_study
    r = mc.monte_carlo(synchroniser_study("short", t_sync=0.1), {n}, seed=3,
                       chunk_size={chunk}, out={out!r}, progress=False, figures=False)
    print("DEVICES", len(__import__("jax").local_devices()), "COMPLETE", r.complete)
""")


def _child(code, env_extra=None, timeout=600):
    env = dict(
        os.environ,
        PYTHONPATH=os.pathsep.join(
            [os.path.join(ROOT, "src"), ROOT, os.environ.get("PYTHONPATH", "")]
        ),
    )
    env.update(env_extra or {})
    return subprocess.Popen(
        [sys.executable, "-c", code],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _wait(proc, timeout=600):
    out, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, out
    return out


@pytest.mark.slow
@RUN16_GROUP
def test_sharded_over_two_devices_gives_the_same_samples(run16, tmp_path):
    out = str(tmp_path / "run")
    code = _CHILD.format(setup="", n=N, chunk=CHUNK, out=out)
    log = _wait(_child(code, {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}))
    assert "DEVICES 2 COMPLETE True" in log, log
    merged = mc.monte_carlo(
        _study(), N, seed=3, chunk_size=CHUNK, out=out, progress=False, figures=False
    )
    # Sharding changes XLA's compiled program (the batch is split, the loops' predicates are
    # reduced across devices): the same samples to the solver's accuracy, with a slightly
    # different step sequence (measured: solver steps within 0.4 %).
    np.testing.assert_allclose(
        merged.table.pop("solver_steps"), run16.table["solver_steps"], rtol=0.01
    )
    _same(
        {k: v for k, v in run16.table.items() if k != "solver_steps"},
        merged.table,
        rtol=SOLVER_RTOL,
        atol=SOLVER_ATOL,
    )
    np.testing.assert_array_equal(run16.table["outcome"], merged.table["outcome"])
    np.testing.assert_array_equal(run16.table["contact_flank"], merged.table["contact_flank"])


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
@RUN16_GROUP
def test_two_process_jax_distributed_run(run16, tmp_path):
    """Two processes under `jax.distributed` (coordinator on 127.0.0.1): each takes its
    chunks by `jax.process_index()`; the merge reads them all."""
    out = str(tmp_path / "run")
    port = _free_port()
    procs = []
    for i in range(2):
        setup = (
            "import jax; jax.distributed.initialize("
            f"coordinator_address='127.0.0.1:{port}', num_processes=2, process_id={i})"
        )
        procs.append(_child(_CHILD.format(setup=setup, n=N, chunk=CHUNK, out=out)))
    logs = [_wait(p) for p in procs]
    assert all("DEVICES 1" in log for log in logs), logs
    merged = mc.monte_carlo(
        _study(),
        N,
        seed=3,
        chunk_size=CHUNK,
        out=out,
        progress=False,
        figures=False,
        process_index=0,
        process_count=1,
    )
    assert merged.complete
    _same(run16.table, merged.table, rtol=1e-9)


@pytest.mark.slow
@RUN16_GROUP
def test_vectorised_metrics_match_synchroniser_metrics(run16):
    """The batch extractor against the per-run `synchroniser_metrics` on two samples."""
    import equinox as eqx

    from dctjax._simulate import simulate
    from dctjax.analysis._metrics import synchroniser_metrics
    from dctjax.dct._params import Params

    scenario = mc.horizon_scenario(_study())
    config = mc.batch_config(scenario)
    for i in (0, int(np.argmax(run16.table["sleeve_max_backtravel_mm"]))):
        sc = eqx.tree_at(
            lambda s: s.chamfer_alignment, scenario, run16.table["chamfer_alignment"][i]
        )
        m = synchroniser_metrics(simulate(sc, Params(), config), sc)
        assert mc.OUTCOMES[int(run16.table["outcome"][i])].value == m["sync_outcome"]
        flank = mc.FLANKS[float(run16.table["contact_flank"][i])]
        assert flank == m["contact_flank"]
        for k in mc.METRICS:
            if k in m and not isinstance(m[k], str):
                np.testing.assert_allclose(
                    run16.table[k][i], m[k], rtol=SOLVER_RTOL, atol=_atol(k, SOLVER_ATOL), err_msg=k
                )


DESIGN = {
    "synchroniser.chamfer_angle": 65.0,
    "synchroniser.cone_angle": 7.0,
    "synchroniser.cone_friction": 0.12,
    "synchroniser.supply_pressure": 20.0,
}


@pytest.mark.slow
@RUN16_GROUP
def test_gradient_of_expected_engagement_matches_fd(run16):
    """d(mean engagement time, smooth P(T > limit))/d(design) through a batch of 2 common
    alignments, against central differences with the same alignments. Constant steps
    (`fixed_step`): the adaptive solution is smooth only to its tolerance."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    scenario = mc.horizon_scenario(_study())
    config = dataclasses.replace(mc.batch_config(scenario), fixed_step=5e-5)
    t = run16.table
    # One sample through chamfer indexing and one into a tooth gap.
    rows = [int(np.argmax(t["indexing_s"])), int(np.argmin(t["indexing_s"]))]
    alignments = jnp.asarray(t["chamfer_alignment"][rows])
    limit = float(np.mean(t["sync_engagement_s"][rows]))
    names = list(DESIGN)
    study = _study()  # built outside the traced function: its horizon is static

    def f(x):
        return jnp.stack(
            mc.expected_engagement(
                dict(zip(names, x, strict=True)), study, alignments, config=config, limit=limit
            )
        )

    x0 = jnp.asarray(list(DESIGN.values()))
    f_j = jax.jit(f)
    jac = np.asarray(jax.jit(jax.jacrev(f))(x0))
    fd = np.zeros_like(jac)
    for j in range(x0.size):
        h = 1e-4 * float(x0[j])
        e = jnp.zeros_like(x0).at[j].set(h)
        fd[:, j] = (np.asarray(f_j(x0 + e)) - np.asarray(f_j(x0 - e))) / (2 * h)
    print(names, jac, fd, sep="\n")
    assert np.all(np.isfinite(jac))
    # Measured: agreement to ~2e-6 relative with fixed steps of 50 us.
    np.testing.assert_allclose(jac, fd, rtol=1e-3, atol=0.0)


@pytest.mark.slow
@RUN16_GROUP
def test_per_sample_forward_gradients_match_fd(run16):
    """`engagement_gradients` (forward mode, one row per sample) on the two alignments of the
    reverse-mode test, against central differences of its own engagement times (the same
    compiled function at shifted design values), with constant steps."""
    import dataclasses

    import jax.numpy as jnp

    scenario = mc.horizon_scenario(_study())
    config = dataclasses.replace(mc.batch_config(scenario), fixed_step=5e-5)
    t = run16.table
    rows = [int(np.argmax(t["indexing_s"])), int(np.argmin(t["indexing_s"]))]
    alignments = jnp.asarray(t["chamfer_alignment"][rows])
    names = list(DESIGN)
    x0 = np.array(list(DESIGN.values()))

    def g(x):
        times, jac = mc.engagement_gradients(
            dict(zip(names, x, strict=True)), _study(), alignments, config=config
        )
        return np.asarray(times), np.asarray(jac)

    times, jac = g(x0)
    assert jac.shape == (2, len(names)) and np.all(np.isfinite(jac))
    np.testing.assert_allclose(times, t["sync_engagement_s"][rows], rtol=1e-4)
    fd = np.zeros_like(jac)
    for j in range(x0.size):
        h = 1e-4 * x0[j]
        e = np.zeros_like(x0)
        e[j] = h
        fd[:, j] = (g(x0 + e)[0] - g(x0 - e)[0]) / (2 * h)
    print(names, jac, fd, sep="\n")
    np.testing.assert_allclose(jac, fd, rtol=1e-3, atol=0.0)


@pytest.mark.slow
def test_full_horizon_runs_the_shift():
    """The whole baseline study (synchroniser and shift): CL2 locks up where the single run
    of the study does (measured 1.40836 s at the study's alignment; the alignment moves it by
    < 1e-5 s)."""
    r = mc.monte_carlo("baseline", 4, chunk_size=4, horizon="full", progress=False)
    t = r.table
    assert np.all(t["status"] == 0) and np.all(np.isfinite(t["cl2_lock_s"]))
    np.testing.assert_allclose(t["cl2_lock_s"], 1.40836, atol=1e-4)
    np.testing.assert_allclose(t["shift_duration_s"], t["cl2_lock_s"] - 0.95)


# --- a manoeuvre -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--vary", "nope=uniform(0, 1)"], "nope"),
        (["--vary", "friction=uniform(-1, 1)"], "--vary friction: .* outside the allowed range"),
        (["--horizon", "full"], "--horizon and --cold-start apply to the synchroniser studies"),
        (["--seed", "-1"], "seed: allowed an integer >= 0, got -1"),
        (["--chunk", "0"], "chunk size: allowed an integer >= 1"),
        (["--vary", "friction=normal(1"], "--vary friction: distribution 'normal\\(1'"),
    ],
)
def test_manoeuvre_refuses_what_does_not_apply_exit_2(argv, message, tmp_path, capsys):
    args = ["montecarlo", "--study", "downshift-power-on", "--n", "2", "--out", str(tmp_path / "o")]
    assert main(args + argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert re.search(message, err), err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_manoeuvre_samples_match_manoeuvre_metrics(tmp_path):
    """Three samples of the power-on downshift over alignment and +-20 % friction, in one
    compiled batch: each sample's metrics equal `manoeuvre_metrics` of its own run (solver
    accuracy), with the energy account closed, no stall, no clash; the output is written."""
    table, summary = manoeuvre_monte_carlo(
        "downshift-power-on",
        3,
        vary={"friction": "uniform(0.8, 1.2)"},
        chunk_size=3,
        out=str(tmp_path / "mc"),
        progress=False,
    )
    assert summary["solver_ok"] == 3
    assert summary["stalled"]["count"] == 0 and summary["clash"]["count"] == 0
    assert (tmp_path / "mc" / "samples.csv").is_file()
    p0 = Params()
    for i in range(3):
        f = float(table["friction"][i])
        p = p0
        for c in ("clutch1", "clutch2"):
            cl = getattr(p, c)
            p = eqx.tree_at(
                lambda q, c=c: (getattr(q, c).mu_dynamic, getattr(q, c).mu_static),
                p,
                (cl.mu_dynamic * f, cl.mu_static * f),
            )
        sc = SCENARIOS["downshift-power-on"]()
        sc = dataclasses.replace(sc, chamfer_alignment=float(table["chamfer_alignment"][i]))
        m = manoeuvre_metrics(simulate(sc, p), p, sc)
        assert m["energy_residual_rel"] < 1e-6
        for k in METRICS:
            if k == "energy_residual_rel":
                continue  # (round-off of two runs, checked above against its bound)
            # The jerk is a difference quotient of the acceleration, which amplifies the
            # solver's differences between a batch and a single run (measured 3.3e-5 in the
            # peak jerk); the other metrics agree to the solver's accuracy.
            rtol = 2e-4 if "jerk" in k or k.startswith("vdv") else SOLVER_RTOL
            np.testing.assert_allclose(table[k][i], m[k], rtol=rtol, atol=SOLVER_ATOL, err_msg=k)
