"""The hybrid solve: one vector field, lock sets as array values, events that end a diffrax solve.

A run is a fixed-length `lax.scan` over *phases*. Each phase is one `diffrax.diffeqsolve` in a
fixed mode (which couplings are locked, and the slip direction of each slipping one), ended by
the first transition event. The next phase starts from the traced event time and state in the new
mode, so the whole run is one `jit` that `grad` and `vmap` pass through
(`shared/notes/diffrax-notes.md` sections 0 and 4; `lax.while_loop` would not reverse-differentiate).

**Friction in a phase.** A slipping coupling transmits the exact Coulomb torque
`direction * T_dynamic` with the direction fixed for the phase, so the vector field is smooth
inside a phase and there is no stiff tanh creep; a locked coupling is an exact constraint
(`Network` lock rows) whose multiplier is the torque it carries. The remaining switches (contact
onset, schedules) are smoothed by the systems that use this engine.

**Smoothed friction.** A system may instead give a coupling a smoothed friction law
(`AbstractSystem.smoothing`, `_friction`): its torque is then a smooth function of its slip,
it never locks and has no stick, slip-reversal or break-away event; its guard is instead the
optional detection of synchronisation (`EventKind.SYNC`, `EventKind.SLIP`), which only records
a time in `Memory` for the controllers and changes neither state nor mode.

**Events.** One scalar guard per phase, the minimum over couplings of
- slipping: `direction * slip + slip_offset`, which crosses zero when the slip reaches zero;
- locked: `T_static - |T_lock|`, which crosses zero at break-away.
The root is found by bisection on the dense output, polished by Newton steps
(`EventRootFinder`); at the event, a slipping coupling locks if the
torque the lock would carry is within static capacity (its speeds are projected onto the lock
with a momentum-conserving impact, whose tiny energy loss enters the energy account), otherwise its
slip reverses; a locked coupling breaks away in the direction of the torque it carried.

**Gradients through an event** follow from the implicit function theorem on the guard
(optimistix root find, diffrax), `dt*/dp = -(dg/dp + dg/dy dy/dp) / (dg/dt)`, and from starting
the next phase at the traced `t*` and `y(t*)`, which carries the saltation terms. The discrete
decisions (which coupling fired, lock or reverse) are piecewise constant in the parameters.

**Coincident events and a consistent start.** One phase ends on one event, but two guards may
cross zero at the same instant (a break-away on the very step a stage boundary is reached).
Every phase therefore starts by settling its mode: up to `SolverConfig.event_sweeps` times, the
most negative guard at or below zero is transitioned as if it had fired (`_transition`). A
phase whose guard is still at or below zero after that could never see it cross (diffrax fires
a falling guard only from a positive value), so the run stops with `Status.STUCK_GUARD` instead
of going on in a mode that no longer holds.

**Status.** If the phases run out before `t1`, a solve fails, the state or its derivative
becomes non-finite, a guard is stuck or a phase makes no progress, the run stops there and
says so in `status` (`Status`, with a message per value); the saved signals up to that time
are kept (NaN after it).
"""

from __future__ import annotations

import abc
import enum
import types

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._friction import Smoothing, regularised_torque
from ._network import (
    Network,
    constrained_solution,
    free_forces,
    kinetic_energy,
    lock_velocity_reset,
)
from ._solvers import make_solver

NEVER = 1.0e6
"""Time stamp (s) of an event that has not happened (finite, so gradients stay finite)."""


class EventKind(enum.IntEnum):
    """What a phase end did (`HybridSolution.event_kind` holds these as ints)."""

    NONE = 0
    LOCK = 1
    BREAK = 2
    REVERSE = 3
    SYSTEM = 4
    SYNC = 5
    SLIP = 6

    @property
    def message(self) -> str:
        return _EVENT_MESSAGES[self]


_EVENT_MESSAGES = {
    EventKind.NONE: "no event",
    EventKind.LOCK: "lock",
    EventKind.BREAK: "break-away",
    EventKind.REVERSE: "slip reversal",
    EventKind.SYSTEM: "stage",
    EventKind.SYNC: "synchronised (smoothed)",
    EventKind.SLIP: "slipping (smoothed)",
}

EVENT_NONE, EVENT_LOCK, EVENT_BREAK, EVENT_REVERSE, EVENT_SYSTEM, EVENT_SYNC, EVENT_SLIP = EventKind
EVENT_KINDS = {
    k: k.message for k in EventKind if k not in (EventKind.NONE, EventKind.SYNC, EventKind.SLIP)
}
"""The exact law's event kinds by message (the detections of a smoothed law, `SYNC` and
`SLIP`, are named by `EventKind.message`)."""


class Status(enum.IntEnum):
    """Outcome of a hybrid run (`HybridSolution.status` holds it as an int, also under vmap).

    Compare with the members (`sol.status == Status.OK`); `Status(int(code)).message` says
    what happened, `Status.describe(code)` too for any int.
    """

    OK = 0
    OUT_OF_PHASES = 1
    SOLVER_FAILED = 2
    NON_FINITE = 3
    STUCK_GUARD = 4
    NO_PROGRESS = 5
    UNSAVED_OUTPUT = 6

    @property
    def message(self) -> str:
        return _STATUS_MESSAGES[self]

    @classmethod
    def describe(cls, code) -> str:
        """The message of a status code (an int or a 0-d array)."""
        try:
            return cls(int(code)).message
        except ValueError:
            return f"unknown status code {int(code)}"


_STATUS_MESSAGES = {
    Status.OK: "ok",
    Status.OUT_OF_PHASES: (
        "all phases used before the end time (raise SolverConfig.n_phases: "
        "events + output points / save_window + 1)"
    ),
    Status.SOLVER_FAILED: "the ODE solver failed (see SolverConfig: tolerances, fixed_step)",
    Status.NON_FINITE: (
        "the state or its derivative became non-finite (inf or NaN): check the "
        "parameters for values that overflow"
    ),
    Status.STUCK_GUARD: (
        "an event guard was at or below zero at the start of a phase: the mode "
        "no longer holds and no event could fire (coincident events that "
        "SolverConfig.event_sweeps did not resolve, or an inconsistent start)"
    ),
    Status.NO_PROGRESS: (
        "a phase took SolverConfig.max_steps steps without advancing time (the step size collapsed)"
    ),
    Status.UNSAVED_OUTPUT: (
        "an output point between the start and where the run got holds no saved state (inf or "
        "NaN): "
        "a defect of dctjax's phase bookkeeping, not of the model; please report it with the "
        "scenario and SolverConfig"
    ),
}

