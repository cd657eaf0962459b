"""The step-size controllers of a phase: constant steps from the phase's traced start
(`FixedSteps`) and diffrax's PID controller (`FinitePIDController`), both stopping on a
non-finite step and recording where the solve is (`_record_end`).

They read and extend diffrax's private controller state (`ConstantStepSize`'s state tuple, the
`adapt_step_size` output); diffrax is pinned to its tested minor version, and
`tests/test_hybrid.py` checks the structure they rely on."""

from __future__ import annotations

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp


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


def _all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def _stop_if_nonfinite(out, y1_candidate, y_error, check_error: bool = True):
    """A step controller's output with the solve stopped (`RESULTS.nonfinite`) on a step whose
    candidate state or, with `check_error`, error estimate is not finite.

    diffrax's PID controller would reject such a step and retry smaller, without end: a
    non-finite vector field (a parameter that overflows) then costs `max_steps` steps in every
    phase. In this model no step size makes a non-finite derivative finite again, so the solve
    stops at the last accepted step instead, and the run reports `Status.non_finite` there.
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
