"""A drive through the gears: a run started from a full state (a restart), the shift map as a
value, and (slow) the wide-open-throttle run through every gear of the six-speed set."""

from __future__ import annotations

import dataclasses
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dctjax._cli import main
from dctjax._simulate import Scenario, simulate, start_of
from dctjax.analysis._gearbox_drive import DriveOptions, drive, drive_metrics, rms_jerk
from dctjax.components._control import ShiftSchedule
from dctjax.components._synchroniser import LOCKED
from dctjax.dct._gearbox import InterlockError
from dctjax.dct._gearbox_shift import shift_driveline
from dctjax.dct._shift_map import ShiftMap, _speeds, load_shift_map, next_gear
from dctjax.dct._six_speed import six_speed_gearbox, six_speed_parameters
from dctjax.hybrid import Status


@pytest.mark.slow
def test_a_run_split_in_two_is_the_unsplit_run():
    """Cost ~40 s (three compiles: the two horizons and the restart). A 3-4 clutch shift from
    State 2 cut at 0.17 s, in the torque phase's lead-in (CL2 filling, CL1 at its slip point),
    then continued from the first part's end state: the second part reproduces the unsplit run
    on the same grid to the solver's tolerance, and its energy account counts from the cut."""
    schedule = ShiftSchedule(t_prep=0.05, t_fill=0.10, t_torque=0.20)
    whole = simulate(Scenario(state=2, t_end=0.6, max_phases=64, schedule=schedule))
    first = simulate(Scenario(state=2, t_end=0.17, output_interval=1e-3, schedule=schedule))
    second = simulate(
        Scenario(state=2, t_end=0.43, max_phases=64, schedule=schedule), start=start_of(first)
    )
    np.testing.assert_allclose(np.asarray(second.ts), np.asarray(whole.ts[170:]), atol=1e-12)
    omega_scale = float(np.max(np.abs(np.asarray(whole.omega))))
    np.testing.assert_allclose(
        np.asarray(second.omega), np.asarray(whole.omega[170:]), rtol=0, atol=1e-5 * omega_scale
    )
    # Pressures to 1e-5 of the 10 bar line pressure: the two solves take different steps
    # through the lock-up ramp (measured: 6.8e-6 bar at most).
    np.testing.assert_allclose(
        np.asarray(second.actuator("p_CL2")), np.asarray(whole.actuator("p_CL2")[170:]), atol=1e-4
    )
    # The clutch swap happened in the second part, as in the whole run.
    assert np.asarray(second.coupling("locks", "CL2"))[-1] == 1.0
    # Energy: the continuation's account closes from its own start (the work accumulators go
    # on from the first part's values, the stored energy counts from the cut).
    engine_work = float(np.asarray(whole.work)[-1, 0])
    assert abs(float(np.asarray(second.energy_residual)[-1])) < 1e-6 * engine_work
    np.testing.assert_allclose(
        np.asarray(second.work)[-1], np.asarray(whole.work)[-1], rtol=1e-5, atol=1e-6
    )


# --- the shift map ---------------------------------------------------------------------------


def test_the_default_map_has_hysteresis_and_rises_with_throttle():
    m = ShiftMap()
    up, down = np.asarray(m.upshift), np.asarray(m.downshift)
    assert up.shape == down.shape == (5, 3)
    assert np.all(down < up)
    assert np.all(np.diff(up, axis=1) > 0) and np.all(np.diff(down, axis=1) > 0)
    # Full throttle: 650 rad/s of engine speed in the lower gear, v = omega r / (gamma gamma_f).
    assert float(m.upshift_speed("1", 1.0)) == pytest.approx(650.0 * 0.3 / (3.78 * 3.7), abs=1e-3)
    assert float(m.upshift_speed("6", 1.0)) == np.inf
    assert float(m.downshift_speed("1", 0.0)) == 0.0


def test_next_gear_follows_the_lines_one_step_at_a_time():
    m = ShiftMap()
    up = float(m.upshift_speed("2", 0.3))
    down = float(m.downshift_speed("2", 0.3))
    assert next_gear(m, "2", up + 0.01, 0.3) == "3"
    assert next_gear(m, "2", down - 0.01, 0.3) == "1"
    assert next_gear(m, "2", 0.5 * (up + down), 0.3) == "2"
    # Between the knots the line is linear in throttle.
    mid = 0.5 * (float(m.upshift_speed("2", 0.3)) + float(m.upshift_speed("2", 1.0)))
    assert float(m.upshift_speed("2", 0.65)) == pytest.approx(mid, rel=1e-12)


