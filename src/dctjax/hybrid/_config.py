"""Solver settings (`SolverConfig`) and their presets (`SOLVER_PRESETS`, `BATCH_CONFIG`,
`INTEGRAL_CONTROLLER`)."""

from __future__ import annotations

import types

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._solvers import make_solver


def _traced_setting(value):
    """A solver tolerance as a 0-d float64 array (traced under `jit`); a bool, string or
    non-number is kept as given, for `SolverConfig`'s check to name."""
    if isinstance(value, (bool, str)) or value is None:
        return value
    if isinstance(value, (int, float, np.number)):
        return np.asarray(value, np.float64)
    return value


class SolverConfig(eqx.Module):
    """Solver settings: an explicit Runge-Kutta method (`solver`: a name in `_solvers.SOLVERS`
    or a diffrax class name) with a PID step-size controller.

    The default is diffrax's Bosh3: on this model the step is limited by the stability of the
    ~2 kHz shaft modes, where Bosh3 damps and Tsit5/Dopri5 amplify the nearly undamped modes.
    `solver="UnrolledBosh3"` is the same method with its stages unrolled: faster forward and
    under vmap, slower gradients, so the Monte-Carlo choice. (Measurements: benchmarks/README.md,
    "Solver choice".)

    `rtol`, `atol`: local error tolerances; `dt0`: first step (s).
    Phases: a phase ends at an event, after `max_steps` steps, or at the last of the
    `save_window` output points it saves into, whichever comes first; the next phase goes on
    from there (in the new mode after an event, in the same one otherwise). `n_phases` is the
    fixed number of phases a run may use: at least the events + the output grid's points /
    `save_window` + 1, or the run stops early with `Status.out_of_phases` (kept up to there).
    Shorter phases cost a little per phase but keep `vmap` lanes in step.
    `slip_offset`: rad/s, how far past zero a slip guard fires (keeps the guard positive at the
    start of a phase whose slip starts at zero); `event_rtol`, `event_atol`: the bisection
    stops when the bracket is below `event_atol + event_rtol * t` (s); `event_newton_steps`
    Newton steps on the guard then take the event time to round-off (`EventRootFinder`).
    `checkpoints`: reverse-mode checkpoints per phase (`diffrax.RecursiveCheckpointAdjoint`;
    None: diffrax's default, O(log max_steps) memory with recomputation). For `jax.grad`, short
    phases with a checkpoint at every step (`max_steps=100, checkpoints=100`, and `n_phases`
    >= steps / 100 + events) recompute nothing and are the fastest (benchmarks/run.py,
    `GRADIENT_CONFIG`).
    `event_sweeps`: how many guards at or below zero a phase start may transition before its
    solve (coincident events; module docstring), in a `lax.fori_loop`; a guard still at or
    below zero after them stops the run with `Status.stuck_guard`.
    `adjoint`: "reverse" (default) or "forward" (`diffrax.ForwardMode`, for `jax.jvp` and
    `jax.jacfwd`: one pass carrying one tangent per parameter, no checkpoints).
    `pcoeff`, `icoeff`: the coefficients of diffrax's PID step-size controller. The default,
    0.4 and 0.3, is a PI controller (diffrax's suggestion for mildly stiff problems): on this
    model the step sits at the stability limit of the shaft modes, where diffrax's integral
    controller (0 and 1, `INTEGRAL_CONTROLLER`) alternates accepted and rejected steps; the PI
    controller rejects about half as many for the same solution (benchmarks/README.md). Not
    for the implicit Kvaerno3 under a smoothed law, where it takes 2.5x the integral
    controller's steps: the "smoothed" preset keeps the integral controller.
    `fixed_step`: None (default) for the adaptive PID controller; a step in s for constant
    steps (`FixedSteps`: steps of exactly `fixed_step` from each phase's traced start). The
    adaptive solution is smooth in the parameters only down to its tolerance, because the
    accepted step sequence jumps when a parameter moves (diffrax does not differentiate step
    sizes), so finite differences of it are noisy at ~rtol. With constant steps the solution is
    a smooth function of every parameter and `jax.grad` is the exact derivative of the discrete
    solution: use it to check gradients against finite differences, or for an optimiser that
    needs a cost smooth to round-off. The step must resolve the fastest mode: Bosh3 is stable
    for dt * omega_max < sqrt(3), i.e. dt < 1.4e-4 s with the ~1.96 kHz shaft mode.
    `newton_kappa`: for an implicit solver, the convergence constant of its Newton iteration
    (diffrax's `VeryChord`: it stops when the estimated remaining error is below kappa times
    the step tolerance); None keeps diffrax's 1e-2. The "smoothed" preset sets 0.1: at 1e-2 the
    iteration stops converging in the studies' long cruise with a creeping smoothed CL1 (each
    failure a rejected step), and the solve stalls (benchmarks/README.md).
    """

    # Tolerances and the first step are traced values (0-d float64 arrays), so a run with
    # other tolerances reuses the compiled solve; the rest set the program's structure.
    rtol: float = eqx.field(default=1e-8, converter=_traced_setting)
    atol: float = eqx.field(default=1e-8, converter=_traced_setting)
    dt0: float = eqx.field(default=1e-4, converter=_traced_setting)
    max_steps: int = eqx.field(static=True, default=60000)
    n_phases: int = eqx.field(static=True, default=24)
    slip_offset: float = eqx.field(default=1e-7, converter=_traced_setting)
    solver: str = eqx.field(static=True, default="Bosh3")
    event_rtol: float = eqx.field(default=1e-12, converter=_traced_setting)
    event_atol: float = eqx.field(default=1e-7, converter=_traced_setting)
    event_newton_steps: int = eqx.field(static=True, default=2)
    checkpoints: int | None = eqx.field(static=True, default=None)
    fixed_step: float | None = eqx.field(static=True, default=None)
    save_window: int = eqx.field(static=True, default=256)
    adjoint: str = eqx.field(static=True, default="reverse")
    event_sweeps: int = eqx.field(static=True, default=4)
    # Traced too: a run with other controller coefficients reuses the compiled solve.
    pcoeff: float = eqx.field(default=0.4, converter=_traced_setting)
    icoeff: float = eqx.field(default=0.3, converter=_traced_setting)
    newton_kappa: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        # Raises a ValueError naming the allowed solvers, or a kappa outside its range.
        make_solver(self.solver, self.newton_kappa)
        if self.fixed_step is not None and not 0.0 < self.fixed_step < float("inf"):
            raise ValueError(
                "SolverConfig.fixed_step: allowed None or a finite step > 0 s, "
                f"got {self.fixed_step!r}"
            )
        if not (isinstance(self.save_window, int) and self.save_window >= 2):
            raise ValueError(
                "SolverConfig.save_window: allowed an int >= 2 (output points per "
                f"phase), got {self.save_window!r}"
            )
        if not (isinstance(self.event_sweeps, int) and self.event_sweeps >= 1):
            raise ValueError(
                f"SolverConfig.event_sweeps: allowed an int >= 1, got {self.event_sweeps!r}"
            )
        if self.adjoint not in ("reverse", "forward"):
            raise ValueError(
                f"SolverConfig.adjoint: allowed 'reverse' or 'forward', got {self.adjoint!r}"
            )
        for name in ("n_phases", "max_steps"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"SolverConfig.{name}: allowed an int >= 1, got {value!r}")
        positive = ("rtol", "atol", "dt0", "slip_offset", "event_rtol", "event_atol")
        for name in ("pcoeff", "icoeff") + positive:
            value = getattr(self, name)
            if isinstance(value, jax.core.Tracer):
                continue
            number = isinstance(value, (np.ndarray, jax.Array)) and jnp.issubdtype(
                value.dtype, jnp.floating
            )
            x = float(value) if number and np.shape(value) == () else float("nan")
            if name in positive:
                ok, allowed = 0.0 < x < float("inf"), "a finite value > 0"
            else:
                ok, allowed = 0.0 <= x <= 1.0, "a value in [0, 1]"
            if not ok:
                raise ValueError(
                    f"SolverConfig.{name}: allowed {allowed}, got {np.asarray(value).tolist()!r}"
                )