STATUS_OK, STATUS_OUT_OF_PHASES, STATUS_SOLVER_FAILED = (
    Status.OK,
    Status.OUT_OF_PHASES,
    Status.SOLVER_FAILED,
)


class SimulationError(RuntimeError):
    """A run that did not end with `Status.OK`: `status` (a `Status`), `t` (s, where it
    stopped), and the message (what happened and what to change)."""

    def __init__(self, message: str, status, t: float):
        super().__init__(message)
        self.status = Status(int(status))
        self.t = float(t)


SOLVER_RESULT_NAMES = (
    "successful",
    "max_steps_reached",
    "event_occurred",
    "nonfinite",
    "dt_min_reached",
    "max_steps_rejected",
    "internal_error",
)
"""`HybridSolution.solver_results` holds the index of a phase's `diffrax.RESULTS` member in
this tuple (-1: any other member, e.g. a promoted nonlinear-solver result)."""


def solver_result_code(result) -> jax.Array:
    """Index in `SOLVER_RESULT_NAMES` of a `diffrax.RESULTS` value (int32; -1 if not listed)."""
    code = jnp.asarray(-1, jnp.int32)
    for k, name in enumerate(SOLVER_RESULT_NAMES):
        code = jnp.where(result == getattr(dfx.RESULTS, name), k, code)
    return code


def solver_result_message(code) -> str:
    """diffrax's message for a `solver_results` code."""
    code = int(code)
    if not 0 <= code < len(SOLVER_RESULT_NAMES):
        return "a diffrax result not listed in SOLVER_RESULT_NAMES"
    name = SOLVER_RESULT_NAMES[code]
    return dfx.RESULTS[getattr(dfx.RESULTS, name)] or name


class State(eqx.Module):
    """ODE state: angles (n,) rad, speeds (n,) rad/s, actuator states (na,), work (nw,) J."""

    theta: jax.Array
    omega: jax.Array
    actuators: jax.Array
    work: jax.Array


class Mode(eqx.Module):
    """Discrete state: lock flags (nc,) 1.0/0.0, slip directions (nc,) +-1, and the stage of
    the system's staged components: shape () for a system with one, (ns,) for ns of them (one
    entry each, the shape the system's `stage_guard` returns)."""

    locks: jax.Array
    directions: jax.Array
    stage: jax.Array


class Memory(eqx.Module):
    """Event times the controllers may react to: last lock and break-away of each coupling (s),
    and the speeds (n,) rad/s of the rotating frame in which the solver holds the angles.

    Inside a solve `State.theta` is `theta - frame_speed * t`: absolute angles grow by hundreds
    of radians, and a relative tolerance on them would allow twist errors of ~1e-6 rad (N m on
    the stiff shafts); in the frame they stay small. `simulate_hybrid` converts in and out, so
    callers always see true angles; `angles` gives them inside a system's methods.
    """

    lock_time: jax.Array
    break_time: jax.Array
    stage_time: jax.Array  # s, last stage event of each staged component (`Mode.stage`'s shape)
    frame_speed: jax.Array


def fresh_memory(nc: int, n: int, stage_shape: tuple[int, ...] = ()) -> Memory:
    """Memory before any event: no lock, break-away or stage yet, a frame at rest."""
    return Memory(
        jnp.full(nc, NEVER), jnp.full(nc, NEVER), jnp.full(stage_shape, NEVER), jnp.zeros(n)
    )


def angles(t, y: "State", memory: Memory) -> jax.Array:
    """True angles (rad) of a solver state at time t."""
    return y.theta + memory.frame_speed * t


class AbstractSystem(eqx.Module):
    """A network with its torque sources, friction capacities and actuators.

    Subclasses implement the abstract methods; each takes `(t, y, mode, memory)` and must be
    continuous in `t` and `y` within a phase.
    """

    network: eqx.AbstractVar[Network]

    @abc.abstractmethod
    def source_torques(self, t, y: State, mode: Mode, memory: Memory) -> jax.Array:
        """Torques of the network's sources (nq,), N m."""

    @abc.abstractmethod
    def capacities(self, t, y: State, mode: Mode, memory: Memory) -> tuple[jax.Array, jax.Array]:
        """Dynamic and static friction capacity of each coupling (nc,), N m, >= 0."""

    @abc.abstractmethod
    def actuator_rates(self, t, y: State, mode: Mode, memory: Memory) -> jax.Array:
        """Time derivative of the actuator states (na,)."""

    def forces(self, t, y: State, mode: Mode, memory: Memory):
        """`(source_torques, (dynamic, static) capacities)`, what `evaluate` asks for. A system
        whose sources and capacities share an intermediate (a component's contact force)
        overrides this to compute it once: it is traced into every evaluation of the vector
        field, its guards and its transitions."""
        return (self.source_torques(t, y, mode, memory), self.capacities(t, y, mode, memory))

    def smoothing(self, mode: Mode) -> Smoothing | None:
        """The couplings' smoothed friction laws in `mode` (`_friction.Smoothing`, scale 0 where
        a coupling's law is exact), or None (default) when every law is exact. None is a Python
        (trace-time) answer: the exact laws then compile to the program without smoothing."""
        return None

    def stage_guard(self, t, y: State, mode: Mode, memory: Memory) -> jax.Array:
        """Guards of the staged components' stage changes, positive until a change, in the
        shape of `mode.stage` (one per staged component). None (inf) by default."""
        return jnp.asarray(jnp.inf)

    def stage_transition(self, t, y: State, mode: Mode, memory: Memory):
        """New `(y, mode)` when the smallest of `stage_guard` fired (the system transitions that
        component). Identity by default."""
        return y, mode


