"""Benchmarks of dctjax against what a user would pick instead, all figures from one run.

    python -m benchmarks.run [--quick] [--only SECTION]... [--out benchmarks/results.json]

1. Forward: the `baseline` study (synchroniser from 0.7 s and the clutch-to-clutch shift, 1.8 s;
   8 events with the default parameters, about 110 with `paper_exact`) with dctjax after compile (and with `UnrolledBosh3`, the same method with
   its stages unrolled, in place of diffrax's Bosh3), against scipy `solve_ivp` (RK45 with terminal
   event functions for the same guards, restarted in the new mode by the same transition
   function; the right-hand side is dctjax's own vector field, jit-compiled and called from
   numpy), at the same rtol/atol, and with the paper's max step 1e-5 s. Steps, right-hand-side
   evaluations and the largest deviation of the engine speed between the trajectories. The
   forward solve's step profile (`Result.step_profile`): per phase its span, steps accepted and
   rejected and the event that ended it.
2. Compile time of the forward solve and of its gradient.
3. Gradient of the shift cost with respect to all schedule parameters, on the `clutch-shift`
   scenario (the cost and its FD check are defined there): time against one forward solve and
   against finite differences (P + 1 forward solves); reverse mode (diffrax's recursive
   checkpointing: `jax.value_and_grad` at the default settings, `jax.grad` with
   `GRADIENT_CONFIG`'s short phases) and forward mode (`jax.jacfwd` with `SolverConfig(adjoint=
   "forward")`, one pass carrying P tangents). Each gradient is timed in alternation with the
   forward solve it is divided by (`_time_against`), so a ratio does not mix two stretches
   of a machine whose speed drifts.
4. Monte-Carlo: simulations per second with vmap over N chamfer alignments (the synchroniser
   engagement, 0 to 0.86 s) against a Python loop of single runs (both with `UnrolledBosh3`); the
   batch uses short phases (`MC_CONFIG`: at most `max_steps` steps or `save_window` output
   points a phase), so that lanes whose events differ in number do not queue their long
   phases one after another; peak memory.
5. Work-precision on `clutch-shift`: error against a tight reference (rtol 1e-11) and time,
   rtol 1e-3 ... 1e-8.
6. Friction laws on `clutch-shift` (`benchmarks/friction_cost.py`): forward, steps, compile and
   `jax.grad` time of the shift cost under the exact and the smoothed law, their ratios, and a
   50-point sweep of the CL2 inertia-phase pressure (cost and gradient of both laws,
   `friction_sweep.png` beside the results file). The exact law's programs are section 3's
   default ones (`friction_cost.shift_cost_programs`): compiled once when both sections run.
7. Drive (`benchmarks/drive.py`): the 30 s wide-open-throttle drive of the six-speed set
   through its gears, forward and compile, beside the baseline study's.

Results with their date and machine, and where the gradient time goes: benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from scipy.integrate import solve_ivp

import dctjax  # noqa: F401  (float64)
from benchmarks.common import best_time, write_results
from benchmarks.drive import drive_section
from benchmarks.friction_cost import shift_cost_programs
from dctjax._simulate import (
    SCENARIOS,
    clutch_shift_scenario,
    output_grid,
    simulate,
    synchroniser_study,
)
from dctjax.dct._params import Params
from dctjax.dct._powertrain import initial_state, make_powertrain
from dctjax.hybrid import (
    INTEGRAL_CONTROLLER,
    SolverConfig,
    event_guard,
    event_transition,
    fresh_memory,
    status_code,
    vector_field,
)

# Monte-Carlo batches: phases of at most 64 output points (32 ms) or 500 steps, so lanes stay
# in step; 80 phases cover 0.86 s (27 windows) plus the ~10 events of an engagement. The
# unrolled Bosh3 (`_solvers`): faster forward, and a batch compiles once. The loop of single
# runs it is compared with uses the same solver.
MC_CONFIG = SolverConfig(n_phases=80, max_steps=500, save_window=64, solver="UnrolledBosh3")
# Reverse-mode gradients: phases of at most 100 steps, each step a checkpoint, so the backward
# pass recomputes nothing (diffrax's default keeps O(log max_steps) checkpoints a phase and
# recomputes ~5 times over); memory ~ steps x solver state. diffrax's Bosh3: its stage loop
# makes a smaller backward pass than `UnrolledBosh3` (`_solvers`).
GRADIENT_CONFIG = SolverConfig(n_phases=200, max_steps=100, checkpoints=100, solver="Bosh3")


def _rel_to_max(g, ref):
    """Largest component difference of two gradients, relative to the largest of `ref`."""
    ref = np.asarray(ref)
    return float(np.max(np.abs(np.asarray(g) - ref)) / np.max(np.abs(ref)))


def _first_call(f, *args):
    """`f(*args)` and the seconds it took: compile plus one run, on the first call of a jit."""
    t = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    return out, time.perf_counter() - t


def _time_against(forward, f, *args, repeat=3):
    """Best times (s) of `forward` and `f`, timed in alternation so that both see the same
    stretch of a machine whose speed drifts (+-30 % over minutes on the 2-core CI box)."""
    best_forward = best_f = np.inf
    for _ in range(repeat):
        best_forward = min(best_forward, best_time(forward, *args, repeat=1))
        best_f = min(best_f, best_time(f, *args, repeat=1))
    return best_forward, best_f


def scipy_hybrid(params, scenario, rtol, atol, max_step=np.inf):
    """The same hybrid model, integrated phase by phase by scipy's RK45 with events.

    Returns the engine speed on the output grid, steps, right-hand-side evaluations and the
    integration time (s), which excludes compiling the jitted right-hand side, guard and
    transition (they are called once first).
    """
    system = make_powertrain(
        params, scenario.schedule, scenario.chamfer_alignment, scenario.engine_speed
    )
    net = system.network
    n_phases = scenario.max_phases
    memory = fresh_memory(3, net.size)
    y0, mode = initial_state(system, scenario.state, scenario.engine_speed, 0.0, memory)
    frame = y0.omega
    memory = eqx.tree_at(lambda m: m.frame_speed, memory, frame)
    flat0, unravel = ravel_pytree(y0)
    # Mode and memory travel as one flat array too: flat arguments keep the per-call dispatch of
    # the jitted functions small (pytree arguments cost ~0.2 ms a call here).
    _, unravel_mm = ravel_pytree((mode, memory))

    def args_of(m):
        md, mm = unravel_mm(m)
        return (system, eqx.tree_at(lambda q: q.stage, md, md.stage.astype(jnp.int32)), mm, 1e-7)

    rhs = jax.jit(lambda t, x, m: ravel_pytree(vector_field(t, unravel(x), args_of(m)))[0])
    guard = jax.jit(lambda t, x, m: event_guard(t, unravel(x), args_of(m)))

    def _step(t, x, m):
        _, md, mm, _ = args_of(m)
        y, md, mm, *_ = event_transition(system, t, unravel(x), md, mm, jnp.asarray(True), 1e-7)
        return ravel_pytree(y)[0], ravel_pytree((md, mm))[0]

    transition = jax.jit(_step)
    ts = output_grid(scenario)
    t, x = 0.0, np.asarray(flat0)
    m = np.asarray(ravel_pytree((mode, memory))[0])
    jax.block_until_ready((rhs(t, x, m), guard(t, x, m), transition(t, x, m)))
    start = time.perf_counter()
    omega1 = np.full(ts.shape, np.nan)
    nfev = steps = 0
    for _ in range(n_phases):

        def ev(tt, xx, m=m):
            return float(guard(tt, xx, m))

        ev.terminal, ev.direction = True, -1
        sol = solve_ivp(
            lambda tt, xx, m=m: np.asarray(rhs(tt, xx, m)),
            (t, scenario.t_end),
            x,
            method="RK45",
            rtol=rtol,
            atol=atol,
            max_step=max_step,
            events=ev,
            dense_output=True,
        )
        nfev += sol.nfev
        steps += len(sol.t) - 1
        t_stop = sol.t[-1]
        sel = (ts >= t) & (ts <= t_stop)
        if sel.any():
            omega1[sel] = sol.sol(ts[sel])[net.size]  # omega[0] follows theta in State
        if sol.status != 1:
            break
        x_new, m_new = transition(t_stop, sol.y[:, -1], m)
        t, x, m = t_stop, np.asarray(x_new), np.asarray(m_new)
    return omega1, steps, nfev, time.perf_counter() - start


def _studies(quick):
    """(forward study, Monte-Carlo engagement, gradient and work-precision scenario)."""
    study = SCENARIOS["baseline"]()
    engagement = dataclasses.replace(synchroniser_study("engagement"), t_end=0.86, max_phases=24)
    shift = clutch_shift_scenario()
    if quick:
        study = dataclasses.replace(engagement, t_end=0.75)
        shift = dataclasses.replace(shift, t_end=0.3)
    return study, engagement, shift


def forward_section(res, params, quick, out):
    """1-2. Forward, compile, step profile, UnrolledBosh3 and scipy; the report lines."""
    study, _, _ = _studies(quick)
    config = SolverConfig(n_phases=study.max_phases)
    res.update(
        study=study.name,
        t_end_s=study.t_end,
        rtol=float(config.rtol),
        atol=float(config.atol),
        solver=config.solver,
    )
    scenario = study
    # 1-2. Forward and compile.
    # The config is an argument: its tolerances and controller coefficients are traced, so
    # the integral controller below runs the same compiled solve.
    fwd = eqx.filter_jit(lambda p, s, c: simulate(s, p, c))
    r, first = _first_call(fwd, params, scenario, config)
    t_fwd = best_time(fwd, params, scenario, config)
    res["forward_s"] = t_fwd
    res["forward_compile_s"] = first - t_fwd
    res["forward_steps"] = int(np.sum(np.asarray(r.hybrid.num_steps)))
    # Per phase: span, steps accepted and rejected, the ending event (`Result.step_profile`;
    # its wall times split the measured forward time by steps, an estimate).
    profile = r.step_profile(t_fwd)
    res["forward_step_profile"] = profile.to_dict()
    # The size of the program XLA compiles: a machine-independent companion of the compile
    # time, which drifts with the machine's load.
    res["forward_stablehlo_lines"] = fwd.lower(params, scenario, config).as_text().count("\n")
    ours = np.asarray(r.omega[:, 0])
    # The cost per accepted step against diffrax's integral step-size controller, the default
    # before the PI controller: the same compiled solve (the coefficients are traced), timed
    # in alternation with the default.
    integral = dataclasses.replace(config, **INTEGRAL_CONTROLLER)
    r_int = jax.block_until_ready(fwd(params, scenario, integral))
    t_def, t_int = _time_against(
        lambda: fwd(params, scenario, config), lambda: fwd(params, scenario, integral)
    )
    p_def, p_int = r.step_profile(t_def), r_int.step_profile(t_int)
    res["forward_integral_controller"] = {
        "time_s": t_int,
        "default_time_s": t_def,
        "accepted": p_int.accepted,
        "rejected": p_int.rejected,
        "default_accepted": p_def.accepted,
        "default_rejected": p_def.rejected,
        "cost_per_accepted_step_s": t_int / p_int.accepted,
        "default_cost_per_accepted_step_s": t_def / p_def.accepted,
        "max_engine_speed_deviation_radps": float(
            np.nanmax(np.abs(np.asarray(r_int.omega[:, 0]) - ours))
        ),
    }
    # The same method with its stages unrolled (`_solvers.UnrolledBosh3`, the Monte-Carlo
    # solver) instead of diffrax's stage loop: what the unrolling buys, and what it costs.
    fwd_alt = eqx.filter_jit(
        lambda p, s: simulate(s, p, SolverConfig(n_phases=study.max_phases, solver="UnrolledBosh3"))
    )
    r_alt, first = _first_call(fwd_alt, params, scenario)
    t_alt = best_time(fwd_alt, params, scenario)
    res["forward_unrolled_bosh3"] = {
        "time_s": t_alt,
        "compile_s": first - t_alt,
        "steps": int(np.sum(np.asarray(r_alt.hybrid.num_steps))),
        "max_engine_speed_deviation_radps": float(
            np.nanmax(np.abs(np.asarray(r_alt.omega[:, 0]) - ours))
        ),
    }
    w, steps, nfev, dt = scipy_hybrid(params, scenario, config.rtol, config.atol)
    res["scipy"] = {
        "time_s": dt,
        "steps": steps,
        "rhs_evaluations": nfev,
        "ratio_to_dctjax": dt / t_fwd,
        "max_engine_speed_deviation_radps": float(np.nanmax(np.abs(w - ours))),
    }
    if not quick:
        # The paper's max step 1e-5 s: 1e5 steps per simulated second at ~1 ms a step here, so
        # it is timed over the first `short` s (steady driving, no event) and scaled to t_end.
        short = 0.02
        sc_short = dataclasses.replace(scenario, t_end=short)
        _, steps, nfev, dt = scipy_hybrid(params, sc_short, config.rtol, config.atol, 1e-5)
        res["scipy_max_step_1e-5"] = {
            "time_s": dt * scenario.t_end / short,
            "steps": int(steps * scenario.t_end / short),
            "rhs_evaluations": int(nfev * scenario.t_end / short),
            "ratio_to_dctjax": dt * scenario.t_end / short / t_fwd,
            "note": f"timed over the first {short} s and scaled to {scenario.t_end} s",
        }

    lines = []
    lines.append(
        f"forward            {t_fwd * 1e3:9.1f} ms  steps {res['forward_steps']}  "
        f"compile {res['forward_compile_s']:.1f} s  "
        f"({res['forward_stablehlo_lines']} StableHLO lines)"
    )
    lines.append(profile.table())
    s = res["forward_integral_controller"]
    lines.append(
        f"forward, integral controller {s['time_s'] * 1e3:.1f} ms  steps {s['accepted']} + "
        f"{s['rejected']} rejected, {s['cost_per_accepted_step_s'] * 1e6:.2f} us an accepted "
        f"step; default (PI) {s['default_time_s'] * 1e3:.1f} ms  {s['default_accepted']} + "
        f"{s['default_rejected']}, {s['default_cost_per_accepted_step_s'] * 1e6:.2f} us: "
        f"{s['cost_per_accepted_step_s'] / s['default_cost_per_accepted_step_s']:.2f}x lower "
        f"per accepted step  max |dw1| {s['max_engine_speed_deviation_radps']:.2e} rad/s"
    )
    s = res["forward_unrolled_bosh3"]
    lines.append(
        f"forward, UnrolledBosh3 {s['time_s'] * 1e3:.1f} ms  steps {s['steps']}  "
        f"({t_fwd / s['time_s']:.2f}x faster than the default)  compile {s['compile_s']:.1f} s"
        f"  max |dw1| {s['max_engine_speed_deviation_radps']:.2e} rad/s"
    )
    for label in ("scipy", "scipy_max_step_1e-5"):
        if label in res:
            s = res[label]
            lines.append(
                f"{label:<19}{s['time_s'] * 1e3:9.1f} ms  steps {s['steps']}  rhs "
                f"{s['rhs_evaluations']}  ratio {s['ratio_to_dctjax']:.1f}x  "
                + (
                    f"max |dw1| {s['max_engine_speed_deviation_radps']:.2e} rad/s"
                    if "note" not in s
                    else s["note"]
                )
            )
    return lines


def gradient_section(res, params, quick, out):
    """3. Gradient of the shift cost: reverse (default and short phases) and forward mode."""
    _, _, shift = _studies(quick)
    scenario = shift
    config = SolverConfig(n_phases=shift.max_phases)
    res["gradient_study"] = shift.name
    # The default setting's programs are the exact law's of the friction section (the same
    # scenario and config): built once if both sections run.
    programs = shift_cost_programs(scenario, params, config)
    x0, cost_with = programs.x0, programs.cost_under
    cost_j, value_grad_j = programs.forward, programs.value_grad
    programs.first_call("forward", x0)
    (_, g_rev), first = programs.first_call("value_grad", x0)
    t_cost, t_grad = _time_against(cost_j, value_grad_j, x0)
    n_par = int(x0.shape[0])
    res["gradient"] = {
        "parameters": n_par,
        "time_s": t_grad,
        "compile_s": first - t_grad,
        "ratio_to_forward": t_grad / t_cost,
        "finite_differences_s": (n_par + 1) * t_cost,
        "speedup_vs_finite_differences": (n_par + 1) * t_cost / t_grad,
    }
    short_j = jax.jit(jax.grad(cost_with(GRADIENT_CONFIG)))
    g_short, first = _first_call(short_j, x0)
    t_cost_short, t_short = _time_against(cost_j, short_j, x0)
    t_cost_same = t_cost_short  # a forward solve with GRADIENT_CONFIG's solver
    if GRADIENT_CONFIG.solver != config.solver:
        cost_same = jax.jit(
            cost_with(SolverConfig(n_phases=shift.max_phases, solver=GRADIENT_CONFIG.solver))
        )
        jax.block_until_ready(cost_same(x0))
        t_cost_same, _ = _time_against(cost_same, short_j, x0)
    res["gradient_short_phases"] = {
        "config": {
            "max_steps": GRADIENT_CONFIG.max_steps,
            "checkpoints": GRADIENT_CONFIG.checkpoints,
            "n_phases": GRADIENT_CONFIG.n_phases,
            "solver": GRADIENT_CONFIG.solver,
        },
        "time_s": t_short,
        "compile_s": first - t_short,
        "ratio_to_forward": t_short / t_cost_short,
        "forward_s": t_cost_short,
        "ratio_to_forward_same_solver": t_short / t_cost_same,
        # Relative to the largest component: the weak ones carry the adaptive step
        # sequence's noise (~1e-8 of the cost), which differs between the two settings.
        "max_difference_to_default_rel_to_max": _rel_to_max(g_short, g_rev),
    }
    jac_j = jax.jit(
        jax.jacfwd(cost_with(SolverConfig(n_phases=shift.max_phases, adjoint="forward")))
    )
    g_fwd, first = _first_call(jac_j, x0)
    t_cost_jac, t_jac = _time_against(cost_j, jac_j, x0)
    res["gradient_forward_mode"] = {
        "time_s": t_jac,
        "compile_s": first - t_jac,
        "ratio_to_forward": t_jac / t_cost_jac,
        "forward_s": t_cost_jac,
        "max_difference_to_reverse_rel_to_max": _rel_to_max(g_fwd, g_rev),
    }

    lines = []
    g = res["gradient"]
    lines.append(
        f"gradient ({g['parameters']} params) {g['time_s'] * 1e3:.1f} ms = "
        f"{g['ratio_to_forward']:.1f} forward; FD {g['finite_differences_s'] * 1e3:.0f} ms "
        f"({g['speedup_vs_finite_differences']:.1f}x slower); compile {g['compile_s']:.1f} s"
    )
    g = res["gradient_short_phases"]
    lines.append(
        f"gradient, short phases {g['config']} {g['time_s'] * 1e3:.1f} ms = "
        f"{g['ratio_to_forward']:.1f} forward ({g['ratio_to_forward_same_solver']:.1f} forward "
        f"solves with its solver); compile {g['compile_s']:.1f} s; max rel. "
        f"difference to the default {g['max_difference_to_default_rel_to_max']:.1e} of max |grad|"
    )
    g = res["gradient_forward_mode"]
    lines.append(
        f"gradient, forward mode {g['time_s'] * 1e3:.1f} ms = {g['ratio_to_forward']:.1f} "
        f"forward; compile {g['compile_s']:.1f} s; max rel. difference to reverse "
        f"{g['max_difference_to_reverse_rel_to_max']:.1e} of max |grad|"
    )
    return lines


def monte_carlo_section(res, params, quick, out):
    """4. Monte-Carlo throughput over the chamfer alignment."""
    _, engagement, _ = _studies(quick)
    single_config = SolverConfig(n_phases=engagement.max_phases, solver=MC_CONFIG.solver)
    pitch = 2 * np.pi / 40

    def one(a, cfg=single_config):
        sc = eqx.tree_at(lambda s: s.chamfer_alignment, engagement, a)
        r = simulate(sc, params, cfg)
        return r.omega[-1, 0], r.actuators[-1, 8], status_code(r.hybrid.status)

    single = jax.jit(one)
    jax.block_until_ready(single(0.1 * pitch))
    t_single = best_time(single, 0.1 * pitch)
    mc = {
        "config": {
            "max_steps": MC_CONFIG.max_steps,
            "save_window": MC_CONFIG.save_window,
            "n_phases": MC_CONFIG.n_phases,
        }
    }
    for n in (1, 4) if quick else (1, 16, 64, 256):
        batch = jax.jit(jax.vmap(lambda a: one(a, MC_CONFIG)))
        xs = jnp.linspace(-0.5, 0.5, n, endpoint=False) * pitch
        status = np.asarray(jax.block_until_ready(batch(xs))[2])  # compile run
        t_b = best_time(batch, xs, repeat=2 if n >= 64 else 3)
        mc[str(n)] = {
            "vmap_s": t_b,
            "vmap_sims_per_s": n / t_b,
            "loop_sims_per_s": 1.0 / t_single,
            "ratio": (n / t_b) * t_single,
            "all_ok": bool(np.all(status == 0)),
        }
    res["monte_carlo"] = mc

    lines = []
    lines.append(f"Monte-Carlo batch config {mc['config']}")
    for n, m in mc.items():
        if n == "config":
            continue
        lines.append(
            f"vmap N={n:>4}: {m['vmap_sims_per_s']:8.2f} sims/s vs loop "
            f"{m['loop_sims_per_s']:.2f} sims/s  ratio {m['ratio']:.2f}"
            + ("" if m["all_ok"] else "  (some lanes failed)")
        )
    return lines


def work_precision_section(res, params, quick, out):
    """5. Work-precision on `clutch-shift` against a tight reference."""
    _, _, scenario = _studies(quick)
    ref = simulate(scenario, params, SolverConfig(rtol=1e-11, atol=1e-11, max_steps=400000))
    wp = []
    # One compiled solve for every tolerance: rtol and atol are traced leaves of the config.
    f = eqx.filter_jit(lambda p, s, cfg: simulate(s, p, cfg))
    for tol in (1e-4, 1e-8) if quick else (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8):
        cfg = SolverConfig(rtol=tol, atol=tol)
        rr = jax.block_until_ready(f(params, scenario, cfg))
        err = float(np.nanmax(np.abs(np.asarray(rr.omega) - np.asarray(ref.omega))))
        wp.append(
            {
                "rtol": tol,
                "time_s": best_time(f, params, scenario, cfg),
                "steps": int(np.sum(np.asarray(rr.hybrid.num_steps))),
                "max_speed_error_radps": err,
                "status": int(status_code(rr.hybrid.status)),
            }
        )
    res["work_precision"] = wp

    lines = []
    for w in wp:
        lines.append(
            f"rtol {w['rtol']:.0e}: {w['time_s'] * 1e3:8.1f} ms  steps {w['steps']:6d}  "
            f"max speed error {w['max_speed_error_radps']:.2e} rad/s  status {w['status']}"
        )
    return lines


def friction_section(res, params, quick, out):
    """6. Friction laws: cost and smoothness (`benchmarks/friction_cost.py`)."""
    from benchmarks.friction_cost import friction_cost
    from benchmarks.friction_cost import report as friction_report

    sweep_plot = os.path.join(os.path.dirname(os.path.abspath(out)), "friction_sweep.png")
    res["friction"] = friction_cost(quick, plot=sweep_plot, params=params)
    return [friction_report(res["friction"])]


SECTIONS = {
    "forward": forward_section,
    "gradient": gradient_section,
    "monte-carlo": monte_carlo_section,
    "work-precision": work_precision_section,
    "friction": friction_section,
    "drive": drive_section,
}
"""The sections of the module docstring, in order, each `f(res, params, quick, out)` filling
`res` and returning its report lines (`--only` picks some: the figures of one section do not
depend on another's)."""


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="tiny sizes (smoke run)")
    ap.add_argument("--out", default="benchmarks/results.json")
    ap.add_argument(
        "--only",
        action="append",
        choices=tuple(SECTIONS),
        help="run this section only (repeat for several; default: all)",
    )
    args = ap.parse_args(argv)
    params = Params()
    res: dict = {"device": str(jax.devices()[0]), "sections": list(args.only or SECTIONS)}
    print(
        f"{res['device']}; sections {', '.join(res['sections'])}"
        + (" (quick sizes)" if args.quick else ""),
        flush=True,
    )
    for name in res["sections"]:
        t = time.perf_counter()
        lines = SECTIONS[name](res, params, args.quick, args.out)
        print(f"-- {name} ({time.perf_counter() - t:.0f} s with its compiles)", flush=True)
        print("\n".join(lines), flush=True)
    res["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {res['peak_rss_MiB']:.0f} MiB")

    write_results(args.out, res, indent=2)
    return res


if __name__ == "__main__":
    main()
