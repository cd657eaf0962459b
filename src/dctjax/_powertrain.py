"""The paper's DCT powertrain as a hybrid system: network, engine, road load, clutches, control."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._clutch import dynamic_torque, pressure_rate, static_torque
from ._control import ShiftSchedule, clutch1_command, clutch2_command, throttle_command
from ._dct import STATE_LOCKS, dct_network, rigid_speeds
from ._engine import engine_torque
from ._hybrid import AbstractSystem, Memory, Mode, State, evaluate, work_names
from ._network import Network, free_forces, quasi_static_angles
from ._params import Params
from ._vehicle import road_load

ACTUATORS: tuple[str, ...] = ("p_CL1", "p_CL2", "throttle")
"""Actuator states: clutch pressures (bar) after the actuation lag, throttle (fraction)."""

DOG_CAPACITY = 1.0e9
"""N m: static capacity of an engaged dog clutch (S2 locked): it does not break away."""

CL1, CL2, S2 = 0, 1, 2


class DctPowertrain(AbstractSystem):
    """Figure 1 with eq. 21 road load, Figure 2 engine map, eq. 22 clutches and Figure 5 control.

    Actuators: `ACTUATORS`. Sources: (T_E, T_V). Couplings: (CL1, CL2, S2).
    S2 here is a dog clutch that is either engaged (locked) or open and torque-free; the
    synchroniser that engages it is a separate stage model.
    """

    network: Network
    params: Params
    schedule: ShiftSchedule

    def source_torques(self, t, y: State, mode: Mode, memory: Memory):
        omega = y.omega
        t_e = engine_torque(self.params.engine, omega[0], y.actuators[2])      # Figure 2
        wheel = 0.5 * (omega[11] + omega[13])
        t_v = road_load(self.params.vehicle, wheel)                             # eq. 21
        return jnp.stack([t_e, t_v])

    def capacities(self, t, y: State, mode: Mode, memory: Memory):
        p1, p2 = y.actuators[0], y.actuators[1]
        c1, c2 = self.params.clutch1, self.params.clutch2
        dyn = jnp.stack([dynamic_torque(c1, p1), dynamic_torque(c2, p2), jnp.zeros(())])
        stat = jnp.stack([static_torque(c1, p1), static_torque(c2, p2),
                          jnp.asarray(DOG_CAPACITY)])
        return dyn, stat

    def commands(self, t, memory: Memory):
        """(p_CL1, p_CL2, throttle) commands at time t, given the event memory."""
        t_lock = memory.lock_time[CL2]
        return jnp.stack([clutch1_command(self.schedule, t),
                          clutch2_command(self.schedule, t, t_lock),
                          throttle_command(self.schedule, t, t_lock)])

    def actuator_rates(self, t, y: State, mode: Mode, memory: Memory):
        cmd = self.commands(t, memory)
        a = y.actuators
        return jnp.stack([pressure_rate(self.params.clutch1, a[0], cmd[0]),
                          pressure_rate(self.params.clutch2, a[1], cmd[1]),
                          (cmd[2] - a[2]) / self.schedule.throttle_lag])


def make_powertrain(params: Params, schedule: ShiftSchedule) -> DctPowertrain:
    return DctPowertrain(dct_network(params.driveline), params, schedule)


def initial_state(system: DctPowertrain, state: int, engine_speed, t0, memory: Memory):
    """Steady start in powertrain `state` (1 or 2) at `engine_speed` (rad/s).

    Speeds are the rigid-body speeds of the gear (free-wheeling lines at their viscous balance),
    actuators at their commanded values, and shaft twists at quasi-static equilibrium under the
    torques acting at t0 (no start-up transient).
    """
    locks = jnp.asarray(STATE_LOCKS[state], jnp.float64)
    omega = rigid_speeds(system.params.driveline, engine_speed, STATE_LOCKS[state])
    net = system.network
    slip = net.coupling_weights @ omega
    mode = Mode(locks, jnp.where(slip >= 0, 1.0, -1.0), jnp.asarray(0))
    y = State(jnp.zeros(net.size), omega, system.commands(t0, memory),
              jnp.zeros(len(work_names(net))))
    ev = evaluate(system, t0, y, mode, memory)
    friction = mode.directions * ev.dynamic_capacity
    force = free_forces(net, jnp.zeros(net.size), omega, ev.source_torques, friction, locks)
    locked = tuple(int(i) for i in np.flatnonzero(np.array(STATE_LOCKS[state])))
    theta = quasi_static_angles(net, locked, force)
    return State(theta, omega, y.actuators, y.work), mode
