"""A synchroniser test rig: a drive inertia, an elastic shaft to a hub, and two loose gears that
two synchronisers engage one after the other, built from the engine and the synchroniser
component with no change to either.

Coordinates (rad, rad/s): `drive`, `hub` (the shaft's far end with both synchroniser hubs),
`gear_a`, `gear_b`. The shaft is a spring with a parallel damper between drive and hub.
Synchroniser A couples gear A to the hub (slip `gear_a - hub`), B gear B; each has its chamfer
drive as a source of the network on its coupling, its eleven actuator states
(`_engagement.ENGAGEMENT_STATES`, A's first) and its entry of `Mode.stage` (A 0, B 1). A's
solenoid opens at `t_a`, B's at `t_b`. The gears start faster (A) and slower (B) than the hub,
so the rig goes through every stage of both engagements (free fly, speed synchronisation, ring
unblocking, second free fly, indexing or a direct entry, lock), each its own stage event, and
after both locks the four inertias turn as one.

The rig's values are estimates chosen to give the DCT's S2 engagement times (tens of ms a
stage) with its `Synchroniser` values: they are not a measured rig.
"""

from __future__ import annotations

import typing

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..components import _synchroniser as sy
from ..components._control import _ramp
from ..components._engagement import ENGAGEMENT_STATES, SynchroniserEngagement
from ..hybrid import (
    AbstractSystem,
    EventKind,
    HybridSolution,
    Memory,
    Mode,
    Network,
    NetworkBuilder,
    SolverConfig,
    State,
    elastic_energy,
    kinetic_energy,
    simulate_hybrid,
    work_names,
)

COORDINATES = ("drive", "hub", "gear_a", "gear_b")
SYNCHRONISERS = ("A", "B")
INERTIA = (0.05, 0.01, 0.027, 0.02)
"""kg m^2 of drive, hub, gear A, gear B. Estimate: gear A as the DCT's gear-2 side (Table 3,
I8A + I8B/gamma2^2 ~ 0.027), the drive a few times larger so the shaft twists visibly."""
SHAFT_STIFFNESS = 5.0e3
"""N m/rad. Estimate: a 120 Hz drive-hub mode, inside the paper's 3-100 Hz band's reach."""
SHAFT_DAMPING = 2.0
"""N m s/rad. Estimate: about 10 % of critical damping of the drive-hub mode."""
EDGE = 2.0e-3
"""s: rise time of a solenoid command (the schedule's step edge, `ShiftSchedule.edge`)."""


def rig_network() -> Network:
    """The rig's network (see the module docstring)."""
    b = NetworkBuilder(list(zip(COORDINATES, INERTIA, strict=True)))
    b.spring("shaft", SHAFT_STIFFNESS, {"drive": 1.0, "hub": -1.0})
    b.parallel_damper("shaft_damper", SHAFT_DAMPING, "shaft")
    for name in SYNCHRONISERS:
        gear = f"gear_{name.lower()}"
        b.source(f"T_I_{name}", {gear: 1.0, "hub": -1.0})  # eq. 29, chamfer drive
    for name in SYNCHRONISERS:
        gear = f"gear_{name.lower()}"
        b.coupling(f"S_{name}", {gear: 1.0, "hub": -1.0}, eliminates=gear)  # eqs 26-28
    return b.build()