BATCH_CONFIG = SolverConfig(max_steps=500, save_window=64, solver="UnrolledBosh3")
"""Solver preset for `vmap` batches (Monte-Carlo): phases of at most 500 steps or 64 output
points, so that lanes whose events differ in number stay in step instead of queueing long
phases one after another (under `vmap` a phase lasts as long as its slowest lane), and the
unrolled Bosh3 (`_solvers`: faster forward, the same method). Set `n_phases` (and
`save_window` for the output grid) per run with `dataclasses.replace`; the values are those of
the vmap throughput benchmark (`benchmarks/run.py`, estimate: 64 points of 0.5 ms are 32 ms,
~300 steps of the ~1e-4 s stability-limited step)."""


INTEGRAL_CONTROLLER = types.MappingProxyType({"pcoeff": 0.0, "icoeff": 1.0})
"""`SolverConfig` coefficients (read-only) of diffrax's integral step-size controller, the
default before the PI controller: `dataclasses.replace(config, **INTEGRAL_CONTROLLER)` (the
same compiled solve: the coefficients are traced). Kept for comparisons of the cost per
accepted step (`make bench`) and for implicit solvers (`controller_coefficients`)."""


def controller_coefficients(solver: str) -> dict:
    """`SolverConfig` step-size controller coefficients that suit `solver` (a name as in
    `SolverConfig.solver`): `INTEGRAL_CONTROLLER` for an implicit solver (as the "smoothed"
    preset has), none (the default PI controller) for an explicit one."""
    implicit = isinstance(make_solver(solver), dfx.AbstractImplicitSolver)
    return dict(INTEGRAL_CONTROLLER) if implicit else {}


SOLVER_PRESETS: dict[str, SolverConfig] = {
    "exact": SolverConfig(),
    "smoothed": SolverConfig(solver="Kvaerno3", newton_kappa=0.1, **INTEGRAL_CONTROLLER),
}
"""Named solver settings by friction law (`solver_preset`): "exact", the default explicit
Bosh3, whose step the ~2 kHz shaft modes limit; "smoothed", diffrax's implicit Kvaerno3 (ESDIRK
3(2), L-stable) for a smoothed friction law, whose stuck state is stiff (slope T_static / v
across the contact), with its Newton iteration's kappa at 0.1 (`SolverConfig.newton_kappa`)
and diffrax's integral step-size controller (`INTEGRAL_CONTROLLER`: with the PI controller of
the default it took 16.7 k steps on the clutch shift at 0.01 rad/s against 6.65 k).
On the clutch shift at v = 0.01 rad/s Kvaerno3 takes ~6.7 k steps where Bosh3 takes ~1.4 M
(benchmarks/README.md). `default_config` gives a run without a config the preset of its
friction law. Set `n_phases` per run with `dataclasses.replace`."""


def solver_preset(name: str) -> SolverConfig:
    """The `SOLVER_PRESETS` entry `name`; ValueError naming the presets otherwise."""
    if name not in SOLVER_PRESETS:
        raise ValueError(f"solver preset: allowed {sorted(SOLVER_PRESETS)}, got {name!r}")
    return SOLVER_PRESETS[name]
