"""A drive through the gears of a gearbox as a chain of clutch-to-clutch shifts.

Each segment is the shift n -> n+1 as the paper's two-gear powertrain (`shift_parameters`:
gear n on the driving shaft in CL1's place, gear n+1 on the idle shaft in CL2's place with its
synchroniser in S2's). A segment runs in pieces of one fixed horizon, each a continuation of the
last (`simulate(..., start=...)`), so that every piece of every segment is one call of one
compiled function (the parameters of the segments are traced values of one structure):

1. pre-selection: the new gear's synchroniser is engaged `DriveOptions.sync_delay` after the
   segment starts (the paper's synchroniser phase, eqs 26-29), while gear n drives;
2. the drive in gear n until the vehicle speed reaches the shift map's upshift speed at the
   drive's throttle. The crossing time is the root of a cubic Hermite interpolant of the
   vehicle speed and acceleration on the output grid (Newton, unrolled), so it is a
   differentiable function of the map's speed and of the run's parameters;
3. the Figure 5 clutch swap timed from that crossing: the piece in which the crossing falls is
   run again from the grid point before it with the ramps' times set from the crossing
   (preparation at the crossing, fill and torque phase `DriveOptions.fill_lead` and
   `torque_lead` after it); the ramps' torque-phase and inertia-phase pressures are those at
   which the on-coming clutch transmits the paper's levels scaled to the engine torque at the
   shift (`DriveOptions`);
4. the end of the swap's piece, gear n+1 driving through its clutch, is mapped onto the next
   segment (`next_segment_start`). The top gear runs to the end of the drive.

What the mapping models: the two input shafts swap roles (the new gear's shaft becomes the
driving one, in CL1's place; the old gear's shaft the idle one, in CL2's place); the old gear
is released, its sleeve back to neutral at the segment boundary (its clutch is open then and
its dog teeth carry only the idle line's drag), and its loose wheel joins the idle shaft's
lumped gears, turning with it; the next gear's synchroniser starts in its first stage (free
fly, sleeve in neutral, solenoid closed); speeds and shaft twists are carried over, the
clutch pressures follow their clutches, the throttle goes on. The stored energy is the same on
both sides when each shaft keeps its stiffness (the six-speed set: one input-shaft stiffness
per shaft, one per output shaft); `DriveResult.mapping_energy` reports what changes.
What it does not model: a sleeve's release travel and the drag of the released gear's open
cone (the release is instantaneous), the free gears' cone drag on the idle shaft beyond the
lumped losses, downshifts (the drive only shifts up: at wide-open throttle the map's
downshift lines are never crossed).
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._simulate import PITCH, Result, Scenario, Start, simulate, start_of
from ..components._clutch import WetClutch, dynamic_torque, kiss_pressure
from ..components._control import ShiftSchedule
from ..components._engine import EngineMap, engine_torque
from ..components._synchroniser import FREE_FLY, LOCKED
from ..dct._gearbox import Gearbox
from ..dct._gearbox_shift import shift_parameters
from ..dct._params import Params
from ..dct._powertrain import ACTUATORS, initial_state, make_powertrain
from ..dct._shift_map import ShiftMap
from ..dct._topology import LOCKS, coordinate_index, dct_network
from ..hybrid import NEVER, Memory, Mode, State, elastic_energy, fresh_memory, kinetic_energy
from ._gearbox_runs import upshift_metrics
from ._metrics import (
    REFERENCE_WINDOW,
    output_torque,
    synchroniser_metrics,
    vehicle_acceleration,
    vehicle_jerk,
)
from ._plots import subplots


def _traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


CL1, CL2, S2 = (LOCKS.index(n) for n in ("CL1", "CL2", "S2"))


@functools.cache
def _paper_levels() -> tuple[float, float]:
    """The paper's on-coming clutch torques in its torque and inertia phases (Figure 5's CL2
    pressures) over the paper's engine torque (72 N m at 300 rad/s and 20 % throttle)."""
    # Evaluated at the first DriveOptions, not at import: run eagerly, the engine map and
    # clutch law are a few hundred small XLA compiles (seconds for every interpreter that
    # imports dctjax, a CLI call or a test worker, most of which never drive).
    schedule = ShiftSchedule()
    engine = float(engine_torque(EngineMap(), 300.0, 0.2))
    return tuple(
        float(dynamic_torque(WetClutch(), p)) / engine
        for p in (schedule.cl2_torque_pressure, schedule.cl2_inertia_pressure)
    )


