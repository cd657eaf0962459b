"""The event root finder: bisection on the dense output, polished by Newton steps."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx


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
