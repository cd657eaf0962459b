"""Synchroniser release (`_engagement`, `_synchroniser.RELEASED`): a sleeve engaged through the
paper's stages, then pulled back by the double-acting cylinder's other chamber, leaves the dog
teeth, opens the coupling and returns to neutral; the freed gear then runs down under its
losses and the open cone's drag. A rig of its own: drive, elastic shaft, hub, one loose gear."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dctjax.components import _synchroniser as sy
from dctjax.components._control import smooth_ramp
from dctjax.components._engagement import ENGAGEMENT_STATES, SynchroniserEngagement, X
from dctjax.hybrid import (
    AbstractSystem,
    EventKind,
    Memory,
    Mode,
    Network,
    NetworkBuilder,
    SolverConfig,
    State,
    Status,
    elastic_energy,
    kinetic_energy,
    simulate_hybrid,
    work_names,
)

INERTIA = (0.05, 0.01, 0.027)  # kg m^2: drive, hub, gear (the two-synchroniser rig's)
T_ENGAGE, T_RELEASE, EDGE = 0.01, 0.15, 2e-3  # s
GEAR_LOSS = 0.05  # N m s/rad: the loose gear's losses to ground, so it runs down once free


def rig_network():
    b = NetworkBuilder(list(zip(("drive", "hub", "gear"), INERTIA, strict=True)))
    b.spring("shaft", 5.0e3, {"drive": 1.0, "hub": -1.0})
    b.parallel_damper("shaft_damper", 2.0, "shaft")
    b.damper("gear_loss", GEAR_LOSS, {"gear": 1.0})
    b.source("T_I", {"gear": 1.0, "hub": -1.0})
    b.coupling("S", {"gear": 1.0, "hub": -1.0}, eliminates="gear")
    return b.build()


class ReleaseRig(AbstractSystem):
    """One synchroniser: solenoid opened at T_ENGAGE, reversed (a release) at T_RELEASE."""

    network: Network
    synchroniser: sy.Synchroniser
    alignment: jax.Array

    @property
    def engagement(self):
        return SynchroniserEngagement(
            self.synchroniser, self.alignment, coupling=0, drive=0, first_actuator=0
        )

    def forces(self, t, y: State, mode: Mode, memory: Memory):
        dyn, stat, drive = self.engagement.parts(self.network, t, y, mode, memory)
        return drive[None], (dyn[None], stat[None])

    def smoothing(self, mode: Mode):
        return None

    def actuator_rates(self, t, y: State, mode: Mode, memory: Memory):
        command = smooth_ramp(t, T_ENGAGE, EDGE) - 2.0 * smooth_ramp(t, T_RELEASE, EDGE)
        return self.engagement.rates(self.network, y, mode, command)

    def stage_guard(self, t, y: State, mode: Mode, memory: Memory):
        return self.engagement.guard(self.network, t, y, mode, memory)

    def stage_transition(self, t, y: State, mode: Mode, memory: Memory):
        return self.engagement.transition(self, t, y, mode, memory)


@pytest.fixture(scope="module")
def run():
    net = rig_network()
    system = ReleaseRig(net, sy.Synchroniser(), jnp.asarray(0.07))
    omega0 = jnp.asarray([100.0, 100.0, 130.0])
    y0 = State(
        jnp.zeros(3), omega0, jnp.zeros(len(ENGAGEMENT_STATES)), jnp.zeros(len(work_names(net)))
    )
    mode0 = Mode(jnp.zeros(1), jnp.ones(1), jnp.asarray(sy.FREE_FLY))
    ts = jnp.linspace(0.0, 0.4, 401)
    sol = eqx.filter_jit(simulate_hybrid)(
        system, y0, mode0, 0.0, 0.4, ts, SolverConfig(n_phases=64)
    )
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
    return sol, np.asarray(residual), float(kinetic_energy(net, omega0))


def _stage_events(sol):
    times, kinds, stages = (
        np.asarray(x) for x in (sol.event_times, sol.event_kind, sol.event_stage)
    )
    coupling = np.asarray(sol.event_coupling)
    order = np.argsort(times, kind="stable")
    return [
        (float(times[i]), int(np.ravel(stages[i])[0]))
        for i in order
        if coupling[i] <= -1 and kinds[i] != EventKind.NONE
    ]


def test_release_after_lock_opens_the_coupling_and_returns_to_neutral(run):
    sol, _, _ = run
    assert bool(sol.status == Status.ok)
    events = _stage_events(sol)
    stages = [s for _, s in events]
    assert sy.LOCKED in stages and stages[-1] == sy.RELEASED, events
    t_lock = max(t for t, s in events if s == sy.LOCKED)
    t_release = [t for t, s in events if s == sy.RELEASED]
    assert len(t_release) == 1 and t_lock < T_RELEASE < t_release[0] < T_RELEASE + 0.05
    ts = np.asarray(sol.ts)
    x = np.asarray(sol.ys.actuators)[:, X]
    locks = np.asarray(sol.locks)[:, 0]
    # Locked between the lock and the release, open after it.
    assert np.all(locks[(ts > t_lock + 1e-3) & (ts < t_release[0] - 1e-3)] == 1.0)
    assert np.all(locks[ts > t_release[0] + 1e-3] == 0.0)
    # The sleeve is back at neutral, pressed into the neutral stop by the release force:
    # F / k_stop = 450 N / 1e7 N/m = 45 um (the contact's softplus adds < 1 %).
    s = sy.Synchroniser()
    pressed = float(sy.sleeve_force(s, 0.0, -1.0) / s.stop_stiffness)
    assert x[-1] == pytest.approx(pressed, rel=0.02)
    # The freed gear runs down against the hub under its losses and the cone drag.
    omega = np.asarray(sol.ys.omega)
    slip = omega[:, 2] - omega[:, 1]
    after = ts > t_release[0] + 0.05
    assert np.all(slip[after] < 0) and abs(slip[-1]) > 0.1


def test_release_closes_the_energy_account(run):
    _, residual, stored0 = run
    assert np.nanmax(np.abs(residual)) < 1e-6 * stored0


def test_chamber_pressures_unchanged_for_an_engagement_and_reversed_for_a_release():
    s = sy.Synchroniser()
    for x_dot in (-0.1, 0.0, 0.2):
        for valve in (0.0, 0.5, 1.0):
            p_a, p_b = sy.chamber_pressures(s, x_dot, valve)
            drop = float(sy.orifice_coefficient(s)) * x_dot * abs(x_dot) / 1e5
            assert float(p_a) == pytest.approx(valve * 20.0 - drop, abs=1e-12)
            assert float(p_b) == pytest.approx(drop, abs=1e-12)
        p_a, p_b = sy.chamber_pressures(s, x_dot, -1.0)
        assert float(sy.sleeve_force(s, 0.0, -1.0)) == pytest.approx(-20.0e5 * 2.25e-4)
        assert float(p_b) - float(p_a) == pytest.approx(20.0 + 2 * drop, abs=1e-12)