class DriveOptions(eqx.Module):
    """How a drive runs (static settings and traced values of the shift ramps).

    - `throttle` (-): the pedal through the drive (1.0: wide-open throttle).
    - `t_end` (s, static): the drive's end; `piece` (s, static), the horizon of each solve;
      `output_interval` (s, static); `max_phases` (static) phases per piece.
    - `sync_delay` (s): pre-selection opens the new gear's solenoid this long after a segment
      starts. `fill_lead`, `torque_lead` (s): the clutch fill and the torque phase start this
      long after the upshift crossing (the preparation starts at it).
    - `torque_level`, `inertia_level` (-): the on-coming clutch's torque-phase and
      inertia-phase torques as multiples of the engine torque at the shift speed; the defaults
      are the paper's Figure 5 levels (3.1 and 5.85 bar on the paper's clutch: 95 and 230 N m)
      over the paper's engine torque (72 N m), i.e. the paper's ramps scaled to the torque.
    - `alignment` (rad): chamfer alignment of every synchroniser (the baseline's positive flank).
    """

    throttle: float = 1.0
    t_end: float = eqx.field(static=True, default=30.0)
    piece: float = eqx.field(static=True, default=1.0)
    output_interval: float = eqx.field(static=True, default=2e-3)
    max_phases: int = eqx.field(static=True, default=192)
    sync_delay: float = 0.05
    fill_lead: float = 0.05
    torque_lead: float = 0.15
    torque_level: float = eqx.field(default_factory=lambda: _paper_levels()[0])
    inertia_level: float = eqx.field(default_factory=lambda: _paper_levels()[1])
    alignment: float = 0.125 * PITCH

    def __check_init__(self):
        if any(_traced(x) for x in (self.throttle, self.fill_lead, self.torque_lead)):
            return
        checks = (
            ("throttle", 0.0 <= self.throttle <= 1.0, "[0, 1]"),
            ("t_end", 0.0 < self.t_end <= 60.0, "(0, 60] s"),
            ("piece", 0.0 < self.piece <= self.t_end, "(0, t_end] s"),
            ("sync_delay", self.sync_delay >= 0.0, ">= 0 s"),
            ("fill_lead", self.fill_lead >= 0.0, ">= 0 s"),
            # The fill pulse (20 ms) and the preparation ramp (50 ms) end before the torque
            # phase (`ShiftSchedule`'s order).
            (
                "torque_lead",
                self.torque_lead >= max(self.fill_lead + 0.02, 0.05),
                ">= fill_lead + 0.02 s and >= 0.05 s",
            ),
            ("torque_level", self.torque_level > 0.0, "> 0"),
            ("inertia_level", self.inertia_level > 0.0, "> 0"),
        )
        for name, ok, allowed in checks:
            if not ok:
                raise ValueError(
                    f"DriveOptions.{name}: allowed {allowed}, got {getattr(self, name)!r}"
                )


class DrivePlan(eqx.Module):
    """The discrete course of a drive, fixed so that a rerun can be differentiated: `pieces`,
    per segment (and, last, the top gear's run-on), the pieces run in gear before the one with
    the upshift crossing (all of them where the drive ends first); `crossing`, per shift, the
    grid index of the last point before the crossing in that piece."""

    pieces: tuple[int, ...] = eqx.field(static=True)
    crossing: tuple[int, ...] = eqx.field(static=True)


class Piece(eqx.Module):
    """One solve of a drive: its `result`, the segment's `params` and `scenario`, the gears
    `off` (driving) and `on` (pre-selected), `used` output points (the rest is run again with
    the shift), and `kind` ("drive" or "shift")."""

    result: Result
    params: Params
    scenario: Scenario
    off: str = eqx.field(static=True)
    on: str = eqx.field(static=True)
    used: int = eqx.field(static=True)
    kind: str = eqx.field(static=True)


