"""Modelica's `CoupledClutches` example as a dctjax network, solved by the generic hybrid engine.

Source model: Modelica Standard Library, `Modelica.Mechanics.Rotational.Examples.CoupledClutches`.
Reference results: Dymola 2016, FMI 1.0 co-simulation FMU, published in `modelica/fmi-cross-check`
at commit b34eb2e7dae04502886d70765c70c802252ebaac, folder
`fmus/1.0/cs/c-code/Dymola/2016/CoupledClutches/` (copied to `tests/data/coupled_clutches/`).

**Model.** Four inertias J1..J4 (1 kg m^2 each) in a chain, joined by clutch1 (J1-J2), clutch2
(J2-J3) and clutch3 (J3-J4). J1 starts at 10 rad/s, the others at rest; all angles 0. A torque
`10 sin(2 pi 5 t)` N m drives J1. Each clutch has fn_max = 20 N, mu = 0.5 while sliding (the MSL
default table `mu_pos = [0, 0.5]`), cgeo = 1 and peak = 1.1, so it slides with
`mu cgeo fn` = 0.5 fn N m, sticks while the torque it carries is within `peak mu cgeo fn`
= 0.55 fn N m, and is free when fn <= 0. Normal forces (N): clutch1 `20 sin(2 pi 0.2 t + pi/2)`
(continuous; it crosses zero at t = 1.25 s), clutch2 a step to 20 at T2 = 0.4 s, clutch3 a step
to 20 at T3 = 0.9 s.

**The steps are segment boundaries.** A step of a capacity is a jump of the vector field and of
the engine's guards, which diffrax must not meet inside one solve. The run is therefore split at
T2 and T3 into three exact segments [0, T2], [T2, T3], [T3, t_end]; each is one
`simulate_hybrid` call that starts from the previous segment's final state and mode. The step
sources are the system's discrete stage: `mode.stage` = number of steps already applied
(0, 1, 2), constant within a segment. At each segment start the mode is made consistent with the
new forces (`simulate_hybrid` calls `consistent_mode`): a locked clutch that cannot hold the torque it now has to carry
breaks away, and slip directions follow the sign of the slip. The segments run in one `lax.scan`
inside one jit, so a single segment body is compiled.

A segment that does not end with `Status.ok` (phases run out, a failed solve) ends the run: the
later segments do not start from its cut-off state (they save nothing, NaN, and keep its status),
and `simulate_coupled_clutches` raises `SimulationError` unless asked not to. Its phases are
sized from the output grid (`simulate_coupled_clutches`), so a dense grid does not run out.

The engine's `Memory` is not carried across segments (`simulate_hybrid` starts it afresh); this
model does not read it.
"""

from __future__ import annotations

import dataclasses
import math
import typing

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..hybrid import (
    EVENT_KINDS,
    AbstractSystem,
    EventKind,
    Memory,
    Mode,
    Network,
    NetworkBuilder,
    SimulationError,
    SolverConfig,
    State,
    Status,
    kinetic_energy,
    simulate_hybrid,
    status_code,
    status_message,
    work_names,
)

STOP_TIME = 1.5
"""s: the example's experiment StopTime."""

DEFAULT_CONFIG = SolverConfig(rtol=1e-10, atol=1e-10, n_phases=8)
"""Solver settings of the comparison: 8 phases per segment for events (the run needs at most 4);
`simulate_coupled_clutches` adds the phases the output grid needs."""


def coupled_clutches_network(inertia=(1.0, 1.0, 1.0, 1.0)) -> Network:
    """The chain J1 -clutch1- J2 -clutch2- J3 -clutch3- J4 with the torque source on J1.

    `inertia`: (4,) kg m^2. Coordinates J1..J4 (rad, rad/s); source `torque` acts on J1;
    couplings `clutch1..3` have slip w_i - w_(i+1) (rad/s, driving side J_i) and a lock
    eliminates the driven inertia.
    """
    names = ("J1", "J2", "J3", "J4")
    builder = NetworkBuilder(list(zip(names, inertia, strict=True)))
    builder.source("torque", {"J1": 1.0})
    for i in range(3):
        builder.coupling(
            f"clutch{i + 1}", {names[i]: 1.0, names[i + 1]: -1.0}, eliminates=names[i + 1]
        )
    return builder.build()


def _array(x):
    return jnp.asarray(x, jnp.float64)


