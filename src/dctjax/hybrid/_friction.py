"""Friction laws of a coupling: the exact Coulomb law with stick-slip events, or a smoothed one.

`Exact()` is the reference: a slipping coupling transmits `direction * T_dynamic` with the slip
direction fixed for a phase, a stuck one is an exact lock constraint held up to `T_static`,
and the hybrid solve switches between them at events (`hybrid._solve`).

`Smoothed(speed_scale)` regularises Coulomb friction (a "tanh" law) so that the
coupling is always slipping with a torque that is a smooth function of its slip `s`:

    T(s) = T_dyn tanh(s / v)                                          static_width = None
    T(s) = T_st tanh(s / v) - (T_st - T_dyn) tanh(s / (w v))          static_width = w

`v` = `speed_scale` (rad/s). With `static_width` the torque rises to nearly the static capacity
`T_st` within a few `v` of zero slip and falls to `T_dyn` over `w v` (a Stribeck-like hump), so a
"stuck" contact holds up to about `T_st` (the peak is `T_st (1 - O(1/w))`) as the exact law does;
without it, a stuck contact holds only up to `T_dyn`, and the static capacity is not represented.
Either way there is no lock: a stuck contact creeps with a slip of order `v`, and its friction
power `T(s) s` (always >= 0: `T` has the sign of `s`) is the coupling's dissipation in the
energy account. Both laws converge to the exact one as `v -> 0`, and their stuck state then
becomes stiff: the slope `dT/ds = T_st / v` at zero slip is a damper of that size across the
contact.

A controller that reacts to a lock-up (the CL2 lock-up that ends the inertia phase) still needs
a time for it. A smoothed coupling may therefore have a *detection speed* `detection * v`
(rad/s): the hybrid solve records when its slip magnitude falls below it ("synchronised",
`EventKind.SYNC`, stored as its lock time) and rises above twice it again ("slipping",
`EventKind.SLIP`, its break-away time; the factor 2 is a hysteresis), like a speed sensor;
these change no state and no force. `detection = 0` records nothing. As `v -> 0` these times
converge to the exact law's lock-up and break-away.
"""

from __future__ import annotations

import abc
import math

import equinox as eqx
import jax
import jax.numpy as jnp

DEFAULT_DETECTION = 3.0
"""Detection speed of a smoothed coupling in units of its speed scale (estimate: tanh(3) =
0.995, so the contact is within 0.5 % of full torque when it is detected synchronised; with
`static_width` = 20 the torque at 3 v is 97.4 % of the static capacity, the peak (at 3.2 v) is
hardly more, so a stuck contact is detected synchronised under any torque it can hold)."""


class AbstractFrictionLaw(eqx.Module):
    """The friction law of one contact (see the module docstring)."""

    @property
    @abc.abstractmethod
    def is_smoothed(self) -> bool:
        """Whether the law is smooth in the slip (no stick-slip events, no lock)."""

    @abc.abstractmethod
    def describe(self) -> str:
        """The law as text, the form `parse_friction_law` reads."""


class Exact(AbstractFrictionLaw):
    """Coulomb friction with exact stick (a lock constraint) and slip, switched by events."""

    @property
    def is_smoothed(self) -> bool:
        return False

    def describe(self) -> str:
        return "exact"


def _positive(name: str, value, allow_none: bool = False):
    if value is None and allow_none:
        return None
    if isinstance(value, jax.core.Tracer):
        return value
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"Smoothed.{name}: allowed a finite value > 0, got {value!r}")
    return jnp.asarray(v, jnp.float64)