class DriveResult(eqx.Module):
    """A drive through the gears: its `pieces` in time order, the `plan` it followed, the
    upshift crossing times `crossings` (s, one a shift), the upshift speeds `upshift_speeds`
    (m/s) and `mapping_energy` (J, one a segment boundary: stored energy after the mapping
    minus before)."""

    pieces: tuple[Piece, ...]
    plan: DrivePlan
    crossings: tuple
    upshift_speeds: tuple
    mapping_energy: tuple
    gears: tuple[str, ...] = eqx.field(static=True, default=())

    def signal(self, fn) -> jax.Array:
        """`fn(result, params)` ((N,) per piece) over the drive's used points, concatenated."""
        return jnp.concatenate([fn(p.result, p.params)[: p.used] for p in self.pieces])

    @property
    def ts(self) -> jax.Array:
        return self.signal(lambda r, p: r.ts)

    def gear(self) -> np.ndarray:
        """(N,) the gear driving at each point, numbered 1, 2, ... in the shift map's order,
        from the on-coming clutch's lock: the off-going gear until it locks."""
        out = []
        for p in self.pieces:
            cl2 = np.asarray(p.result.coupling("locks", "CL2"))[: p.used]
            off, on = self.gears.index(p.off) + 1, self.gears.index(p.on) + 1
            out.append(np.where(cl2 > 0.5, float(on), float(off)))
        return np.concatenate(out)

    def vehicle_speed(self) -> jax.Array:
        """(N,) m/s."""
        return self.signal(_vehicle_speed)


def _vehicle_speed(result, params):
    return params.vehicle.wheel_radius * 0.5 * (result.speed("theta13") + result.speed("theta15"))


def _clutch_pressure(clutch: WetClutch, torque):
    """bar: the pressure at which `clutch` slides with `torque` (N m), above its kiss point."""
    k = kiss_pressure(clutch)
    per_bar = dynamic_torque(clutch, k + 2.0) - dynamic_torque(clutch, k + 1.0)
    return k + 1.0 + (torque - dynamic_torque(clutch, k + 1.0)) / per_bar


def overall_ratio(params: Params):
    """Engine speed over wheel speed with the driving (CL1's) gear: gamma1 gamma3."""
    return params.driveline.gamma1 * params.driveline.gamma3


@eqx.filter_jit
def segment_schedule(options: DriveOptions, params: Params, t_start, t_cross, shift_speed):
    """The ramp schedule of a segment that started at `t_start` (s), with the upshift crossing
    at `t_cross` (s; far in the future while driving in gear) and the engine at `shift_speed`
    (rad/s) there."""
    torque = engine_torque(params.engine, shift_speed, options.throttle)
    return ShiftSchedule(
        throttle=options.throttle,
        t_sync=t_start + options.sync_delay,
        t_prep=t_cross,
        t_fill=t_cross + options.fill_lead,
        t_torque=t_cross + options.torque_lead,
        cl2_torque_pressure=_clutch_pressure(params.clutch2, options.torque_level * torque),
        cl2_inertia_pressure=_clutch_pressure(params.clutch2, options.inertia_level * torque),
    )


def _scenario(options: DriveOptions, schedule, shift_speed) -> Scenario:
    return Scenario(
        name="drive",
        state=1,
        t_end=options.piece,
        output_interval=options.output_interval,
        max_phases=options.max_phases,
        engine_speed=shift_speed,
        chamfer_alignment=options.alignment,
        schedule=schedule,
    )


@eqx.filter_jit
def first_start(params: Params, scenario: Scenario) -> Start:
    """The `Start` of `scenario`'s coded steady state at t = 0 (`initial_state`), so that the
    first piece of a drive is the same compiled solve as the others."""
    system = make_powertrain(
        params, scenario.schedule, scenario.chamfer_alignment, scenario.engine_speed
    )
    n = system.network.size
    nc = len(system.network.coupling_names)
    memory = fresh_memory(nc, n)
    t0 = jnp.asarray(0.0)
    y, mode = initial_state(system, scenario.state, scenario.engine_speed, t0, memory)
    return Start(t0, y, mode, memory)


