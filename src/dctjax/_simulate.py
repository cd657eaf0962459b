"""Scenarios and `simulate`: one jit-compiled hybrid run with signals and the energy account."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import Scalar
from ._parameter import Parameters, check_declared, parameter, setting
from ._validate import checked
from .components._control import AbstractController, ShiftSchedule, cruise_schedule
from .components._shift_control import ClutchToClutchShift, LaunchControl, ShiftType
from .dct._friction import FrictionLaws, friction_laws
from .dct._params import Params
from .dct._powertrain import (
    ACTUATORS,
    FROM_REST,
    actuator_index,
    initial_state,
    make_powertrain,
)
from .dct._profile import StepProfile, step_profile
from .dct._reduction import ModelReduction
from .dct._reduction import reduction as named_reduction
from .dct._topology import COORDINATES, LOCKS, SOURCES, coordinate_index
from .hybrid import (
    NEVER,
    SOLVER_PRESETS,
    HybridSolution,
    Memory,
    Mode,
    SimulationError,
    SolverConfig,
    State,
    Status,
    elastic_energy,
    evaluate,
    fresh_memory,
    kinetic_energy,
    simulate_hybrid,
    solver_result_message,
    work_names,
)

T_END_MAX = 60.0
"""s: the longest horizon a `Scenario` accepts. An estimate: the studies last at most 1.8 s,
and the ~2 kHz shaft modes hold the adaptive step near 1e-4 s (10.4 k steps for the 1 s
cruise), so 60 s is ~6e5 steps, minutes of solve per run, and more would need `max_phases`
sized for it; a longer horizon is more likely a unit slip (ms for s) than a study."""

MAX_OUTPUT_POINTS = 2_000_000
"""The most output points (`t_end / output_interval + 1`) a `Scenario` accepts. An estimate
from the size of a run: each point holds ~90 float64 signals in the `Result` (~0.7 kB) and as
much again in the solve's saved states and the grid evaluation, and is a ~0.9 kB row of
`signals.csv` (90 columns for the cruise), so 2e6 points is ~3 GB of memory and ~1.8 GB of
CSV."""

MAX_PHASES = 100_000
"""The most phases (`max_phases`) a `Scenario` accepts. An estimate: the studies need 24-192;
60 s of the S2 line's micro-slip (two events a 632 Hz cycle) would need ~8e4, and every phase
is an iteration of the compiled solve (~0.1 ms when idle) and a slot in its event arrays."""

_GRID_TOLERANCE = 1e-6  # of one interval: t_end / output_interval this close to a whole number


class Scenario(Parameters):
    """What to simulate: initial state, speed, horizon and the control schedule.

    `name`, `state` (initial powertrain state, 1 or 2), `t_end` (s, at most `T_END_MAX`),
    `output_interval` (s; `t_end` a whole number of them, at most `MAX_OUTPUT_POINTS` points)
    and `max_phases` (1 to `MAX_PHASES`, the hybrid solve's fixed number of phases when no
    `SolverConfig` is given: events + output points / `SolverConfig.save_window` + 1) are
    static (they set the shapes of the result); `engine_speed` (rad/s), `chamfer_alignment`
    (rad) and the schedule's values are traced.
    """

    name: str = eqx.field(static=True, default="custom")
    state: int = setting(
        1,
        "-",
        "paper: State 1 (S2 open), 2 (S2 engaged) or 4 (4th gear); 0: at rest, clutches open "
        "(a launch, FROM_REST)",
        (0, 4, True),
        kind=int,
    )
    t_end: float = setting(
        1.0,
        "s",
        "horizon of the run; at most T_END_MAX (estimate, _simulate)",
        (0.0, T_END_MAX, False),
    )
    output_interval: float = setting(
        1e-3,
        "s",
        "spacing of the output grid; at most MAX_OUTPUT_POINTS points (estimate, _simulate)",
    )
    max_phases: int = setting(
        24,
        "-",
        "phases of the hybrid solve (SolverConfig.n_phases); "
        "at most MAX_PHASES (estimate, _simulate)",
        (1, MAX_PHASES, True),
        kind=int,
    )
    engine_speed: Scalar = parameter(300.0, "rad/s", "paper, Numerical simulations (Figs 6-8, 10)")
    chamfer_alignment: Scalar = parameter(
        0.0,
        "rad",
        "uncertain input: angle of a sleeve tooth from the dog-roof apex at the end "
        "of ring unblocking (wrapped to one 9 deg pitch; _synchroniser)",
        (-np.pi, np.pi, True),
    )
    schedule: AbstractController = eqx.field(default_factory=ShiftSchedule)

    def __check_init__(self):
        check_declared(self)  # types and ranges first: the checks below assume them
        if not isinstance(self.name, str):
            raise ValueError(f"Scenario.name: expected a string, got {self.name!r}")
        if self.state == 3:
            raise ValueError(
                "Scenario.state: allowed values 0 (at rest), 1, 2, 4 (State 3 is a shift's "
                "transient, not a steady start), got 3"
            )
        if not isinstance(self.schedule, AbstractController):
            raise ValueError(
                "Scenario.schedule: expected a controller (a ShiftSchedule or a closed-loop "
                f"controller), got {type(self.schedule).__name__}"
            )
        if self.output_interval > self.t_end:
            raise ValueError(
                f"Scenario.output_interval: allowed range (0, t_end = "
                f"{self.t_end:g} s], got {self.output_interval!r}"
            )
        intervals = self.t_end / self.output_interval
        if intervals + 1 > MAX_OUTPUT_POINTS:
            raise ValueError(
                f"Scenario: t_end / output_interval + 1 = {intervals + 1:.4g} "
                f"output points (t_end = {self.t_end:g} s, output_interval = "
                f"{self.output_interval:g} s), more than the limit of "
                f"{MAX_OUTPUT_POINTS:.4g} (MAX_OUTPUT_POINTS); raise "
                "output_interval or shorten t_end"
            )
        if abs(intervals - round(intervals)) > _GRID_TOLERANCE:
            # output_grid spaces round(t_end / output_interval) intervals evenly over t_end,
            # which would silently use another interval than the one asked for.
            raise ValueError(
                f"Scenario.output_interval: t_end = {self.t_end:g} s must be a "
                f"whole number of output intervals, got {self.output_interval:g} "
                f"s ({intervals:.6g} intervals)"
            )


PITCH = 2.0 * np.pi / 40.0
"""rad: tooth pitch of the default synchroniser (N_C = 40), the unit of the study alignments."""


def synchroniser_study(
    name: str, engine_speed: float = 300.0, t_sync: float = 0.70, alignment: float = 0.125 * PITCH
) -> Scenario:
    """One of the paper's studies: State 1 in 3rd from `engine_speed`, S2 engaged from `t_sync`,
    then the Figure 5 clutch-to-clutch shift from 1.1 s, to 1.8 s (the paper shows 1.6 s; the
    0.2 s more give the post-shift shuffle two more periods to be measured).

    `max_phases` is 192: after the S2 lock the S2 line rings at its 632 Hz mode (zeta 3.6e-4
    with Table 3's damping), and once CL1 is down at its slip point (1.0 s) it micro-slips on
    each cycle, two events a cycle (about 110 events in the baseline).

    `alignment` (rad) is `Scenario.chamfer_alignment`. The paper "predefines" the flank at
    indexing; here the flank follows from the alignment after unblocking and the relative
    rotation in the second free fly, and the defaults were picked from a 16-point scan at
    300 rad/s (`notebooks/01_paper_reproduction.ipynb`): 0.125 pitch meets the positive flank,
    0.3125 pitch the negative one.
    """
    return Scenario(
        name=name,
        state=1,
        t_end=1.8,
        output_interval=5e-4,
        max_phases=192,
        engine_speed=engine_speed,
        chamfer_alignment=alignment,
        schedule=ShiftSchedule(t_sync=t_sync),
    )


def baseline_scenario() -> Scenario:
    """Figure 6: 300 rad/s, synchroniser from 0.7 s, shift from 1.1 s, positive flank."""
    return synchroniser_study("baseline")


def negative_flank_scenario() -> Scenario:
    """Figures 7-8: as baseline, the sleeve meets the negative chamfer flank."""
    return synchroniser_study("negative-flank", alignment=0.3125 * PITCH)


def high_speed_scenario() -> Scenario:
    """Figure 9: as baseline from 400 rad/s."""
    return synchroniser_study("high-speed", engine_speed=400.0)


def late_sync_scenario() -> Scenario:
    """Figure 10: the synchroniser starts 200 ms later (0.9 s), into the shift preparation."""
    return synchroniser_study("late-sync", t_sync=0.90)


def cruise_scenario() -> Scenario:
    """3rd gear, State 1, constant 20 % throttle from 300 rad/s for 1 s (foundation check)."""
    return Scenario(name="cruise", state=1, t_end=1.0, schedule=cruise_schedule(0.2))


def clutch_shift_scenario() -> Scenario:
    """3rd-to-4th clutch-to-clutch upshift from 300 rad/s, S2 engaged from the start (State 2).

    The paper's Figure 5 timeline moved 0.9 s earlier (the 0.95 s of steady driving before the
    shift preparation adds nothing but cost): preparation 0.05 s, CL2 fill 0.10 s, torque phase
    0.20 s; the run ends 0.5 s after the expected lock-up so the 7.4 Hz shuffle is seen.
    """
    schedule = ShiftSchedule(t_prep=0.05, t_fill=0.10, t_torque=0.20)
    return Scenario(name="clutch-shift", state=2, t_end=1.0, schedule=schedule)


# --- manoeuvres on the paper's 3/4 model -----------------------------------------------------


def _shift(
    name: str, shift: ShiftType, engine_speed: float, t_end: float, **calibration
) -> Scenario:
    """`name`: a closed-loop clutch-to-clutch shift of type `shift` from a steady drive in its old gear
    (State 2 for an upshift: 3rd with S2 engaged; State 4 for a downshift) at `engine_speed`
    (rad/s), to `t_end` (s); `calibration`: the `ClutchToClutchShift` values of the shift."""
    return Scenario(
        name=name,
        state=shift.initial_state,
        t_end=t_end,
        output_interval=1e-3,
        max_phases=64,
        engine_speed=engine_speed,
        schedule=ClutchToClutchShift(shift_type=shift, **calibration),
    )


def upshift_power_on_scenario() -> Scenario:
    """Power-on 3->4 upshift under closed-loop control from 300 rad/s at 20 % throttle: torque
    phase 50 ms, inertia phase 0.3 s on CL2 with the throttle cut to 10 % (the paper's
    Figure 5 shift, closed loop)."""
    return _shift(
        "upshift-power-on",
        ShiftType.POWER_ON_UPSHIFT,
        300.0,
        0.8,
        throttle=0.2,
        intervention=-0.1,
        inertia_pressure=1.8,
        inertia_duration=0.3,
    )


def downshift_power_on_scenario() -> Scenario:
    """Power-on 4->3 downshift (a kick-down) from 200 rad/s in 4th at 60 % throttle with a blip
    to 90 %: inertia phase 0.7 s on CL2 (the engine flares to the 3rd-gear speed, limited by the
    engine side's 0.8 kg m^2), then the torque handover to CL1."""
    return _shift(
        "downshift-power-on",
        ShiftType.POWER_ON_DOWNSHIFT,
        200.0,
        1.2,
        throttle=0.6,
        intervention=0.3,
        inertia_pressure=4.5,
        oc_torque_pressure=5.0,
        inertia_duration=0.7,
    )


def upshift_coast_scenario() -> Scenario:
    """Coast 3->4 upshift at zero throttle from 150 rad/s: inertia phase first, CL1 slipping
    under control while the engine falls by its drag torque (the Figure 2 map's zero-throttle
    row, ~13 N m here, against 0.8 kg m^2: about 16 rad/s^2, so the 38 rad/s gear gap takes
    2.4 s at the least), then the torque handover to CL2. The smootherstep target's peak
    rate is 15/8 of its mean: over 5.5 s its 41 rad/s (gap plus overshoot) peak at 14 rad/s^2,
    below the drag's deceleration, so CL1 never has to fall below its kiss point and the loop
    never saturates (over 4.5 s, 17 rad/s^2: the engine then falls by its drag alone where the
    target is steepest, and the lock-up time moved by 0.025 s at +-20 % friction against 0.009
    s open loop; over 5.5 s 0.0006 s against 0.012 s, measured 2026-12-24). The horizon holds
    the open loop's later lock-up (5.68 s) and the shuffle after it."""
    return _shift(
        "upshift-coast",
        ShiftType.COAST_UPSHIFT,
        150.0,
        6.5,
        throttle=0.0,
        inertia_pressure=1.44,
        oc_torque_pressure=1.6,
        inertia_duration=5.5,
    )


def downshift_coast_scenario() -> Scenario:
    """Coast 4->3 downshift at zero throttle from 200 rad/s in 4th: torque phase (CL1 takes
    the drag torque), then inertia phase 0.5 s on CL1, which drags the engine up to the
    3rd-gear speed helped by a 10 % throttle blip."""
    return _shift(
        "downshift-coast",
        ShiftType.COAST_DOWNSHIFT,
        200.0,
        1.0,
        throttle=0.0,
        intervention=0.1,
        inertia_pressure=0.55,
        oc_torque_pressure=1.6,
        inertia_duration=0.5,
    )


def _tip(name: str, throttle: float, step: float) -> Scenario:
    """A throttle step `step` from `throttle` at 0.1 s in 3rd gear (State 1) from 300 rad/s,
    open loop (the ramp schedule's tip-in step), to 1.0 s."""
    schedule = dataclasses.replace(
        cruise_schedule(throttle), tip_in_time=0.1, tip_in_step=step, tip_in_duration=0.02
    )
    return Scenario(name=name, state=1, t_end=1.0, schedule=schedule)


def tip_in_scenario() -> Scenario:
    """Tip-in in 3rd: 10 % to 60 % throttle at 0.1 s, 300 rad/s."""
    return _tip("tip-in-3rd", 0.1, 0.5)


def tip_out_scenario() -> Scenario:
    """Tip-out in 3rd: 40 % to zero throttle at 0.1 s (the engine's drag torque then brakes),
    300 rad/s."""
    return _tip("tip-out-3rd", 0.4, -0.4)


def launch_scenario(throttle: float = 1.0) -> Scenario:
    """Launch from rest in 3rd gear on the paper's model (the only CL1 gear of the paper's
    3/4 model, not a production launch gear) under `LaunchControl` at `throttle` (1.0 or 0.5):
    the engine starts at 100 rad/s (~idle), rises to 200 rad/s and holds while CL1 slips, and
    the slip reduction starts when the car has reached ~4 m/s (measured: 3.3 s at full
    throttle, 4.3 s at half), so that CL1 locks up above 20 km/h with the engine above idle."""
    if throttle not in (1.0, 0.5):
        raise ValueError(f"launch_scenario: throttle must be 1.0 or 0.5, got {throttle!r}")
    t_slip, t_end = (3.3, 4.8) if throttle == 1.0 else (4.3, 5.7)
    return Scenario(
        name="launch-3rd" if throttle == 1.0 else "launch-3rd-half-throttle",
        state=FROM_REST,
        t_end=t_end,
        output_interval=5e-3,
        max_phases=128,
        engine_speed=100.0,
        schedule=LaunchControl(throttle=throttle, t_slip_reduction=t_slip, slip_reduction_time=1.0),
    )


SHIFT_SCENARIOS = (
    "upshift-power-on",
    "downshift-power-on",
    "upshift-coast",
    "downshift-coast",
    "tip-in-3rd",
    "tip-out-3rd",
    "launch-3rd",
    "launch-3rd-half-throttle",
)
"""The manoeuvres on the paper's 3/4 model: the four shift types under closed-loop control,
tip-in and tip-out in 3rd, and a launch from rest in 3rd at full and half throttle (labelled
"paper model, 3rd gear": the paper's model has no 1st gear)."""

SCENARIOS = {
    "cruise": cruise_scenario,
    "clutch-shift": clutch_shift_scenario,
    "baseline": baseline_scenario,
    "negative-flank": negative_flank_scenario,
    "high-speed": high_speed_scenario,
    "late-sync": late_sync_scenario,
    "upshift-power-on": upshift_power_on_scenario,
    "downshift-power-on": downshift_power_on_scenario,
    "upshift-coast": upshift_coast_scenario,
    "downshift-coast": downshift_coast_scenario,
    "tip-in-3rd": tip_in_scenario,
    "tip-out-3rd": tip_out_scenario,
    "launch-3rd": launch_scenario,
    "launch-3rd-half-throttle": lambda: launch_scenario(0.5),
}
STUDIES = ("baseline", "negative-flank", "high-speed", "late-sync")
"""The paper's four studies (Figures 6-10), all with the same compiled structure."""


class Result(eqx.Module):
    """A simulation on its output grid (N points); NaN past `t_final` if the run stopped early.

    Signals: `theta`, `omega`, `accelerations` (N, 14) rad, rad/s, rad/s^2 (columns
    `COORDINATES`); `actuators` (N, 14), the actuator states and held stage values of
    `_powertrain.ACTUATORS` (read them by name, `actuator(name)`);
    `locks`, `directions` (N, 3); `lock_torques`, `coupling_torques` (N, 3) N m (the torque each
    of CL1, CL2, S2 transmits: friction while slipping, lock torque while locked);
    `slip` (N, 3) rad/s; `source_torques` (N, 3) = (T_E, T_V, T_I) N m (T_I: the S2 chamfer
    drive); `static_capacity` (N, 3).
    Energy (J): `work` (N, nw) accumulated source work and dissipation (`work_names`),
    `kinetic`, `elastic` (N,), `energy_residual` (N,): stored - initial stored - source work +
    dissipation, which is zero for an exact solution.
    Reduced model (`_reduction`): `rigid_shafts` names the shafts held rigid, `rigid_torques`
    (N, len(rigid_shafts)) N m the torque each carries beyond its frozen twist
    (`rigid_torque`); empty for the full model.
    """

    ts: jax.Array
    theta: jax.Array
    omega: jax.Array
    accelerations: jax.Array
    actuators: jax.Array
    locks: jax.Array
    directions: jax.Array
    lock_torques: jax.Array
    coupling_torques: jax.Array
    slip: jax.Array
    source_torques: jax.Array
    static_capacity: jax.Array
    work: jax.Array
    kinetic: jax.Array
    elastic: jax.Array
    energy_residual: jax.Array
    rigid_torques: jax.Array
    hybrid: HybridSolution
    work_names: tuple[str, ...] = eqx.field(static=True)
    output_interval: float = eqx.field(static=True, default=1e-3)
    rigid_shafts: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def valid(self) -> jax.Array:
        return self.ts <= self.hybrid.t_final

    def step_profile(self, forward_s: float | None = None) -> StepProfile:
        """Steps accepted and rejected, span and ending event of each phase of the solve
        (`dct._profile.StepProfile`; `.table()` prints it). `forward_s`: the measured time (s)
        of this forward solve, split over the phases in proportion to their steps (an
        estimate)."""
        return step_profile(self, forward_s)

    # Signals by name (`COORDINATES`, `ACTUATORS`, `LOCKS`, `SOURCES`), so that analysis code
    # never indexes by number.
    def angle(self, name: str) -> jax.Array:
        """(N,) rad of coordinate `name` (e.g. "theta13")."""
        return self.theta[:, coordinate_index(name)]

    def speed(self, name: str) -> jax.Array:
        """(N,) rad/s of coordinate `name`."""
        return self.omega[:, coordinate_index(name)]

    def acceleration(self, name: str) -> jax.Array:
        """(N,) rad/s^2 of coordinate `name`."""
        return self.accelerations[:, coordinate_index(name)]

    def rigid_torque(self, spring: str) -> jax.Array:
        """(N,) N m the constraint of rigid shaft `spring` carries, to add to the spring's
        `K (w . theta)` for the shaft torque; zeros for an elastic shaft."""
        if spring not in self.rigid_shafts:
            return jnp.zeros_like(self.ts)
        return self.rigid_torques[:, self.rigid_shafts.index(spring)]

    def actuator(self, name: str) -> jax.Array:
        """(N,) actuator state `name` (`ACTUATORS`: "p_CL1" bar, "sleeve_x" m, ...)."""
        return self.actuators[:, actuator_index(name)]

    def source_torque(self, name: str) -> jax.Array:
        """(N,) N m of source `name` (`SOURCES`: "T_E", "T_V", "T_I")."""
        return self.source_torques[:, _named(SOURCES, name, "source")]

    def coupling(self, signal: str, name: str) -> jax.Array:
        """(N,) `signal` ("locks", "directions", "lock_torques", "coupling_torques", "slip",
        "static_capacity") of coupling `name` (`LOCKS`: "CL1", "CL2", "S2")."""
        if signal not in _COUPLING_SIGNALS:
            raise ValueError(f"signal: allowed names {list(_COUPLING_SIGNALS)}, got {signal!r}")
        return getattr(self, signal)[:, _named(LOCKS, name, "coupling")]


_COUPLING_SIGNALS = (
    "locks",
    "directions",
    "lock_torques",
    "coupling_torques",
    "slip",
    "static_capacity",
)


def _named(names: tuple[str, ...], name: str, what: str) -> int:
    if name not in names:
        raise ValueError(f"{what}: allowed names {list(names)}, got {name!r}")
    return names.index(name)


def _non_finite_quantities(result) -> list[str]:
    """Names of the non-finite entries of the state where the run stopped (first few)."""
    y = result.hybrid.y_final
    names = {
        "theta": COORDINATES,
        "omega": tuple(f"{c}_dot" for c in COORDINATES),
        "actuators": ACTUATORS,
        "work": tuple(result.work_names),
    }
    out = []
    for field, labels in names.items():
        values = np.asarray(getattr(y, field))
        for k in np.flatnonzero(~np.isfinite(values)):
            out.append(labels[k] if k < len(labels) else f"{field}[{k}]")
    return out


def _describe(status: Status, config_given: bool = False) -> str:
    """The message of `status`, with the setting to change named as the user sets it: the scenario's
    `max_phases` (`--set max_phases=N`) unless a `SolverConfig` was given."""
    if status == Status.out_of_phases and not config_given:
        return (
            "all phases used before the end time (raise the scenario's max_phases, e.g. "
            "--set max_phases=N on the command line: events + output points / save_window + 1)"
        )
    return Status[status]


def status_text(result, config_given: bool = False) -> str:
    """ "ok", or what stopped the run, when, and what to change (`Status` messages; the
    phase budget named `max_phases`, the scenario's setting, unless `config_given`: then
    `SolverConfig.n_phases`)."""
    h = result.hybrid
    s = h.status
    if s == Status.ok:
        return "ok"
    text = f"{_describe(s, config_given)}; stopped at t = {float(h.t_final):.6f} s"
    if s == Status.out_of_phases:
        text += f" after all {len(np.asarray(h.num_steps))} phases"
    elif s == Status.non_finite:
        bad = _non_finite_quantities(result)
        text += (
            f" (non-finite: {', '.join(bad[:5])})"
            if bad
            else " (the state there is finite; the next step's state or derivative was not)"
        )
    elif s == Status.solver_failed:
        codes = np.asarray(h.solver_results)
        failed = sorted({solver_result_message(c) for c in codes if c not in (0, 1, 2)})
        if failed:
            text += f" (diffrax: {'; '.join(failed)})"
    return text


def output_grid(scenario: Scenario) -> np.ndarray:
    n = int(round(scenario.t_end / scenario.output_interval)) + 1
    return np.linspace(0.0, scenario.t_end, n)


class Start(eqx.Module):
    """A run's start from a full state rather than a coded steady one (`Scenario.state`).

    `time` (s) the start time; `state` the `State` there (true angles (14,) rad, speeds (14,)
    rad/s, actuators, work accumulators J: these go on from their values); `mode` the lock
    flags, slip directions and synchroniser stage; `memory` the event times known at `time`
    (its frame speed is not used). All traced: a run from `start_of(result)` continues
    `result`, and gradients flow through the start into the continuation (a restart at the
    event time with the state there, both traced)."""

    time: Scalar
    state: State
    mode: Mode
    memory: Memory


def start_of(result: "Result") -> Start:
    """The `Start` that continues `result` from where it stopped (`hybrid.t_final`)."""
    h = result.hybrid
    return Start(h.t_final, h.y_final, h.mode_final, h.memory_final)


@eqx.filter_jit
def _simulate(
    params: Params,
    scenario: Scenario,
    config: SolverConfig,
    friction: FrictionLaws | None = None,
    rigid: tuple[str, ...] = (),
    start: Start | None = None,
) -> Result:
    # Values set by eqx.tree_at or traced in were never seen by the constructors' checks: a
    # NaN or out-of-range value stops the run here, naming the field.
    params, scenario = checked((params, scenario), (params, "Params"), (scenario, "Scenario"))
    system = make_powertrain(
        params,
        scenario.schedule,
        scenario.chamfer_alignment,
        scenario.engine_speed,
        friction,
        rigid,
    )
    net = system.network
    nc = len(net.coupling_names)
    if start is None:
        t0 = jnp.asarray(0.0)
        memory0 = fresh_memory(nc, net.size)
        y0, mode0 = initial_state(system, scenario.state, scenario.engine_speed, t0, memory0)
        memory0 = None
    else:
        # A continuation: the horizon t_end is counted from the start time.
        t0, y0, mode0, memory0 = start.time, start.state, start.mode, start.memory
    ts = t0 + jnp.asarray(output_grid(scenario))
    sol = simulate_hybrid(system, y0, mode0, t0, t0 + scenario.t_end, ts, config, memory0)
    valid = ts <= sol.t_final
    # Evaluate the model on the grid; past t_final use the final state (then mask), so that no
    # NaN enters a derivative.
    ys = jax.tree.map(
        lambda g, f: jnp.where(valid.reshape((-1,) + (1,) * f.ndim), g, f), sol.ys, sol.y_final
    )
    locks = jnp.where(valid[:, None], sol.locks, sol.mode_final.locks)
    dirs = jnp.where(valid[:, None], sol.directions, sol.mode_final.directions)
    stages = jnp.where(valid, sol.stages, sol.mode_final.stage).astype(sol.mode_final.stage.dtype)
    # Memory on the grid: an event is known from its time on.
    memory = sol.memory_final

    def at(t, y, lk, dr, st):
        mem = Memory(
            jnp.where(memory.lock_time <= t, memory.lock_time, NEVER),
            jnp.where(memory.break_time <= t, memory.break_time, NEVER),
            jnp.where(memory.stage_time <= t, memory.stage_time, NEVER),
            jnp.zeros_like(memory.frame_speed),
        )  # grid angles are true angles
        return evaluate(system, t, y, Mode(lk, dr, st), mem)

    ev = jax.vmap(at)(ts, ys, locks, dirs, stages)
    kin = jax.vmap(lambda w: kinetic_energy(net, w))(ys.omega)
    ela = jax.vmap(lambda th: elastic_energy(net, th))(ys.theta)
    n_src = len(net.source_names)
    stored0 = kinetic_energy(net, y0.omega) + elastic_energy(net, y0.theta)
    residual = (
        kin
        + ela
        - stored0
        - jnp.sum(ys.work[:, :n_src] - y0.work[:n_src], axis=1)
        + jnp.sum(ys.work[:, n_src:] - y0.work[n_src:], axis=1)
    )

    def mask(x):
        return jnp.where(valid.reshape((-1,) + (1,) * (x.ndim - 1)), x, jnp.nan)

    return Result(
        ts,
        mask(ys.theta),
        mask(ys.omega),
        mask(ev.accelerations),
        mask(ys.actuators),
        mask(locks),
        mask(dirs),
        mask(ev.lock_torques),
        mask(ev.coupling_torques),
        mask(ev.slip),
        mask(ev.source_torques),
        mask(ev.static_capacity),
        mask(ys.work),
        mask(kin),
        mask(ela),
        mask(residual),
        mask(ev.constraint_torques),
        sol,
        work_names(net),
        scenario.output_interval,
        net.constraint_names,
    )


def _strongly_typed(tree):
    """`tree` with every numeric array leaf of its own dtype but not weakly typed."""

    def strong(x):
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.number):
            return jnp.asarray(x, dtype=x.dtype)
        return x

    return jax.tree.map(strong, tree)


