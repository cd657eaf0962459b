"""UnrolledBosh3 against diffrax's Bosh3, on the full and on a reduced model.

    python -m benchmarks.solvers [--model batch] [--n 64] [--repeat 5] [--out FILE]

For each model (the full one and `--model`, a named `ModelReduction`) and each solver:

1. forward: the baseline study (1.8 s) with the default `SolverConfig` but the solver, best of
   `--repeat` calls after the compile; the two solvers timed in alternation (`_alternate`), so
   their ratio does not mix two stretches of a machine whose speed drifts;
2. the Monte-Carlo case: `vmap` over `--n` chamfer alignments on the engagement horizon with
   `batch_config` (`BATCH_CONFIG`'s short phases) and the solver, timed the same way.

Reports times, steps, the ratio Bosh3 / UnrolledBosh3 (> 1: the unrolled one is faster) and
the largest engine-speed difference between the two solvers' runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import dctjax  # noqa: F401  (float64)
from benchmarks.common import write_results
from dctjax._simulate import PITCH, SCENARIOS, simulate
from dctjax.dct._params import Params
from dctjax.dct._reduction import ModelReduction, reduction
from dctjax.hybrid import SolverConfig, status_code
from dctjax.jobs import _montecarlo as mc

SOLVERS = ("Bosh3", "UnrolledBosh3")


def _alternate(fs: dict, repeat: int) -> dict:
    """Best time (s) of each callable, the callables called in turn `repeat` times."""
    best = dict.fromkeys(fs, math.inf)
    for _ in range(repeat):
        for k, f in fs.items():
            t = time.perf_counter()
            jax.block_until_ready(f())
            best[k] = min(best[k], time.perf_counter() - t)
    return best


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="batch", help="a named model reduction (REDUCTIONS)")
    ap.add_argument("--n", type=int, default=64, help="alignments of the vmap batch")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default="benchmarks/solvers.json")
    args = ap.parse_args(argv)
    params = Params()
    study = SCENARIOS["baseline"]()
    engagement = mc.horizon_scenario(study)
    batch_cfg = mc.batch_config(engagement)
    xs = jnp.linspace(-0.5, 0.5, args.n, endpoint=False) * PITCH
    res: dict = {"device": str(jax.devices()[0]), "n": args.n, "models": {}}
    models = {"full": None, args.model: reduction(args.model)}
    for label, model in models.items():
        red = None if model is None else ModelReduction(rigid=model.shafts(params))
        fwd = eqx.filter_jit(lambda p, s, cfg, red=red: simulate(s, p, cfg, reduction=red))
        cfgs = {s: SolverConfig(n_phases=study.max_phases, solver=s) for s in SOLVERS}
        runs = {s: jax.block_until_ready(fwd(params, study, cfgs[s])) for s in SOLVERS}
        times = _alternate(
            {s: (lambda s=s, f=fwd, c=cfgs: f(params, study, c[s])) for s in SOLVERS}, args.repeat
        )

        def one(a, cfg, red=red):
            sc = eqx.tree_at(lambda q: q.chamfer_alignment, engagement, a)
            r = simulate(sc, params, cfg, check=False, reduction=red)
            return r.omega[-1, 0], jnp.sum(r.hybrid.num_steps), status_code(r.hybrid.status)

        batches = {
            s: jax.jit(jax.vmap(lambda a, s=s: one(a, dataclasses.replace(batch_cfg, solver=s))))
            for s in SOLVERS
        }
        outs = {s: jax.block_until_ready(batches[s](xs)) for s in SOLVERS}
        vtimes = _alternate({s: (lambda s=s, b=batches: b[s](xs)) for s in SOLVERS}, args.repeat)
        w = [np.asarray(runs[s].omega[:, 0]) for s in SOLVERS]
        res["models"][label] = {
            "rigid": [] if red is None else list(red.rigid),
            "forward_s": times,
            "forward_steps": {
                s: int(np.sum(np.asarray(runs[s].hybrid.num_steps))) for s in SOLVERS
            },
            "forward_ratio_bosh3_over_unrolled": times["Bosh3"] / times["UnrolledBosh3"],
            "max_engine_speed_difference_radps": float(np.nanmax(np.abs(w[0] - w[1]))),
            "vmap_s": vtimes,
            "vmap_sims_per_s": {s: args.n / vtimes[s] for s in SOLVERS},
            "vmap_steps_mean": {s: float(np.mean(np.asarray(outs[s][1]))) for s in SOLVERS},
            "vmap_all_ok": {s: bool(np.all(np.asarray(outs[s][2]) == 0)) for s in SOLVERS},
            "vmap_ratio_bosh3_over_unrolled": vtimes["Bosh3"] / vtimes["UnrolledBosh3"],
        }
        m = res["models"][label]
        print(
            f"{label:<6} forward Bosh3 {times['Bosh3'] * 1e3:7.1f} ms, UnrolledBosh3 "
            f"{times['UnrolledBosh3'] * 1e3:7.1f} ms (steps {m['forward_steps']}), ratio "
            f"{m['forward_ratio_bosh3_over_unrolled']:.2f}; vmap N={args.n} Bosh3 "
            f"{m['vmap_sims_per_s']['Bosh3']:.1f}/s, UnrolledBosh3 "
            f"{m['vmap_sims_per_s']['UnrolledBosh3']:.1f}/s, ratio "
            f"{m['vmap_ratio_bosh3_over_unrolled']:.2f}; all ok {m['vmap_all_ok']}",
            flush=True,
        )
    write_results(args.out, res)
    return res


if __name__ == "__main__":
    main()