@eqx.filter_jit
def grid_start(result: Result, i: int) -> Start:
    """The `Start` at output point `i` of `result`: the state, mode and the event times known
    there."""
    h = result.hybrid
    t = result.ts[i]
    y = jax.tree.map(lambda a: a[i], h.ys)
    mode = Mode(h.locks[i], h.directions[i], h.stages[i].astype(h.mode_final.stage.dtype))
    m = h.memory_final
    memory = Memory(
        jnp.where(m.lock_time <= t, m.lock_time, NEVER),
        jnp.where(m.break_time <= t, m.break_time, NEVER),
        jnp.where(m.stage_time <= t, m.stage_time, NEVER),
        m.frame_speed,
    )
    return Start(t, y, mode, memory)


@eqx.filter_jit
def crossing_time(result: Result, params: Params, i: int, speed):
    """s: when the vehicle speed reaches `speed` (m/s) between output points `i` and `i + 1`:
    the root of the cubic Hermite interpolant of speed and acceleration there (six Newton
    steps from the linear guess, unrolled: differentiable in `speed` and the solution)."""
    ts = result.ts
    v = _vehicle_speed(result, params)
    a = vehicle_acceleration(result, params)
    h = ts[i + 1] - ts[i]
    v0, v1, a0, a1 = v[i], v[i + 1], a[i] * h, a[i + 1] * h
    s = jnp.clip((speed - v0) / (v1 - v0), 0.0, 1.0)
    for _ in range(6):
        s2, s3 = s * s, s * s * s
        value = (
            (2 * s3 - 3 * s2 + 1) * v0
            + (s3 - 2 * s2 + s) * a0
            + (-2 * s3 + 3 * s2) * v1
            + (s3 - s2) * a1
        )
        slope = (6 * s2 - 6 * s) * v0 + (3 * s2 - 4 * s + 1) * a0 + (6 * s - 6 * s2) * v1
        slope = slope + (3 * s2 - 2 * s) * a1
        s = s - (value - speed) / slope
    return ts[i] + s * h


@eqx.filter_jit
def next_segment_start(end: Start, old: Params, new: Params, neutral: State):
    """The start of the next segment from the `end` of a shift (module docstring): `old` the
    shift's parameters, `new` the next shift's, `neutral` a state of the next segment whose
    actuators hold the new synchroniser in neutral (`first_start`). Returns `(Start,
    stored energy after minus before, J)`."""
    th, om = end.state.theta, end.state.omega
    i = coordinate_index
    g1_old, g2_old, g3_old, g4_old = (
        old.driveline.gamma1,
        old.driveline.gamma2,
        old.driveline.gamma3,
        old.driveline.gamma4,
    )
    # The twist of the new driving line's output shaft (K4 in the new projection) is the old
    # on-coming output shaft's (K6): the final drive and what follows it move by delta.
    delta = (th[i("theta8A")] / g2_old - th[i("theta9")]) / g4_old
    new_theta = (
        th.at[i("theta4")]
        .set(th[i("theta7")])
        .at[i("theta5A")]
        .set(th[i("theta8A")])
        .at[i("theta7")]
        .set(th[i("theta4")])
        .at[i("theta8A")]
        .set(th[i("theta5A")])
        .at[i("theta9")]
        .set(th[i("theta5A")] / g1_old + g3_old * delta)
    )
    downstream = jnp.arange(th.shape[0]) >= i("theta10B")
    new_theta = jnp.where(downstream, new_theta + delta, new_theta)
    new_omega = (
        om.at[i("theta4")]
        .set(om[i("theta7")])
        .at[i("theta5A")]
        .set(om[i("theta8A")])
        .at[i("theta7")]
        .set(om[i("theta4")])
        .at[i("theta8A")]
        .set(om[i("theta5A")])
        .at[i("theta9")]
        .set(om[i("theta5A")] / g1_old)
    )
    p1, p2, thr = (ACTUATORS.index(n) for n in ("p_CL1", "p_CL2", "throttle"))
    a = end.state.actuators
    acts = neutral.actuators.at[p1].set(a[p2]).at[p2].set(a[p1]).at[thr].set(a[thr])
    state = State(new_theta, new_omega, acts, jnp.zeros_like(end.state.work))
    lk, dr = end.mode.locks, end.mode.directions
    new_net = dct_network(new.driveline)
    s2_slip = (new_net.coupling_weights @ new_omega)[S2]
    # The clutches swap places; the new gear's cone slips in its first stage.
    mode = Mode(
        jnp.stack([lk[CL2], lk[CL1], jnp.zeros(())]),
        jnp.stack([dr[CL2], dr[CL1], jnp.where(s2_slip >= 0, 1.0, -1.0)]),
        jnp.asarray(FREE_FLY, end.mode.stage.dtype),
    )
    nc, n = len(new_net.coupling_names), new_net.size
    old_net = dct_network(old.driveline)
    jump = (kinetic_energy(new_net, new_omega) + elastic_energy(new_net, new_theta)) - (
        kinetic_energy(old_net, om) + elastic_energy(old_net, th)
    )
    return Start(end.time, state, mode, fresh_memory(nc, n)), jump