def default_config(scenario: Scenario, friction=None) -> SolverConfig:
    """The `SolverConfig` of a run given none: the `SOLVER_PRESETS` entry of its friction law
    ("exact" when every contact is exact, else "smoothed": a smoothed contact's stuck state is
    stiff, which an explicit solver crosses only at its stability limit, with millions of steps
    at v <= 0.01 rad/s and a reverse pass whose tangent grows without bound), with
    `n_phases = scenario.max_phases`."""
    if friction_laws(friction).is_exact:
        return SolverConfig(n_phases=scenario.max_phases)
    return dataclasses.replace(SOLVER_PRESETS["smoothed"], n_phases=scenario.max_phases)


def simulate(
    scenario: Scenario | str = "cruise",
    params: Params | None = None,
    config: SolverConfig | None = None,
    check: bool = True,
    friction=None,
    reduction: ModelReduction | str | None = None,
    start: Start | None = None,
) -> Result:
    """Simulate a scenario (a `Scenario` or the name of one in `SCENARIOS`).

    `start`: a full state to start from (`Start`, e.g. `start_of(previous_result)`) in place
    of the scenario's coded one; the run then covers `[start.time, start.time + t_end]`, its
    grid shifted by `start.time`, and its energy account counts from the start's state.

    `reduction`: shafts held rigid (a `_reduction.ModelReduction`, or the name of one in
    `REDUCTIONS`, e.g. "batch"); None, the full elastic model. A frequency cut is resolved
    with the concrete `params` (`ModelReduction.shafts`).

    jit-compiled once per scenario structure (initial state, horizon, output grid) and solver
    config; every parameter and schedule value is traced, so `jax.grad` and `jax.vmap` apply
    (differentiate `_simulate`-backed functions such as `final_vehicle_speed`).

    A parameter or scenario value that is non-finite or outside its declared range raises at
    once (an `equinox` runtime error naming the field), also under `jit`. With `check` (the
    default) a run whose status is not `Status.ok` raises `SimulationError` (message, time);
    `check=False` returns it with its status, e.g. for batch jobs that sort failures out
    themselves. Under `jit`, `vmap` or `grad` the status is traced and not checked here: read
    `result.hybrid.status` there.

    `friction`: the friction law of CL1, CL2 and the S2 cone (`dct._friction.friction_laws`:
    None or "exact" for the exact reference, a law such as `Smoothed(0.1)` or "smoothed:0.1"
    for every contact, or a `FrictionLaws`). A smoothed law's speed scale is traced: runs at
    different scales share one compile. `config` None: `default_config(scenario, friction)`,
    the preset of the friction law (Bosh3 for the exact law, Kvaerno3 for a smoothed one).
    """
    if isinstance(scenario, str):
        if scenario not in SCENARIOS:
            raise ValueError(f"scenario: allowed names {sorted(SCENARIOS)}, got {scenario!r}")
        scenario = SCENARIOS[scenario]()
    params = Params() if params is None else params
    if isinstance(reduction, str):
        reduction = named_reduction(reduction)
    rigid = () if reduction is None else reduction.shafts(params)
    config_given = config is not None
    config = default_config(scenario, friction) if config is None else config
    # The name is static but changes nothing in the computation: drop it, so that studies of
    # the same structure share one compiled function. A weakly typed leaf (`jnp.asarray(0.01)`
    # set by `eqx.tree_at`, or a start made by a compiled function from Python numbers)
    # would be another compile of the same function: make it strong.
    name = scenario.name  # for the message of a failed run
    params, scenario, start = _strongly_typed(
        (params, dataclasses.replace(scenario, name=""), start)
    )
    laws = friction_laws(friction)
    result = _simulate(params, scenario, config, None if laws.is_exact else laws, rigid, start)
    status = result.hybrid.status
    if check and not status.is_traced() and status != Status.ok:
        raise _failure(name, result, config_given)
    return result


def _failure(name: str, result: Result, config_given: bool) -> SimulationError:
    """The `SimulationError` of a run whose (concrete) status is not OK. Under `jax.grad` the
    status is concrete but the stop time and the state are traced: the message then says
    what stopped the run without them (rather than failing on a tracer)."""
    status = result.hybrid.status
    try:
        text, t = status_text(result, config_given), float(result.hybrid.t_final)
    except (
        jax.errors.ConcretizationTypeError,
        jax.errors.TracerArrayConversionError,
        jax.errors.TracerIntegerConversionError,
    ):
        text = (
            f"{_describe(status, config_given)} (the stop time and state are traced under "
            "this JAX transformation: rerun it without jax.grad for them)"
        )
        t = float("nan")
    return SimulationError(f"simulation of {name!r} failed: {text}", status, t)
