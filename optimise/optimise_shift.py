"""Optimise the clutch-to-clutch shift schedule with optax: gradients of jerk and torque hole
through the hybrid solve.

    python -m optimise.optimise_shift --steps 30 --out out/optimise

Minimises `dctjax.shift_cost` (RMS vehicle jerk in m/s^3 + smoothed torque-hole area in N m s,
over the fixed window from the nominal preparation start to the end of the run) of the
`clutch-shift` scenario with respect to the torque- and inertia-phase controls below, by
projected Adam: each Adam step on the parameters scaled by their start values, then a projection
onto the schedule's allowed ranges (pressures within [PRESSURE_FLOOR, max_pressure], durations
within [DURATION_FLOOR, 5x their start]); every projection that changes a value is written to the
history, nothing is clamped silently. Writes `optimise.json` (cost, the parameters and the
gradient at every step) and `optimise.png` (cost history; CL2 pressure and output torque before
and after).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

import dctjax
from dctjax import SolverConfig, clutch_shift_scenario, output_torque, shift_cost, simulate

CONTROLS = ("cl2_torque_pressure", "cl2_inertia_pressure", "torque_duration", "inertia_ramp",
            "throttle_cut")
"""Schedule fields optimised: the torque-phase CL2 level (bar), the inertia-phase CL2 level
(bar), the torque-phase duration (s), the ramp into the inertia phase (s), the throttle cut (s)."""

PRESSURE_FLOOR = 0.5
"""bar: lowest pressure level the projection allows (estimate: below ~0.5 bar CL2 would not
be past its kiss point, parameters.md s.3, and the shift would not happen)."""

DURATION_FLOOR = 2.0e-3
"""s: shortest ramp or phase duration the projection allows (estimate: the schedule's command
`edge`, below which a ramp is a step)."""

HORIZON = 0.8
"""s: the run ends 0.3 s after the nominal lock-up (0.51 s), so the lock-up clunk and the
start of the 4th-gear shuffle are in the cost, and a lock-up up to ~0.2 s later still is."""

CONFIG = SolverConfig(max_steps=100, checkpoints=100, n_phases=150, solver="Bosh3")
"""Short phases with a checkpoint at every step: `jax.grad` without recomputation
(`SolverConfig` docstring; ~11 k steps on this horizon, so 150 phases). diffrax's Bosh3, named
so that it stays if the default changes: its stage loop makes a smaller backward pass than
`UnrolledBosh3`'s (`_solvers`)."""


def _bounds(schedule):
    lo, hi = [], []
    for name in CONTROLS:
        x0 = float(getattr(schedule, name))
        if name.endswith("pressure"):
            lo.append(PRESSURE_FLOOR)
            hi.append(float(schedule.max_pressure))
        else:
            lo.append(DURATION_FLOOR)
            hi.append(5.0 * x0)
    return np.array(lo), np.array(hi)


def make_cost(params=None, horizon=HORIZON, config=CONFIG):
    """(cost(x), scenario): the shift cost as a function of the CONTROLS vector x."""
    params = dctjax.Params() if params is None else params
    scenario = dataclasses.replace(clutch_shift_scenario(), t_end=horizon)
    window = (float(scenario.schedule.t_prep), horizon)

    def with_controls(x):
        return eqx.tree_at(lambda s: [getattr(s.schedule, n) for n in CONTROLS], scenario,
                           [x[i] for i in range(len(CONTROLS))])

    def cost(x):
        return shift_cost(simulate(with_controls(x), params, config), params, window)

    return cost, scenario, with_controls, params


def run(steps: int = 30, learning_rate: float = 0.03, out: Path | None = None,
        horizon: float = HORIZON) -> dict:
    """Projected Adam for `steps` steps; returns (and writes to `out`, if given) the history."""
    cost, scenario, with_controls, params = make_cost(horizon=horizon)
    x0 = jnp.array([float(getattr(scenario.schedule, n)) for n in CONTROLS])
    lo, hi = _bounds(scenario.schedule)
    value_and_grad = jax.jit(jax.value_and_grad(lambda u: cost(u * x0)))
    optimiser = optax.adam(learning_rate)
    u = jnp.ones_like(x0)
    state = optimiser.init(u)
    history = []
    t_start = time.perf_counter()
    for k in range(steps + 1):
        c, g = value_and_grad(u)
        if not (np.isfinite(float(c)) and np.all(np.isfinite(np.asarray(g)))):
            raise FloatingPointError(f"optimise: cost or gradient not finite at step {k}: "
                                     f"cost {float(c)}, x {np.asarray(u * x0)}")
        history.append({"step": k, "cost": float(c), "x": (np.asarray(u * x0)).tolist(),
                        "grad": (np.asarray(g) / np.asarray(x0)).tolist(),
                        "seconds": time.perf_counter() - t_start})
        print(f"step {k:3d}  cost {float(c):.6f}  "
              + "  ".join(f"{n} {v:.5g}" for n, v in zip(CONTROLS, np.asarray(u * x0),
                                                          strict=True)), flush=True)
        if k == steps:
            break
        updates, state = optimiser.update(g, state, u)
        u = optax.apply_updates(u, updates)
        x = np.asarray(u * x0)
        projected = np.clip(x, lo, hi)
        moved = [CONTROLS[i] for i in np.flatnonzero(projected != x)]
        if moved:
            history[-1]["projected"] = moved
            u = jnp.asarray(projected) / x0
    result = {"controls": list(CONTROLS), "start": np.asarray(x0).tolist(),
              "best": min(history, key=lambda h: h["cost"]), "history": history,
              "horizon_s": horizon, "learning_rate": learning_rate}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "optimise.json").write_text(json.dumps(result, indent=1))
        _plot(out / "optimise.png", result, with_controls, params)
    return result


def _plot(path, result, with_controls, params):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    axes[0].plot([h["cost"] for h in result["history"]], "o-")
    axes[0].set(xlabel="Adam step", ylabel="RMS jerk + hole area", title="shift cost")
    for label, x in (("start", result["start"]), ("best", result["best"]["x"])):
        r = simulate(with_controls(jnp.asarray(x)), params, CONFIG)
        ts = np.asarray(r.ts)
        axes[1].plot(ts, np.asarray(r.actuators[:, 1]), label=label)
        axes[2].plot(ts, np.asarray(output_torque(r, params)), label=label)
    axes[1].set(xlabel="t (s)", ylabel="CL2 pressure (bar)", title="CL2 pressure")
    axes[2].set(xlabel="t (s)", ylabel="N m", title="output torque")
    for ax in axes[1:]:
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--learning-rate", type=float, default=0.03)
    p.add_argument("--horizon", type=float, default=HORIZON)
    p.add_argument("--out", type=Path, default=Path("out/optimise"))
    a = p.parse_args(argv)
    if a.steps < 0:
        p.error(f"--steps: allowed >= 0, got {a.steps}")
    if not 0.0 < a.learning_rate < 1.0:
        p.error(f"--learning-rate: allowed (0, 1), got {a.learning_rate}")
    r = run(a.steps, a.learning_rate, a.out, a.horizon)
    print(f"best cost {r['best']['cost']:.6f} at step {r['best']['step']} "
          f"(start {r['history'][0]['cost']:.6f}); wrote {a.out}/optimise.json, optimise.png")


if __name__ == "__main__":
    main()