def drive(
    gb: Gearbox,
    params: Params,
    shift_map: ShiftMap,
    start_speed: float = 10.0 / 3.6,
    options: DriveOptions | None = None,
    plan: DrivePlan | None = None,
) -> DriveResult:
    """Drive `gb` (with the engine, vehicle and clutches of `params`) through its gears from
    `start_speed` (m/s, in the map's first gear, steady, the second gear's sleeve in neutral)
    at `options.throttle`, shifting up where `shift_map` says, to `options.t_end` or the
    top gear's end (module docstring).

    `plan` None: the course (pieces in gear, crossing points) is decided from the concrete
    run, and returned as `DriveResult.plan`. Under `jax.grad` or `jit` pass that plan: the
    rerun follows it, and its values are differentiable in `params`, `shift_map`'s speeds and
    `options`' traced values (a perturbation that moves a crossing past its neighbouring grid
    point still follows the plan's interval: the Hermite root extrapolates smoothly).
    Raises `ValueError` for a map whose gears are not gears of `gb`, and a shift whose
    pre-selected state fails the interlock (`Gearbox.check_engagement`), before any solve;
    and for an upshift speed reached before the new gear's pre-selection has locked (the
    swap would hand the drive to a free wheel).
    """
    options = DriveOptions() if options is None else options
    gears = shift_map.gears
    for g in gears:
        gb.gear(g)
    # Every shift's projection first: a pair that is not a clutch-to-clutch shift across the
    # shafts, or whose pre-selected state fails the interlock, is refused before any solve.
    params_of = [
        shift_parameters(gb, params, a, b) for a, b in zip(gears[:-1], gears[1:], strict=True)
    ]
    n_seg = len(gears) - 1
    concrete = plan is None
    pieces, crossings, speeds, jumps = [], [], [], []
    plan_pieces, plan_cross = [], []
    far = 1.0e3 + options.t_end  # s: a crossing not yet seen
    p = params_of[0]
    v_up = shift_map.upshift_speed(gears[0], options.throttle)
    engine0 = start_speed * overall_ratio(p) / p.vehicle.wheel_radius
    sc0 = _scenario(options, segment_schedule(options, p, 0.0, far, engine0), engine0)
    start = first_start(p, dataclasses.replace(sc0, name=""))
    shift_sc = sc0
    for k in range(n_seg + 1):
        top = k == n_seg
        p = params_of[min(k, n_seg - 1)]
        if top:
            # The top gear: the last shift's projection runs on, its schedule past the swap.
            sc = shift_sc
        else:
            v_up = shift_map.upshift_speed(gears[k], options.throttle)
            shift_speed = v_up * overall_ratio(p) / p.vehicle.wheel_radius
            t_seg = start.time
            sc = _scenario(
                options, segment_schedule(options, p, t_seg, far, shift_speed), shift_speed
            )
        n_in_gear, index, ended = 0, -1, False
        while True:
            r = simulate(sc, p, start=start, check=concrete)
            if not concrete:
                shifts = k < len(plan.crossing)  # the segment ends with a shift
                found = not top and shifts and n_in_gear == plan.pieces[k]
                index = plan.crossing[k] if found else -1
                ended = not shifts and n_in_gear + 1 >= plan.pieces[k]
            else:
                found = False
                if not top:
                    v = np.asarray(_vehicle_speed(r, p))
                    above = np.flatnonzero(v >= float(v_up))
                    if above.size and above[0] == 0:
                        raise ValueError(
                            f"drive: the vehicle is at the {gears[k]}-{gears[k + 1]} upshift "
                            "speed at the start of its segment; raise the map's upshift speed"
                        )
                    index = int(above[0]) - 1 if above.size else -1
                    found = index >= 0
                    stage = int(np.asarray(r.hybrid.stages)[index]) if found else LOCKED
                    if stage != LOCKED:
                        # A clutch swap onto a gear whose sleeve is not in would hand the
                        # drive to a free wheel: the map asks for the shift too early.
                        raise ValueError(
                            f"drive: gear {gears[k + 1]}'s pre-selection had not completed "
                            f"when the vehicle reached the {gears[k]}-{gears[k + 1]} upshift "
                            f"speed ({float(v_up):.3f} m/s at t = {float(r.ts[index]):.3f} s, "
                            f"synchroniser stage {stage}); start slower or raise the speed"
                        )
                ended = not found and float(r.ts[-1]) >= options.t_end - 1e-9
            if found:
                break
            off, on = (gears[-2], gears[-1]) if top else (gears[k], gears[k + 1])
            pieces.append(Piece(r, p, sc, off, on, r.ts.shape[0] - (0 if ended else 1), "drive"))
            start = start_of(r)
            n_in_gear += 1
            if ended:
                break
        plan_pieces.append(n_in_gear)
        if top or not found:
            break
        plan_cross.append(index)
        t_cross = crossing_time(r, p, jnp.asarray(index), v_up)
        crossings.append(t_cross)
        speeds.append(v_up)
        pieces.append(Piece(r, p, sc, gears[k], gears[k + 1], index + 1, "drive"))
        shift_sc = _scenario(
            options, segment_schedule(options, p, t_seg, t_cross, shift_speed), shift_speed
        )
        r = simulate(shift_sc, p, start=grid_start(r, jnp.asarray(index)), check=concrete)
        ended = concrete and float(r.ts[-1]) >= options.t_end - 1e-9
        # The swap's piece ended the drive: the plan then closes with a segment of no piece.
        last = ended or (
            not concrete and len(plan.crossing) == k + 1 and plan.pieces[k + 1 :] == (0,)
        )
        pieces.append(
            Piece(
                r, p, shift_sc, gears[k], gears[k + 1], r.ts.shape[0] - (0 if last else 1), "shift"
            )
        )
        if last:
            plan_pieces.append(0)
            break
        start = start_of(r)
        if k + 1 < n_seg:
            q = params_of[k + 1]
            neutral = first_start(q, dataclasses.replace(sc, name=""))
            start, jump = next_segment_start(start, p, q, neutral.state)
            jumps.append(jump)
    return DriveResult(
        tuple(pieces),
        DrivePlan(tuple(plan_pieces), tuple(plan_cross)),
        tuple(crossings),
        tuple(speeds),
        tuple(jumps),
        gears,
    )


