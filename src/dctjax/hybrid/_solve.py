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
most negative guard at or below zero is transitioned as if it had fired (`event_transition`). A
phase whose guard is still at or below zero after that could never see it cross (diffrax fires
a falling guard only from a positive value), so the run stops with `Status.stuck_guard` instead
of going on in a mode that no longer holds.

**Status.** If the phases run out before `t1`, a solve fails, the state or its derivative
becomes non-finite, a guard is stuck or a phase makes no progress, the run stops there and
says so in `status` (a `Status` item, whose value is its message); the saved signals up to that time
are kept (NaN after it).
"""

from __future__ import annotations

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp

from ._config import SolverConfig
from ._event import _settle, consistent_mode
from ._network import lock_velocity_reset
from ._root_finder import EventRootFinder
from ._solvers import make_solver
from ._state import NEVER, Memory, Mode, State, fresh_memory
from ._status import Status, solver_result_code
from ._step_size_controller import FinitePIDController, FixedSteps, _all_finite
from ._system import AbstractSystem, event_guard, vector_field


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
    - `status`: a `Status` item (`status_code` for its int code); `num_steps` (n_phases,) solver steps per phase (accepted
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
    status: Status
    num_steps: jax.Array
    solver_results: jax.Array
    num_rejected_steps: jax.Array
    phase_start: jax.Array
    phase_end: jax.Array


def unsaved_output(ts, t0, t_reached, grid) -> jax.Array:
    """Whether an output point of `ts` (shape (n,)) in [t0, t_reached] holds a non-finite
    (unsaved: diffrax leaves inf, the grid starts as NaN) value in any leaf of `grid` (leaves of
    shape (n, ...)); points outside are not looked at. A bool 0-d array."""
    n = ts.shape[0]
    finite = [jnp.all(jnp.isfinite(x.reshape(n, -1)), axis=1) for x in jax.tree.leaves(grid)]
    reached = (ts >= t0) & (ts <= t_reached)
    return jnp.any(reached & ~jnp.all(jnp.stack(finite), axis=0))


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
    status: Status
    pending: jax.Array


def simulate_hybrid(
    system: AbstractSystem,
    y0: State,
    mode0: Mode,
    t0,
    t1,
    ts,
    config: SolverConfig | None = None,
    memory0: Memory | None = None,
) -> HybridSolution:
    """Run `system` from `(t0, y0, mode0)` to `t1`, saving on the grid `ts` (see module doc).

    `memory0`: the event times (lock, break-away, stage) known at t0, e.g. the `memory_final`
    of the run this one continues; None, no event yet. Its frame speed is not used: the frame
    is set from `y0`.

    `mode0` is first made consistent with the forces at t0 (`consistent_mode`). Each phase
    then starts by settling guards at or below zero (`SolverConfig.event_sweeps`) and checks
    its start: a non-finite state or derivative (`Status.non_finite`) or a guard still at or
    below zero (`Status.stuck_guard`) stops the run there, before any step.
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
        event_guard,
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
    if memory0 is None:
        memory0 = Memory(
            jnp.full(nc, NEVER), jnp.full(nc, NEVER), jnp.full(stage_shape, NEVER), frame
        )
    else:
        memory0 = Memory(memory0.lock_time, memory0.break_time, memory0.stage_time, frame)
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
        active = (t < t1) & (status == Status.ok) & ~last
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
        start_status = Status.where(
            ~finite,
            Status.non_finite,
            Status.where(g_start <= 0, Status.stuck_guard, Status.ok),
        )
        status = Status.where(active, start_status, status)
        running = active & (start_status == Status.ok)
        # The phase saves into a window of `width` grid points from the first one at or after
        # t, and ends at the window's last point if no event comes first: its cost is
        # O(width), not O(grid), and under vmap lanes reach the window ends together.
        start = jnp.minimum(jnp.searchsorted(ts, t, side="left"), n_grid - width)
        window = jax.lax.dynamic_slice(ts, (start,), (width,))
        stop = jnp.where(window[-1] > t, jnp.minimum(t1, window[-1]), t1)  # past the grid
        t_stop_req = jnp.where(running, stop, t)
        sol = dfx.diffeqsolve(
            dfx.ODETerm(vector_field),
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
        phase_status = Status.where(
            stopped | ~finite_end,
            Status.non_finite,
            Status.where(
                ~ok,
                Status.solver_failed,
                Status.where(stalled, Status.no_progress, Status.ok),
            ),
        )
        status_new = Status.where(running, phase_status, status)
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
        Status.ok,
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
    status = Status.where((status == Status.ok) & (t_f < t1), Status.out_of_phases, status)
    # A check of the bookkeeping itself: a phase that ended past where its solver stopped
    # (`_record_end`) once left output points unsaved behind a status of ok.
    unsaved = unsaved_output(ts, t0, t_f, grid)
    status = Status.where((status == Status.ok) & unsaved, Status.unsaved_output, status)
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
