"""Cost and smoothness of the two friction laws on the `clutch-shift` scenario (section 6 of
`benchmarks/run.py`, or alone: `python -m benchmarks.friction_cost [--quick] [--scale V]`).

- forward time, solver steps, compile time and `jax.value_and_grad` time of the shift cost
  (`_metrics.shift_cost` over `cost_window`, with respect to the 25 schedule parameters) under
  the exact law (`SOLVER_PRESETS["exact"]`) and under `Smoothed(V, static_width=20)` on CL1
  and CL2 (`SOLVER_PRESETS["smoothed"]`), with the ratios smoothed / exact;
- a sweep of `cl2_inertia_pressure` (the CL2 pressure of the inertia phase, bar) over +-10 %
  of its default: the shift cost and its `jax.grad` under both laws, written as
  `friction_sweep.png` (cost and gradient on shared axes; the gradient beside the central
  differences of the swept cost) and returned in the results.

`--quick` is a smoke run of this code: a 0.3 s horizon, two sweep points, and no forward
program (its time, compile and ratios are None), so that each law compiles one program.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import dctjax  # noqa: F401  (float64)
from benchmarks.common import best_time, write_results
from dctjax._simulate import clutch_shift_scenario, simulate
from dctjax.analysis._metrics import cost_window, shift_cost
from dctjax.dct._params import Params
from dctjax.hybrid import SOLVER_PRESETS, Smoothed

SCALE = 0.01
"""rad/s: the smoothed law's speed scale here (the smallest of `compare-friction`'s default
scales that the smoothed preset solves in seconds)."""


class ShiftCostPrograms:
    """The shift cost (`shift_cost` over `cost_window`) of `scenario` as a function of its
    schedule vector `x0` (the schedule's inexact leaves, raveled), under `config` and the
    friction law `law` (None: the exact law); its programs are jitted on first use:

    - `forward(x) -> (cost, solver steps)`;
    - `value_grad(x) -> ((cost, solver steps), d cost / dx)` (`jax.value_and_grad`).

    Built through `shift_cost_programs`, which hands back the same object for equal inputs, so
    that two benchmark sections of one run on the same cost share its compiles."""

    def __init__(self, scenario, params, config, law):
        self.key = (scenario, params, config, law)
        arrs, static = eqx.partition(scenario.schedule, eqx.is_inexact_array)
        self.x0, unravel = ravel_pytree(arrs)
        self.names = [
            f.name
            for f in dataclasses.fields(scenario.schedule)
            if eqx.is_inexact_array(getattr(scenario.schedule, f.name))
        ]
        window = cost_window(scenario)

        def run(x, config):
            schedule = eqx.combine(unravel(x), static)
            sc = eqx.tree_at(lambda s: s.schedule, scenario, schedule)
            r = simulate(sc, params, config, friction=law)
            return shift_cost(r, params, window), jnp.sum(r.hybrid.num_steps)

        self._run = run
        self._cost_and_steps = lambda x: run(x, config)
        self._forward = self._value_grad = None
        self._first_call_s = {}

    def called(self, which):
        """Whether `which` has had its first call (through `first_call`) in this process."""
        return which in self._first_call_s

    def first_call(self, which, x):
        """`which` ("forward" or "value_grad") at `x`, and the seconds of its first call in
        this process (its compile plus one run), whichever section made it."""
        f = getattr(self, which)
        t = time.perf_counter()
        out = jax.block_until_ready(f(x))
        self._first_call_s.setdefault(which, time.perf_counter() - t)
        return out, self._first_call_s[which]

    def cost_under(self, config):
        """The cost alone, `x -> cost`, with another `SolverConfig` (not jitted)."""
        return lambda x: self._run(x, config)[0]

    @property
    def forward(self):
        if self._forward is None:
            self._forward = jax.jit(self._cost_and_steps)
        return self._forward

    @property
    def value_grad(self):
        if self._value_grad is None:
            self._value_grad = jax.jit(jax.value_and_grad(self._cost_and_steps, has_aux=True))
        return self._value_grad


_PROGRAMS: list[ShiftCostPrograms] = []


def shift_cost_programs(scenario, params, config, law=None) -> ShiftCostPrograms:
    """The `ShiftCostPrograms` of these inputs, built once per process for equal inputs
    (`equinox.tree_equal`: same structure, static fields and array values)."""
    key = (scenario, params, config, law)
    for programs in _PROGRAMS:
        if bool(eqx.tree_equal(programs.key, key)):
            return programs
    _PROGRAMS.append(ShiftCostPrograms(scenario, params, config, law))
    return _PROGRAMS[-1]


def _law_figures(programs, repeat=2, forward=True):
    """The figures of one law from its `ShiftCostPrograms`. `forward=False` (`--quick`) builds
    no forward program: the forward time, its compile and the ratio to it are then None."""
    x0 = programs.x0
    figures = {"forward_s": None, "compile_s": None}
    if forward:
        _, first = programs.first_call("forward", x0)
        t_fwd = best_time(programs.forward, x0, repeat=repeat)
        figures = {"forward_s": t_fwd, "compile_s": first - t_fwd}
    # The cost and its gradient in one pass (reverse mode computes the cost anyway); the sweep
    # reuses this compiled function.
    shared = programs.called("value_grad")
    ((c, steps), _), first_grad = programs.first_call("value_grad", x0)
    t_grad = best_time(programs.value_grad, x0, repeat=1)
    return figures | {
        "cost": float(c),
        "steps": int(steps),
        "grad_s": t_grad,
        "grad_compile_s": first_grad - t_grad,
        "grad_over_forward": None if figures["forward_s"] is None else t_grad / t_fwd,
        "grad_compiled_by_another_section": shared,
    }


def friction_cost(
    quick=False, scale=SCALE, points=50, plot="benchmarks/friction_sweep.png", params=None
):
    """The figures of the module docstring as a dict (and the sweep plot at `plot`); `params`
    defaults to `Params()`."""
    params = Params() if params is None else params
    scenario = clutch_shift_scenario()
    repeat = 2
    if quick:
        # A smoke run: the smoothed law's runs take seconds each even on this horizon, and
        # each law builds its gradient program only (no forward program to time).
        scenario = dataclasses.replace(scenario, t_end=0.3)
        points, repeat = 2, 1
    laws = {
        "exact": (SOLVER_PRESETS["exact"], None),
        "smoothed": (SOLVER_PRESETS["smoothed"], Smoothed(scale, 20.0)),
    }
    res = {"scenario": scenario.name, "t_end_s": scenario.t_end, "speed_scale_radps": scale}
    sweep = {}
    for label, (base, law) in laws.items():
        config = dataclasses.replace(base, n_phases=scenario.max_phases)
        programs = shift_cost_programs(scenario, params, config, law)
        x0 = programs.x0
        i = programs.names.index("cl2_inertia_pressure")
        p0 = float(x0[i])
        ps = np.linspace(0.9 * p0, 1.1 * p0, points)
        sweep["cl2_inertia_pressure_bar"] = ps.tolist()
        figures = _law_figures(programs, repeat, forward=not quick)
        res[label] = figures | {"solver": config.solver}
        values, grads = [], []
        for p in ps:
            (v, _), g = programs.value_grad(x0.at[i].set(p))
            values.append(float(v))
            grads.append(float(g[i]))
        sweep[label] = {"cost": values, "grad": grads}
    res["ratios_smoothed_over_exact"] = {
        k: res["smoothed"][k] / res["exact"][k]
        for k in ("forward_s", "steps", "compile_s", "grad_s")
        if res["exact"][k] is not None
    }
    res["sweep"] = sweep
    if plot:
        _plot(sweep, plot, scale)
        res["sweep_plot"] = plot
    return res


def _plot(sweep, path, scale):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ps = np.asarray(sweep["cl2_inertia_pressure_bar"])
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    for label, style in (("exact", "-"), ("smoothed", "--")):
        name = label if label == "exact" else f"smoothed v = {scale:g} rad/s"
        c = np.asarray(sweep[label]["cost"])
        g = np.asarray(sweep[label]["grad"])
        a.plot(ps, c, style, marker=".", label=name)
        b.plot(ps, g, style, marker=".", label=f"{name}: jax.grad")
        mid = 0.5 * (ps[1:] + ps[:-1])
        b.plot(mid, np.diff(c) / np.diff(ps), style, lw=0.6, alpha=0.6, label=f"{name}: FD")
    a.set_xlabel("cl2_inertia_pressure (bar)")
    a.set_ylabel("shift cost")
    b.set_xlabel("cl2_inertia_pressure (bar)")
    b.set_ylabel("d cost / d pressure (1/bar)")
    a.legend(fontsize=7)
    b.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report(res) -> str:
    lines = [f"friction laws on {res['scenario']} ({res['t_end_s']} s):"]
    for label in ("exact", "smoothed"):
        f = res[label]
        if f["forward_s"] is None:  # --quick: no forward program
            forward, ratio = "forward not timed", ""
        else:
            forward = f"forward {f['forward_s'] * 1e3:8.1f} ms  compile {f['compile_s']:5.1f} s"
            ratio = f"= {f['grad_over_forward']:.1f} forward, "
        lines.append(
            f"  {label:8s} {f['solver']:9s} {forward}  steps {f['steps']:7d}  grad "
            f"{f['grad_s'] * 1e3:8.1f} ms ({ratio}compile {f['grad_compile_s']:.1f} s)"
        )
    r = res["ratios_smoothed_over_exact"]
    lines.append(
        "  smoothed / exact: " + ", ".join(f"{k.removesuffix('_s')} {v:.2f}x" for k, v in r.items())
    )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scale", type=float, default=SCALE)
    ap.add_argument("--points", type=int, default=50)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    res = friction_cost(args.quick, args.scale, args.points)
    print(report(res))
    if args.out:
        write_results(args.out, res)
    return res


if __name__ == "__main__":
    main()
