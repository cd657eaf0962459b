"""A drive through the gears: a run started from a full state (a restart), the shift map as a
value, and (slow) the wide-open-throttle run through every gear of the six-speed set."""

from __future__ import annotations

import numpy as np
import pytest

from dctjax._simulate import Scenario, simulate, start_of
from dctjax.components._control import ShiftSchedule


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