class EventRootFinder(optx.Bisection):
    """Event time: bisection on the dense output to a bracket, then Newton steps on the guard.

    Bisection alone leaves the event time anywhere in its final bracket, a piecewise-constant
    function of the parameters: finite differences of anything downstream then jump by
    (bracket / step). `newton_steps` Newton iterations from the bracket's midpoint
    (`t - g / g'`, g' by forward-mode autodiff of the guard on the interpolant) converge
    quadratically to the root, so the event time is a smooth function of the parameters to
    round-off. A Newton step that leaves the bracket or is not finite (a guard with g' ~ 0, a
    grazing contact) is not taken, leaving the bisection's answer, within the bracket.

    The bisection stops when the bracket is below `atol + rtol * |t|` (s) or cannot shrink in
    floating point; unlike `optimistix.Bisection` it does not also wait for `|g| < atol`, which
    may never hold when the guard's round-off is above `atol`. The gradient does not follow
    these iterations: diffrax differentiates the root by the implicit function theorem.
    """

    newton_steps: int = eqx.field(static=True, default=2)

    def terminate(self, fn, y, args, options, state, tags):
        del fn, args, options, tags
        width = jnp.abs(state.upper - state.lower)
        mid = state.lower + 0.5 * (state.upper - state.lower)
        stuck = (mid == state.lower) | (mid == state.upper)
        return (width < self.atol + self.rtol * jnp.abs(y)) | stuck, optx.RESULTS.successful

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        del options, tags, result
        lower, upper = state.lower, state.upper  # bisection keeps lower <= upper in t

        # A loop, not unrolled: the guard's JVP (a model evaluation and its tangent) is traced
        # and compiled once for all the steps.
        def newton(_, y):
            g, slope = jax.jvp(lambda t: fn(t, args)[0], (y,), (jnp.ones_like(y),))
            trial = y - g / jnp.where(slope == 0, 1.0, slope)
            take = (slope != 0) & jnp.isfinite(trial) & (trial >= lower) & (trial <= upper)
            return jnp.where(take, trial, y)

        return jax.lax.fori_loop(0, self.newton_steps, newton, y), aux, {}


class FixedSteps(dfx.ConstantStepSize):
    """Steps of exactly `dt0` from the solve's start, the last one clipped to its end.

    `diffrax.ConstantStepSize` instead divides [t0, t1] into ceil((t1 - t0) / dt0) equal
    steps: each time an event moves `t1 - t0` across a multiple of dt0 the whole step grid of
    the phase changes, and the solution jumps by the change of its discretisation error
    (measured: 6e-5 N m in the output torque at dt0 = 5e-5 s). Here the grid moves with the
    phase's start, and the step count changes only by the final, clipped step. Its state also
    records where the solve is (`_record_end`).
    """

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        if dt0 is None:
            raise ValueError("FixedSteps needs dt0")
        # num_steps = -1 is ConstantStepSize's marker for "add dt0 each step".
        state = (
            jnp.asarray(1, jnp.int32),
            jnp.asarray(-1, jnp.int32),
            t0,
            jnp.asarray(dt0, jnp.result_type(t0, dt0)),
        )
        return t0 + dt0, (state, t0, y0)

    def adapt_step_size(
        self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
    ):
        out = super().adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state[0]
        )
        return _record_end(_stop_if_nonfinite(out, y1_candidate, y_error), y0, y1_candidate)


def unsaved_output(ts, t0, t_reached, grid) -> jax.Array:
    """Whether an output point of `ts` (shape (n,)) in [t0, t_reached] holds a non-finite
    (unsaved: diffrax leaves inf, the grid starts as NaN) value in any leaf of `grid` (leaves of
    shape (n, ...)); points outside are not looked at. A bool 0-d array."""
    n = ts.shape[0]
    finite = [jnp.all(jnp.isfinite(x.reshape(n, -1)), axis=1) for x in jax.tree.leaves(grid)]
    reached = (ts >= t0) & (ts <= t_reached)
    return jnp.any(reached & ~jnp.all(jnp.stack(finite), axis=0))


def _all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def _stop_if_nonfinite(out, y1_candidate, y_error, check_error: bool = True):
    """A step controller's output with the solve stopped (`RESULTS.nonfinite`) on a step whose
    candidate state or, with `check_error`, error estimate is not finite.

    diffrax's PID controller would reject such a step and retry smaller, without end: a
    non-finite vector field (a parameter that overflows) then costs `max_steps` steps in every
    phase. In this model no step size makes a non-finite derivative finite again, so the solve
    stops at the last accepted step instead, and the run reports `Status.NON_FINITE` there.
    For an implicit solver (`check_error=False`) an infinite error estimate with a finite
    candidate is left to the controller to reject: it is how diffrax marks a step whose Newton
    iteration did not converge, which a smaller step cures.
    """
    *rest, result = out
    finite = _all_finite(y1_candidate)
    if check_error:
        finite = finite & _all_finite(y_error)
    return (*rest, dfx.RESULTS.where(finite, result, dfx.RESULTS.nonfinite))


def _record_end(out, y0, y1_candidate):
    """A step controller's output with where the solve is after the step appended to its
    state: `(state, t, y)`, the time and state diffrax's loop keeps (the step's end if the
    step is kept, else its start; diffrax's `tprev` and `y` exactly).

    `simulate_hybrid` ends a phase without an event there (`SaveAt(controller_state=True)`),
    not at `diffeqsolve`'s t1 output: under `vmap`, once one lane's event fires diffrax
    root-finds every lane, and a lane without an event gets as its end the end of its last
    *attempted* step and the interpolant there. When that step was rejected (a phase that ran
    out of `max_steps` on a rejected step) this is past where the lane stopped, its state the
    rejected candidate, and the output points in between were never saved (inf). Unbatched,
    diffrax skips the root find and returns what is recorded here.
    """
    keep, next_t0, next_t1, made_jump, state, result = out
    y = jax.tree.map(lambda a, b: jnp.where(keep, a, b), y1_candidate, y0)
    return keep, next_t0, next_t1, made_jump, (state, next_t0, y), result


