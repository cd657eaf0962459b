"""Runge-Kutta solvers for the hybrid solve, beyond the ones diffrax ships.

`UnrolledBosh3` is diffrax's `Bosh3` (Bogacki-Shampine 3(2), FSAL, third-order Hermite dense
output) with its stages written out in the step instead of run by diffrax's stage loop (an
`equinox.internal.while_loop` of three iterations inside every step). On this model the step
is cheap (14 inertias) and the loop's per-iteration overhead is a large share of it.
It is faster forward and under vmap and compiles a little slower; its gradients are slower
(the figures, with the commits they were measured at, are in benchmarks/README.md,
"UnrolledBosh3").

So diffrax's Bosh3 stays the default, and this is the Monte-Carlo solver (`_config.BATCH_CONFIG`).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import diffrax as dfx
import jax

# Bogacki & Shampine (1989) tableau, as diffrax's `_solver/bosh3.py`.
_C2, _C3 = 1 / 2, 3 / 4
_B = (2 / 9, 1 / 3, 4 / 9)  # third-order solution
_E = (2 / 9 - 7 / 24, 1 / 3 - 1 / 4, 4 / 9 - 1 / 3, -1 / 8)  # minus the embedded 2nd order


class UnrolledBosh3(dfx.AbstractAdaptiveSolver):
    """Bogacki-Shampine 3(2) with FSAL and cubic Hermite interpolation, stages unrolled.

    The same method as `diffrax.Bosh3` (accepted steps agree, solutions to round-off: see
    `tests/test_hybrid.py`); the solver state is the vector field at the step's start (FSAL).
    For ODE terms (`diffrax.ODETerm`) only.
    """

    term_structure: ClassVar = dfx.AbstractTerm
    interpolation_cls: ClassVar = dfx.ThirdOrderHermitePolynomialInterpolation

    def order(self, terms):
        del terms
        return 3

    def init(self, terms, t0, t1, y0, args):
        del t1
        return terms.vf(t0, y0, args)

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        if made_jump is False:  # static: no jump times (the hybrid solve never declares any)
            f0 = solver_state
        else:  # after a jump the stored FSAL stage belongs to the old field
            f0 = jax.lax.cond(made_jump, lambda: terms.vf(t0, y0, args), lambda: solver_state)
        h = t1 - t0

        def stage(coefficients, fs):
            return jax.tree.map(
                lambda y, *f: y + h * sum(c * fi for c, fi in zip(coefficients, f, strict=True)),
                y0,
                *fs,
            )

        f1 = terms.vf(t0 + _C2 * h, stage((_C2,), (f0,)), args)
        f2 = terms.vf(t0 + _C3 * h, stage((_C3,), (f1,)), args)
        y1 = stage(_B, (f0, f1, f2))
        f3 = terms.vf(t1, y1, args)
        y_error = jax.tree.map(
            lambda *f: h * sum(e * fi for e, fi in zip(_E, f, strict=True)), f0, f1, f2, f3
        )
        dense_info = dict(
            y0=y0, y1=y1, k0=jax.tree.map(lambda f: h * f, f0), k1=jax.tree.map(lambda f: h * f, f3)
        )
        return y1, y_error, dense_info, f3, dfx.RESULTS.successful


SOLVERS = {"UnrolledBosh3": UnrolledBosh3}
"""dctjax's solvers by `SolverConfig.solver` name; any other name is a diffrax class."""


def make_solver(name: str, newton_kappa: float | None = None):
    """The solver called `name`: one of `SOLVERS` or a diffrax solver class name (explicit, or
    an implicit one such as `Kvaerno3`, whose Newton iteration takes the step controller's
    tolerances). `newton_kappa` (implicit solvers only; None: diffrax's default): the
    convergence constant of that iteration (`diffrax.VeryChord.kappa`), in (0, 1]."""
    if name in SOLVERS:
        solver = SOLVERS[name]()
    else:
        cls = getattr(dfx, name, None)
        if not (isinstance(cls, type) and issubclass(cls, dfx.AbstractSolver)):
            raise ValueError(
                f"SolverConfig.solver: allowed {sorted(SOLVERS)} or a diffrax solver "
                f"class name such as 'Bosh3' or 'Tsit5', got {name!r}"
            )
        solver = cls()
    if newton_kappa is None:
        return solver
    if not isinstance(solver, dfx.AbstractImplicitSolver):
        raise ValueError(
            f"SolverConfig.newton_kappa: allowed only with an implicit solver such as "
            f"'Kvaerno3' (None otherwise), got {newton_kappa!r} with {name!r}"
        )
    number = isinstance(newton_kappa, float | int) and not isinstance(newton_kappa, bool)
    if not (number and 0.0 < newton_kappa <= 1.0):
        raise ValueError(
            f"SolverConfig.newton_kappa: allowed a number in (0, 1], got {newton_kappa!r}"
        )
    finder = dfx.with_stepsize_controller_tols(dfx.VeryChord)(kappa=float(newton_kappa))
    return dataclasses.replace(solver, root_finder=finder)