@typing.final
class CoupledClutches(AbstractSystem):
    """The MSL CoupledClutches example (module docstring) as an `AbstractSystem`.

    Fields (all traced): `torque_amplitude` N m and `torque_frequency` Hz of the sine torque on
    J1; `fn_max` (3,) N, the maximum normal force of each clutch; `mu` (-) sliding friction
    coefficient (constant; mu(0) = mu); `cgeo` (-) geometry constant; `peak` (-) static over
    sliding friction; `clutch1_frequency` Hz and `clutch1_phase` rad of clutch1's normalised
    normal force; `step_times` (2,) s, T2 and T3 of the clutch2 and clutch3 steps.

    Clutch2 and clutch3 read their (normalised) normal force from `mode.stage`, the number of
    steps applied: 1 for clutch2 when stage >= 1, 1 for clutch3 when stage >= 2 (see
    `simulate_coupled_clutches`, which sets the stage at the segment boundaries `step_times`).
    No actuator states (`y.actuators` has shape (0,)).
    """

    network: Network
    torque_amplitude: jax.Array = eqx.field(converter=_array, default=10.0)
    torque_frequency: jax.Array = eqx.field(converter=_array, default=5.0)
    fn_max: jax.Array = eqx.field(converter=_array, default=(20.0, 20.0, 20.0))
    mu: jax.Array = eqx.field(converter=_array, default=0.5)
    cgeo: jax.Array = eqx.field(converter=_array, default=1.0)
    peak: jax.Array = eqx.field(converter=_array, default=1.1)
    clutch1_frequency: jax.Array = eqx.field(converter=_array, default=0.2)
    clutch1_phase: jax.Array = eqx.field(converter=_array, default=np.pi / 2)
    step_times: jax.Array = eqx.field(converter=_array, default=(0.4, 0.9))

    def normal_forces(self, t, stage) -> jax.Array:
        """Normal forces fn (3,) N of clutch1..3 at time t (s) in segment `stage`."""
        f1 = jnp.sin(2 * jnp.pi * self.clutch1_frequency * t + self.clutch1_phase)
        f2 = jnp.where(stage >= 1, 1.0, 0.0)
        f3 = jnp.where(stage >= 2, 1.0, 0.0)
        return self.fn_max * jnp.stack([f1, f2, f3])

    def forces(self, t, y: State, mode: Mode, memory: Memory):
        """The sine torque on J1 (1,) N m; sliding `mu cgeo max(fn, 0)` and sticking
        `peak mu cgeo max(fn, 0)` capacities (3,) N m."""
        torque = jnp.atleast_1d(
            self.torque_amplitude * jnp.sin(2 * jnp.pi * self.torque_frequency * t)
        )
        fn = jnp.maximum(self.normal_forces(t, mode.stage), 0.0)
        dynamic = self.cgeo * self.mu * fn
        return torque, (dynamic, self.peak * dynamic)

    def actuator_rates(self, t, y: State, mode: Mode, memory: Memory):
        return jnp.zeros(0)

    def smoothing(self, mode: Mode) -> None:
        """Every clutch has the exact Coulomb law (MSL's)."""
        return None

    def stage_guard(self, t, y: State, mode: Mode, memory: Memory):
        """No stage events: the steps are segment boundaries (module docstring)."""
        return jnp.asarray(jnp.inf)

    def stage_transition(self, t, y: State, mode: Mode, memory: Memory):
        return y, mode


def initial_state(system: CoupledClutches) -> tuple[State, Mode]:
    """t = 0: angles 0 rad, w = (10, 0, 0, 0) rad/s, work 0 J, stage 0, consistent locks."""
    net = system.network
    nc = len(net.coupling_names)
    omega = jnp.zeros(net.size).at[0].set(10.0)
    y0 = State(jnp.zeros(net.size), omega, jnp.zeros(0), jnp.zeros(len(work_names(net))))
    # All open; `simulate_hybrid` locks what holds at t0 (`consistent_mode`).
    return y0, Mode(jnp.zeros(nc), jnp.ones(nc), jnp.asarray(0))


class CoupledClutchesRun(eqx.Module):
    """Raw output of `_run`: a leading segment axis (3) on every per-segment field.

    `omega` (3, N, 4) rad/s and `work` (3, N, 5) J on the grid (NaN outside the segment);
    `event_times` (3, n_phases * (1 + event_sweeps)) s, `event_kind`, `event_coupling`;
    `status`, `t_final` (3,);
    `y_final` the state at t_end; `kinetic0` J.
    """

    omega: jax.Array
    work: jax.Array
    event_times: jax.Array
    event_kind: jax.Array
    event_coupling: jax.Array
    status: Status  # (3,) batched over the segments
    t_final: jax.Array
    num_steps: jax.Array
    y_final: State
    kinetic0: jax.Array


@eqx.filter_jit
def _run(system: CoupledClutches, ts, t_end, config: SolverConfig) -> CoupledClutchesRun:
    """The three segments (module docstring) in one `lax.scan`, one compiled segment body."""
    y0, mode0 = initial_state(system)
    bounds = jnp.concatenate([jnp.zeros(1), system.step_times, jnp.atleast_1d(t_end)])

    def segment(carry, x):
        y, mode, status = carry
        stage, ta, tb = x
        # After a failed segment the state is where that one stopped, not at ta: solve nothing
        # (an empty interval) and pass its status on.
        go = status == Status.ok
        sol = simulate_hybrid(
            system,
            y,
            Mode(mode.locks, mode.directions, stage),
            ta,
            jnp.where(go, tb, ta),
            ts,
            config,
        )
        status = Status.where(go, sol.status, status)
        out = (
            sol.ys.omega,
            sol.ys.work,
            sol.event_times,
            sol.event_kind,
            sol.event_coupling,
            status,
            sol.t_final,
            sol.num_steps,
        )
        y_next = jax.tree.map(lambda a, b: jnp.where(go, a, b), sol.y_final, y)
        mode_next = jax.tree.map(lambda a, b: jnp.where(go, a, b), sol.mode_final, mode)
        return (y_next, mode_next, status), out

    xs = (jnp.arange(3), bounds[:-1], bounds[1:])
    (y_f, _, _), outs = jax.lax.scan(segment, (y0, mode0, Status.ok), xs)
    return CoupledClutchesRun(*outs, y_f, kinetic_energy(system.network, y0.omega))


