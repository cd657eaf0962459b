"""Monte-Carlo over the chamfer alignment: throughput, memory and a check against a sweep.

    python -m benchmarks.montecarlo [--quick] [--out benchmarks/montecarlo.json]

On the baseline study's engagement horizon (`dctjax.jobs._montecarlo.horizon_scenario`: to 0.2 s
after the solenoid command), with `monte_carlo`'s defaults (`batch_config`, chunks of 256):

1. compile time of one chunk (the first `monte_carlo` call, less the run time measured after);
2. time for N = 1024 alignments (Sobol, compile excluded; target <= 30 s on 2 cores) and the
   throughput against a Python loop of single default runs (`simulate(scenario)` with the
   default `SolverConfig`, compiled, timed on a few alignments; target >= 5x); and one chunk
   from t = 0 (`warm_start=False`), to tell the batching's share from the warm start's;
3. peak resident memory (`ru_maxrss`, the whole process) after N = 4096 in chunks of 256
   (target < 4 GiB);
4. the count of non-finite values in the samples' metrics of the N = 1024 (and 4096) run
   (`dctjax.jobs._montecarlo.non_finite_counts`, in `summary["non_finite"]`; target 0: every
   sample engages, so every metric is defined);
5. the 1024 Monte-Carlo engagement times against a dense deterministic sweep of 2048
   alignments (mid-points of 2048 equal cells of one pitch, the exact distribution to
   ~1/2048): the Monte-Carlo mean within the sweep mean's 95 % interval widened by the
   Monte-Carlo standard error, and the Kolmogorov-Smirnov distance (target <= 0.05);
6. the per-sample gradients of the engagement time with respect to the design parameters of
   `GRADIENT_DESIGN` over the same 1024 alignments (`mc.engagement_gradients`, forward mode,
   in chunks): their time and count of non-finite values (target 0); `--no-gradients` skips it.

`--quick` runs N = 64 / 128 / 256 instead (a smoke run; the targets are not judged).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import time

import equinox as eqx
import jax
import numpy as np

import dctjax  # noqa: F401  (float64)
from benchmarks.common import write_results
from dctjax._simulate import SCENARIOS, simulate
from dctjax.dct._params import Params
from dctjax.jobs import _montecarlo as mc

GRADIENT_DESIGN = (
    "synchroniser.chamfer_angle",
    "synchroniser.cone_angle",
    "synchroniser.cone_friction",
    "synchroniser.supply_pressure",
)
"""The design parameters of the gradients (chamfer angle, cone angle, cone friction and the
supply pressure that sets the actuator force), at their default values."""


def ks_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sample Kolmogorov-Smirnov statistic sup |F_a - F_b|."""
    a, b = np.sort(a), np.sort(b)
    x = np.concatenate([a, b])
    fa = np.searchsorted(a, x, side="right") / a.size
    fb = np.searchsorted(b, x, side="right") / b.size
    return float(np.max(np.abs(fa - fb)))