class Smoothed(AbstractFrictionLaw):
    """Regularised Coulomb friction (module docstring).

    `speed_scale` v (rad/s, > 0): the slip over which the torque rises to full capacity;
    `static_width` w (-, > 1, or None): with it the capacity near zero slip is the static one,
    falling to the dynamic one over `w v`; `detection` (-, >= 0): the detection speed in units of
    v (`DEFAULT_DETECTION`). `speed_scale` is a traced leaf, so runs at different scales share one
    compiled program.
    """

    speed_scale: jax.Array
    static_width: jax.Array | None = None
    detection: jax.Array = DEFAULT_DETECTION

    def __init__(self, speed_scale, static_width=None, detection=DEFAULT_DETECTION):
        self.speed_scale = _positive("speed_scale", speed_scale)
        w = _positive("static_width", static_width, allow_none=True)
        if w is not None and not isinstance(w, jax.core.Tracer) and float(w) <= 1.0:
            raise ValueError(f"Smoothed.static_width: allowed None or a value > 1, got {w!r}")
        self.static_width = w
        if not isinstance(detection, jax.core.Tracer):
            d = float(detection)
            if not (math.isfinite(d) and d >= 0.0):
                raise ValueError(
                    f"Smoothed.detection: allowed a finite value >= 0, got {detection!r}"
                )
            detection = jnp.asarray(d, jnp.float64)
        self.detection = detection

    @property
    def is_smoothed(self) -> bool:
        return True

    def describe(self) -> str:
        text = f"smoothed:{float(self.speed_scale):g}"
        if self.static_width is not None:
            text += f":{float(self.static_width):g}"
        return text

    def torque(self, dynamic, static, slip):
        """Friction torque (N m) for capacities `dynamic`, `static` (N m) and `slip` (rad/s)."""
        return regularised_torque(dynamic, static, slip, self.speed_scale, self.width())

    def width(self) -> jax.Array:
        """`static_width`, or 0 for the law without a static hump."""
        return jnp.asarray(0.0) if self.static_width is None else self.static_width


def regularised_torque(dynamic, static, slip, scale, width):
    """Smoothed Coulomb torque (N m), the law of `Smoothed` (module docstring), elementwise.

    `scale` v > 0 (rad/s); `width` w: > 1 for the static hump, 0 for `T_dyn tanh(s / v)`.
    """
    x = slip / scale
    hump = width > 0
    w = jnp.where(hump, width, 1.0)
    with_static = static * jnp.tanh(x) - (static - dynamic) * jnp.tanh(x / w)
    return jnp.where(hump, with_static, dynamic * jnp.tanh(x))


class Smoothing(eqx.Module):
    """What a system tells the hybrid solve about its smoothed couplings, (nc,) each: the speed
    scale v (rad/s; 0 where the coupling's law is exact in this mode), the static width w (0:
    none) and the detection speed (rad/s; 0: no detection events)."""

    scale: jax.Array
    width: jax.Array
    detection: jax.Array


def law_arrays(laws) -> Smoothing:
    """`Smoothing` of a sequence of laws, one per coupling (Exact: scale 0)."""

    def pick(law, f):
        return f(law) if law.is_smoothed else jnp.asarray(0.0)

    return Smoothing(
        jnp.stack([pick(law, lambda s: s.speed_scale) for law in laws]),
        jnp.stack([pick(law, lambda s: s.width()) for law in laws]),
        jnp.stack([pick(law, lambda s: s.detection * s.speed_scale) for law in laws]),
    )


def parse_friction_law(text: str) -> AbstractFrictionLaw:
    """`exact`, `smoothed:V` or `smoothed:V:W` (V rad/s, W the static width) as a law;
    ValueError naming the allowed forms otherwise."""
    allowed = "allowed 'exact', 'smoothed:V' or 'smoothed:V:W' (V > 0 rad/s, W > 1)"
    parts = text.strip().lower().split(":")
    if parts == ["exact"]:
        return Exact()
    if parts[0] == "smoothed" and len(parts) in (2, 3):
        try:
            values = [float(p) for p in parts[1:]]
        except ValueError:
            raise ValueError(f"friction: {allowed}, got {text!r}") from None
        try:
            return Smoothed(*values)
        except ValueError as e:
            raise ValueError(f"friction: {allowed}, got {text!r} ({e})") from None
    raise ValueError(f"friction: {allowed}, got {text!r}")
