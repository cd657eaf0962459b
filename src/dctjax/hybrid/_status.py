"""The outcome of a hybrid run (`Status`, an enumeration whose values are their messages, as
diffrax's `RESULTS`), the error a failed run raises (`SimulationError`), and the per-phase codes
of diffrax's own results (`SOLVER_RESULT_NAMES`)."""

from __future__ import annotations

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


class Status(eqx.Enumeration):
    """Outcome of a hybrid run: `HybridSolution.status` is one of these items (a JAX value,
    batched under vmap, as diffrax's `Solution.result`).

    Compare with the members (`sol.status == Status.ok`, a bool array); `Status[item]` is the
    message: what happened and what to change. `status_code` gives an item's code (its index
    in this order, an int array) for tables, `status_from_code` the item of a code.
    """

    ok = "ok"
    out_of_phases = (
        "all phases used before the end time (raise SolverConfig.n_phases: "
        "events + output points / save_window + 1)"
    )
    solver_failed = "the ODE solver failed (see SolverConfig: tolerances, fixed_step)"
    non_finite = (
        "the state or its derivative became non-finite (inf or NaN): check the "
        "parameters for values that overflow"
    )
    stuck_guard = (
        "an event guard was at or below zero at the start of a phase: the mode "
        "no longer holds and no event could fire (coincident events that "
        "SolverConfig.event_sweeps did not resolve, or an inconsistent start)"
    )
    no_progress = (
        "a phase took SolverConfig.max_steps steps without advancing time (the step size collapsed)"
    )
    unsaved_output = (
        "an output point between the start and where the run got holds no saved state (inf or "
        "NaN): "
        "a defect of dctjax's phase bookkeeping, not of the model; please report it with the "
        "scenario and SolverConfig"
    )


def status_code(status: Status) -> jax.Array:
    """The code of a `Status` item: its index in `Status`'s order (ok 0, out_of_phases 1, ...,
    unsaved_output 6), an int32 array of the item's batch shape (() unbatched). For tables
    (CSV, JSON) and numpy code; the solver itself compares items."""
    if not isinstance(status, Status):
        raise TypeError(f"status_code: a Status item expected, got {type(status).__name__}")
    # equinox keeps an item's index in `_value` (the field diffrax reads for its RESULTS too);
    # tests/test_hybrid.py checks that it is there.
    return jnp.asarray(status._value, jnp.int32)


def status_from_code(code) -> Status:
    """The `Status` item of a code (`status_code`: an int, or an int array of any shape);
    ValueError naming the allowed codes otherwise."""
    value = np.asarray(code)
    if not (
        np.issubdtype(value.dtype, np.integer) and np.all((value >= 0) & (value < len(Status)))
    ):
        raise ValueError(
            f"status code: allowed integers 0 to {len(Status) - 1}, got {value.tolist()!r}"
        )
    # An item is its index and its enumeration, as `Status.where` builds one.
    return type(Status.ok)(value.astype(np.int32), Status)


def status_message(code) -> str:
    """The message of a status code (an int or a 0-d array; `status_code`)."""
    return Status[status_from_code(int(code))]


class SimulationError(RuntimeError):
    """A run that did not end with `Status.ok`: `status` (a `Status` item), `t` (s, where it
    stopped), and the message (what happened and what to change)."""

    def __init__(self, message: str, status, t: float):
        super().__init__(message)
        self.status = status if isinstance(status, Status) else status_from_code(int(status))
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
