"""Closed-loop manoeuvres on a gearbox: power-on and coast shifts between any two gears of
different input shafts (skip shifts across the shafts among them), same-shaft skip shifts
through the gear between them, and the launch from rest in 1st; the named scenarios of the
six-speed set (`GEARBOX_SCENARIOS`, `dctjax simulate --scenario six-speed-...`).

Each shift runs on the paper's 3/4 slots (`dct._gearbox_shift.shift_slots`, `gearbox_shift`)
under the paper manoeuvre's controller, rescaled (`rescaled_controller`); the metrics are
`manoeuvre_metrics`, with the slots' clutches named as the gearbox's (for 2->3 the gearbox's
CL2 sits in CL1's slot) and the event sequence measured from the run: which clutch breaks away
first, which one carries the slip control, and the order of the torque and inertia phases.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .._simulate import (
    Result,
    Scenario,
    downshift_coast_scenario,
    downshift_power_on_scenario,
    simulate,
    status_text,
    upshift_coast_scenario,
    upshift_power_on_scenario,
)
from ..components._engine import engine_torque
from ..components._shift_control import ClutchToClutchShift, LaunchControl, ShiftType
from ..dct._driveline import Driveline
from ..dct._gearbox import Gearbox
from ..dct._gearbox_shift import (
    GEARBOX_MARK,
    closed_loop_shift_parameters,
    gear_gap,
    rescaled_controller,
    rescaled_launch,
    skip_route,
    slot_clutches,
)
from ..dct._params import Params
from ..dct._powertrain import FROM_REST
from ..dct._six_speed import six_speed_gearbox, six_speed_parameters
from ..hybrid import NEVER, EventKind
from ._metrics import event_time, manoeuvre_metrics

# --- the scenarios ---------------------------------------------------------------------------
# A shift between two gears of the six-speed set (`dct._six_speed`) runs on the paper's 3/4
# slots (`dct._gearbox_shift.shift_slots`: the lower gear in CL1's place) under the paper
# manoeuvre's controller, rescaled to the gearbox's clutch, the engine torque at the start and
# the gear gap (`rescaled_controller`). Names: `six-speed-<type>-<off>-<on>` with <type>
# `downshift` (power-on), `coast-upshift`, `coast-downshift`, `skip` (a power-on downshift
# over more than one gear, across the shafts), and `six-speed-launch-1st[-half-throttle]`.

_GEARBOX_TEMPLATES = {
    ShiftType.POWER_ON_DOWNSHIFT: downshift_power_on_scenario,
    ShiftType.COAST_UPSHIFT: upshift_coast_scenario,
    ShiftType.COAST_DOWNSHIFT: downshift_coast_scenario,
    ShiftType.POWER_ON_UPSHIFT: upshift_power_on_scenario,
}


_engine_torque = jax.jit(engine_torque)
"""`engine_torque` compiled once: evaluated eagerly, its ~100 operations are compiled one by
one on first use (5 s on the 2-core machine against 0.3 s)."""


def shift_label(shift: ShiftType) -> str:
    """ "power-on downshift", "coast upshift", ...: the type's name in words."""
    return shift.name.lower().replace("power_on", "power-on").replace("_", " ")


def _gearbox_and_parameters(
    gb: Gearbox | None, base: Params | None, caller: str
) -> tuple[Gearbox, Params]:
    """(gearbox, parameters) of a manoeuvre's arguments `gb` (None: the six-speed set) and
    `base` (None: `six_speed_parameters` for the six-speed set); ValueError naming `caller`
    for another gearbox without its parameters (the six-speed set's would not fit it)."""
    gb = six_speed_gearbox() if gb is None else gb
    base = six_speed_parameters() if base is None and gb.name == "six-speed" else base
    if base is None:
        raise ValueError(f"{caller}: give the parameters (base) of a gearbox other than six-speed")
    return gb, base


