"""Single shifts of a gearbox as the paper's two-gear powertrain: the mapping (the paper's
gearbox maps back onto its own driveline, the other gears ride along with the kinetic energy
they have in the full network), the refused pairs, the clutch rescaling, and (slow) every
upshift 1-2 ... 5-6 of the six-speed set with pre-selection before the clutch swap."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests._finite_differences import richardson_fd

from dctjax._simulate import Scenario, simulate
from dctjax.analysis._gearbox_runs import UPSHIFT_TIMES, simulate_upshift, upshift_metrics
from dctjax.analysis._metrics import shift_times, vehicle_jerk
from dctjax.components._clutch import WetClutch, dynamic_torque
from dctjax.components._control import ShiftSchedule
from dctjax.dct._driveline import Driveline
from dctjax.dct._gearbox import InterlockError
from dctjax.dct._gearbox_network import gearbox_network, paper_gearbox
from dctjax.dct._gearbox_shift import rescaled_schedule, shift_driveline, shift_parameters
from dctjax.dct._six_speed import six_speed_gearbox, six_speed_parameters
from dctjax.dct._topology import dct_network
from dctjax.hybrid import SolverConfig


def test_paper_gearbox_shift_is_the_paper_driveline():
    d = Driveline(K9=25e3, gamma2=1.1)
    mapped = shift_driveline(paper_gearbox(d), "3", "4")
    for f in dataclasses.fields(Driveline):
        assert float(getattr(mapped, f.name)) == float(getattr(d, f.name)), f.name


@pytest.mark.parametrize("off,on", [("1", "2"), ("2", "3"), ("5", "6")])
def test_the_other_gears_ride_along_with_their_kinetic_energy(off, on):
    """At one speed of each input shaft, with the engaged gears' hubs turning with them, the
    reduced model's lumped line holds the kinetic energy of the full network's gears of that
    shaft and the hubs of its output shaft."""
    gb = six_speed_gearbox()
    full = gearbox_network(gb)
    reduced = dct_network(shift_driveline(gb, off, on))
    inertia = dict(zip(full.coordinates, np.asarray(full.inertia), strict=True))
    for gear, column in ((off, "theta5A"), (on, "theta8A")):
        g = gb.gear(gear)
        shaft_gears = [n for n in gb.on_shaft(g.input_shaft)]
        expected = sum(inertia[f"gear:{n}"] for n in shaft_gears)
        if gear == off:  # its hubs are lumped on the line (always engaged in the shift)
            expected += inertia[f"hub{g.output_shaft}"] / float(g.ratio) ** 2
        i = reduced.coordinates.index(column)
        assert float(reduced.inertia[i]) == pytest.approx(expected, rel=1e-14)


@pytest.mark.parametrize(
    "off,on,message",
    [
        ("1", "3", "sleeve S13 cannot engage both of its gears"),
        ("1", "5", "at most one of them may be engaged"),
        ("2", "7", "gear: allowed names"),
    ],
)
def test_a_shift_that_is_not_across_the_shafts_is_refused_before_any_solve(off, on, message):
    with pytest.raises(ValueError, match=message):
        shift_driveline(six_speed_gearbox(), off, on)
    # A forced request through the run itself is refused the same way, before anything is
    # compiled or solved.
    with pytest.raises(InterlockError if "7" not in on else ValueError, match=message):
        simulate_upshift(six_speed_gearbox(), six_speed_parameters(), off, on)


def test_a_gear_without_a_sleeve_cannot_be_pre_selected():
    with pytest.raises(ValueError, match="gear 3 has no sleeve"):
        shift_driveline(paper_gearbox(), "4", "3")


def test_rescaled_schedule_gives_the_paper_clutch_torques():
    clutch = six_speed_parameters().clutch2
    paper = ShiftSchedule(**UPSHIFT_TIMES)
    scaled = rescaled_schedule(paper, clutch)
    for name in ("cl2_torque_pressure", "cl2_inertia_pressure"):
        old, new = getattr(paper, name), getattr(scaled, name)
        assert float(new) < float(old)  # the six-speed clutch carries more per bar
        assert float(dynamic_torque(clutch, new)) == pytest.approx(
            float(dynamic_torque(WetClutch(), old)), rel=1e-9
        )


@pytest.fixture(scope="module")
def upshifts():
    gb, params = six_speed_gearbox(), six_speed_parameters()
    runs = {}
    for n in range(1, 6):
        off, on = str(n), str(n + 1)
        result, p, scenario = simulate_upshift(gb, params, off, on)
        runs[off, on] = (result, p, scenario, upshift_metrics(result, p, scenario, off, on))
    return runs


@pytest.mark.slow
@pytest.mark.parametrize("n", range(1, 6))
def test_every_upshift_completes_with_pre_selection_before_the_swap(upshifts, n):
    gb = six_speed_gearbox()
    off, on = str(n), str(n + 1)
    result, p, scenario, m = upshifts[off, on]
    s = scenario.schedule
    # The new gear is synchronised and its dog teeth interlocked on the idle shaft before the
    # torque phase, through every stage of the paper's synchroniser.
    assert m["sync_outcome"] in ("clean", "partial clash")
    for stage in ("speed_sync_s", "ring_unblock_s", "free_fly_s"):
        assert m[stage] > 0.0, stage
    assert float(s.t_sync) < m["sync_lock_s"] < float(s.t_prep)
    # The clutch swap: a torque phase, then an inertia phase to the on-coming clutch's lock-up.
    assert 0.0 < m["torque_phase_s"] < 0.1
    assert 0.0 < m["inertia_phase_s"] < 0.5
    assert m["cl2_lock_s"] < scenario.t_end - 0.2
    # After lock-up the engine turns at the new gear's speed.
    ratio = float(gb.gear(on).ratio) / float(gb.gear(off).ratio)
    assert m["engine_speed_after_lockup_radps"] == pytest.approx(
        m["new_gear_engine_speed_radps"], rel=5e-3
    )
    assert ratio < 0.95  # a shift, not a ride in one gear
    # The energy account closes.
    assert abs(m["energy_residual_J"]) < 1e-6 * m["engine_work_J"]
    assert np.all(np.abs(np.asarray(result.energy_residual)) < 1e-6 * m["engine_work_J"])


@pytest.mark.slow
def test_the_larger_ratio_step_has_the_longer_inertia_phase(upshifts):
    """At one engine speed and one on-coming clutch torque, the inertia phase lasts as long as
    the engine-side speed drop, which the ratio step sets: 1-2 (0.58) > 3-4 (0.72) > 5-6."""
    phase = {k[0]: v[3]["inertia_phase_s"] for k, v in upshifts.items()}
    assert phase["1"] > phase["3"] > phase["5"]


# About 3-5 min on the 2-core machine (a gradient compile and 8 forward runs): slow set.
@pytest.mark.slow
def test_grad_of_rms_jerk_wrt_ramp_pressures_matches_central_differences():
    """jax.grad of the RMS vehicle jerk of the six-speed 3-4 clutch swap (the new gear engaged
    from the start, State 2) with respect to the on-coming clutch's torque-phase and
    inertia-phase pressures, against Richardson-extrapolated central differences, to 1e-3.
    Constant steps (5e-5 s) as in test_shift's gradient check, so that the cost is a smooth
    function of the pressures; h = 1e-3 of each pressure."""
    gb, base = six_speed_gearbox(), six_speed_parameters()
    params = shift_parameters(gb, base, "3", "4")
    schedule = rescaled_schedule(
        ShiftSchedule(t_prep=0.05, t_fill=0.10, t_torque=0.20), params.clutch2
    )
    scenario = Scenario(name="", state=2, t_end=0.6, schedule=schedule)
    config = SolverConfig(fixed_step=5e-5, n_phases=12, max_steps=20000)
    window = (float(schedule.t_prep), scenario.t_end)

    def rms_jerk(x):
        sc = eqx.tree_at(
            lambda s: (s.schedule.cl2_torque_pressure, s.schedule.cl2_inertia_pressure),
            scenario,
            (x[0], x[1]),
        )
        r = simulate(sc, params, config)
        ts = r.ts
        w = ((ts >= window[0]) & (ts <= window[1])).astype(ts.dtype)
        rms = jnp.sqrt(jnp.sum(w * vehicle_jerk(r, params) ** 2) / jnp.sum(w))
        return rms, shift_times(r, sc.schedule)[2]

    x0 = jnp.stack([schedule.cl2_torque_pressure, schedule.cl2_inertia_pressure])
    cost = jax.jit(rms_jerk)
    grad = np.asarray(jax.jit(jax.grad(lambda x: rms_jerk(x)[0]))(x0))
    lock = float(cost(x0)[1])
    assert 0.2 < lock < 0.55  # the shift locks up inside the horizon
    for i in range(2):
        fd, moved = richardson_fd(cost, x0, i, 1e-3 * float(x0[i]), -np.inf)
        print(f"pressure {i}: grad {grad[i]:+.8e} fd {fd:+.8e} lock-up moved {moved:.1e} s")
        assert np.isfinite(grad[i]) and abs(fd) > 0
        assert grad[i] == pytest.approx(fd, rel=1e-3)