# --- metrics and the figure -----------------------------------------------------------------


def rms_jerk(d: DriveResult) -> jax.Array:
    """m/s^3: the root-mean-square vehicle jerk over the drive's used points (`vehicle_jerk`
    per piece; traced)."""
    jerk = d.signal(vehicle_jerk)
    return jnp.sqrt(jnp.mean(jerk**2))


def energy_account(d: DriveResult) -> dict[str, float]:
    """The energy account of the whole drive (J): `engine_work_J`, `energy_residual_J` (the sum
    of the pieces' residuals, each counted from its own start: stored - stored at the start -
    source work + dissipation), `mapping_energy_J` (the stored energy the segment boundaries
    add, `next_segment_start`), and `energy_residual_rel`, the residual over the engine work."""
    engine = residual = 0.0
    for p in d.pieces:
        r, u = p.result, p.used
        e = list(r.work_names).index("work_T_E")
        engine += float(r.work[u - 1, e] - r.work[0, e])
        residual += float(r.energy_residual[u - 1])
    mapping = float(sum(float(j) for j in d.mapping_energy))
    return {
        "engine_work_J": engine,
        "energy_residual_J": residual,
        "mapping_energy_J": mapping,
        "energy_residual_rel": abs(residual) / abs(engine),
    }


def crossing_of(ts: np.ndarray, v: np.ndarray, level: float) -> float:
    """s: the first time `v` reaches `level` (linear between grid points); NaN if never."""
    above = np.flatnonzero(v >= level)
    if not above.size or above[0] == 0:
        return float("nan")
    i = above[0] - 1
    return float(ts[i] + (level - v[i]) / (v[i + 1] - v[i]) * (ts[i + 1] - ts[i]))