def gearbox_shift(
    off: str,
    on: str,
    shift: ShiftType,
    engine_speed: float | None = None,
    t_end: float | None = None,
    gb: Gearbox | None = None,
    base: Params | None = None,
) -> tuple[Scenario, Params]:
    """(scenario, parameters) of the closed-loop shift `off` -> `on` of gearbox `gb` (None:
    the six-speed set, with `base` None its `six_speed_parameters`) of type `shift`: the
    paper manoeuvre's scenario of that type (`_GEARBOX_TEMPLATES`) from `engine_speed` (rad/s
    in `off`; None: the template's), its controller rescaled to the gearbox's clutch, to the
    engine torque at `engine_speed` against the template's (at the throttle with the
    intervention) and to the gear gap against the paper's 3/4 gap at the template's speed;
    `t_end` (s; None) the template's time after the shift's planned end added to the
    rescaled shift. ValueError for a pair the shift type does not fit (an upshift type on a
    downshift) and for a pair `shift_slots` refuses."""
    gb, base = _gearbox_and_parameters(gb, base, "gearbox_shift")
    if gb.gear(off).input_shaft == gb.gear(on).input_shaft:
        route = skip_route(gb, off, on)  # refuses a pair with no gear between
        raise ValueError(
            f"gearbox_shift {off}->{on}: both gears are on input shaft "
            f"{gb.gear(on).input_shaft}; shift through the other shaft's gear between them, "
            f"{' then '.join(f'{a}->{b}' for a, b in route)} (skip_route)"
        )
    upshift = float(gb.gear(on).ratio) < float(gb.gear(off).ratio)
    if upshift != shift.upshift:
        raise ValueError(
            f"gearbox_shift {off}->{on}: {'an up' if upshift else 'a down'}shift, not a "
            f"{shift_label(shift)}"
        )
    params = closed_loop_shift_parameters(gb, base, off, on)
    template = _GEARBOX_TEMPLATES[shift]()
    ctl = template.schedule
    w0 = float(template.engine_speed)
    w = w0 if engine_speed is None else float(engine_speed)
    d = Driveline()
    paper = (d.gamma1, d.gamma2) if shift.upshift else (d.gamma2, d.gamma1)  # (off, on)
    paper_gap = w0 * abs(float(paper[1]) / float(paper[0]) - 1.0)
    gap = float(gear_gap(gb, off, on, w))
    throttle = ctl.throttle + ctl.intervention
    torque = float(_engine_torque(params.engine, w, throttle))
    torque0 = float(_engine_torque(params.engine, w0, throttle))
    controller = rescaled_controller(ctl, params.clutch1, torque / torque0, gap / paper_gap)
    planned = float(ctl.t_start + ctl.torque_duration + ctl.inertia_duration)
    tail = template.t_end - planned
    if t_end is None:
        planned_new = float(controller.t_start + controller.torque_duration)
        t_end = np.ceil(10.0 * (planned_new + float(controller.inertia_duration) + tail)) / 10.0
    scenario = dataclasses.replace(
        template,
        name=f"{gb.name}{GEARBOX_MARK}{shift_label(shift)} {off}->{on}",
        engine_speed=w,
        t_end=float(t_end),
        schedule=controller,
    )
    return scenario, params


def gearbox_launch(
    throttle: float = 1.0, gb: Gearbox | None = None, base: Params | None = None
) -> tuple[Scenario, Params]:
    """(scenario, parameters) of the launch from rest in 1st of the six-speed set (or of `gb`
    with `base`: in its gear of the largest ratio, in the CL1 slot, the other shaft's first
    gear in the CL2 slot, open) under `LaunchControl` at `throttle` (1.0 or 0.5): the engine
    from 100 rad/s rises to 200 rad/s and holds while the launch clutch slips; the slip
    reduction starts at `LAUNCH_TIMES` (1.0 s, 1.3 s at half throttle) and lasts 0.6 s (an
    estimate, not tuned; the start times picked from starts at 0.6, 1.0 and 1.3 s), so
    that the clutch locks up with the engine above idle, and the run goes on in 1st past
    20 km/h. The launch clutch's levels and gains are the paper launch's, moved to the
    gearbox's clutch (`rescaled_launch`)."""
    if throttle not in (1.0, 0.5):
        raise ValueError(f"gearbox_launch: throttle must be 1.0 or 0.5, got {throttle!r}")
    gb, base = _gearbox_and_parameters(gb, base, "gearbox_launch")
    gears = sorted((g for g in gb.gears if not g.reverse), key=lambda g: -float(g.ratio))
    first, second = (
        gears[0].name,
        next(g.name for g in gears if g.input_shaft != gears[0].input_shaft),
    )
    params = closed_loop_shift_parameters(gb, base, first, second)
    t_slip, t_end = LAUNCH_TIMES[throttle]
    launch = rescaled_launch(
        LaunchControl(throttle=throttle, t_slip_reduction=t_slip, slip_reduction_time=0.6),
        params.clutch1,
    )
    scenario = Scenario(
        name=f"{gb.name}{GEARBOX_MARK}launch in {first}"
        + ("" if throttle == 1.0 else " (half throttle)"),
        state=FROM_REST,
        t_end=t_end,
        output_interval=5e-3,
        max_phases=128,
        engine_speed=100.0,
        schedule=launch,
    )
    return scenario, params


