"""The anytime comparison: best feasible objective against wall-clock seconds, compiles
included, for `dctjax optimise` (the study's default method) and CMA-ES (`cmaes`, several
seeds, the same start, box, constraints and objective: `dctjax.jobs._compare`), run
alternately by this one script on each study.

    python -m optimise.anytime --out out/anytime                      # 20 min a run
    python -m optimise.anytime --out out/anytime --minutes 2 --studies baseline --seeds 1

Each run builds its own `Problem` (so each pays its compiles, counted in its curve), the
gradient run stopped by its own rules or by the budget, CMA-ES by the budget. Writes
`comparison.json` (every curve, and at each whole minute of the budget dctjax's best, CMA-ES's
median and best over the seeds) and `comparison.png` in `--out` (a new folder, or this
script's earlier output: `dctjax._output.OutputFolder`), and after every run the runs so far
in `.NAME.partial.json` beside it, so that a stopped comparison keeps the runs it finished.
The gradient run's curve counts only records under the exact law (the continuation's
smoothed stages are another model).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import dctjax
from dctjax._output import OutputError, OutputFolder, write_json
from dctjax.jobs._compare import CMA_SIGMA, run_cmaes
from dctjax.jobs._optimise import Problem, optimise

JOB = "anytime-comparison"
"""The job name in the output folder's marker (`dctjax._output.MARKER`)."""

STUDIES = {"baseline": "baseline.toml", "robust": "robust.toml"}


def best_at(curve: list[tuple[float, float]], t: float) -> float:
    """The best objective of a (seconds, best so far) curve at time t (inf before its first
    point)."""
    best = [b for s, b in curve if s <= t]
    return min(best) if best else float("inf")


def exact_feasible_curve(
    history: list[dict], setup: float, tol: float
) -> list[tuple[float, float]]:
    """(seconds, best feasible objective so far) after each record of an `optimise` history,
    `setup` (s) added to its clock. A smoothed stage's objective is of another model
    (`optimise`'s result is a point under the exact law): only exact-law records count, as
    for the run's own best; feasible: violation at most `tol` and no clash."""
    curve, best = [], float("inf")
    for h in history:
        exact = h.get("cl2_speed_scale") is None
        if exact and h["violation"] <= tol and not h["clash"]:
            best = min(best, h["objective"])
        curve.append((setup + h["seconds"], best))
    return curve


def gradient_run(study, seconds: float) -> dict:
    t0 = time.perf_counter()
    problem = Problem(study)
    setup = time.perf_counter() - t0
    record = optimise(problem, steps=10**6, progress=False, seconds=max(seconds - setup, 0.0))
    curve = exact_feasible_curve(record["history"], setup, study.optimiser.feasibility_tol)
    return {
        "curve": curve,
        "stop_reason": record["stop_reason"],
        "setup_seconds": setup,
        "steps": record["steps"],
        "best_x": record["best"]["x"],
        "design_variables": problem.design.names(),
    }


def cmaes_run(study, seconds: float, seed: int, population, sigma: float) -> dict:
    t0 = time.perf_counter()
    problem = Problem(study)
    setup = time.perf_counter() - t0
    run = run_cmaes(
        problem,
        10**9,
        seed=seed,
        population=population,
        progress=False,
        seconds=max(seconds - setup, 0.0),
        sigma=sigma,
    )
    curve = [(setup + t, b) for t, (_, b) in zip(run["times"], run["curve"], strict=True)]
    # The best feasible design in the design's units, as the gradient run's (`best_x`).
    best_x = (np.asarray(run["best_x"]) * problem.design.scales()).tolist()
    return {
        "curve": curve,
        "simulations": run["simulations"],
        "setup_seconds": setup,
        "best_x": best_x,
    }