def drive_metrics(d: DriveResult) -> tuple[list[dict], dict]:
    """(per-shift metrics, run metrics). Per shift: `upshift_metrics` of its swap (torque and
    inertia phases, jerk, torque hole, clutch energies over the segment) with the crossing
    time and speed, the pre-selection's synchroniser metrics (`preselect_`: stages and
    outcome) of the segment's first piece, and when its sleeve was in over the whole segment
    (`preselect_lock_time_s`, `preselect_locked_at_crossing`). Run: the 0-100 km/h time from the start, the final gear and
    speed, the energy account (`energy_account`), RMS jerk and the solver's steps."""
    shifts = []
    first_of_segment = {}
    for p in d.pieces:
        first_of_segment.setdefault((p.off, p.on), p)
    k = 0
    ts_all, torque = np.asarray(d.ts), np.asarray(d.signal(output_torque))
    for p in d.pieces:
        if p.kind != "shift":
            continue
        sc = dataclasses.replace(p.scenario, state=2)  # the sync ran in the segment's first piece
        m = upshift_metrics(p.result, p.params, sc, p.off, p.on)
        # The torque hole against the level before the crossing, which lies in the piece
        # before the swap's (the schedule's reference window, before the pre-selection, does
        # not apply to a drive): depth and area below the mean output torque over the
        # REFERENCE_WINDOW s before the crossing, from the crossing to the lock-up.
        t_cross = float(d.crossings[k])
        ref = (ts_all >= t_cross - REFERENCE_WINDOW) & (ts_all <= t_cross)
        level = float(np.mean(torque[ref]))
        hole = (ts_all >= t_cross) & (ts_all <= m["cl2_lock_s"])
        drop = np.maximum(level - torque[hole], 0.0) if hole.any() else np.zeros(1)
        dt = float(ts_all[1] - ts_all[0])
        for key in _NOT_FOR_A_DRIVE:
            m.pop(key, None)
        m.update(
            torque_level_Nm=level,
            torque_hole_Nm=float(np.max(drop)),
            torque_hole_area_Nms=float(np.sum(drop) * dt),
        )
        first = first_of_segment[(p.off, p.on)]
        sync = synchroniser_metrics(first.result, first.scenario)
        m.update({f"preselect_{key}": value for key, value in sync.items()})
        # The stage machine's metrics above cover the segment's first piece only: a
        # pre-selection longer than a piece reads as unfinished there. When the sleeve was
        # in, over all the segment's pieces (first grid point in stage LOCKED):
        m["preselect_lock_time_s"] = _lock_time(
            [q for q in d.pieces if (q.off, q.on) == (p.off, p.on) and q.kind == "drive"]
        )
        m["preselect_locked_at_crossing"] = bool(
            m["preselect_lock_time_s"] <= float(d.crossings[k])
        )
        m["crossing_s"] = float(d.crossings[k])
        m["upshift_speed_mps"] = float(d.upshift_speeds[k])
        shifts.append({key: _plain(value) for key, value in m.items()})
        k += 1
    ts, v = np.asarray(d.ts), np.asarray(d.vehicle_speed())
    run = {
        "t_end_s": float(ts[-1]),
        "vehicle_speed_start_kmh": float(v[0] * 3.6),
        "vehicle_speed_final_kmh": float(v[-1] * 3.6),
        "gear_final": d.gears[int(d.gear()[-1]) - 1],
        "shifts": len(shifts),
        "time_0_100_kmh_s": crossing_of(ts, v, 100.0 / 3.6),
        "rms_jerk_mps3": float(rms_jerk(d)),
        "solver_steps": int(
            sum(int(np.sum(np.asarray(p.result.hybrid.num_steps))) for p in d.pieces)
        ),
    }
    run.update(energy_account(d))
    return shifts, run