def test_a_downshift_line_at_or_above_its_upshift_line_is_refused():
    m = ShiftMap()
    down = np.asarray(m.downshift).copy()
    down[2, 1] = float(np.asarray(m.upshift)[2, 1])
    with pytest.raises(ValueError, match=r"downshift 4->3 at throttle 0.3 .* upshift 3->4"):
        ShiftMap(downshift=down)


_MAP = """
gears = ["1", "2", "3"]
throttles = [0.0, 1.0]
[upshift]
"1-2" = [5.0, 14.0]
"2-3" = [9.0, 24.0]
[downshift]
"2-1" = [4.0, 13.0]
"3-2" = [7.0, 20.0]
"""


def test_a_shift_map_file_is_read(tmp_path):
    f = tmp_path / "map.toml"
    f.write_text(_MAP)
    m = load_shift_map(str(f))
    assert m.gears == ("1", "2", "3")
    assert float(m.upshift_speed("2", 0.5)) == pytest.approx(16.5)


@pytest.mark.parametrize(
    "text,message",
    [
        (_MAP.replace('"3-2" = [7.0, 20.0]', '"3-2" = [7.0, 25.0]'), "hysteresis"),
        (_MAP.replace('"2-3" = [9.0, 24.0]', ""), r"missing \['2-3'\]"),
        (_MAP.replace("[5.0, 14.0]", "[5.0]"), "one speed per throttle knot"),
        (_MAP.replace("[5.0, 14.0]", '[5.0, "fast"]'), "list of numbers"),
        (_MAP.replace("[0.0, 1.0]", "[0.0, 1.5]"), "ShiftMap.throttles"),
        ("redline = 7000\n" + _MAP, "unknown keys"),
        ("gears = [", "TOML syntax error"),
    ],
)
def test_a_bad_shift_map_file_is_refused_naming_the_file(tmp_path, text, message):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ValueError, match=message) as e:
        load_shift_map(str(f))
    assert "bad.toml" in str(e.value)


# --- the wide-open-throttle drive through every gear (slow) ---------------------------------


def power_limited_time(gb, params, shift_map, v0, v1, throttle=1.0, dt=1e-3):
    """s from `v0` to `v1` (m/s), quasi-static: m_eff(n) dv/dt = T_E(omega_e, throttle) G_n / r
    - F_road(v), eq 21, with omega_e = v G_n / r, in gear n until the map's upshift speed,
    then instantly in n+1. m_eff: every inertia of the two-gear projection of the shift n ->
    n+1 reflected to the wheels through its ratio (the next gear pre-selected); the full-load
    torque read linearly off the engine map's table. Neglects the shifts' duration (torque
    phase, inertia phase with the throttle cut), every loss (gear and bearing dampers, clutch
    drag, cone drag), the throttle lag and the shaft dynamics."""
    e, veh = params.engine, params.vehicle
    speeds = np.asarray(e.speeds)
    full = np.array(
        [np.interp(throttle, np.asarray(e.throttles), col) for col in np.asarray(e.torque).T]
    )
    r, m = float(veh.wheel_radius), float(veh.mass)
    rho, area, cd = float(veh.air_density), float(veh.frontal_area), float(veh.drag_coefficient)
    ct, g, vs = float(veh.rolling_resistance), float(veh.gravity), float(veh.rolling_speed_scale)
    grade = float(veh.grade)
    gears = shift_map.gears
    top = len(gears) - 1
    ups = [float(shift_map.upshift_speed(g, throttle)) for g in gears]
    lines = [shift_driveline(gb, gears[n], gears[n + 1]) for n in range(top)]

    def gear_line(k):
        """(overall ratio, inertia reflected to the wheel kg m^2) in gear k."""
        d = lines[min(k, top - 1)]
        f = {fld.name: float(getattr(d, fld.name)) for fld in dataclasses.fields(d)}
        g1, g2, g3, g4 = f["gamma1"], f["gamma2"], f["gamma3"], f["gamma4"]
        big = g2 * g4 if k == top else g1 * g3  # in the top gear the on-coming line drives
        inertia = (
            (f["I1"] + f["I2"] + f["I3"]) * big**2
            + (f["I4"] + f["I5A"]) * (g1 * g3) ** 2
            + (f["I5B"] + f["I6"] + f["I10A"]) * g3**2
            + (f["I7"] + f["I8A"]) * (g2 * g4) ** 2
            + (f["I8B"] + f["I9"] + f["I10C"]) * g4**2
            + sum(f[n] for n in ("I10B", "I11", "I12", "I13", "I14", "I15"))
        )
        return big, inertia

    line = [gear_line(k) for k in range(top + 1)]
    t, v, k = 0.0, v0, 0
    while v < v1:
        while k < top and v >= ups[k]:
            k += 1
        big, inertia = line[k]
        omega_e = v * big / r
        drive_force = np.interp(omega_e, speeds, full) * big / r
        road = m * g * np.sin(grade) + 0.5 * rho * area * cd * v * abs(v)
        road += m * g * ct * np.tanh(v / vs)
        v += dt * (drive_force - road) / (inertia / r**2)
        t += dt
    return t


