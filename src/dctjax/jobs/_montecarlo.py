"""Monte-Carlo over the chamfer alignment (and any other traced input) of a synchroniser study.

The alignment of a sleeve tooth against the dog-roof apex when the ring unblocks is not set by
the design: it is uniform over one tooth pitch. `monte_carlo` samples it (and, optionally,
other inputs by parameter name with a distribution; `_montecarlo_sampling`), runs the samples
as `jax.vmap` batches ("chunks", a bounded memory), sharded over the local devices, extracts
the engagement metrics inside the compiled batch (vectorised, from the event arrays and the
final state; `_montecarlo_batch`) and writes a per-sample table, a summary with confidence
intervals (`_montecarlo_summary`) and figures. The samples share the study up to the solenoid
command `t_sync` (the alignment acts only from ring unblocking), so by default that part is
solved once and every sample starts from its state (`prefix_start`, where that provably
changes nothing but the step sequence); the batch then solves 0.2 s of engagement instead of
0.9 s of study.

A run with an output folder `PARENT/NAME` works in the shared output module's work folder
(`dctjax._output.WorkFolder`, `PARENT/.NAME.work/`): its `manifest.json` records everything
that sets the samples and the model, and each finished chunk is written there as
`chunks/chunk_NNNNN.npz` (atomically, numbers only, read back without pickle). A rerun with a
matching manifest takes the finished chunks and computes only the rest, so an interrupted run
resumes; a chunk that cannot be read (truncated, garbage, other samples) is computed again; a
different run's work folder is refused. Only when every chunk is present is the output
written: `PARENT/NAME/` with the marker, `manifest.json`, `chunks/`, `samples.csv` (and
`samples.parquet` with pyarrow), `summary.json` and the figures, replacing an earlier output
only then; the work folder is removed after. A rerun of a finished run reads its chunks from
that output. Processes (`process_index`, `process_count`; by default those of
`jax.distributed`) each take every `process_count`-th chunk into the same work folder; the one
that finds every chunk present writes the output.

`expected_engagement` is the differentiable side: the mean engagement time over a fixed set
of samples (common random numbers) and a smooth surrogate of P(engagement > limit), a
function of design parameters that `jax.grad` passes through.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np
from matplotlib.figure import Figure
from tqdm.auto import tqdm

from .._output import (
    DamagedFileError,
    WorkFolder,
    load_npz,
    provenance,
    replace_file,
    save_npz,
    strict_json,
    write_csv,
    write_json,
    write_parquet,
)
from ..components import _synchroniser as sy
from ..dct._params import Params
from ..hybrid import SolverConfig
from ._montecarlo_batch import ENGAGEMENT_INTERVAL as ENGAGEMENT_INTERVAL
from ._montecarlo_batch import ENGAGEMENT_MARGIN as ENGAGEMENT_MARGIN
from ._montecarlo_batch import EVENT_ALLOWANCE as EVENT_ALLOWANCE
from ._montecarlo_batch import HORIZONS as HORIZONS
from ._montecarlo_batch import SURROGATE_SCALE as SURROGATE_SCALE
from ._montecarlo_batch import Start as Start
from ._montecarlo_batch import _study
from ._montecarlo_batch import apply_inputs as apply_inputs
from ._montecarlo_batch import batch_config as batch_config
from ._montecarlo_batch import engagement_gradients as engagement_gradients
from ._montecarlo_batch import engagement_metrics as engagement_metrics
from ._montecarlo_batch import expected_engagement as expected_engagement
from ._montecarlo_batch import horizon_scenario as horizon_scenario
from ._montecarlo_batch import prefix_scenario as prefix_scenario
from ._montecarlo_batch import prefix_start as prefix_start
from ._montecarlo_batch import run_batch as run_batch
from ._montecarlo_sampling import MAX_SAMPLES as MAX_SAMPLES
from ._montecarlo_sampling import SAMPLERS as SAMPLERS
from ._montecarlo_sampling import AbstractDistribution as AbstractDistribution
from ._montecarlo_sampling import Input as Input
from ._montecarlo_sampling import Normal as Normal
from ._montecarlo_sampling import Uniform as Uniform
from ._montecarlo_sampling import check_run_arguments
from ._montecarlo_sampling import check_samples as check_samples
from ._montecarlo_sampling import draw as draw
from ._montecarlo_sampling import parse_distribution as parse_distribution
from ._montecarlo_sampling import parse_vary as parse_vary
from ._montecarlo_sampling import resolve_inputs as resolve_inputs
from ._montecarlo_sampling import sample_inputs as sample_inputs
from ._montecarlo_sampling import uniforms as uniforms
from ._montecarlo_summary import ENGAGEMENT_LIMIT as ENGAGEMENT_LIMIT
from ._montecarlo_summary import FLANKS as FLANKS
from ._montecarlo_summary import METRICS as METRICS
from ._montecarlo_summary import OUTCOMES as OUTCOMES
from ._montecarlo_summary import SHIFT_METRICS as SHIFT_METRICS
from ._montecarlo_summary import non_finite_counts as non_finite_counts
from ._montecarlo_summary import summarise as summarise
from ._montecarlo_summary import wilson_interval as wilson_interval

JOB = "montecarlo"
"""The job's name in its output and work folders' markers."""


@dataclasses.dataclass
class MonteCarloResult:
    """`table`: {column: (n,) numpy} (the sampled inputs, then `METRICS`), `summary` (see
    `summarise`, with the run's `provenance`), `complete` (False when this process left
    chunks to others), `out` folder."""

    table: dict[str, np.ndarray]
    summary: dict | None
    complete: bool
    out: str | None = None


def _input_text(i: Input) -> str:
    return "uniform over one pitch" if i.distribution is None else i.distribution.text()


def _manifest(study, scenario, params, config, inputs, n, seed, sampler, chunk, horizon, limit):
    data = {
        "kind": "dctjax monte-carlo",
        "study": study.name,
        "n": n,
        "seed": seed,
        "sampler": sampler,
        "chunk_size": chunk,
        "horizon": horizon,
        "engagement_limit_s": limit,
        "inputs": {i.name: _input_text(i) for i in inputs},
        "provenance": provenance(scenario, params, config, None),
    }
    # A resumed run may follow an upgrade or other XLA flags (results to the solver's accuracy).
    data["provenance"].pop("dctjax_version")
    data["provenance"].pop("xla_flags")
    return strict_json(data)[0]


def _chunk_path(folder, k):
    return os.path.join(folder, "chunks", f"chunk_{k:05d}.npz")


def _load_chunk(path, index, columns) -> dict[str, np.ndarray]:
    """The chunk at `path` if it holds the samples `index` and every column, each of their
    length; `DamagedFileError` naming it otherwise (unreadable, or another run's piece)."""
    data = load_npz(path, "Monte-Carlo chunk")
    missing = [c for c in columns if c not in data]
    if missing:
        raise DamagedFileError(f"Monte-Carlo chunk {path}: lacks the columns {missing}")
    if not np.array_equal(data["sample"], index):
        raise DamagedFileError(f"Monte-Carlo chunk {path}: holds other samples")
    if any(np.shape(data[c]) != index.shape for c in columns):
        raise DamagedFileError(f"Monte-Carlo chunk {path}: columns of the wrong length")
    return {c: data[c] for c in columns}


def monte_carlo(
    study="baseline",
    n: int = 1024,
    *,
    vary: Mapping[str, Any] | None = None,
    seed: int = 0,
    chunk_size: int = 256,
    sampler: str = "sobol",
    horizon: str = "engagement",
    params=None,
    config: SolverConfig | None = None,
    out: str | None = None,
    progress: bool = True,
    engagement_limit: float = ENGAGEMENT_LIMIT,
    process_index: int | None = None,
    process_count: int | None = None,
    on_chunk: Callable[[int, int], None] | None = None,
    figures: bool = True,
    warm_start: bool = True,
) -> MonteCarloResult:
    """Monte-Carlo of a synchroniser study over the chamfer alignment.

    - `study`: a name in `STUDIES` or a State 1 `Scenario`; `params`: `Params` (default set);
    - `n` samples: the alignment (rad) uniform over one tooth pitch (2 pi / N_C, centred on
      the roof apex), plus each input of `vary`, `{name: distribution}` (a `--set` name, e.g.
      `"synchroniser.cone_friction"`, and `Normal(mean, std)`, `Uniform(a, b)` or their text
      `"normal(0.12, 0.01)"`) in the parameter's unit; samples outside a parameter's allowed
      range are refused;
    - `sampler`: "sobol" (scrambled, scipy), "kronecker" or "random", seeded by `seed`;
    - `horizon`: "engagement" (to `ENGAGEMENT_MARGIN` after `t_sync`) or "full";
    - `chunk_size`: samples per compiled `vmap` batch (rounded up to a multiple of the local
      devices; the last chunk is padded, so every chunk has one shape and compiles once);
    - `config`: the solver (default `batch_config`, from `BATCH_CONFIG`);
    - `out`: a folder for `manifest.json`, `chunks/`, `samples.csv` (and `samples.parquet`
      with pyarrow), `summary.json` and figures; a folder with a matching manifest resumes;
    - `process_index`, `process_count`: this process takes chunks k with
      k % count == index (default `jax.process_index()`, `jax.process_count()`); only with
      `out`, where the chunks of all processes meet;
    - `on_chunk(k, n_chunks)`: called after chunk k is done (written, with `out`);
    - `warm_start`: start every sample from the state at `t_sync` of one run of the study
      (`prefix_start`; used only where it provably changes nothing but the solver's step
      sequence: no events before `t_sync`, and no sampled input changes that state), so the
      batch solves only the engagement. The same samples to the solver's accuracy (~1e-8 s
      in event times, the adaptive steps restart at t_sync); False runs each from t = 0.

    Returns a `MonteCarloResult`; `table` holds the chunks this process can see.
    """
    check_run_arguments(n, chunk_size, seed, sampler)
    params = Params() if params is None else params
    study = _study(study, params)
    scenario = horizon_scenario(study, horizon)
    config = batch_config(scenario, horizon) if config is None else config
    inputs, values = sample_inputs(params, scenario, vary, n, seed, sampler)
    pitch = float(sy.pitch(params.synchroniser))
    n_dev = len(jax.local_devices())
    chunk = int(math.ceil(min(chunk_size, n) / n_dev) * n_dev)
    n_chunks = math.ceil(n / chunk)
    index = process_index if process_index is not None else jax.process_index()
    count = process_count if process_count is not None else jax.process_count()
    if not (
        isinstance(count, int) and count >= 1 and isinstance(index, int) and 0 <= index < count
    ):
        raise ValueError(f"process {index!r} of {count!r}: needs 0 <= index < count")
    if count > 1 and out is None:
        raise ValueError("several processes need an output folder to meet in (out=)")
    full = horizon == "full"
    work = None
    if out is not None:
        manifest = _manifest(
            study,
            scenario,
            params,
            config,
            inputs,
            int(n),
            int(seed),
            sampler,
            chunk,
            horizon,
            engagement_limit,
        )
        manifest["warm_start"] = bool(warm_start)
        work = WorkFolder(out, JOB, manifest)  # refuses a folder that is not this run's
    earlier = work is not None and work.earlier_output_matches()

    def stored(k, idx):
        """Chunk k from the work folder, else from a complete output of the same run; None
        if neither holds a readable one (a damaged chunk of the work folder is removed, to
        be computed again)."""
        if work is None:
            return None
        for path in (_chunk_path(work.path, k), _chunk_path(out, k) if earlier else None):
            if path is None or not os.path.isfile(path):
                continue
            try:
                return _load_chunk(path, idx, columns)
            except DamagedFileError as e:
                warnings.warn(f"{e}; it is computed again", stacklevel=3)
                if path.startswith(work.path + os.sep):
                    with contextlib.suppress(OSError):
                        os.remove(path)
        return None

    columns = (
        ["sample"]
        + [i.column for i in inputs]
        + list(METRICS)
        + (list(SHIFT_METRICS) if full else [])
        + ["warm_start"]
    )
    mine = [k for k in range(n_chunks) if k % count == index]
    results: dict[int, dict[str, np.ndarray]] = {}
    for k in range(n_chunks):
        done = stored(k, np.arange(k * chunk, min((k + 1) * chunk, n)))
        if done is not None:
            results[k] = done
    start = None
    if warm_start and any(k not in results for k in mine):
        start = prefix_start(params, scenario, inputs, values)
    bar = (
        tqdm(total=len(mine), desc=f"monte-carlo {study.name}", unit="chunk") if progress else None
    )
    if bar is not None:
        bar.update(sum(k in results for k in mine))
    for k in range(n_chunks):
        idx = np.arange(k * chunk, min((k + 1) * chunk, n))
        if k not in results and work is not None:
            done = stored(k, idx)  # another process may have written it meanwhile
            if done is not None:
                results[k] = done
        if k in results or k not in mine:
            continue
        x = values[idx]
        if x.shape[0] < chunk:  # pad with the last sample: one shape, one compile
            x = np.concatenate([x, np.repeat(x[-1:], chunk - x.shape[0], axis=0)])
        m = run_batch(params, scenario, inputs, x, config, full, start)
        data = {"sample": idx} | {i.column: values[idx, j] for j, i in enumerate(inputs)}
        data |= {key: v[: idx.size] for key, v in m.items()}
        data["warm_start"] = np.full(idx.size, float(start is not None))
        if work is not None:
            save_npz(work.piece("chunks", os.path.basename(_chunk_path(out, k))), data)
        results[k] = data
        if bar is not None:
            bar.update(1)
        if on_chunk is not None:
            on_chunk(k, n_chunks)
    if bar is not None:
        bar.close()
    complete = len(results) == n_chunks
    table = {
        c: np.concatenate([results[k][c] for k in sorted(results)]) if results else np.zeros(0)
        for c in columns
    }
    summary = None
    if complete:
        summary = summarise(table, engagement_limit)
        summary["provenance"] = provenance(
            scenario,
            params,
            config,
            None,
            study=study.name,
            n=int(n),
            seed=int(seed),
            sampler=sampler,
            horizon=horizon,
            inputs={i.name: _input_text(i) for i in inputs},
        )
    if complete and work is not None:  # whichever process completes it (atomic writes)

        def write(folder):
            os.makedirs(os.path.join(folder, "chunks"))
            for k in sorted(results):
                save_npz(os.path.join(folder, "chunks", f"chunk_{k:05d}.npz"), results[k])
            write_outputs(folder, table, summary, pitch, figures=figures)

        # Several processes share the work folder: the one that completes leaves it for the
        # others (a later run of one process removes it); a single process removes it.
        work.finish(write, remove=count == 1)
    return MonteCarloResult(table, summary, complete, out)


def write_outputs(
    out: str, table: dict, summary: dict, pitch: float, figures: bool = True
) -> list[str]:
    """`samples.csv` (and `samples.parquet` if pyarrow is installed), `summary.json` and the
    figures into the folder `out`, each written atomically; returns the paths."""
    written = []
    cols = dict(table)
    cols["outcome"] = np.array([OUTCOMES[int(c)].value for c in table["outcome"]])
    cols["contact_flank"] = np.array(
        [FLANKS.get(float(c), "none (tooth gap)") for c in table["contact_flank"]]
    )
    path = os.path.join(out, "samples.csv")
    write_csv(path, cols, digits=12)
    written.append(path)
    path = os.path.join(out, "samples.parquet")
    if write_parquet(path, cols):
        written.append(path)
    path = os.path.join(out, "summary.json")
    write_json(path, summary)
    written.append(path)
    if figures:
        written += plot_monte_carlo(out, table, summary, pitch)
    return written


def plot_monte_carlo(out: str, table: dict, summary: dict, pitch: float) -> list[str]:
    """`engagement_distribution.png` (histogram and ECDF of the engagement time),
    `times_vs_alignment.png` (engagement and indexing time against the alignment in pitches)
    and `outcome_vs_alignment.png`."""
    eng = np.asarray(table["sync_engagement_s"], float) * 1e3
    idx = np.asarray(table["indexing_s"], float) * 1e3
    a = np.asarray(table["chamfer_alignment"], float) / pitch
    outcome = np.asarray(table["outcome"]).astype(int)
    ok = np.isfinite(eng)
    paths = []

    def save(fig, name):
        path = os.path.join(out, name)
        replace_file(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
        paths.append(path)

    fig = Figure(figsize=(9, 3.5), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    if ok.any():
        ax1.hist(eng[ok], bins=min(50, max(5, int(np.sqrt(ok.sum())))), color="C0")
        xs = np.sort(eng[ok])
        ax2.step(xs, np.arange(1, xs.size + 1) / eng.size, where="post")
    limit = summary["engagement_limit_s"] * 1e3
    for ax in (ax1, ax2):
        ax.axvline(limit, color="C3", ls="--", lw=1, label=f"limit {limit:g} ms")
        ax.set_xlabel("engagement time (ms)")
    ax1.set_ylabel("samples")
    ax2.set_ylabel("ECDF (of all samples)")
    ax2.legend()
    fig.suptitle(f"Engagement time over {eng.size} samples")
    save(fig, "engagement_distribution.png")

    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.subplots()
    ax.plot(a, eng, ".", ms=3, label="engagement")
    ax.plot(a, idx, ".", ms=3, label="indexing")
    ax.set_xlabel("chamfer alignment (pitches)")
    ax.set_ylabel("time (ms)")
    ax.legend()
    save(fig, "times_vs_alignment.png")

    fig = Figure(figsize=(7, 3), layout="constrained")
    ax = fig.subplots()
    for i, o in enumerate(OUTCOMES):
        sel = outcome == i
        ax.plot(a[sel], np.full(sel.sum(), i), "|", ms=12, label=o.value)
    ax.set_yticks(range(len(OUTCOMES)), [o.value for o in OUTCOMES])
    ax.set_xlabel("chamfer alignment (pitches)")
    save(fig, "outcome_vs_alignment.png")
    return paths
