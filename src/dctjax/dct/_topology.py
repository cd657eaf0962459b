"""The paper's DCT powertrain (Figure 1, eqs 1-20) as a `Network`, and its four states.

Fourteen rotations are retained, in the paper's order (`COORDINATES`); 5B, 6, 8B, 10A and 10C are
lumped as in eqs 4, 6, 8 and 14. The four powertrain states are lock sets of the same system:

| state | locks | DOF | paper |
|---|---|---|---|
| 1 | CL1 | 13 | eqs 1-13 (3rd gear, before synchronisation) |
| 2 | CL1, S2 | 12 | eqs 14-15 replace 6-8 |
| 3 | S2 | 13 | eqs 16-17 split eq 3 (CL1 opens, CL2 slips) |
| 4 | CL2, S2 | 12 | eqs 18-20 (4th gear) |

Typo resolution (`shared/notes/parameters.md` section 6), applied consistently so that the
network is one energy-consistent system in every state:

- eqs 17 and 19: input shaft 1 (K3) twists between the CL1 plates and gear 1, K3(theta4 - theta5A);
  in States 1-2 theta3 = theta4 and eqs 3-4 read as printed.
- the clutch-pack drag C2 acts between the CL1 plates theta4 and the CL2 plates theta7, as in eqs
  17, 18, 19 and 25 (in State 1 theta4 = theta3, which is eqs 3 and 5 as printed).
- eq 28: the S2 slip speed is theta8A'/gamma2 - theta9 (the coupling weights of S2 below).
- eq 27: the C4 term takes the sign of eq 6 (the S2 lock torque is computed from the constraint,
  which is eq 6 solved exactly).
- eq 8: the final-drive damping is (gamma3 C5 + gamma4 C6) theta10B' as printed (not gamma^2), and
  the lumped inertia I10B + gamma3^2 I10A + gamma4^2 I10C as printed.
- C8 of Table 3 appears in none of eqs 1-20 and is not used.

Added to Table 3: structural dampers `CK1`-`CK7` in parallel with the springs K1-K7
(`Driveline.shaft_damping_ratio`; zero in `paper_exact`).

Torque senses: T_E drives theta1; T_C1 is transmitted from the drum theta3 to the CL1 plates theta4,
T_C2 from theta3 to the CL2 plates theta7, T_S2 from gear 2 to the S2 hub theta9 (eqs 6-7);
T_V (eq 21) is split as T_V/2 on each tyre-and-half-vehicle inertia (eqs 11, 13).
"""

from __future__ import annotations

import jax.numpy as jnp

from .._custom_types import Array, Float
from ..hybrid import Network, NetworkBuilder, network_accelerations
from ._driveline import STRUCTURALLY_DAMPED, Driveline

COORDINATES: tuple[str, ...] = (
    "theta1",
    "theta2",
    "theta3",
    "theta4",
    "theta5A",
    "theta7",
    "theta8A",
    "theta9",
    "theta10B",
    "theta11",
    "theta12",
    "theta13",
    "theta14",
    "theta15",
)
"""The 14 retained rotations, in the paper's order (rad, and rad/s for their speeds)."""

COORDINATE_INDEX: dict[str, int] = {name: i for i, name in enumerate(COORDINATES)}
"""Position of each coordinate in the state vectors (`COORDINATES` order)."""


def coordinate_index(name: str) -> int:
    """Index of coordinate `name` in the state vectors; ValueError listing the names."""
    if name not in COORDINATE_INDEX:
        raise ValueError(f"coordinate: allowed names {list(COORDINATES)}, got {name!r}")
    return COORDINATE_INDEX[name]


COORDINATE_LABELS: dict[str, str] = {
    "theta1": "engine",
    "theta2": "flywheel",
    "theta3": "clutch drum",
    "theta4": "CL1 plates",
    "theta5A": "gear 1 (3rd)",
    "theta7": "CL2 plates",
    "theta8A": "gear 2 (4th)",
    "theta9": "S2 hub",
    "theta10B": "final drive",
    "theta11": "differential",
    "theta12": "wheel hub 1",
    "theta13": "tyre + half vehicle 1",
    "theta14": "wheel hub 2",
    "theta15": "tyre + half vehicle 2",
}

TORQUE_INPUTS: tuple[str, ...] = ("T_E", "T_C1", "T_C2", "T_S2", "T_V")
"""Order of the `torques` argument of `powertrain_accelerations` (N m)."""

LOCKS: tuple[str, ...] = ("CL1", "CL2", "S2")
"""Order of the lock flags and lock torques."""

SOURCES: tuple[str, ...] = ("T_E", "T_V", "T_I")
"""Order of the network's torque sources (`Result.source_torques`): engine, road load, the S2
chamfer drive."""