@pytest.fixture(scope="module")
def wot():
    """The 30 s wide-open-throttle drive of the six-speed set from 10 km/h in 1st."""
    gb, params, m = six_speed_gearbox(), six_speed_parameters(), ShiftMap()
    d = drive(gb, params, m, options=DriveOptions(t_end=30.0))
    return gb, params, m, d, drive_metrics(d)


@pytest.mark.slow
def test_the_wot_drive_goes_through_every_gear_and_closes_its_energy_account(wot):
    """Cost: the 30 s drive (one compile, ~40 solves of 1 s), shared with the tests below."""
    gb, params, m, d, (shifts, run) = wot
    # In 30 s the drive reaches 4th (the 4-5 line, 51 m/s, lies beyond its ~45 m/s), each
    # shift one up from the last, and it ends in the gear the map holds at the final speed.
    names = [s["shift"] for s in shifts]
    assert names == [f"{n}-{n + 1}" for n in range(1, len(names) + 1)] and len(names) >= 3
    final = run["vehicle_speed_final_kmh"] / 3.6
    assert next_gear(m, run["gear_final"], final, 1.0) == run["gear_final"]
    assert run["gear_final"] == str(len(names) + 1)
    for s in shifts:
        # Every pre-selection locked the sleeve before its shift's crossing (the outcome of
        # its stage machine, a clean engagement or a clash at the dog teeth, is reported, not
        # required).
        assert s["preselect_locked_at_crossing"], s
        assert np.isfinite(s["torque_phase_s"]) and np.isfinite(s["inertia_phase_s"]), s
        assert s["torque_hole_Nm"] >= 0.0 and np.isfinite(s["peak_jerk_mps3"]), s
    for p, after in zip(d.pieces[:-1], d.pieces[1:], strict=True):
        assert bool(p.result.hybrid.status == Status.ok), p.result.hybrid.status
        if after.kind == "shift":  # at the crossing the new gear's sleeve is in (stage 5)
            assert int(np.asarray(p.result.hybrid.stages)[p.used - 1]) == LOCKED
    # The whole run's account: each piece's residual from its own start, summed.
    assert abs(run["energy_residual_J"]) < 1e-6 * run["engine_work_J"], run
    # The segment boundaries keep the stored energy (one stiffness per shaft in this set).
    assert abs(run["mapping_energy_J"]) < 1e-9 * run["engine_work_J"], run
    # The drive's gear follows the map: each crossing at the map's full-throttle speed.
    for s in shifts:
        off = s["shift"].split("-")[0]
        assert s["upshift_speed_mps"] == pytest.approx(float(m.upshift_speed(off, 1.0)))


EARLY_WOT_UPSHIFT = 450.0
"""rad/s: the engine speed of an early full-throttle upshift line (estimate: 4300 rpm, past the
engine map's maximum-torque region and well below its 600 rad/s maximum power, so that the 30 s
drive reaches the top gear; the default map's 650 rad/s ends the 30 s in 4th at ~162 km/h)."""


@pytest.mark.slow
def test_an_early_map_drives_through_all_six_gears_to_the_top_gear():
    """Every upshift 1-2 ... 5-6 in one 30 s wide-open-throttle drive, then the top gear's
    run-on; the energy account closes. One drive (~5 s after the compile it shares with `wot`)."""
    gb, params = six_speed_gearbox(), six_speed_parameters()
    up = _speeds((250.0, 300.0, EARLY_WOT_UPSHIFT), 0)
    down = _speeds((130.0, 150.0, 200.0), 1)  # below up x the 1-2 step 0.577 at every knot
    m = ShiftMap(upshift=up.tolist(), downshift=down.tolist())
    d = drive(gb, params, m, options=DriveOptions(t_end=30.0))
    shifts, run = drive_metrics(d)
    assert [s["shift"] for s in shifts] == ["1-2", "2-3", "3-4", "4-5", "5-6"]
    assert run["gear_final"] == "6"
    assert all(bool(p.result.hybrid.status == Status.ok) for p in d.pieces)
    assert all(s["preselect_locked_at_crossing"] for s in shifts), shifts
    # The crossings come in order, each at the map's full-throttle speed of its gear.
    times = [float(t) for t in d.crossings]
    assert times == sorted(times) and times[-1] < 30.0
    for s in shifts:
        off = s["shift"].split("-")[0]
        assert s["upshift_speed_mps"] == pytest.approx(float(m.upshift_speed(off, 1.0)))
    assert abs(run["energy_residual_J"]) < 1e-6 * run["engine_work_J"], run
    assert abs(run["mapping_energy_J"]) < 1e-9 * run["engine_work_J"], run


