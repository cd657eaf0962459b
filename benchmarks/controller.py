"""Step-size controller coefficients: accepted and rejected steps, forward time, metrics.

    python -m benchmarks.controller [--scenario baseline] [--pid 0.4:0.3,0.3:0.3] [--repeat 3]

The baseline study with the default `SolverConfig` (diffrax's integral controller, pcoeff 0,
icoeff 1) and with each `pcoeff:icoeff` pair of `--pid`: steps accepted and rejected
(`Result.step_profile`), forward time (best of `--repeat`, all configurations timed in turn),
and the largest difference of `scenario_metrics` from the default's (times in s, the others
relative; `benchmarks.reduction.compare`).
"""

from __future__ import annotations

import argparse
import dataclasses

import equinox as eqx
import jax

import dctjax  # noqa: F401  (float64)
from benchmarks.common import write_results
from benchmarks.reduction import compare
from benchmarks.solvers import _alternate
from dctjax._simulate import SCENARIOS, simulate
from dctjax.analysis._metrics import scenario_metrics
from dctjax.dct._params import Params
from dctjax.hybrid import SolverConfig


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="baseline")
    ap.add_argument("--pid", default="0.4:0.3,0.3:0.3,0.2:0.4")
    ap.add_argument("--model", default=None, help="a named model reduction (REDUCTIONS)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/controller.json")
    args = ap.parse_args(argv)
    params = Params()
    scenario = SCENARIOS[args.scenario]()
    base = SolverConfig(n_phases=scenario.max_phases)
    cfgs = {"0:1": base}
    for pair in args.pid.split(","):
        p, i = (float(x) for x in pair.split(":"))
        cfgs[pair] = dataclasses.replace(base, pcoeff=p, icoeff=i)
    fwd = eqx.filter_jit(lambda p, s, c: simulate(s, p, c, check=False, reduction=args.model))
    runs = {k: jax.block_until_ready(fwd(params, scenario, c)) for k, c in cfgs.items()}
    times = _alternate(
        {k: (lambda c=c: fwd(params, scenario, c)) for k, c in cfgs.items()}, args.repeat
    )
    ref = scenario_metrics(runs["0:1"], params, scenario)
    res: dict = {"scenario": scenario.name, "model": args.model, "controllers": {}}
    for k, r in runs.items():
        prof = r.step_profile(times[k])
        cmp = compare(ref, scenario_metrics(r, params, scenario))
        worst_t = max((v["difference"] for n, v in cmp.items() if n.endswith("_s")), default=0)
        worst_r = max((v["difference"] for n, v in cmp.items() if not n.endswith("_s")), default=0)
        res["controllers"][k] = {
            "accepted": prof.accepted,
            "rejected": prof.rejected,
            "forward_s": times[k],
            "engine_speed_final_radps": float(r.hybrid.y_final.omega[0]),
            "worst_time_difference_s": worst_t,
            "worst_relative_difference": worst_r,
            "outside_2_percent": sorted(n for n, v in cmp.items() if not v["ok"]),
        }
        print(
            f"pcoeff:icoeff {k:<8} accepted {prof.accepted:6d} rejected {prof.rejected:5d} "
            f"forward {times[k] * 1e3:7.1f} ms  engine {float(r.hybrid.y_final.omega[0]):.13f}"
            f"  worst {worst_t * 1e3:.3f} ms, {worst_r * 100:.3f} %",
            flush=True,
        )
    write_results(args.out, res)
    return res


if __name__ == "__main__":
    main()
