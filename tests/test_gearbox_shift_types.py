"""Every shift type on the six-speed gearbox under closed-loop control: the five power-on
downshifts, coast up- and downshifts for both shaft pairings, skip shifts across the shafts and
through the gear between them on one shaft, and the launch from rest in 1st. Each checks its
event sequence (which clutch breaks away first, which one carries the slip control, the order
of the phases) with the gearbox's clutch names, the new gear's speed after the lock-up and the
energy account; the cheap tests check the calibration's rescaling and the refusals."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from dctjax._cli import main
from dctjax.analysis._gearbox_manoeuvres import (
    GEARBOX_SCENARIOS,
    gearbox_launch,
    gearbox_shift,
    shift_label,
    simulate_launch,
    simulate_shift,
    simulate_skip,
)
from dctjax.components._clutch import WetClutch, dynamic_torque
from dctjax.components._shift_control import ClutchToClutchShift, LaunchControl, ShiftType
from dctjax.dct._gearbox_network import paper_gearbox
from dctjax.dct._gearbox_shift import (
    rescaled_controller,
    rescaled_launch,
    shift_slots,
    skip_route,
    slot_clutches,
)
from dctjax.dct._six_speed import six_speed_gearbox, six_speed_parameters

IDLE = 80.0  # rad/s, parameters.md s.2: the engine's idle, below which it counts as stalled
GB = six_speed_gearbox()
DOWN, COAST_UP, COAST_DOWN = (
    ShiftType.POWER_ON_DOWNSHIFT,
    ShiftType.COAST_UPSHIFT,
    ShiftType.COAST_DOWNSHIFT,
)

# --- cheap: slots, rescaling, routes, refusals ---------------------------------------------


def test_the_lower_gear_takes_the_third_gear_slot_whatever_its_shaft():
    assert shift_slots(GB, "4", "3") == ("3", "4")
    assert shift_slots(GB, "2", "3") == ("2", "3")
    assert slot_clutches(GB, "2", "3") == ("CL2", "CL1")  # the gearbox's CL2 in CL1's slot
    assert slot_clutches(GB, "6", "3") == ("CL1", "CL2")


def test_rescaled_controller_keeps_the_clutch_torques_gains_and_slip_rate():
    clutch = six_speed_parameters().clutch1
    paper = ClutchToClutchShift(inertia_pressure=4.5, oc_torque_pressure=5.0)
    moved = rescaled_controller(paper, clutch, torque_scale=0.8, gap_scale=1.5)
    ref = WetClutch()
    for name in ("inertia_pressure", "oc_torque_pressure"):
        assert float(dynamic_torque(clutch, getattr(moved, name))) == pytest.approx(
            0.8 * float(dynamic_torque(ref, getattr(paper, name))), rel=1e-9
        )
    # One bar of the paper's clutch is as much torque as `ratio` bar of the gearbox's.
    ratio = float(dynamic_torque(ref, 4.17) - dynamic_torque(ref, 3.17)) / float(
        dynamic_torque(clutch, 4.17) - dynamic_torque(clutch, 3.17)
    )
    for name in ("kp", "ki", "acceleration_feedforward"):
        assert float(getattr(moved, name)) == pytest.approx(
            float(getattr(paper, name)) * ratio, rel=1e-9
        )
    assert float(moved.inertia_duration) == pytest.approx(1.5 * float(paper.inertia_duration))
    launch = rescaled_launch(LaunchControl(), clutch)
    assert float(dynamic_torque(clutch, launch.feedforward_pressure)) == pytest.approx(
        float(dynamic_torque(ref, LaunchControl().feedforward_pressure)), rel=1e-9
    )


def test_skip_routes():
    assert skip_route(GB, "6", "3") == (("6", "3"),)  # across the shafts: one shift
    assert skip_route(GB, "4", "1") == (("4", "1"),)
    assert skip_route(GB, "5", "3") == (("5", "4"), ("4", "3"))  # one shaft: through 4th
    assert skip_route(GB, "3", "5") == (("3", "4"), ("4", "5"))
    assert skip_route(GB, "6", "2") == (("6", "3"), ("3", "2"))  # the gear nearest the target


def test_a_same_shaft_skip_with_no_gear_between_is_refused():
    no_fourth = dataclasses.replace(GB, gears=tuple(g for g in GB.gears if g.name != "4"))
    with pytest.raises(ValueError, match="no gear of input shaft 2 has a ratio between"):
        skip_route(no_fourth, "5", "3")
    with pytest.raises(ValueError, match="already engaged"):
        skip_route(GB, "3", "3")


def test_a_pair_on_one_output_shaft_is_refused_with_its_reason():
    """The projection has one output shaft per input shaft (Figure 1): in a layout where 1st
    and 3rd (sleeve S13) drive output shaft 2, as 4th does, 4->3 (and a skip route through
    it) is refused, naming the shaft; the six-speed layout has no such pair."""
    gears = tuple(
        dataclasses.replace(g, output_shaft=2) if g.name in ("1", "3") else g for g in GB.gears
    )
    shared = dataclasses.replace(GB, gears=gears)
    with pytest.raises(ValueError, match="both gears drive output shaft 2"):
        shift_slots(shared, "4", "3")
    with pytest.raises(ValueError, match="both gears drive output shaft 2"):
        skip_route(shared, "5", "3")
    for a in GB.gears:
        for b in GB.gears:
            if a.input_shaft != b.input_shaft:
                assert skip_route(GB, a.name, b.name) == ((a.name, b.name),)


def test_a_shift_that_does_not_fit_is_refused_before_any_solve():
    with pytest.raises(ValueError, match="both gears are on input shaft 1.*5->4 then 4->3"):
        gearbox_shift("5", "3", DOWN)
    with pytest.raises(ValueError, match="an upshift, not a power-on downshift"):
        gearbox_shift("3", "4", DOWN)
    with pytest.raises(ValueError, match="gear: allowed names"):
        gearbox_shift("7", "6", DOWN)


def test_a_gearbox_other_than_the_six_speed_set_needs_its_parameters():
    # The six-speed set's parameters do not fit another gearbox: every manoeuvre refuses them.
    with pytest.raises(ValueError, match="gearbox_shift: give the parameters"):
        gearbox_shift("3", "4", ShiftType.POWER_ON_UPSHIFT, gb=paper_gearbox())
    with pytest.raises(ValueError, match="gearbox_launch: give the parameters"):
        gearbox_launch(gb=paper_gearbox())
    with pytest.raises(ValueError, match="simulate_launch: give the parameters"):
        simulate_launch(gb=paper_gearbox())


CHEAP = ("downshift-2-1", "downshift-4-3", "downshift-6-5", "coast-upshift-4-5", "launch-1st")


@pytest.fixture(scope="module")
def scenarios():
    """A few of the gearbox scenarios (each ~0.1 s to build; the slow tests run them all)."""
    return {f"six-speed-{n}": GEARBOX_SCENARIOS[f"six-speed-{n}"]() for n in CHEAP}


def test_gearbox_scenarios_build_with_the_six_speed_clutch(scenarios):
    assert set(GEARBOX_SCENARIOS) >= set(scenarios)
    for name, (scenario, params) in scenarios.items():
        assert name.startswith("six-speed-") and scenario.name.startswith("six-speed gearbox: ")
        assert float(params.clutch1.mu_dynamic) == 0.30  # the six-speed clutch


def test_a_downshift_inertia_phase_lasts_as_the_gear_gap_asks(scenarios):
    """At the template's engine speed and throttle the engine torque is the same for every
    gear, so the levels are the same; the inertia phase scales with the gear gap: 2->1 (ratio
    step 1.73) longer than 4->3 (1.39) longer than 6->5 (1.11)."""
    sc = {n: scenarios[f"six-speed-downshift-{n}-{n - 1}"][0].schedule for n in (2, 4, 6)}
    assert float(sc[2].inertia_pressure) == pytest.approx(float(sc[6].inertia_pressure))
    d = [float(sc[n].inertia_duration) for n in (2, 4, 6)]
    assert d[0] > d[1] > d[2]
    gaps = [200.0 * (3.78 / 2.18 - 1), 200.0 * (1.43 / 1.03 - 1), 200.0 * (0.935 / 0.84 - 1)]
    np.testing.assert_allclose(np.array(d) / d[1], np.array(gaps) / gaps[1], rtol=1e-9)
    # The paper's 4->3 at 200 rad/s (gap 68.5 rad/s) takes 0.7 s: the same rate here.
    paper_gap = 200.0 * (1.45 / 1.08 - 1)
    assert d[1] == pytest.approx(0.7 * gaps[1] / paper_gap, rel=1e-9)


def test_the_cli_refuses_a_parameter_set_for_a_gearbox_scenario(tmp_path, capsys):
    """A gearbox scenario runs on its shift's parameters: --params is refused (exit 2, one
    line, nothing written); an unknown scenario's message lists the gearbox's names too; the
    manoeuvres job knows them under --only."""
    out = tmp_path / "o"
    argv = ["simulate", "--scenario", "six-speed-downshift-4-3", "--params", "default"]
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--params" in err[0] and "six-speed" in err[0]
    assert main(["simulate", "--scenario", "six-speed-downshift-7-6", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "six-speed-launch-1st" in err and "downshift-power-on" in err
    assert main(["manoeuvres", "--out", str(out), "--only", "six-speed-downshift-1-0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "six-speed-downshift-2-1" in err
    assert not out.exists()


# --- slow: the runs --------------------------------------------------------------------------


def _check_shift(run, off, on, shift):
    result, params, scenario, m = run
    print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in m.items()})
    assert m["status"] == "ok"
    assert m["shift_type"].startswith(f"{shift_label(shift)} {off}->{on}: ")
    g_off, g_on = GB.gear(off), GB.gear(on)
    off_clutch, on_clutch = f"CL{g_off.input_shaft}", f"CL{g_on.input_shaft}"
    assert (m["off_going_clutch"], m["on_coming_clutch"]) == (off_clutch, on_clutch)
    # The off-going clutch is the first to break away; the on-coming one locks after it.
    assert m["first_slipping_clutch"] == off_clutch
    assert float(scenario.schedule.t_start) < m["first_break_s"] < m["end_s"] < scenario.t_end
    # Which clutch is under slip control, and the phases in the type's order, measured.
    controlled = off_clutch if not shift.torque_first else on_clutch
    assert m["controlled_clutch"] == controlled
    assert m["phase_order"] == m["planned_phase_order"] == ", ".join(shift.phases)
    # After the lock-up the engine turns at the new gear's speed; it never stalls.
    assert m["engine_speed_at_lockup_radps"] == pytest.approx(
        m["new_gear_engine_speed_radps"], rel=1e-2
    )
    assert m["engine_speed_min_radps"] > IDLE
    assert np.isfinite(m["shift_duration_s"]) and m["clutch1_energy_J"] + m["clutch2_energy_J"] > 0
    # The energy account closes along the whole run.
    assert m["energy_residual_rel"] < 1e-6
    work = m["engine_work_J"]
    assert np.nanmax(np.abs(np.asarray(result.energy_residual))) < 1e-6 * abs(work)


# ~55 s for the first (the compile), ~1 s each after it.
@pytest.mark.slow
@pytest.mark.parametrize("n", range(6, 1, -1))
def test_every_power_on_downshift(n):
    off, on = str(n), str(n - 1)
    run = simulate_shift(off, on, DOWN, t_end=2.0)
    _check_shift(run, off, on, DOWN)
    m = run[3]
    # A downshift: the engine speed rises to the lower gear's.
    assert m["engine_speed_at_lockup_radps"] > 1.05 * float(run[2].engine_speed)


# One compile per horizon (2.2, 2.3, 1.3 and 1.1 s of run), ~1 min each on the 2-core machine.
@pytest.mark.slow
@pytest.mark.parametrize(
    "off,on,shift",
    [("4", "5", COAST_UP), ("5", "6", COAST_UP), ("3", "2", COAST_DOWN), ("4", "3", COAST_DOWN)],
)
def test_coast_shifts_for_both_shaft_pairings(off, on, shift):
    """Coast up- and downshifts from CL2 to CL1 (4->5, 4->3) and from CL1 to CL2 (5->6,
    3->2): each coast shift's sequence, with the engine's drag carrying the coast upshift's
    inertia phase."""
    run = simulate_shift(off, on, shift)
    _check_shift(run, off, on, shift)
    assert run[3]["torque_before_Nm"] < 0.0  # coasting: the engine drags the car


@pytest.mark.slow
def test_skip_shift_across_the_shafts_is_one_shift():
    """6->3 (a kick-down over two gears, CL2 to CL1) as one power-on downshift."""
    run = simulate_shift("6", "3", DOWN, t_end=2.0)
    _check_shift(run, "6", "3", DOWN)
    assert run[3]["engine_speed_at_lockup_radps"] > 1.6 * float(run[2].engine_speed)


@pytest.mark.slow
def test_skip_shift_on_one_shaft_goes_through_the_gear_between():
    """5->3 (both on CL1's shaft) as 5->4 and 4->3: each a complete power-on downshift, the
    second from the speed the first left the engine at, ending at 3rd gear's speed."""
    runs = simulate_skip("5", "3", DOWN, t_end=2.0)
    assert [r[3]["shift"] for r in runs] == ["5-4", "4-3"]
    for (off, on), run in zip((("5", "4"), ("4", "3")), runs, strict=True):
        _check_shift(run, off, on, DOWN)
    first, second = runs[0][3], runs[1][3]
    assert float(runs[1][2].engine_speed) > first["engine_speed_at_lockup_radps"] * 0.98
    assert second["engine_speed_at_lockup_radps"] > float(runs[0][2].engine_speed) * 1.4


@pytest.mark.slow
@pytest.mark.parametrize("throttle", [1.0, 0.5])
def test_launch_in_first_reaches_20_kmh(throttle):
    """Launch from rest in 1st: the launch clutch (the gearbox's CL1) locks up, 20 km/h is
    reached without the engine falling to idle; clutch energy and time reported."""
    result, params, scenario, m = simulate_launch(throttle)
    print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in m.items()})
    print(
        f"launch in 1st at {throttle:.0%}: 20 km/h at {m['time_to_20kmh_s']:.3f} s, lock-up "
        f"{m['end_s']:.3f} s, clutch energy {m['launch_clutch_energy_J']:.0f} J"
    )
    assert m["status"] == "ok" and m["launch_clutch"] == "CL1"
    assert np.isfinite(m["end_s"]) and m["time_to_20kmh_s"] < scenario.t_end
    assert m["engine_speed_min_radps"] > IDLE
    # The other clutch stays open: only its drag (C2) dissipates, ~1e-23 J.
    assert m["launch_clutch_energy_J"] > 0 and m["clutch2_energy_J"] < 1e-9
    assert m["energy_residual_rel"] < 1e-6


@pytest.mark.slow
def test_the_cli_runs_a_gearbox_scenario_and_the_manoeuvres_job(tmp_path):
    """`dctjax simulate --scenario six-speed-downshift-4-3` and `dctjax manoeuvres --gearbox
    --only ...` (the compile of the downshift tests): metrics with the gearbox's names, the
    table and a figure."""
    out = tmp_path / "s"
    assert main(["simulate", "--scenario", "six-speed-downshift-4-3", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["model"] == "six-speed gearbox on the paper's 3/4 slots"
    assert m["energy_residual_rel"] < 1e-6
    job = tmp_path / "m"
    argv = ["manoeuvres", "--gearbox", "--out", str(job), "--only", "six-speed-downshift-4-3"]
    assert main(argv) == 0
    record = json.loads((job / "metrics.json").read_text())["six-speed-downshift-4-3"]
    assert record["first_slipping_clutch"] == record["controlled_clutch"] == "CL2"
    assert record["phase_order"] == "inertia, torque"
    assert "| six-speed-downshift-4-3 |" in (job / "metrics.md").read_text()
    assert (job / "six-speed-downshift-4-3.png").stat().st_size > 10_000