def _lock_time(pieces) -> float:
    """s: the first output point of `pieces` (in time order) whose synchroniser stage is
    LOCKED; NaN if none."""
    for q in pieces:
        stages = np.asarray(q.result.hybrid.stages)[: q.used]
        hit = np.flatnonzero(stages == LOCKED)
        if hit.size:
            return float(np.asarray(q.result.ts)[hit[0]])
    return float("nan")


_NOT_FOR_A_DRIVE = (
    "preparation_dip_Nm",
    "preparation_dip_area_Nms",
    "shift_hole_Nm",
    "shift_hole_area_Nms",
    "shift_cost",
)
"""Keys of `scenario_metrics` whose windows (from the schedule's pre-selection) do not apply to
a drive's shift."""


def _plain(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, jax.Array) and x.ndim == 0:
        return float(x)
    return x


def drive_columns(d: DriveResult, gb: Gearbox) -> dict[str, np.ndarray]:
    """The drive's signals on its points, by physical shaft and clutch (the projection puts
    the driving one in CL1's place each segment): time, engine, input shaft 1 and 2 speeds
    (rad/s), vehicle speed (km/h), gear, clutch 1 and 2 pressures (bar), output torque (N m)."""
    cols = {k: [] for k in ("t_s", "engine_radps", "input1_radps", "input2_radps")}
    cols.update({k: [] for k in ("vehicle_kmh", "p_clutch1_bar", "p_clutch2_bar", "output_Nm")})
    for p in d.pieces:
        r, u = p.result, p.used
        odd_drives = gb.gear(p.off).input_shaft == 1
        w4, w7 = np.asarray(r.speed("theta4"))[:u], np.asarray(r.speed("theta7"))[:u]
        p1, p2 = np.asarray(r.actuator("p_CL1"))[:u], np.asarray(r.actuator("p_CL2"))[:u]
        cols["t_s"].append(np.asarray(r.ts)[:u])
        cols["engine_radps"].append(np.asarray(r.speed("theta1"))[:u])
        cols["input1_radps"].append(w4 if odd_drives else w7)
        cols["input2_radps"].append(w7 if odd_drives else w4)
        cols["vehicle_kmh"].append(3.6 * np.asarray(_vehicle_speed(r, p.params))[:u])
        cols["p_clutch1_bar"].append(p1 if odd_drives else p2)
        cols["p_clutch2_bar"].append(p2 if odd_drives else p1)
        cols["output_Nm"].append(np.asarray(output_torque(r, p.params))[:u])
    out = {k: np.concatenate(v) for k, v in cols.items()}
    out["gear"] = d.gear()
    return out


def plot_drive(cols: dict[str, np.ndarray], title: str = "drive through the gears"):
    """Figure (4 rows) of `drive_columns`: speeds, gear and vehicle speed, clutch pressures,
    output torque."""
    fig, ax = subplots(4, 1, figsize=(9, 10), sharex=True)
    t = cols["t_s"]
    ax[0].plot(t, cols["engine_radps"], label="engine")
    ax[0].plot(t, cols["input1_radps"], label="input shaft 1 (odd)", lw=0.8)
    ax[0].plot(t, cols["input2_radps"], label="input shaft 2 (even)", lw=0.8)
    ax[0].set_ylabel("rad/s")
    ax[0].legend(loc="upper left", fontsize=8)
    ax[0].set_title(title)
    ax[1].step(t, cols["gear"], where="post", color="k", label="gear")
    ax[1].set_ylabel("gear")
    twin = ax[1].twinx()
    twin.plot(t, cols["vehicle_kmh"], color="C3", label="vehicle")
    twin.set_ylabel("vehicle km/h")
    ax[2].plot(t, cols["p_clutch1_bar"], label="clutch 1 (odd)")
    ax[2].plot(t, cols["p_clutch2_bar"], label="clutch 2 (even)")
    ax[2].set_ylabel("bar")
    ax[2].legend(loc="upper left", fontsize=8)
    ax[3].plot(t, cols["output_Nm"], lw=0.8)
    ax[3].set_ylabel("output torque N m")
    ax[3].set_xlabel("t s")
    return fig