class FinitePIDController(dfx.PIDController):
    """`diffrax.PIDController` that stops the solve on a non-finite step (`_stop_if_nonfinite`);
    on finite steps it is the PID controller unchanged. `check_error=False` for an implicit
    solver, whose failed Newton iterations show as an infinite error estimate. Its state also
    records where the solve is (`_record_end`)."""

    check_error: bool = eqx.field(static=True, default=True)

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        tnext, state = super().init(terms, t0, t1, y0, dt0, args, func, error_order)
        return tnext, (state, t0, y0)

    def adapt_step_size(
        self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
    ):
        out = super().adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state[0]
        )
        out = _stop_if_nonfinite(out, y1_candidate, y_error, self.check_error)
        return _record_end(out, y0, y1_candidate)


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
    `save_window` + 1, or the run stops early with `Status.OUT_OF_PHASES` (kept up to there).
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
    below zero after them stops the run with `Status.STUCK_GUARD`.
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


class Evaluation(eqx.Module):
    """Everything the model computes at one `(t, y, mode)`; the vector field is a part of it."""

    accelerations: jax.Array
    lock_torques: jax.Array
    coupling_torques: jax.Array  # transmitted by each coupling: friction or lock torque, N m
    slip: jax.Array
    source_torques: jax.Array
    dynamic_capacity: jax.Array
    static_capacity: jax.Array
    actuator_rates: jax.Array
    work_rates: jax.Array
    guards: jax.Array
    constraint_torques: jax.Array  # (nk,) N m, of the network's rigid constraints


def work_names(net: Network) -> tuple[str, ...]:
    """Names of the work accumulators: source work, damper and coupling dissipation (J)."""
    return (
        tuple(f"work_{s}" for s in net.source_names)
        + tuple(f"dissipated_{d}" for d in net.damper_names)
        + tuple(f"dissipated_{c}" for c in net.coupling_names)
        + ("dissipated_lock_impacts",)
    )


def evaluate(
    system: AbstractSystem, t, y: State, mode: Mode, memory: Memory, slip_offset: float = 1e-7
) -> Evaluation:
    net = system.network
    src, (dyn, stat) = system.forces(t, y, mode, memory)
    friction = mode.directions * dyn
    locks = mode.locks
    smooth = system.smoothing(mode)
    if smooth is not None:
        # A smoothed coupling is never a constraint; its torque follows its slip.
        smoothed = smooth.scale > 0
        locks = jnp.where(smoothed, 0.0, locks)
        law = regularised_torque(
            dyn,
            stat,
            net.coupling_weights @ y.omega,
            jnp.where(smoothed, smooth.scale, 1.0),
            smooth.width,
        )
        friction = jnp.where(smoothed, law, friction)
    force = free_forces(net, angles(t, y, memory), y.omega, src, friction, locks)
    accel, lam, mu = constrained_solution(net, force, locks)
    slip = net.coupling_weights @ y.omega
    transmitted = jnp.where(locks > 0, lam, friction)
    power_sources = src * (net.source_weights @ y.omega)
    power_dampers = net.damping * (net.damper_weights @ y.omega) ** 2
    power_couplings = (1.0 - locks) * friction * slip
    # The last accumulator (lock impacts) changes only at events (see `_transition`).
    work_rates = jnp.concatenate([power_sources, power_dampers, power_couplings, jnp.zeros(1)])
    guards = jnp.where(mode.locks > 0, stat - jnp.abs(lam), mode.directions * slip + slip_offset)
    if smooth is not None:
        guards = jnp.where(smoothed, _detection_guards(smooth, slip, memory), guards)
    return Evaluation(
        accel,
        lam,
        transmitted,
        slip,
        src,
        dyn,
        stat,
        system.actuator_rates(t, y, mode, memory),
        work_rates,
        guards,
        mu,
    )


def synchronised(memory: Memory) -> jax.Array:
    """(nc,) bool: whether each smoothed coupling was last detected synchronised (its last
    `EventKind.SYNC`, stored as its lock time, is later than its last `EventKind.SLIP`)."""
    return (memory.lock_time < NEVER) & (
        (memory.break_time >= NEVER) | (memory.break_time < memory.lock_time)
    )


def _detection_guards(smooth: Smoothing, slip, memory: Memory) -> jax.Array:
    """Guards (nc,) of smoothed couplings: |slip| falling to the detection speed, or, once
    synchronised, rising past twice that (a hysteresis, so that a detection leaves the other
    guard well positive instead of firing it again at once); `NEVER` (no event) where the
    detection speed is 0."""
    speed = jnp.abs(slip)
    guard = jnp.where(
        synchronised(memory), 2.0 * smooth.detection - speed, speed - smooth.detection
    )
    return jnp.where(smooth.detection > 0, guard, NEVER)


def _vector_field(t, y: State, args) -> State:
    system, mode, memory, offset = args
    ev = evaluate(system, t, y, mode, memory, offset)
    return State(y.omega - memory.frame_speed, ev.accelerations, ev.actuator_rates, ev.work_rates)


def _guard(t, y, args, **kwargs):
    system, mode, memory, offset = args
    ev = evaluate(system, t, y, mode, memory, offset)
    return jnp.minimum(jnp.min(ev.guards), jnp.min(system.stage_guard(t, y, mode, memory)))


def evaluate_pair(system: AbstractSystem, t, ys, modes, memory: Memory, *slip_offset):
    """`evaluate` at two states `ys` and modes `modes` (pairs) at one time, as one batched
    evaluation: traced once, where two calls would each be traced and compiled. `slip_offset`,
    if given, is `evaluate`'s."""
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), (ys[0], modes[0]), (ys[1], modes[1]))
    out = jax.vmap(lambda y, mode: evaluate(system, t, y, mode, memory, *slip_offset))(*stacked)
    return jax.tree.map(lambda x: x[0], out), jax.tree.map(lambda x: x[1], out)