def simulate_coupled_clutches(
    ts,
    system: CoupledClutches | None = None,
    config: SolverConfig | None = None,
    t_end: float = STOP_TIME,
    check: bool = True,
) -> dict:
    """Simulate the example from 0 to `t_end` (s) and sample it at `ts` (s, in [0, t_end]).

    `config.n_phases` is the phase budget of a segment for its events; each segment gets
    `ceil(len(ts) / save_window) + 1` phases more for the output grid (a phase ends at the last
    grid point of its save window). With `check` (default) a segment that did not end with
    `Status.ok` raises `SimulationError`; `check=False` returns the run with `status` (values
    past the failure are NaN).

    Returns a dict of numpy arrays:
    - `time` (N,) s; `w1`..`w4` (N,) rad/s, the speeds of J1..J4;
    - `work` (N, 5) J, accumulated source work `work_torque`, the clutch dissipation
      `dissipated_clutch1..3` and `dissipated_lock_impacts` (order of `work_names`);
    - `energy_residual` (N,) J: kinetic energy - initial kinetic energy - source work +
      dissipation (zero for an exact solution);
    - `event_time` (ne,) s, `event_kind` (ne,) str (`lock`, `break-away`, `slip reversal`),
      `event_coupling` (ne,) str (`clutch1`..`clutch3`): the engine's events in time order;
    - `status` (3,) the `Status` code of each segment (`status_code`), `t_final` (3,) s,
      `num_steps` (3, n_phases).
    """
    system = CoupledClutches(coupled_clutches_network()) if system is None else system
    config = DEFAULT_CONFIG if config is None else config
    ts_np = np.asarray(ts, np.float64)
    if ts_np.ndim != 1 or ts_np.min() < 0.0 or ts_np.max() > t_end:
        raise ValueError(f"ts: a 1-D grid within [0, {t_end}] s expected")
    windows = math.ceil(len(ts_np) / min(config.save_window, len(ts_np)))
    config = dataclasses.replace(config, n_phases=config.n_phases + windows + 1)
    run = _run(system, jnp.asarray(ts_np), jnp.asarray(t_end, jnp.float64), config)
    status = np.asarray(status_code(run.status))
    failed = np.flatnonzero(status != int(status_code(Status.ok)))
    if check and failed.size:
        k = int(failed[0])
        t_stop = float(np.asarray(run.t_final)[k])
        raise SimulationError(
            f"CoupledClutches segment {k} failed: "
            f"{status_message(status[k])}; stopped at t = {t_stop:.6f} s",
            int(status[k]),
            t_stop,
        )
    omega = np.asarray(run.omega)
    work = np.asarray(run.work)
    # Each grid time is saved by the segment that contains it; a time on a boundary is saved by
    # both (equal values: speeds and work are continuous there) and the later one is kept.
    w, wk = omega[0], work[0]
    for k in range(1, omega.shape[0]):
        have = ~np.isnan(omega[k, :, 0])
        w = np.where(have[:, None], omega[k], w)
        wk = np.where(have[:, None], work[k], wk)
    net = system.network
    inertia = np.asarray(net.inertia)
    kinetic = 0.5 * np.sum(inertia * w**2, axis=1)
    n_src = len(net.source_names)
    residual = kinetic - float(run.kinetic0) - wk[:, :n_src].sum(axis=1) + wk[:, n_src:].sum(axis=1)
    et = np.asarray(run.event_times).ravel()
    ek = np.asarray(run.event_kind).ravel()
    ec = np.asarray(run.event_coupling).ravel()
    fired = ek != EventKind.NONE
    order = np.argsort(et[fired], kind="stable")
    names = net.coupling_names
    return {
        "time": ts_np,
        **{f"w{i + 1}": w[:, i] for i in range(net.size)},
        "work": wk,
        "energy_residual": residual,
        "event_time": et[fired][order],
        "event_kind": np.array([EVENT_KINDS[int(k)] for k in ek[fired][order]], dtype=object),
        "event_coupling": np.array(
            [names[int(c)] if c >= 0 else "stage" for c in ec[fired][order]], dtype=object
        ),
        "status": status,
        "t_final": np.asarray(run.t_final),
        "num_steps": np.asarray(run.num_steps),
    }
