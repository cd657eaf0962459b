"""The modes of a gearbox in any engaged configuration, and single upshifts n -> n+1: the synchroniser pre-selects the new gear on the idle
shaft, then the Figure 5 clutch swap hands the drive over (`dct._gearbox_shift`), with each
shift's stages, torque and inertia phases and energy account (`_metrics.scenario_metrics`)."""

from __future__ import annotations

import dataclasses

import numpy as np

from .._simulate import PITCH, Result, Scenario, simulate
from ..components._control import ShiftSchedule
from ..dct._gearbox import Gearbox
from ..dct._gearbox_network import gearbox_network, locked_couplings
from ..dct._gearbox_shift import rescaled_schedule, shift_parameters
from ..dct._params import Params
from ..hybrid import SolverConfig
from ._metrics import scenario_metrics
from ._modes import network_damping_ratios, network_modes

UPSHIFT_TIMES: dict[str, float] = {
    "t_sync": 0.05,
    "t_prep": 0.50,
    "t_fill": 0.55,
    "t_torque": 0.65,
}
"""s: the paper's Figure 5 timeline (synchroniser from 0.7 s, preparation 0.95 s, fill 1.0 s,
torque phase 1.1 s) moved 0.45 s earlier, with the synchroniser 0.2 s earlier still: the 0.45 s
from the solenoid to the preparation hold the 1-2 pre-selection, the longest (measured 0.43 s:
the idle CL2 line, with all three even gears, turns ~100 rad/s above 2nd's speed, twice the
paper's 3-4 difference, and its speed synchronisation takes 0.27 s)."""

UPSHIFT_END = 1.45
"""s: end of an upshift run; the 1-2 inertia phase (the largest ratio step, 0.35 s) locks up
near 1.05 s, so 0.4 s of the post-shift shuffle are seen."""


def upshift_scenario(
    clutch, engine_speed: float = 300.0, alignment: float = 0.125 * PITCH
) -> Scenario:
    """The upshift scenario: State 1 (the old gear driving, the new one's sleeve in neutral)
    from `engine_speed` (rad/s) at the schedule's 20 % throttle, the `UPSHIFT_TIMES` timeline
    with the on-coming clutch's levels moved to the torques they give the paper's clutch
    (`rescaled_schedule`, `clutch` the gearbox's `WetClutch`); `alignment` (rad) the chamfer
    alignment (the paper's baseline's positive flank)."""
    schedule = rescaled_schedule(ShiftSchedule(**UPSHIFT_TIMES), clutch)
    return Scenario(
        name="upshift",
        state=1,
        t_end=UPSHIFT_END,
        output_interval=5e-4,
        max_phases=192,
        engine_speed=engine_speed,
        chamfer_alignment=alignment,
        schedule=schedule,
    )


def simulate_upshift(
    gb: Gearbox,
    params: Params,
    off: str,
    on: str,
    scenario: Scenario | None = None,
    config: SolverConfig | None = None,
    check: bool = True,
) -> tuple[Result, Params, Scenario]:
    """Simulate the upshift `off` -> `on` of `gb` with the engine, vehicle and clutches of
    `params`; `scenario` None: `upshift_scenario(params.clutch2)`. Returns the result, the
    shift's parameters (`shift_parameters`) and the scenario, as `upshift_metrics` takes them.
    All shifts of a gearbox share one compiled function."""
    p = shift_parameters(gb, params, off, on)
    s = upshift_scenario(params.clutch2) if scenario is None else scenario
    return simulate(s, p, config=config, check=check), p, s


def upshift_metrics(result: Result, params: Params, scenario: Scenario, off: str, on: str):
    """`scenario_metrics` of an upshift (torque and inertia phases, synchroniser stages and
    outcome, jerk, torque hole, clutch energies, energy account), with `shift` = "off-on".
    The keys written for the paper's 3-4 shift keep their names: CL2 is the on-coming clutch,
    `engine_speed_4th_ratio_radps` the engine speed the new gear's ratio gives."""
    m = scenario_metrics(result, params, dataclasses.replace(scenario, name=f"upshift {off}-{on}"))
    m["shift"] = f"{off}-{on}"
    m["new_gear_engine_speed_radps"] = m.pop("engine_speed_4th_ratio_radps", float("nan"))
    return {k: (float(v) if isinstance(v, np.floating) else v) for k, v in m.items()}


def gearbox_modes(gb: Gearbox, clutches: tuple[str, ...], engaged: tuple[str, ...]):
    """Modes of gearbox `gb` with the clutches `clutches` locked and the gears `engaged`
    engaged (after the interlock check, `Gearbox.check_engagement`): `(frequencies_hz (dof,),
    damping_ratios (dof,), dof)`, ascending, rigid-body modes at 0 Hz with damping NaN."""
    net = gearbox_network(gb)
    locked = locked_couplings(gb, clutches, engaged)
    freq, _, _ = network_modes(net, locked)
    return np.asarray(freq), network_damping_ratios(net, locked), net.size - len(locked)