def consistent_mode(system: AbstractSystem, t, y: State, mode: Mode, memory: Memory) -> Mode:
    """Make `mode` consistent with the forces at `(t, y)`: run once at `simulate_hybrid`'s t0.

    - a slipping coupling's direction becomes the sign of its slip (kept where the slip is 0);
    - a locked coupling whose lock torque exceeds its static capacity breaks away, in the
      direction of the torque it carried;
    - a slipping coupling with exactly zero slip locks if the lock would hold (static capacity
      > 0 and lock torque within it).

    The couplings are visited one at a time, `nc` sweeps, re-evaluating after each change, so a
    lock set settles the way an event iteration would. Speeds are not changed. The `nc * nc`
    visits are one `lax.fori_loop` (one traced body, not `nc * nc` unrolled copies).
    """
    net = system.network
    nc = net.coupling_weights.shape[0]
    slip = net.coupling_weights @ y.omega
    directions = jnp.where(slip > 0, 1.0, jnp.where(slip < 0, -1.0, mode.directions))
    mode = Mode(mode.locks, directions, mode.stage)
    smooth = system.smoothing(mode)
    exact = jnp.ones(nc, bool) if smooth is None else smooth.scale <= 0
    mode = Mode(jnp.where(exact, mode.locks, 0.0), directions, mode.stage)  # never locked

    def visit(k, mode):
        i = k % nc
        locked = mode.locks[i] > 0
        trial = Mode(mode.locks.at[i].set(1.0), mode.directions, mode.stage)
        ev, ev_trial = evaluate_pair(system, t, (y, y), (mode, trial), memory)
        breaks = locked & (jnp.abs(ev.lock_torques[i]) > ev.static_capacity[i])
        holds = (
            ~locked
            & exact[i]
            & (slip[i] == 0)
            & (ev_trial.static_capacity[i] > 0)
            & (jnp.abs(ev_trial.lock_torques[i]) <= ev_trial.static_capacity[i])
        )
        locks = mode.locks.at[i].set(jnp.where(breaks, 0.0, jnp.where(holds, 1.0, mode.locks[i])))
        break_dir = jnp.where(ev.lock_torques[i] >= 0, 1.0, -1.0)
        dirs = mode.directions.at[i].set(jnp.where(breaks, break_dir, mode.directions[i]))
        return Mode(locks, dirs, mode.stage)

    return jax.lax.fori_loop(0, nc * nc, visit, mode)


class HybridSolution(eqx.Module):
    """A hybrid run on a time grid.

    - `ts` (N,) s; `ys` a `State` with a leading N axis; `locks`, `directions` (N, nc);
      `stages` (N,) + `Mode.stage`'s shape; NaN where the run did not reach.
    - `event_times`, `event_coupling`, `event_kind`, `event_stage` (n_phases * (1 +
      event_sweeps),): per phase, first the transitions that settled its start (at most
      `SolverConfig.event_sweeps`, at the phase's start time), then its end event; in time
      order (`EventKind` codes; kind 0 and time `NEVER` for an empty entry). `event_coupling`
      is the coupling of a coupling event, and -1 - j for a stage event of staged component j
      (-1 for a system with one); `event_stage` (with `Mode.stage`'s shape after the first
      axis) the stages after the event.
    - `t_final`, `y_final`, `mode_final`, `memory_final` (lock-impact losses are the last
      work accumulator, `y_final.work[-1]`): where the run stopped (`t1` when `status` is ok).
    - `status`: a `Status` code (int); `num_steps` (n_phases,) solver steps per phase (accepted
      and rejected); `solver_results` (n_phases,) each phase's `diffrax.RESULTS` as an index into
      `SOLVER_RESULT_NAMES` (`solver_result_message`).
    - `num_rejected_steps` (n_phases,) the rejected ones among `num_steps`; `phase_start`,
      `phase_end` (n_phases,) s, the simulated time span of each phase (equal for a phase that
      did not run).
    """

    ts: jax.Array
    ys: State
    locks: jax.Array
    directions: jax.Array
    stages: jax.Array
    event_times: jax.Array
    event_coupling: jax.Array
    event_kind: jax.Array
    event_stage: jax.Array
    t_final: jax.Array
    y_final: State
    mode_final: Mode
    memory_final: Memory
    status: jax.Array
    num_steps: jax.Array
    solver_results: jax.Array
    num_rejected_steps: jax.Array
    phase_start: jax.Array
    phase_end: jax.Array


