"""A drive through the gears: a run started from a full state (a restart), the shift map as a
value, and (slow) the wide-open-throttle run through every gear of the six-speed set."""

from __future__ import annotations

import numpy as np
import pytest

from dctjax._simulate import Scenario, simulate, start_of
from dctjax.components._control import ShiftSchedule
from dctjax.dct._shift_map import ShiftMap, load_shift_map, next_gear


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