LAUNCH_TIMES = {1.0: (1.0, 3.5), 0.5: (1.3, 3.5)}
"""s: (start of the slip reduction, end of the run) of the launch in 1st at full and half
throttle (one horizon: one compiled function for both). Measured on the six-speed set: the
car is at 6.1 and 6.4 km/h when the slip reduction starts, the launch clutch locks up at 1.44
and 1.75 s, and 20 km/h is reached in 1st at 2.3 and 2.9 s."""

DOWNSHIFT_T_END = 2.0
"""s: the horizon of every power-on downshift of the six-speed set (one compiled function for
the five; 2->1, the largest gap, plans 1.6 s)."""


def _downshift(n: int):
    return lambda: gearbox_shift(
        str(n), str(n - 1), ShiftType.POWER_ON_DOWNSHIFT, t_end=DOWNSHIFT_T_END
    )


GEARBOX_SCENARIOS = {
    **{f"six-speed-downshift-{n}-{n - 1}": _downshift(n) for n in range(6, 1, -1)},
    "six-speed-coast-upshift-4-5": lambda: gearbox_shift("4", "5", ShiftType.COAST_UPSHIFT),
    "six-speed-coast-upshift-5-6": lambda: gearbox_shift("5", "6", ShiftType.COAST_UPSHIFT),
    "six-speed-coast-downshift-3-2": lambda: gearbox_shift("3", "2", ShiftType.COAST_DOWNSHIFT),
    "six-speed-coast-downshift-4-3": lambda: gearbox_shift("4", "3", ShiftType.COAST_DOWNSHIFT),
    "six-speed-skip-6-3": lambda: gearbox_shift(
        "6", "3", ShiftType.POWER_ON_DOWNSHIFT, t_end=DOWNSHIFT_T_END
    ),
    "six-speed-launch-1st": gearbox_launch,
    "six-speed-launch-1st-half-throttle": lambda: gearbox_launch(0.5),
}
"""The manoeuvres on the six-speed gearbox: name -> () -> (scenario, parameters) (see
`gearbox_shift` and `gearbox_launch`; `dctjax simulate --scenario NAME`, `dctjax manoeuvres`).
The coast shifts cover both shaft pairings each way (CL2 to CL1: 4->5 up, 4->3 down; CL1 to
CL2: 5->6 up, 3->2 down). A coast upshift 2->3 from the template's 150 rad/s is not among them:
the car is at 20 km/h in 2nd, the drag-limited inertia phase of the 52 rad/s gap lasts 4.7 s,
and the engine braking in 2nd slows the car so far meanwhile that the engine ends at 71 rad/s
in 3rd, below idle (measured)."""


TARGET_SPEED = 20.0 / 3.6
"""m/s: the speed a launch must reach (20 km/h)."""


def _first_event(result: Result, coupling: int, kind: int, after: float) -> float:
    return float(event_time(result, coupling, kind, after=after))


def phase_order(result: Result, scenario: Scenario) -> tuple[str, str]:
    """The order of the torque and inertia phases measured from the run: the torque phase is
    dated by the time the on-coming clutch first carries half the torque it carries 0.1-0.2 s
    after its lock-up, the inertia phase by the time its slip has covered half the gear gap;
    ("torque", "inertia") if the torque moved first. ("?", "?") if the clutch never locked."""
    st = scenario.schedule.shift_type
    ts = np.asarray(result.ts)
    t0 = float(scenario.schedule.t_start)
    t_lock = _first_event(result, st.on_coming, EventKind.LOCK, t0)
    after = (ts > t_lock + 0.1) & (ts < t_lock + 0.2)
    if not np.any(after):
        return ("?", "?")
    torque = np.abs(np.asarray(result.coupling_torques[:, st.on_coming]))
    slip = np.asarray(result.slip[:, st.on_coming])
    sel = ts >= t0
    gap0 = slip[np.searchsorted(ts, t0)]
    torque_half = ts[sel][np.argmax(torque[sel] >= 0.5 * np.mean(torque[after]))]
    speed_half = ts[sel][np.argmax(np.abs(slip[sel]) <= 0.5 * abs(gap0))]
    return ("torque", "inertia") if torque_half < speed_half else ("inertia", "torque")