STATE_LOCKS: dict[int, tuple[float, float, float]] = {
    1: (1.0, 0.0, 0.0),
    2: (1.0, 0.0, 1.0),
    3: (0.0, 0.0, 1.0),
    4: (0.0, 1.0, 1.0),
}
"""Lock flags (CL1, CL2, S2) of the paper's powertrain states 1-4."""


def state_locks(state: int) -> Float[Array, "3"]:
    """Lock flags of powertrain state 1-4 as a float64 array."""
    if state not in STATE_LOCKS:
        raise ValueError(f"state: allowed values 1, 2, 3, 4, got {state!r}")
    return jnp.asarray(STATE_LOCKS[state], jnp.float64)


def dct_network(d: Driveline, rigid: tuple[str, ...] = ()) -> Network:
    """The paper's powertrain (Figure 1) as a network; values traced from `d`.

    `rigid`: names of springs (K1-K11) held rigid, an exact constraint on each (a reduced
    model, `_reduction`); the full elastic model by default."""
    g1, g2, g3, g4 = d.gamma1, d.gamma2, d.gamma3, d.gamma4
    b = NetworkBuilder(
        [
            ("theta1", d.I1),  # eq 1
            ("theta2", d.I2),  # eq 2
            ("theta3", d.I3),  # eqs 3, 16
            ("theta4", d.I4),  # eqs 3, 17
            ("theta5A", d.I5A + (d.I5B + d.I6) / g1**2),  # eq 4
            ("theta7", d.I7),  # eq 5
            ("theta8A", d.I8A + d.I8B / g2**2),  # eq 6 (eq 14 when S2 locks)
            ("theta9", d.I9),  # eq 7
            ("theta10B", d.I10B + g3**2 * d.I10A + g4**2 * d.I10C),  # eq 8, as printed
            ("theta11", d.I11),  # eq 9
            ("theta12", d.I12),  # eq 10
            ("theta13", d.I13),  # eq 11
            ("theta14", d.I14),  # eq 12
            ("theta15", d.I15),  # eq 13
        ]
    )
    b.spring("K1", d.K1, {"theta1": 1.0, "theta2": -1.0})  # eqs 1-2
    b.spring("K2", d.K2, {"theta2": 1.0, "theta3": -1.0})  # eqs 2-3
    b.spring("K3", d.K3, {"theta4": 1.0, "theta5A": -1.0})  # eqs 3-4, 17 (typo fixed)
    b.spring("K4", d.K4, {"theta5A": 1.0 / g1, "theta10B": -g3})  # eqs 4, 8
    b.spring("K5", d.K5, {"theta7": 1.0, "theta8A": -1.0})  # eqs 5-6
    b.spring("K6", d.K6, {"theta9": 1.0, "theta10B": -g4})  # eqs 7-8
    b.spring("K7", d.K7, {"theta10B": 1.0, "theta11": -1.0})  # eqs 8-9
    b.spring("K8", d.K8, {"theta11": 1.0, "theta12": -1.0})  # eqs 9-10
    b.spring("K9", d.K9, {"theta12": 1.0, "theta13": -1.0})  # eqs 10-11
    b.spring("K10", d.K10, {"theta11": 1.0, "theta14": -1.0})  # eqs 9, 12
    b.spring("K11", d.K11, {"theta14": 1.0, "theta15": -1.0})  # eqs 12-13
    b.damper("C1", d.C1, {"theta2": 1.0, "theta3": -1.0})  # eqs 2-3
    b.damper("C2", d.C2, {"theta4": 1.0, "theta7": -1.0})  # eqs 3, 5, 17-19, 25
    b.damper("C3", d.C3, {"theta5A": 1.0})  # eq 4
    b.damper("C4", d.C4, {"theta8A": 1.0})  # eq 6
    b.damper("C5", g3 * d.C5, {"theta10B": 1.0})  # eq 8, as printed
    b.damper("C6", g4 * d.C6, {"theta10B": 1.0})  # eq 8, as printed
    b.damper("C7", d.C7, {"theta10B": 1.0, "theta11": -1.0})  # eqs 8-9
    b.damper("C9", d.C9, {"theta12": 1.0, "theta13": -1.0})  # eqs 10-11
    b.damper("C10", d.C10, {"theta14": 1.0, "theta15": -1.0})  # eqs 12-13
    # Structural damping across the shafts (`Driveline`, parameters.md s.8): a damper beta K_i
    # with the weights of each spring K1-K7; zero dampers when shaft_damping_ratio = 0.
    beta = d.shaft_damping_beta
    for spring in STRUCTURALLY_DAMPED:
        b.parallel_damper(f"C{spring}", beta * getattr(d, spring), spring)
    b.source("T_E", {"theta1": 1.0})  # eq 1
    b.source("T_V", {"theta13": -0.5, "theta15": -0.5})  # eqs 11, 13
    b.source("T_I", {"theta8A": 1.0 / g2, "theta9": -1.0})  # eq 29, chamfer drive on S2
    b.coupling("CL1", {"theta3": 1.0, "theta4": -1.0}, eliminates="theta4")  # eqs 16-17
    b.coupling("CL2", {"theta3": 1.0, "theta7": -1.0}, eliminates="theta7")  # eqs 3, 5, 18
    b.coupling("S2", {"theta8A": 1.0 / g2, "theta9": -1.0}, eliminates="theta9")  # eqs 6-7, 28
    for spring in rigid:
        b.rigid(spring)
    return b.build()