def _progress(res: dict) -> None:
    """The figures so far on stderr (a long run that is stopped still reports)."""
    import sys

    print(json.dumps(res), file=sys.stderr, flush=True)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None, help="write the figures as JSON here")
    ap.add_argument(
        "--no-gradients", action="store_true", help="skip the per-sample gradients (item 6)"
    )
    args = ap.parse_args(argv)
    n_mc, n_sweep, n_mem = (64, 128, 256) if args.quick else (1024, 2048, 4096)
    chunk = 256 if not args.quick else 64
    params = Params()
    study = SCENARIOS["baseline"]()
    res = {
        "machine": "shared 2-core CPU (timings vary with the other users' load)",
        "devices": len(jax.local_devices()),
        "chunk_size": chunk,
    }

    t = time.perf_counter()
    mc.monte_carlo(study, chunk, chunk_size=chunk, progress=False, seed=99)
    first = time.perf_counter() - t
    t = time.perf_counter()
    run = mc.monte_carlo(study, n_mc, chunk_size=chunk, progress=False, seed=0)
    t_mc = time.perf_counter() - t
    res["compile_s"] = first - t_mc * chunk / n_mc
    res[f"time_{n_mc}_s"] = t_mc
    res["mc_sims_per_s"] = n_mc / t_mc
    # Non-finite values in the samples' metrics (`mc.non_finite_counts`; target 0).
    res[f"non_finite_{n_mc}"] = run.summary["non_finite"]
    _progress(res)

    scenario = mc.horizon_scenario(study)

    def single(a):
        r = simulate(eqx.tree_at(lambda s: s.chamfer_alignment, scenario, a), params)
        return r.hybrid.t_final

    single_j = jax.jit(single)
    jax.block_until_ready(single_j(0.01))
    xs = run.table["chamfer_alignment"][:8]
    t = time.perf_counter()
    for a in xs:
        jax.block_until_ready(single_j(float(a)))
    t_single = (time.perf_counter() - t) / xs.size
    res["loop_sims_per_s"] = 1.0 / t_single
    res["throughput_ratio"] = res["mc_sims_per_s"] * t_single
    _progress(res)

    # The same batch from t = 0 (no warm start): how much of the ratio is the shared prefix.
    cold = dict(chunk_size=chunk, progress=False, warm_start=False)
    mc.monte_carlo(study, chunk, seed=99, **cold)
    t = time.perf_counter()
    mc.monte_carlo(study, chunk, seed=0, **cold)
    t_cold = time.perf_counter() - t
    res["cold_start"] = {
        "n": chunk,
        "time_s": t_cold,
        "sims_per_s": chunk / t_cold,
        "throughput_ratio": chunk / t_cold * t_single,
    }
    _progress(res)

    # The sweep: mid-points of n_sweep equal cells of one pitch.
    pitch = float(mc.sy.pitch(params.synchroniser))
    inputs = mc.resolve_inputs(params, scenario, None)
    cells = ((np.arange(n_sweep) + 0.5) / n_sweep - 0.5) * pitch
    config = mc.batch_config(scenario)
    start = mc.prefix_start(params, scenario, inputs, cells[:, None])
    sweep = np.concatenate(
        [
            mc.run_batch(params, scenario, inputs, cells[i : i + chunk, None], config, start=start)[
                "sync_engagement_s"
            ]
            for i in range(0, n_sweep, chunk)
        ]
    )
    eng = run.table["sync_engagement_s"]
    se_sweep = np.std(sweep, ddof=1) / math.sqrt(sweep.size)
    se_mc = np.std(eng, ddof=1) / math.sqrt(eng.size)
    res["sweep"] = {
        "n": n_sweep,
        "mean_s": float(np.mean(sweep)),
        "std_s": float(np.std(sweep, ddof=1)),
        "mc_mean_s": float(np.mean(eng)),
        "mc_std_s": float(np.std(eng, ddof=1)),
        "mean_difference_s": float(np.mean(eng) - np.mean(sweep)),
        "mean_tolerance_s": float(1.96 * math.hypot(se_sweep, se_mc)),
        "ks_distance": ks_distance(eng, sweep),
        "all_finite": bool(np.all(np.isfinite(sweep)) and np.all(np.isfinite(eng))),
    }
    res["sweep"]["mean_within_ci"] = (
        abs(res["sweep"]["mean_difference_s"]) <= res["sweep"]["mean_tolerance_s"]
    )
    _progress(res)

    t = time.perf_counter()
    big = mc.monte_carlo(study, n_mem, chunk_size=chunk, progress=False, seed=1)
    res[f"time_{n_mem}_s"] = time.perf_counter() - t
    res[f"all_ok_{n_mem}"] = bool(np.all(big.table["status"] == 0))
    res[f"non_finite_{n_mem}"] = big.summary["non_finite"]
    res["peak_rss_GiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    if not args.no_gradients:
        design = {n: float(getattr(params.synchroniser, n.split(".")[1])) for n in GRADIENT_DESIGN}
        al = run.table["chamfer_alignment"]
        t = time.perf_counter()
        mc.engagement_gradients(design, study, al[:chunk])  # compile
        first = time.perf_counter() - t
        t = time.perf_counter()
        g = np.concatenate(
            [
                np.asarray(mc.engagement_gradients(design, study, al[i : i + chunk])[1])
                for i in range(0, al.size, chunk)
            ]
        )
        t_g = time.perf_counter() - t
        bad = ~np.isfinite(g)
        res["gradients"] = {
            "n": int(al.size),
            "design": list(design),
            "time_s": t_g,
            "compile_s": first - t_g * chunk / al.size,
            "non_finite": int(bad.sum()),
            "samples_with_non_finite": int(bad.any(axis=1).sum()),
            "mean": dict(zip(design, np.mean(g, axis=0).tolist(), strict=True)),
        }
        _progress(res)
    res["targets"] = {
        "time_1024_le_30s": res.get("time_1024_s", math.inf) <= 30,
        "no_non_finite_metric_1024": res.get("non_finite_1024", {}).get("total") == 0,
        "no_non_finite_gradient_1024": (
            res.get("gradients", {}).get("n") == 1024 and res["gradients"]["non_finite"] == 0
        ),
        "ratio_ge_5": res["throughput_ratio"] >= 5,
        "peak_rss_lt_4GiB": res["peak_rss_GiB"] < 4,
        "ks_le_0.05": res["sweep"]["ks_distance"] <= 0.05,
        "mean_within_ci": res["sweep"]["mean_within_ci"],
    }
    print(json.dumps(res, indent=2))
    if args.out:
        write_results(args.out, res, indent=2)
    return res


if __name__ == "__main__":
    main()