def shift_metrics(
    result: Result, params: Params, scenario: Scenario, gb: Gearbox, off: str, on: str
) -> dict:
    """`manoeuvre_metrics` of the closed-loop shift `off` -> `on` of `gb`, with the gearbox's
    names: `clutch1_energy_J` and `clutch2_energy_J` those of the gearbox's CL1 and CL2,
    `slot_clutches` (the gearbox's clutches in the CL1 and CL2 slots, "CL2, CL1" for 2->3),
    `shift_type` (the type, the gears and the clutches), `shift`, `model`, `off_going_clutch`, `on_coming_clutch`, `controlled_clutch`
    (the one under slip control in the inertia phase), `first_slipping_clutch` (the first to
    break away after the start), `phase_order` measured ("torque, inertia" or "inertia,
    torque"), `planned_phase_order` (the shift type's), `engine_speed_at_lockup_radps` and
    `new_gear_engine_speed_radps` (the engine speed the new gear's ratio gives at the wheels'
    speed), rad/s, means over 0.05-0.25 s after the lock-up (NaN where the run has none)."""
    ctl: ClutchToClutchShift = scenario.schedule
    st = ctl.shift_type
    names = slot_clutches(gb, off, on)  # the gearbox's clutch in each slot
    m = manoeuvre_metrics(result, params, scenario)
    t0 = float(ctl.t_start)
    breaks = {c: _first_event(result, c, EventKind.BREAK, t0) for c in (0, 1)}
    first = min(breaks, key=breaks.get)
    ts = np.asarray(result.ts)
    lock = m["end_s"]
    if names == ("CL2", "CL1"):  # the energies by the gearbox's clutch names
        m["clutch1_energy_J"], m["clutch2_energy_J"] = m["clutch2_energy_J"], m["clutch1_energy_J"]
    m.update(
        slot_clutches=", ".join(names),
        shift_type=(
            f"{shift_label(st)} {off}->{on}: {st.phases[0]} phase, then {st.phases[1]}; slip "
            f"control on the {'on-coming' if st.torque_first else 'off-going'} "
            f"{names[st.controlled]}"
        ),
        manoeuvre=scenario.name,
        model=f"{gb.name} gearbox, gears {off}->{on} on the paper's 3/4 slots",
        shift=f"{off}-{on}",
        off_going_clutch=names[st.off_going],
        on_coming_clutch=names[st.on_coming],
        controlled_clutch=names[st.controlled],
        first_slipping_clutch=names[first] if breaks[first] < NEVER else "none",
        first_break_s=breaks[first] if breaks[first] < NEVER else float("nan"),
        phase_order=", ".join(phase_order(result, scenario)),
        planned_phase_order=", ".join(st.phases),
    )
    m["engine_speed_at_lockup_radps"] = m["new_gear_engine_speed_radps"] = float("nan")
    window = (ts >= lock + 0.05) & (ts <= lock + 0.25) & np.isfinite(np.asarray(result.kinetic))
    if np.isfinite(lock) and np.any(window):
        # Means over 0.05-0.25 s after the lock-up (past its pressure ramp, about a period of
        # the post-shift shuffle, in which the engine swings about the wheels' speed).
        wheel = 0.5 * (np.asarray(result.speed("theta13")) + np.asarray(result.speed("theta15")))
        g = gb.gear(on)
        ratio = float(g.ratio) * float(gb.output_shafts[g.output_shaft - 1].final_drive_ratio)
        engine = np.asarray(result.speed("theta1"))
        m["engine_speed_at_lockup_radps"] = float(np.mean(engine[window]))
        m["new_gear_engine_speed_radps"] = float(np.mean(wheel[window])) * ratio
    return m


def simulate_shift(
    off: str,
    on: str,
    shift: ShiftType,
    engine_speed: float | None = None,
    t_end: float | None = None,
    gb: Gearbox | None = None,
    base: Params | None = None,
    check: bool = True,
) -> tuple[Result, Params, Scenario, dict]:
    """Run the closed-loop shift `off` -> `on` of type `shift` (`gearbox_shift`;
    None: the six-speed set) and return (result, slot parameters, scenario, `shift_metrics`)."""
    gb, base = _gearbox_and_parameters(gb, base, "simulate_shift")
    scenario, params = gearbox_shift(off, on, shift, engine_speed, t_end, gb, base)
    result = simulate(scenario, params, check=check)
    m = shift_metrics(result, params, scenario, gb, off, on)
    m["status"] = status_text(result)
    return result, params, scenario, m


