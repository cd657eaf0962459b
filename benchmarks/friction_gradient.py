"""`jax.grad` of the shift cost under the smoothed friction law against finite differences,
with adaptive steps, at any speed scale, solver and tolerance:

    python -m benchmarks.friction_gradient [--scale 1] [--solver Tsit5] [--tol 1e-12] [--kappa K]

The cost is RMS jerk + torque-hole area over `cost_window` on the 0.6 s clutch shift, with
`Smoothed(scale, static_width=20)` on CL1 and CL2, with respect to the 25 schedule
parameters. The finite differences are those of the slow test
`tests/test_friction.py::test_smoothed_law_grad_with_adaptive_steps_matches_fd_for_every_schedule_parameter`
(`tests/_finite_differences.py`: Richardson central differences at h = 1e-3 max(|x|, 0.01),
shrunk where the CL2 lock-up moves by more than 20 us, one-sided for a throttle on a knot of
the engine map). Run from the repository root. Results: benchmarks/README.md ("the smoothed
law's gradient with adaptive steps").
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import equinox as eqx
import jax
import numpy as np
from tests._finite_differences import richardson_fd, schedule_vector

import dctjax  # noqa: F401  (float64)
from benchmarks.common import write_results
from dctjax._simulate import clutch_shift_scenario, simulate
from dctjax.analysis._metrics import cost_window, shift_cost, shift_times
from dctjax.dct._params import Params
from dctjax.hybrid import Smoothed, SolverConfig, controller_coefficients

THROTTLE_FIELDS = ("throttle", "inertia_throttle")
"""The schedule's throttle fractions: the inputs of the engine map, which is C1 at its knots."""


def gradient_check(
    scale=1.0, solver="Tsit5", tol=1e-12, t_end=0.6, event_atol=1e-9, newton_kappa=None
):
    """A dict: the settings, the cost, the solver steps, the first-call and forward seconds,
    and per schedule parameter the gradient, the finite difference and their relative
    difference (0 where both are exactly 0)."""
    params = Params()
    scenario = dataclasses.replace(clutch_shift_scenario(), t_end=t_end)
    law = Smoothed(scale, 20.0)
    config = SolverConfig(
        rtol=tol,
        atol=tol,
        event_atol=event_atol,
        solver=solver,
        newton_kappa=newton_kappa,
        **controller_coefficients(solver),
    )
    window = cost_window(scenario)
    x0, names, lower, rebuild = schedule_vector(scenario.schedule)

    def run(x):
        sc = eqx.tree_at(lambda s: s.schedule, scenario, rebuild(x))
        r = simulate(sc, params, config, check=False, friction=law)
        lock_up = shift_times(r, sc.schedule)[2]
        return shift_cost(r, params, window), lock_up, r.hybrid.num_steps.sum()

    full = jax.jit(run)

    def f(x):
        """(cost, lock-up time): what the finite differences take."""
        return full(x)[:2]

    t = time.perf_counter()
    cost, _, steps = full(x0)
    first = time.perf_counter() - t
    t = time.perf_counter()
    jax.block_until_ready(full(x0))
    forward = time.perf_counter() - t
    grad = np.asarray(jax.jit(jax.grad(lambda x: run(x)[0]))(x0))
    knots = set(np.asarray(params.engine.throttles).tolist())
    rows = []
    for i, name in enumerate(names):
        on_knot = name in THROTTLE_FIELDS and float(x0[i]) in knots
        h = 1e-3 * max(abs(float(x0[i])), 1e-2)
        fd, moved = richardson_fd(f, x0, i, h, lower[i], on_knot)
        if moved > 2e-5:
            fd, _ = richardson_fd(f, x0, i, h * 2e-5 / moved, lower[i], on_knot)
        g = float(grad[i])
        rel = 0.0 if g == 0.0 and fd == 0.0 else abs(g - fd) / max(abs(fd), 1e-300)
        rows.append({"parameter": name, "grad": g, "fd": fd, "rel": rel})
    return {
        "scale": scale,
        "solver": solver,
        "tol": tol,
        "newton_kappa": newton_kappa,
        "cost": float(cost),
        "steps": int(steps),
        "first_call_s": first,
        "forward_s": forward,
        "rows": rows,
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scale", type=float, default=1.0, help="speed scale v (rad/s)")
    p.add_argument("--solver", default="Tsit5", help="a diffrax solver name")
    p.add_argument("--tol", type=float, default=1e-12, help="rtol = atol")
    p.add_argument("--kappa", type=float, help="SolverConfig.newton_kappa (implicit solvers)")
    p.add_argument("--json", help="write the result here")
    args = p.parse_args(argv)
    out = gradient_check(args.scale, args.solver, args.tol, newton_kappa=args.kappa)
    print(f"cost {out['cost']:.8f}, {out['steps']} steps, forward {out['forward_s']:.3f} s")
    for r in out["rows"]:
        print(f"{r['parameter']:24s} grad {r['grad']:+.8e}  fd {r['fd']:+.8e}  rel {r['rel']:.1e}")
    print(f"largest relative difference {max(r['rel'] for r in out['rows']):.1e}")
    if args.json:
        write_results(args.json, out)


if __name__ == "__main__":
    main()