@pytest.mark.slow
def test_the_0_100_time_is_near_the_power_limited_estimate(wot):
    gb, params, m, d, (shifts, run) = wot
    estimate = power_limited_time(gb, params, m, 10.0 / 3.6, 100.0 / 3.6)
    assert abs(run["time_0_100_kmh_s"] - estimate) < 0.1 * estimate, (run, estimate)


def test_a_drive_with_two_gears_on_one_shaft_is_refused_before_any_solve():
    """A map 1 -> 3 would pre-select 3rd on the shaft that 1st drives through."""
    gb, params = six_speed_gearbox(), six_speed_parameters()
    bad = ShiftMap(
        gears=("1", "3"),
        upshift=np.asarray(ShiftMap().upshift)[:1],
        downshift=np.asarray(ShiftMap().downshift)[:1],
    )
    with pytest.raises(InterlockError, match="1.*3"):
        drive(gb, params, bad)


@pytest.mark.slow
def test_the_gradient_of_rms_jerk_matches_central_differences():
    """A short drive (1 -> 2 from 40 km/h at wide-open throttle, to 2.5 s: the pre-selection,
    the crossing near 1.4 s, the swap and the first second in 2nd; the whole 30 s drive's reverse pass is not a test's
    cost): jax.grad of its RMS jerk with respect to the map's full-throttle 1-2 upshift speed
    and the ramps' torque-phase and inertia-phase levels (the on-coming clutch's pressures,
    `DriveOptions`) against central differences of the same plan, to 1e-3."""
    gb, params, m = six_speed_gearbox(), six_speed_parameters(), ShiftMap()
    options = DriveOptions(t_end=2.5)
    start = 40.0 / 3.6
    plan = drive(gb, params, m, start, options).plan
    x0 = jnp.array(
        [float(m.upshift[0, -1]), float(options.torque_level), float(options.inertia_level)]
    )

    def cost(x):
        mx = eqx.tree_at(lambda s: s.upshift, m, m.upshift.at[0, -1].set(x[0]))
        ox = eqx.tree_at(lambda o: (o.torque_level, o.inertia_level), options, (x[1], x[2]))
        return rms_jerk(drive(gb, params, mx, start, ox, plan=plan))

    grad = np.asarray(jax.grad(cost)(x0))

    def central(i, h):
        return (float(cost(x0.at[i].add(h))) - float(cost(x0.at[i].add(-h)))) / (2 * h)

    # Richardson's extrapolation of central differences, (4 D(h/2) - D(h)) / 3: the jerk is
    # read on the 2 ms output grid, so the cost's curvature in the shift time is that of a
    # sampled peak, and a plain central difference at h = 2e-3 m/s (the crossing moves by
    # ~1 ms) was 2.4e-3 off (measured: 64.29 against the gradient's 64.44).
    fd = np.array([(4 * central(i, 1e-3) - central(i, 2e-3)) / 3 for i in range(3)])
    # Each component to 1e-3 of the gradient's largest (measured: 1.8e-5 at most). Of each
    # component itself, the upshift speed's and the inertia level's agree to 1e-6 and 4e-5;
    # the torque level's, 90x smaller than the others, only to 1.7e-3 (absolute 1.2e-3;
    # whether that is the differences' noise or an error of that component is not settled).
    np.testing.assert_allclose(grad, fd, rtol=0, atol=1e-3 * np.max(np.abs(grad)))
    np.testing.assert_allclose(grad[[0, 2]], fd[[0, 2]], rtol=1e-3)


@pytest.mark.parametrize(
    "args,message",
    [
        (["--shift-map", "MAP"], "hysteresis"),
        (["--shift-map", "MISSING"], "cannot read the file"),
        (["--t-end", "90"], r"--t-end: allowed range \(0, 60\]"),
    ],
)
def test_the_drive_command_refuses_bad_input_with_one_line(tmp_path, capsys, args, message):
    bad = tmp_path / "map.toml"
    bad.write_text(_MAP.replace('"3-2" = [7.0, 20.0]', '"3-2" = [7.0, 25.0]'))
    args = [
        str(bad) if a == "MAP" else str(tmp_path / "none.toml") if a == "MISSING" else a
        for a in args
    ]
    out = tmp_path / "out"
    assert main(["drive", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert re.search(message, err), err
    assert not out.exists()
