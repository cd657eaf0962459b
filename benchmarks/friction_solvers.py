"""Which ODE solver for the smoothed friction law: steps, forward time and status on the
`clutch-shift` scenario, for explicit (Bosh3, Tsit5) and implicit (Kvaerno3, Kvaerno5) diffrax
solvers, at speed scales from 1 rad/s down to where the stuck state is stiff.

    python -m benchmarks.friction_solvers [--scales 1,0.1,0.03,0.01] [--solvers Bosh3,Kvaerno3]

Each solver compiles once (the speed scale is traced); the forward time is the best of two
runs after compile. Results: benchmarks/README.md ("Friction law: solver choice").
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

import dctjax  # noqa: F401  (float64)
from benchmarks.common import write_results
from dctjax._simulate import clutch_shift_scenario, simulate
from dctjax.analysis._metrics import scenario_metrics
from dctjax.dct._params import Params
from dctjax.hybrid import Smoothed, SolverConfig, controller_coefficients, status_code


def measure(solver: str, scales, static_width=20.0, rtol=1e-8, atol=1e-8, max_steps=60000):
    """One row per scale: solver, scale, status, steps, compile+first (s), forward (s), and the
    shift metrics (`scenario_metrics`)."""
    sc = clutch_shift_scenario()
    params = Params()
    config = SolverConfig(
        n_phases=sc.max_phases,
        solver=solver,
        rtol=rtol,
        atol=atol,
        max_steps=max_steps,
        **controller_coefficients(solver),
    )
    rows = []
    for k, v in enumerate(scales):
        law = Smoothed(v, static_width)
        t = time.perf_counter()
        r = simulate(sc, params, config, check=False, friction=law)
        first = time.perf_counter() - t
        times = []
        for _ in range(2):
            t = time.perf_counter()
            r = simulate(sc, params, config, check=False, friction=law)
            jax.block_until_ready(r.hybrid.status)
            times.append(time.perf_counter() - t)
        status = int(status_code(r.hybrid.status))
        row = {
            "solver": solver,
            "speed_scale": v,
            "status": status,
            "steps": int(np.sum(r.hybrid.num_steps)),
            "first_call_s": first if k == 0 else None,
            "forward_s": min(times),
        }
        if status == 0:
            m = scenario_metrics(r, params, sc)
            row.update({key: m[key] for key in ("cl2_lock_s", "torque_hole_Nm", "shift_cost")})
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scales", default="1,0.1,0.03,0.01")
    ap.add_argument("--solvers", default="Bosh3,Tsit5,Kvaerno3,Kvaerno5")
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    scales = [float(v) for v in args.scales.split(",")]
    rows = []
    for solver in args.solvers.split(","):
        rows += measure(solver, scales)
    if args.out:
        write_results(args.out, rows)


if __name__ == "__main__":
    main()