def _driveline_of(params) -> Driveline:
    return params if isinstance(params, Driveline) else params.driveline


def powertrain_accelerations(params, theta, omega, torques, locks):
    """Generalised accelerations of the paper's powertrain, and the lock torques.

    **Arguments:**

    - `params`: a `Driveline`, or any parameter set with a `.driveline` (e.g. `Params`).
    - `theta`: (14,) angles in rad, `omega`: (14,) speeds in rad/s, in `COORDINATES` order.
    - `torques`: (5,) N m, `(T_E, T_C1, T_C2, T_S2, T_V)` (`TORQUE_INPUTS`). The friction torque
      of a locked coupling is ignored: its lock carries the torque.
    - `locks`: (3,) lock flags `(CL1, CL2, S2)`, 1.0 locked, 0.0 open (`STATE_LOCKS`).

    **Returns:** `(accelerations (14,) rad/s^2, lock_torques (3,) N m)`; a lock torque is the
    torque the locked contact carries in the sense of its friction torque (the paper's T_avg of
    eqs 23-25 for CL2, and its analogues for CL1 and, eq 27, S2), and 0 when unlocked.

    Works under `jit`, `vmap` and `grad`. States with locked couplings expect states on the lock
    manifold (zero slip speed); the accelerations then keep the slip at zero.
    """
    net = dct_network(_driveline_of(params))
    torques = jnp.asarray(torques, jnp.float64)
    # The paper's T_S2 is the whole synchroniser torque; the network's chamfer drive T_I is 0.
    source = jnp.stack([torques[0], torques[4], jnp.zeros(())])
    coupling = torques[1:4]
    return network_accelerations(
        net,
        jnp.asarray(theta, jnp.float64),
        jnp.asarray(omega, jnp.float64),
        source,
        coupling,
        jnp.asarray(locks, jnp.float64),
    )


def rigid_speeds(d: Driveline, engine_speed, locks, cone_drag=0.0) -> Float[Array, "14"]:
    """Speeds (rad/s) of a steady drive in the gear that `locks` selects, from `engine_speed`.

    The lines rigidly joined to the wheels turn at the ratio speeds. A line that no lock joins
    to them free-wheels at its viscous balance: the CL2/gear-2 line of State 1 turns at
    C2/(C2 + C4) of the CL1-plate speed (parameters.md section 7b), or, with the open S2
    cone's viscous drag `cone_drag` (N m s/rad, eq. 26 line 1) between gear 2 and the hub,
    (C2 w_E + c w_hub / g2) / (C2 + C4 + c / g2^2). States 1, 2 and 4 are supported.
    """
    g1, g2, g3, g4 = d.gamma1, d.gamma2, d.gamma3, d.gamma4
    locks = tuple(float(x) for x in locks)
    if locks == STATE_LOCKS[1]:
        wheel = engine_speed / (g1 * g3)
        free = (d.C2 * engine_speed + cone_drag * g4 * wheel / g2) / (
            d.C2 + d.C4 + cone_drag / g2**2
        )
        return jnp.stack([engine_speed] * 5 + [free, free, g4 * wheel, wheel] + [wheel] * 5)
    if locks == STATE_LOCKS[2]:
        wheel = engine_speed / (g1 * g3)
        gear2 = g2 * g4 * wheel
        return jnp.stack([engine_speed] * 5 + [gear2, gear2, g4 * wheel, wheel] + [wheel] * 5)
    if locks == STATE_LOCKS[4]:
        # 4th gear: the CL1 line is open but still meshed (S1 stays closed), so it turns with
        # the wheels at the 3rd-gear ratio.
        wheel = engine_speed / (g2 * g4)
        line1 = g1 * g3 * wheel
        return jnp.stack(
            [engine_speed] * 3
            + [line1, line1, engine_speed, engine_speed, g4 * wheel, wheel]
            + [wheel] * 5
        )
    raise ValueError(f"rigid_speeds: locks must be those of State 1, 2 or 4, got {locks}")