def _transition(
    system: AbstractSystem,
    t,
    y: State,
    mode: Mode,
    memory: Memory,
    fired,
    offset,
    settle=False,
):
    """Mode change after a phase ended on its guard (`fired`); identity when not fired.

    The most negative guard (couplings and stage) is the one transitioned. With `settle` (a
    bool, traced or not), it is transitioned only if it is at or below zero (`fired` then says
    whether the run is active): one sweep of the phase-start settling.

    Returns `(y, mode, memory, kind, coupling, ev, stage_g)`: the new state, mode and memory,
    the `EventKind` and coupling of the transition, and the `Evaluation` and smallest stage guard
    at the state before it.
    """
    net = system.network
    ev = evaluate(system, t, y, mode, memory, offset)
    stage_guards = system.stage_guard(t, y, mode, memory)
    stage_g = jnp.min(stage_guards)
    j = jnp.argmin(jnp.ravel(stage_guards))
    stage_fired = jax.nn.one_hot(j, stage_guards.size).reshape(stage_guards.shape) > 0
    coupling_g = jnp.min(ev.guards)
    fired = fired & (~jnp.asarray(settle) | (jnp.minimum(coupling_g, stage_g) <= 0))
    coupling_first = coupling_g <= stage_g
    i = jnp.argmin(ev.guards)
    onehot = jax.nn.one_hot(i, net.coupling_weights.shape[0])
    was_locked = mode.locks[i] > 0
    # Slipping coupling reached zero slip: lock if the lock can hold, else reverse.
    trial_locks = jnp.maximum(mode.locks, onehot)
    # Project onto the whole new lock set: correcting only the new lock would move inertias it
    # shares with locks already held, leaving them a small permanent slip.
    omega_locked, _ = lock_velocity_reset(net, y.omega, trial_locks)
    y_trial = State(y.theta, omega_locked, y.actuators, y.work)
    trial_mode = Mode(trial_locks, mode.directions, mode.stage)
    ev_trial = evaluate(system, t, y_trial, trial_mode, memory, offset)
    holds = jnp.abs(ev_trial.lock_torques[i]) <= ev_trial.static_capacity[i]
    holds = holds & (ev_trial.static_capacity[i] > 0)
    smooth = system.smoothing(mode)
    exact = jnp.asarray(True) if smooth is None else smooth.scale[i] <= 0
    do_lock = fired & coupling_first & ~was_locked & holds & exact
    do_reverse = fired & coupling_first & ~was_locked & ~holds & exact
    do_break = fired & coupling_first & was_locked & exact
    do_stage = fired & ~coupling_first
    # A smoothed coupling's guard is its detection: it records a time, nothing else changes.
    do_sync = fired & coupling_first & ~exact & ~synchronised(memory)[i]
    do_slip = fired & coupling_first & ~exact & synchronised(memory)[i]
    new_dir_break = jnp.where(ev.lock_torques[i] >= 0, 1.0, -1.0)
    locks = jnp.where(
        do_lock, trial_locks, jnp.where(do_break, mode.locks * (1 - onehot), mode.locks)
    )
    directions = jnp.where(
        do_reverse,
        mode.directions * (1 - 2 * onehot),
        jnp.where(
            do_break, mode.directions * (1 - onehot) + new_dir_break * onehot, mode.directions
        ),
    )
    omega = jnp.where(do_lock, omega_locked, y.omega)
    loss = jnp.where(do_lock, kinetic_energy(net, y.omega) - kinetic_energy(net, omega), 0.0)
    y_new = State(y.theta, omega, y.actuators, y.work)
    mode_new = Mode(locks, directions, mode.stage)
    y_stage, mode_stage = system.stage_transition(t, y, mode, memory)
    y_new = jax.tree.map(lambda a, b: jnp.where(do_stage, a, b), y_stage, y_new)
    mode_new = jax.tree.map(lambda a, b: jnp.where(do_stage, a, b), mode_stage, mode_new)
    loss = loss + jnp.where(
        do_stage, kinetic_energy(net, y.omega) - kinetic_energy(net, y_stage.omega), 0.0
    )
    y_new = State(y_new.theta, y_new.omega, y_new.actuators, y_new.work.at[-1].add(loss))
    memory_new = Memory(
        lock_time=jnp.where((do_lock | do_sync) & (onehot > 0), t, memory.lock_time),
        break_time=jnp.where((do_break | do_slip) & (onehot > 0), t, memory.break_time),
        stage_time=jnp.where(do_stage & stage_fired, t, memory.stage_time),
        frame_speed=memory.frame_speed,
    )
    kind = jnp.where(
        do_lock,
        EVENT_LOCK,
        jnp.where(
            do_break,
            EVENT_BREAK,
            jnp.where(
                do_reverse,
                EVENT_REVERSE,
                jnp.where(
                    do_stage,
                    EVENT_SYSTEM,
                    jnp.where(do_sync, EVENT_SYNC, jnp.where(do_slip, EVENT_SLIP, EVENT_NONE)),
                ),
            ),
        ),
    )
    coupling = jnp.where(do_stage, -1 - j, i)
    return y_new, mode_new, memory_new, kind, coupling, ev, stage_g


class EventRecord(eqx.Module):
    """Events in order (k,): time (s; `NEVER` where none), coupling (-1 - j for a stage event of
    staged component j), kind (`EventKind`; `EVENT_NONE` where none) and the stages after it
    ((k,) + `Mode.stage`'s shape)."""

    times: jax.Array
    couplings: jax.Array
    kinds: jax.Array
    stages: jax.Array


def _settle(
    system: AbstractSystem,
    t,
    y: State,
    mode: Mode,
    memory: Memory,
    pending,
    active,
    offset,
    sweeps: int,
):
    """The transition of the event that ended the previous phase at `t` (if `pending`), then,
    one at a time, the guards at or below zero at `(t, y)` (`sweeps` at most, if `active`).

    One loop of `2 + sweeps` transitions, so that the transition (two model evaluations and a
    stage transition) is traced and compiled once; the last one transitions nothing and only
    evaluates the settled state. Returns the new `(y, mode, memory)`, the `EventRecord`,
    (1 + sweeps,): first the pending event (time `NEVER` if none), then the sweeps (time `NEVER`
    and kind `EVENT_NONE` where nothing fired), and the settled state's `Evaluation` and
    smallest stage guard.
    """

    def sweep(k, carry):
        y, mode, memory, rec, _, _ = carry
        first = k == 0
        fired = jnp.where(first, pending, active & (k <= sweeps))
        y, mode, memory, kind, coupling, ev, stage_g = _transition(
            system, t, y, mode, memory, fired, offset, settle=~first
        )
        did = jnp.where(first, pending, kind != EVENT_NONE)
        rec = EventRecord(
            rec.times.at[k].set(jnp.where(did, t, NEVER)),
            rec.couplings.at[k].set(jnp.where(did, coupling, -1).astype(jnp.int32)),
            rec.kinds.at[k].set(jnp.where(did, kind, EVENT_NONE).astype(jnp.int32)),
            rec.stages.at[k].set(mode.stage.astype(rec.stages.dtype)),
        )
        return y, mode, memory, rec, ev, stage_g

    size = 2 + sweeps
    record = EventRecord(
        jnp.full(size, NEVER, jnp.result_type(t)),
        jnp.full(size, -1, jnp.int32),
        jnp.zeros(size, jnp.int32),
        jnp.broadcast_to(mode.stage, (size,) + mode.stage.shape),
    )
    shapes = jax.eval_shape(lambda: _transition(system, t, y, mode, memory, False, offset)[5:])
    ev0, stage_g0 = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    y, mode, memory, record, ev, stage_g = jax.lax.fori_loop(
        0, size, sweep, (y, mode, memory, record, ev0, stage_g0)
    )
    return y, mode, memory, jax.tree.map(lambda a: a[:-1], record), ev, stage_g