def plot(path: str, results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(6 * len(results), 4), squeeze=False)
    for ax, (name, r) in zip(axes[0], results.items(), strict=True):
        t = np.asarray(r["grid_s"]) / 60
        ax.step(t, r["dctjax"], where="post", label="dctjax optimise", color="C0")
        ax.step(t, r["cmaes_median"], where="post", label="CMA-ES median", color="C1")
        ax.step(t, r["cmaes_best"], where="post", label="CMA-ES best seed", color="C1", ls=":")
        ax.set(title=name, xlabel="wall clock (min, compiles included)")
        ax.set_ylabel("best feasible objective")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def summarise(runs: dict, grid: np.ndarray) -> dict:
    """The runs of one study and, at each time of `grid` (s), dctjax's best and CMA-ES's
    median and best over the seeds run so far."""
    out = {"runs": runs, "grid_s": grid.tolist()}
    out["dctjax"] = [best_at(runs["dctjax"]["curve"], t) for t in grid]
    if runs["cmaes"]:
        theirs = np.array([[best_at(r["curve"], t) for t in grid] for r in runs["cmaes"]])
        out["cmaes_median"] = np.median(theirs, axis=0).tolist()
        out["cmaes_best"] = theirs.min(axis=0).tolist()
    return out


def compare(study, seconds, grid, seeds, population, sigma, record) -> None:
    """The gradient run, then CMA-ES at each seed, on `study`; after each run
    `record(summarise(...))` with the runs so far."""
    runs = {"dctjax": None, "cmaes": []}
    # Alternately, so that a change of the machine's load falls on both methods.
    runs["dctjax"] = gradient_run(study, seconds)
    record(summarise(runs, grid))
    for seed in range(seeds):
        runs["cmaes"].append(cmaes_run(study, seconds, seed, population, sigma))
        record(summarise(runs, grid))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--studies", default="baseline,robust")
    p.add_argument("--minutes", type=float, default=20.0)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--population", type=int, default=None, help="CMA-ES population")
    p.add_argument("--sigma", type=float, default=CMA_SIGMA, help="CMA-ES initial step")
    a = p.parse_args(argv)
    names = a.studies.split(",")
    bad = [n for n in names if n not in STUDIES]
    if bad or a.minutes <= 0 or a.seeds < 1:
        p.error(f"--studies from {sorted(STUDIES)}, --minutes > 0, --seeds >= 1 (got {a})")
    try:
        # Refuses a folder that is not this script's earlier output before anything runs.
        staged = OutputFolder(a.out, JOB)
    except OutputError as e:
        p.error(str(e))
    partial = os.path.join(
        os.path.dirname(staged.target), f".{os.path.basename(staged.target)}.partial.json"
    )
    seconds = 60.0 * a.minutes
    here = os.path.dirname(os.path.abspath(__file__))
    results = {}
    meta = {"minutes": a.minutes, "seeds": a.seeds, "population": a.population, "sigma": a.sigma}
    grid = np.arange(60.0, seconds + 1e-9, 60.0)

    def write():
        # The runs so far, beside the output (the output folder appears only when all ran).
        write_json(partial, {"settings": meta, "studies": results})

    # The runs inside the staged folder: a run that raises (or Ctrl-C) removes it, and the
    # partial file keeps the runs that finished.
    with staged:
        for name in names:
            study = dctjax.load_study(os.path.join(here, STUDIES[name]))

            def record(summary, name=name):
                results[name] = summary
                write()

            compare(study, seconds, grid, a.seeds, a.population, a.sigma, record)
            r = results[name]
            rows = zip(grid / 60, r["dctjax"], r["cmaes_median"], r["cmaes_best"], strict=True)
            for t, o, m, b in rows:
                print(f"{name} {t:4.0f} min: dctjax {o:.4f}  CMA-ES median {m:.4f} best {b:.4f}")
        write_json(
            os.path.join(staged.path, "comparison.json"), {"settings": meta, "studies": results}
        )
        plot(os.path.join(staged.path, "comparison.png"), results)
    os.remove(partial)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