def simulate_skip(
    off: str,
    on: str,
    shift: ShiftType = ShiftType.POWER_ON_DOWNSHIFT,
    engine_speed: float | None = None,
    t_end: float | None = None,
    gb: Gearbox | None = None,
    base: Params | None = None,
) -> list[tuple[Result, Params, Scenario, dict]]:
    """A skip shift `off` -> `on` along `skip_route`: one shift across the shafts (6->3), or
    two through the gear between them on the other shaft (5->3 as 5->4, 4->3). The second
    shift starts as a steady drive in the intermediate gear at the engine speed the first
    one's new gear gives at its end (the run's last point): the post-shift shuffle of the
    first is not carried over, so the pair is a sequence of two shifts, not one continuous
    run. Raises `ValueError` (before any solve) for a pair with no route."""
    gb, base = _gearbox_and_parameters(gb, base, "simulate_skip")
    route = skip_route(gb, off, on)
    for a, b in route:  # every step refused or accepted before the first solve
        gearbox_shift(a, b, shift, engine_speed, t_end, gb, base)
    runs = []
    speed = engine_speed
    for a, b in route:
        run = simulate_shift(a, b, shift, speed, t_end, gb, base)
        runs.append(run)
        r = run[0]
        last = int(np.flatnonzero(np.isfinite(np.asarray(r.kinetic)))[-1])
        wheel = 0.5 * (float(r.speed("theta13")[last]) + float(r.speed("theta15")[last]))
        g = gb.gear(b)
        speed = (
            wheel * float(g.ratio) * float(gb.output_shafts[g.output_shaft - 1].final_drive_ratio)
        )
    return runs


def launch_metrics(result: Result, params: Params, scenario: Scenario, gb: Gearbox) -> dict:
    """`manoeuvre_metrics` of a launch from rest on `gb` with `time_to_20kmh_s` (NaN if not
    reached), `launch_clutch` (the gearbox's name of the clutch that launches) and the model
    named."""
    m = manoeuvre_metrics(result, params, scenario)
    speed = np.asarray(
        params.vehicle.wheel_radius * 0.5 * (result.speed("theta13") + result.speed("theta15"))
    )
    ts = np.asarray(result.ts)
    reached = np.flatnonzero(speed >= TARGET_SPEED)
    gear = max((g for g in gb.gears if not g.reverse), key=lambda g: float(g.ratio))
    m.update(
        manoeuvre=scenario.name,
        model=f"{gb.name} gearbox, launch in {gear.name} (on the paper's CL1 slot)",
        launch_clutch=f"CL{gear.input_shaft}",
        time_to_20kmh_s=float(ts[reached[0]]) if reached.size else float("nan"),
        launch_clutch_energy_J=m["clutch1_energy_J"],
    )
    return m


def simulate_launch(
    throttle: float = 1.0, gb: Gearbox | None = None, base: Params | None = None
) -> tuple[Result, Params, Scenario, dict]:
    """Run the launch from rest in 1st (`gearbox_launch`) and return (result, slot
    parameters, scenario, `launch_metrics`)."""
    gb, base = _gearbox_and_parameters(gb, base, "simulate_launch")
    scenario, params = gearbox_launch(throttle, gb, base)
    result = simulate(scenario, params, check=False)
    m = launch_metrics(result, params, scenario, gb)
    m["status"] = status_text(result)
    return result, params, scenario, m


def gearbox_manoeuvre_metrics(result: Result, params: Params, scenario: Scenario) -> dict:
    """The metrics of a run of one of `GEARBOX_SCENARIOS` on the six-speed set:
    `shift_metrics` for a shift (the gears read from the scenario's name, `... off->on`),
    `launch_metrics` for a launch."""
    gb = six_speed_gearbox()
    if isinstance(scenario.schedule, ClutchToClutchShift):
        off, on = scenario.name.rsplit(" ", 1)[1].split("->")
        return shift_metrics(result, params, scenario, gb, off, on)
    return launch_metrics(result, params, scenario, gb)
