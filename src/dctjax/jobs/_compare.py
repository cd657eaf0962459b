"""The gradient optimiser against a derivative-free baseline, CMA-ES (the `cmaes` package,
`pip install 'dctjax[cmaes]'`), on the same objective, constraints, start and box.

Both minimise the objective of `_optimise.Problem` with the constraints as an exact penalty
for CMA-ES (`EXACT_PENALTY` times the sum of the normalised violations, plus `EXACT_PENALTY`
for a synchroniser clash or a failed run); an infeasible point, or one that clashes, is never
"best", for either method. Simulations are counted alike: a forward run of the study is one simulation
(per alignment lane), a gradient evaluation is one simulation plus its measured cost ratio
(`gradient_ratio`: the time of one value-and-gradient over that of one forward run, timed on
this machine in alternation).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from ._optimise import CONSTRAINTS, METHOD_NAMES, Problem, clash

EXACT_PENALTY = 100.0
"""Weight of the normalised constraint violations in CMA-ES's cost (estimate: large against
the objective's start value, the sum of the weights, so that a feasible point always wins)."""

CMA_SIGMA = 0.05
"""Initial step of CMA-ES in the normalised design (0.5 bar, 5 ms of t_sync, 0.05 throttle;
estimate: five steps of projected Adam at its default learning rate)."""


def gradient_ratio(problem: Problem, repeats: int = 3) -> float:
    """Measured time of one value-and-gradient over one forward run at the start (both already
    compiled; the median of `repeats` alternations)."""
    u = problem.u0
    mult = problem.initial_multipliers()
    problem.evaluate(u)
    jax.block_until_ready(problem.value_and_grad(u, mult, 1.0))
    ratios = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        problem.evaluate(u)
        t1 = time.perf_counter()
        jax.block_until_ready(problem.value_and_grad(u, mult, 1.0))
        t2 = time.perf_counter()
        ratios.append((t2 - t1) / (t1 - t0))
    return float(np.median(ratios))


def penalised(problem: Problem, u) -> tuple[float, float, float, bool]:
    """(penalised cost, objective, largest normalised violation, clash) at u, forward only.
    `clash`: a lane's synchroniser locked without ring unblocking, or a lane's run failed
    (`_optimise.clash`, the check the gradient run applies to its accepted points)."""
    lanes = problem._lanes_jit(jnp.asarray(u), problem.windows)
    terms, g, _ = problem._evaluate(jnp.asarray(u), lanes)
    f = float(problem.objective(terms))
    v = sum(
        float(np.sum(np.maximum(np.asarray(g[k]) / problem.CONSTRAINT_SCALES[k], 0.0)))
        for k in CONSTRAINTS
    )
    clashed = clash(lanes)
    cost = f + EXACT_PENALTY * (v + float(clashed))
    return cost, f, problem.violation(g), clashed


def run_cmaes(
    problem: Problem,
    simulations: int,
    seed: int = 0,
    population: int | None = None,
    progress: bool = True,
    seconds: float | None = None,
    sigma: float = CMA_SIGMA,
) -> dict:
    """CMA-ES from the problem's start within its box, for `simulations` forward runs (each
    candidate costs `alignments` of them) or until `seconds` (s, wall clock from the call)
    have passed; returns the best feasible objective after each simulation count (`curve`)
    and the wall-clock second at which each was reached (`times`)."""
    from cmaes import CMA

    lanes = int(problem.alignments.size)
    bounds = np.stack([problem.lower, problem.upper], axis=1)
    opt = CMA(
        mean=np.clip(problem.u0, problem.lower, problem.upper),
        sigma=sigma,
        bounds=bounds,
        seed=seed,
        population_size=population,
    )
    used, best, curve, times, best_x = 0, np.inf, [], [], problem.u0.copy()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=simulations, desc="cma-es", unit="sim")
    t0 = time.perf_counter()
    while used + lanes <= simulations:
        told = []
        for _ in range(opt.population_size):
            if used + lanes > simulations or (
                seconds is not None and time.perf_counter() - t0 >= seconds
            ):
                break
            x = opt.ask()
            cost, f, v, clashed = penalised(problem, x)
            used += lanes
            if v <= problem.study.optimiser.feasibility_tol and not clashed and f < best:
                best, best_x = f, x.copy()
            curve.append((used, best))
            times.append(time.perf_counter() - t0)
            told.append((x, cost))
            if bar is not None:
                bar.update(lanes)
                bar.set_postfix(best=f"{best:.4f}")
        if len(told) < opt.population_size:
            break
        opt.tell(told)
    if bar is not None:
        bar.close()
    return {
        "curve": curve,
        "times": times,
        "best_objective": best,
        "best_x": best_x.tolist(),
        "simulations": used,
        "seconds": time.perf_counter() - t0,
    }


def gradient_curve(record: dict, ratio: float, lanes: int, tol: float) -> list[tuple[float, float]]:
    """(equivalent simulations, best objective so far among points with violation <= `tol`
    and no clash) after each gradient step of an `optimise` record: a gradient counts 1 +
    `ratio` simulations, each forward run of a line search one (all times `lanes`)."""
    out, best, used = [], np.inf, 0.0
    for h in record["history"]:
        used += (1.0 + ratio) * lanes
        if h["violation"] <= tol and not h["clash"]:
            best = min(best, h["objective"])
        out.append((used, best))
        # The line search that follows this point's gradient leads to the next point.
        used += h.get("forward_evaluations", 0) * lanes
    return out


def compare(
    problem: Problem,
    record: dict,
    budget_factor: float = 10.0,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """CMA-ES with `budget_factor` times the gradient run's equivalent simulations; both
    curves, the simulations each needed to reach CMA-ES's final cost, and the ratio."""
    ratio = gradient_ratio(problem)
    lanes = int(problem.alignments.size)
    grad = gradient_curve(record, ratio, lanes, problem.study.optimiser.feasibility_tol)
    budget = int(np.ceil(budget_factor * grad[-1][0]))
    cma = run_cmaes(problem, budget, seed=seed, progress=progress)
    target = cma["best_objective"]

    def first(curve, level):
        return next((n for n, c in curve if c <= level), None)

    g_n = first(grad, target)
    c_n = first(cma["curve"], target)
    return {
        "method": record.get("method", "adam"),
        "gradient_ratio": ratio,
        "gradient_curve": grad,
        "cmaes": cma,
        "cmaes_final_objective": target,
        "gradient_final_objective": grad[-1][1],
        "gradient_simulations_to_cmaes_final": g_n,
        "cmaes_simulations_to_its_final": c_n,
        "speed_up": (c_n / g_n) if (g_n and c_n) else None,
    }


def plot_comparison(path: str, comparison: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    g = np.asarray(comparison["gradient_curve"], dtype=float)
    c = np.asarray(comparison["cmaes"]["curve"], dtype=float)
    ax.step(
        g[:, 0],
        g[:, 1],
        where="post",
        label=(
            f"projected {METHOD_NAMES.get(comparison.get('method'), 'Adam')} "
            f"(gradient = 1 + {comparison['gradient_ratio']:.1f} sims)"
        ),
    )
    ax.step(c[:, 0], c[:, 1], where="post", label="CMA-ES")
    ax.set(
        xscale="log",
        xlabel="simulations",
        ylabel="best feasible objective",
        title="gradient vs CMA-ES, same objective, constraints and start",
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