@typing.final
class TwoSynchroniserRig(AbstractSystem):
    """The rig as a hybrid system: two `SynchroniserEngagement`s wired into one network.

    `t_a`, `t_b`: s, when each solenoid opens. `alignments`: (2,) rad, each synchroniser's
    chamfer alignment.
    """

    network: Network
    synchroniser: sy.Synchroniser
    t_a: jax.Array
    t_b: jax.Array
    alignments: jax.Array

    @property
    def engagements(self) -> tuple[SynchroniserEngagement, ...]:
        n = len(ENGAGEMENT_STATES)
        net = self.network
        return tuple(
            SynchroniserEngagement(
                self.synchroniser,
                self.alignments[k],
                coupling=net.coupling_names.index(f"S_{name}"),
                drive=net.source_names.index(f"T_I_{name}"),
                first_actuator=k * n,
                stage_slot=k,
            )
            for k, name in enumerate(SYNCHRONISERS)
        )

    def forces(self, t, y: State, mode: Mode, memory: Memory):
        parts = [e.parts(self.network, t, y, mode, memory) for e in self.engagements]
        dyn, stat, drive = (jnp.stack(p) for p in zip(*parts, strict=True))
        return drive, (dyn, stat)

    def smoothing(self, mode: Mode) -> None:
        """Both cones and dog clutches have the exact law."""
        return None

    def actuator_rates(self, t, y: State, mode: Mode, memory: Memory):
        commands = (_ramp(t, self.t_a, EDGE), _ramp(t, self.t_b, EDGE))
        return jnp.concatenate(
            [
                e.rates(self.network, y, mode, c)
                for e, c in zip(self.engagements, commands, strict=True)
            ]
        )

    def stage_guard(self, t, y: State, mode: Mode, memory: Memory):
        return jnp.stack([e.guard(self.network, t, y, mode, memory) for e in self.engagements])

    def stage_transition(self, t, y: State, mode: Mode, memory: Memory):
        # The engine transitions the component whose guard is smallest.
        which = jnp.argmin(self.stage_guard(t, y, mode, memory))
        out_y, out_mode = y, mode
        for k, e in enumerate(self.engagements):
            yk, mk = e.transition(self, t, y, mode, memory)
            out_y = jax.tree.map(lambda n, o, k=k: jnp.where(which == k, n, o), yk, out_y)
            out_mode = jax.tree.map(lambda n, o, k=k: jnp.where(which == k, n, o), mk, out_mode)
        return out_y, out_mode


class RigRun(eqx.Module):
    """A rig run: the engine's solution and the energy residual (N,) J on its grid: stored
    energy - initial stored energy - source work (the chamfer drives) + dissipation (shaft
    damper, cone drag and friction, chamfer friction bands, lock impacts)."""

    solution: HybridSolution
    energy_residual: jax.Array


def simulate_rig(
    t_end: float = 0.3,
    t_a: float = 0.01,
    t_b: float = 0.12,
    speeds=(100.0, 100.0, 130.0, 70.0),
    alignments=(0.07, -0.07),
    n_points: int = 301,
    config: SolverConfig | None = None,
) -> RigRun:
    """Run the rig from rest twist with `speeds` (4,) rad/s of `COORDINATES` to `t_end` (s),
    saving `n_points` equally spaced times; both synchronisers start in first free fly.

    With the default alignments (rad) each sleeve meets a dog-tooth roof: after unblocking the
    loose gear still turns against the hub at a few rad/s, so the alignment at roof contact is
    the given one less about 0.06 rad, and both go through indexing with a change of flank."""
    net = rig_network()
    system = TwoSynchroniserRig(
        net,
        sy.Synchroniser(),
        jnp.asarray(t_a),
        jnp.asarray(t_b),
        jnp.asarray(alignments, jnp.float64),
    )
    config = SolverConfig(n_phases=96) if config is None else config
    omega0 = jnp.asarray(speeds, jnp.float64)
    y0 = State(
        jnp.zeros(net.size),
        omega0,
        jnp.zeros(len(SYNCHRONISERS) * len(ENGAGEMENT_STATES)),
        jnp.zeros(len(work_names(net))),
    )
    slip = net.coupling_weights @ omega0
    mode0 = Mode(
        jnp.zeros(len(SYNCHRONISERS)),
        jnp.where(slip >= 0, 1.0, -1.0),
        jnp.full(len(SYNCHRONISERS), sy.FREE_FLY, jnp.int32),
    )
    ts = jnp.linspace(0.0, t_end, n_points)
    sol = eqx.filter_jit(simulate_hybrid)(system, y0, mode0, 0.0, t_end, ts, config)
    ys = sol.ys
    stored = jax.vmap(lambda th, w: elastic_energy(net, th) + kinetic_energy(net, w))(
        ys.theta, ys.omega
    )
    n_src = len(net.source_names)
    residual = (
        stored
        - kinetic_energy(net, omega0)
        - jnp.sum(ys.work[:, :n_src], axis=1)
        + jnp.sum(ys.work[:, n_src:], axis=1)
    )
    return RigRun(sol, residual)


def stage_events(run: RigRun) -> list[tuple[float, str, int]]:
    """The stage events of a run in time order: (time s, synchroniser name, stage after)."""
    sol = run.solution
    times = np.asarray(sol.event_times)
    coupling = np.asarray(sol.event_coupling)
    kinds = np.asarray(sol.event_kind)
    stages = np.asarray(sol.event_stage)
    events = []
    for i in np.argsort(times, kind="stable"):
        if coupling[i] <= -1 and kinds[i] != EventKind.NONE:
            k = -1 - int(coupling[i])
            events.append((float(times[i]), SYNCHRONISERS[k], int(stages[i, k])))
    return events