class _PhaseCarry(eqx.Module):
    """What one phase of `simulate_hybrid` hands the next: the time, state, mode and memory
    where it stopped (before the transition of the event it stopped on, if `pending`), the
    output grid filled so far (the state, lock flags, slip directions and stages at each grid
    time; NaN where not reached) and the run's `Status`."""

    t: jax.Array
    y: State
    mode: Mode
    memory: Memory
    grid: State
    grid_locks: jax.Array
    grid_directions: jax.Array
    grid_stages: jax.Array
    status: jax.Array
    pending: jax.Array


def simulate_hybrid(
    system: AbstractSystem, y0: State, mode0: Mode, t0, t1, ts, config: SolverConfig | None = None
) -> HybridSolution:
    """Run `system` from `(t0, y0, mode0)` to `t1`, saving on the grid `ts` (see module doc).

    `mode0` is first made consistent with the forces at t0 (`consistent_mode`). Each phase
    then starts by settling guards at or below zero (`SolverConfig.event_sweeps`) and checks
    its start: a non-finite state or derivative (`Status.NON_FINITE`) or a guard still at or
    below zero (`Status.STUCK_GUARD`) stops the run there, before any step.
    """
    config = SolverConfig() if config is None else config
    nc = system.network.coupling_weights.shape[0]
    ts = jnp.asarray(ts, jnp.float64)
    t0 = jnp.asarray(t0, jnp.float64)
    t1 = jnp.asarray(t1, jnp.float64)
    offset = config.slip_offset
    sweeps = config.event_sweeps
    # flip=True: the guard falls through zero (direction=False), so it is positive at the lower
    # end. Stating it skips Bisection's bracket check, which under vmap would also run for lanes
    # without an event (diffrax root-finds the whole batch if any lane fired) and raise there.
    event = dfx.Event(
        _guard,
        EventRootFinder(
            rtol=config.event_rtol,
            atol=config.event_atol,
            flip=True,
            newton_steps=config.event_newton_steps,
        ),
        direction=False,
    )
    if config.fixed_step is None:
        implicit = isinstance(
            make_solver(config.solver, config.newton_kappa), dfx.AbstractImplicitSolver
        )
        controller = FinitePIDController(
            rtol=config.rtol,
            atol=config.atol,
            pcoeff=config.pcoeff,
            icoeff=config.icoeff,
            check_error=not implicit,
        )
        dt0 = config.dt0
    else:
        controller, dt0 = FixedSteps(), config.fixed_step
    adjoint = (
        dfx.RecursiveCheckpointAdjoint(checkpoints=config.checkpoints)
        if config.adjoint == "reverse"
        else dfx.ForwardMode()
    )
    n_grid = ts.shape[0]
    width = min(config.save_window, n_grid)
    nan_state = jax.tree.map(lambda a: jnp.full((n_grid,) + a.shape, jnp.nan), y0)
    frame = jax.lax.stop_gradient(y0.omega)
    stage_shape = jnp.shape(mode0.stage)
    memory0 = Memory(jnp.full(nc, NEVER), jnp.full(nc, NEVER), jnp.full(stage_shape, NEVER), frame)
    # A lock that no longer holds (or a slip direction that does not match) at t0 would never
    # fire an event; start from the mode the forces at t0 imply.
    mode0 = consistent_mode(system, t0, y0, mode0, fresh_memory(nc, y0.omega.shape[0], stage_shape))
    if system.network.constraint_weights is not None:
        # Rigid constraints hold w . omega = 0 as an invariant of the solve (the solver keeps
        # linear invariants): a start off it would drift the frozen twists. Project onto it.
        omega0, _ = lock_velocity_reset(system.network, y0.omega, mode0.locks)
        y0 = State(y0.theta, omega0, y0.actuators, y0.work)
    y0 = State(y0.theta - frame * t0, y0.omega, y0.actuators, y0.work)
    # A phase that takes max_steps steps and advances less than this has stalled.
    progress = 1e-9 * jnp.abs(t1 - t0)

    def phase(carry: _PhaseCarry, last):
        t, y, mode, memory, status = carry.t, carry.y, carry.mode, carry.memory, carry.status
        # The scan has one iteration more than `n_phases`, the `last`: it only transitions the
        # event the last phase ended on (the transition is traced once, in `_settle`).
        active = (t < t1) & (status == Status.OK) & ~last
        # Transition the event that ended the previous phase, then settle the start: guards
        # that reached zero together with it (or at t0) are transitioned now; a guard left at
        # or below zero could never fire (diffrax detects a falling guard only from a positive
        # value).
        y, mode, memory, settled, ev, stage_g = _settle(
            system, t, y, mode, memory, carry.pending, active, offset, sweeps
        )
        g_start = jnp.minimum(jnp.min(ev.guards), stage_g)
        finite = (
            _all_finite(y)
            & _all_finite((ev.accelerations, ev.actuator_rates, ev.work_rates))
            & jnp.isfinite(g_start)
        )
        start_status = jnp.where(
            ~finite, Status.NON_FINITE, jnp.where(g_start <= 0, Status.STUCK_GUARD, Status.OK)
        )
        status = jnp.where(active, start_status, status)
        running = active & (start_status == Status.OK)
        # The phase saves into a window of `width` grid points from the first one at or after
        # t, and ends at the window's last point if no event comes first: its cost is
        # O(width), not O(grid), and under vmap lanes reach the window ends together.
        start = jnp.minimum(jnp.searchsorted(ts, t, side="left"), n_grid - width)
        window = jax.lax.dynamic_slice(ts, (start,), (width,))
        stop = jnp.where(window[-1] > t, jnp.minimum(t1, window[-1]), t1)  # past the grid
        t_stop_req = jnp.where(running, stop, t)
        sol = dfx.diffeqsolve(
            dfx.ODETerm(_vector_field),
            make_solver(config.solver, config.newton_kappa),
            t,
            t_stop_req,
            dt0,
            y,
            args=(system, mode, memory, offset),
            saveat=dfx.SaveAt(
                subs=[dfx.SubSaveAt(ts=jnp.clip(window, t, t_stop_req)), dfx.SubSaveAt(t1=True)],
                controller_state=True,
            ),
            stepsize_controller=controller,
            event=event,
            max_steps=config.max_steps,
            adjoint=adjoint,
            throw=False,
        )
        # The end: the event's root if the phase ended on one, else where the solver's loop
        # stopped, recorded by the step controller (`_record_end`; under vmap diffrax's t1
        # output of a lane without an event may lie past it).
        on_event = dfx.is_event(sol.result)
        _, t_reached, y_reached = sol.controller_state
        t_end = jnp.where(on_event, sol.ts[1][-1], t_reached)
        y_end = jax.tree.map(lambda a, b: jnp.where(on_event, a[-1], b), sol.ys[1], y_reached)
        # max_steps without an event ends the phase like t1 would: the next one continues
        # from there in the same mode (a run then needs n_phases >= events + chunks), unless
        # the phase did not get anywhere.
        max_steps = sol.result == dfx.RESULTS.max_steps_reached
        stopped = sol.result == dfx.RESULTS.nonfinite  # at the last finite step
        finite_end = _all_finite(y_end) & jnp.isfinite(t_end)
        ok = (dfx.is_okay(sol.result) | max_steps) & finite_end
        stalled = max_steps & ~(t_end - t > progress)
        fired = dfx.is_event(sol.result) & running & finite_end
        phase_status = jnp.where(
            stopped | ~finite_end,
            Status.NON_FINITE,
            jnp.where(~ok, Status.SOLVER_FAILED, jnp.where(stalled, Status.NO_PROGRESS, Status.OK)),
        )
        status_new = jnp.where(running, phase_status, status)
        # What was solved up to the last accepted step is kept: on success, and up to the step
        # that went non-finite.
        keep = running & (ok | (stopped & finite_end))
        in_phase = (window >= t) & ((window < t_end) | ((t_end >= t1) & (window <= t1))) & keep

        def merge(new, old):
            mask = in_phase.reshape((-1,) + (1,) * (new.ndim - 1))
            piece = jax.lax.dynamic_slice_in_dim(old, start, width)
            return jax.lax.dynamic_update_slice_in_dim(old, jnp.where(mask, new, piece), start, 0)

        grid = jax.tree.map(merge, sol.ys[0], carry.grid)
        glocks = merge(jnp.broadcast_to(mode.locks, (width, nc)), carry.grid_locks)
        gdirs = merge(jnp.broadcast_to(mode.directions, (width, nc)), carry.grid_directions)
        gstage = merge(
            jnp.broadcast_to(mode.stage, (width,) + stage_shape).astype(carry.grid_stages.dtype),
            carry.grid_stages,
        )
        # The event is transitioned at the next iteration's start (`pending`; an event implies
        # `keep`).
        t_next = jnp.where(keep, t_end, t)
        y_next = jax.tree.map(lambda a, b: jnp.where(keep, a, b), y_end, y)
        out = (
            settled,
            sol.stats["num_steps"],
            jnp.where(running, solver_result_code(sol.result), 0),
            sol.stats["num_rejected_steps"],
            t,
            t_next,
        )
        carry = _PhaseCarry(
            t_next, y_next, mode, memory, grid, glocks, gdirs, gstage, status_new, fired
        )
        return carry, out

    init = _PhaseCarry(
        t0,
        y0,
        mode0,
        memory0,
        nan_state,
        jnp.full((n_grid, nc), jnp.nan),
        jnp.full((n_grid, nc), jnp.nan),
        jnp.full((n_grid,) + stage_shape, jnp.nan),
        jnp.asarray(Status.OK, jnp.int32),
        jnp.asarray(False),
    )
    n_phases = config.n_phases
    final, (events, nsteps, results, rejected, p_start, p_end) = jax.lax.scan(
        phase, init, jnp.arange(n_phases + 1) == n_phases
    )
    # Iteration k recorded the event that ended phase k - 1, then phase k's settling sweeps:
    # shifted by one entry, phase k's settling and then its end event. The first entry (no
    # phase before) and the last iteration's sweeps (none: it is not active) are dropped.
    events = jax.tree.map(
        lambda x: x.reshape((-1,) + x.shape[2:])[1 : 1 + n_phases * (1 + sweeps)], events
    )
    nsteps, results, rejected, p_start, p_end = (
        x[:n_phases] for x in (nsteps, results, rejected, p_start, p_end)
    )
    t_f, y_f, mode_f, memory_f, status = final.t, final.y, final.mode, final.memory, final.status
    grid, glocks, gdirs, gstage = (
        final.grid,
        final.grid_locks,
        final.grid_directions,
        final.grid_stages,
    )
    etimes, ecoupling, ekind, estage = events.times, events.couplings, events.kinds, events.stages
    status = jnp.where((status == Status.OK) & (t_f < t1), Status.OUT_OF_PHASES, status)
    # A check of the bookkeeping itself: a phase that ended past where its solver stopped
    # (`_record_end`) once left output points unsaved behind a status of ok.
    unsaved = unsaved_output(ts, t0, t_f, grid)
    status = jnp.where((status == Status.OK) & unsaved, Status.UNSAVED_OUTPUT, status)
    grid = State(grid.theta + frame * ts[:, None], grid.omega, grid.actuators, grid.work)
    y_f = State(y_f.theta + frame * t_f, y_f.omega, y_f.actuators, y_f.work)
    return HybridSolution(
        ts,
        grid,
        glocks,
        gdirs,
        gstage,
        etimes,
        ecoupling,
        ekind,
        estage,
        t_f,
        y_f,
        mode_f,
        memory_f,
        status,
        nsteps,
        results,
        rejected,
        p_start,
        p_end,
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
