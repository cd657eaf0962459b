"""Run a ready study through the Python API, and optionally the CMA-ES comparison.

    python -m optimise.optimise_shift --config optimise/baseline.toml --out out/optimise
    python -m optimise.optimise_shift --config optimise/baseline.toml --out out/optimise \\
        --cmaes 10        # CMA-ES with 10x the gradient run's simulations (pip install cmaes)

The same as `dctjax optimise --config ... --out ...` (`dctjax.optimise_shift`), plus the
comparison: `comparison.json` (both best-cost curves against simulations, the measured
gradient cost ratio, the simulations each needed to reach CMA-ES's final cost) and
`comparison.png` in `--out`.
"""

from __future__ import annotations

import argparse
import os

import dctjax
from dctjax._output import write_json


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=os.path.join(os.path.dirname(__file__), "baseline.toml"))
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int)
    p.add_argument("--verify", type=int, default=0)
    p.add_argument(
        "--cmaes",
        type=float,
        default=0.0,
        metavar="FACTOR",
        help="also run CMA-ES with FACTOR x the gradient run's simulations",
    )
    a = p.parse_args(argv)
    if a.cmaes < 0:
        p.error(f"--cmaes: allowed >= 0, got {a.cmaes}")
    from dctjax.jobs._optimise import Problem

    study = dctjax.load_study(a.config)
    problem = Problem(study)
    record = dctjax.optimise_shift(
        study, a.out, steps=a.steps, verify_alignments=a.verify, problem=problem
    )
    h0, best = record["history"][0], record["best"]
    print(
        f"objective {h0['objective']:.4f} -> {best['objective']:.4f} (step {best['step']}, "
        f"{record['stop_reason']}, {record['wall_seconds']:.0f} s)"
    )
    if a.cmaes > 0:
        from dctjax.jobs._compare import compare, plot_comparison

        c = compare(problem, record, budget_factor=a.cmaes)
        # Into the completed output, atomically and as strict JSON (an infinite cost as null).
        write_json(os.path.join(a.out, "comparison.json"), c)
        plot_comparison(os.path.join(a.out, "comparison.png"), c)
        print(
            f"gradient: {c['gradient_final_objective']:.4f} after "
            f"{c['gradient_curve'][-1][0]:.0f} simulations (ratio {c['gradient_ratio']:.2f}); "
            f"CMA-ES: {c['cmaes_final_objective']:.4f} after {c['cmaes']['simulations']}; "
            f"to CMA-ES's final cost: gradient {c['gradient_simulations_to_cmaes_final']}, "
            f"CMA-ES {c['cmaes_simulations_to_its_final']} simulations"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
