"""Every shift type under closed-loop control on the paper's 3/4 model: the event sequence and
phase order of each type, which clutch carries the slip control, the energy account of every
manoeuvre, closed loop against open loop under +-20 % clutch friction, launch from rest, and
gradients with respect to the controller's gains and feedforward levels."""

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dctjax
from dctjax._cli import main
from dctjax._simulate import SCENARIOS, SHIFT_SCENARIOS, Scenario, simulate
from dctjax.analysis._metrics import (
    event_time,
    manoeuvre_metrics,
    output_torque,
    slip_tracking_error,
)
from dctjax.components._control import ShiftSchedule
from dctjax.components._engine import EngineMap, engine_torque, motoring_torque
from dctjax.components._shift_control import ClutchToClutchShift, ShiftType, shift_type
from dctjax.components._synchroniser import LOCKED
from dctjax.dct._powertrain import ACTUATORS, make_powertrain
from dctjax.hybrid import EventKind

CL1, CL2, S2 = 0, 1, 2
IDLE = 80.0  # rad/s, parameters.md s.2: the engine's idle, below which it counts as stalled


@pytest.fixture(scope="module")
def params():
    return dctjax.Params()


_RUNS: dict = {}


def run(name, params, mu=1.0, **controller):
    """The scenario `name` with both clutches' friction coefficients times `mu` and the
    controller's fields `controller` replaced (one compile per scenario structure)."""
    key = (name, mu, tuple(sorted(controller.items())))
    if key not in _RUNS:
        sc = SCENARIOS[name]()
        if controller:
            sc = dataclasses.replace(sc, schedule=dataclasses.replace(sc.schedule, **controller))
        p = params
        for c in ("clutch1", "clutch2"):
            clutch = getattr(p, c)
            p = eqx.tree_at(
                lambda q, c=c: (getattr(q, c).mu_dynamic, getattr(q, c).mu_static),
                p,
                (clutch.mu_dynamic * mu, clutch.mu_static * mu),
            )
        r = simulate(sc, p)
        _RUNS[key] = (sc, p, r, manoeuvre_metrics(r, p, sc))
    return _RUNS[key]


def _events(r):
    h = r.hybrid
    return [
        (float(t), int(c), int(k))
        for t, c, k in zip(h.event_times, h.event_coupling, h.event_kind, strict=True)
        if k
    ]


def _first(events, coupling, kind):
    times = [t for t, c, k in events if c == coupling and k == kind]
    return times[0] if times else np.inf


# --- engine drag -----------------------------------------------------------------------------


def test_motoring_torque_is_the_maps_closed_throttle_row():
    """The drag (motoring) torque is negative at every speed, grows with speed, and is
    parameters.md s.2's T_0 = -(10 + 0.025 w) to the table's rounding (1 N m)."""
    engine = EngineMap()
    w = jnp.linspace(80.0, 700.0, 63)
    drag = np.asarray(jax.vmap(lambda x: motoring_torque(engine, x))(w))
    assert np.all(drag < 0.0)
    assert np.all(np.diff(drag) <= 1e-9)
    np.testing.assert_allclose(drag, -(10.0 + 0.025 * np.asarray(w)), atol=1.0)
    # It is the map at zero throttle, so the paper's throttle-off inertia phase is unchanged.
    at_zero = np.asarray(jax.vmap(lambda x: engine_torque(engine, x, 0.0))(w))
    np.testing.assert_array_equal(drag, at_zero)


def test_open_loop_schedule_keeps_its_actuators(params):
    """The Figure 5 schedule gets no controller states and no feedback (its program is the
    paper studies', which test_shift and test_findings check), a closed-loop one its own."""
    open_loop = make_powertrain(params, ShiftSchedule(), 0.0, 300.0)
    assert not open_loop.closed_loop and open_loop.n_actuators == len(ACTUATORS)
    closed = make_powertrain(params, ClutchToClutchShift(), 0.0, 300.0)
    assert closed.closed_loop
    assert closed.n_actuators == len(ACTUATORS) + len(closed.schedule.controller_states)


def test_shift_type_names_and_bad_input():
    assert shift_type("power-on-downshift") is ShiftType.POWER_ON_DOWNSHIFT
    with pytest.raises(ValueError, match="shift_type: allowed names"):
        shift_type("double-clutch")
    with pytest.raises(ValueError, match="ClutchToClutchShift.inertia_pressure"):
        ClutchToClutchShift(inertia_pressure=12.0)
    with pytest.raises(ValueError, match="throttle \\+ intervention"):
        ClutchToClutchShift(throttle=0.2, intervention=-0.5)
    with pytest.raises(ValueError, match="Scenario.state"):
        Scenario(state=3)


# --- event sequences -------------------------------------------------------------------------


def _phase_order(sc, p, r):
    """(time the on-coming clutch carries half the torque it ends with, time the engine speed
    has covered half the gear gap), s, measured from the signals."""
    st = sc.schedule.shift_type
    ts = np.asarray(r.ts)
    oc_torque = np.abs(np.asarray(r.coupling_torques[:, st.on_coming]))
    t0 = float(sc.schedule.t_start)
    t_lock = _first(_events(r), st.on_coming, EventKind.LOCK)
    after = (ts > t_lock + 0.1) & (ts < t_lock + 0.2)
    final_torque = np.mean(oc_torque[after])
    slip_oc = np.asarray(r.slip[:, st.on_coming])
    gap0 = slip_oc[np.searchsorted(ts, t0)]
    sel = ts >= t0
    torque_half = ts[sel][np.argmax(oc_torque[sel] >= 0.5 * final_torque)]
    speed_half = ts[sel][np.argmax(np.abs(slip_oc[sel]) <= 0.5 * abs(gap0))]
    return torque_half, speed_half


def _check_sequence(name, params):
    sc, p, r, m = run(name, params)
    st = sc.schedule.shift_type
    ev = _events(r)
    print(name, ev[:12])
    print({k: v for k, v in m.items() if isinstance(v, float)})
    og, oc = st.off_going, st.on_coming
    # The off-going clutch is the one that slips first; the on-coming one locks after it.
    t_break = _first(ev, og, EventKind.BREAK)
    t_lock = _first(ev, oc, EventKind.LOCK)
    assert float(sc.schedule.t_start) < t_break < t_lock < float(sc.t_end)
    # S2 stays engaged (no clash, no disengagement) and the engine does not stall.
    assert np.all(np.asarray(r.hybrid.stages) == LOCKED)
    assert np.all(np.asarray(r.coupling("locks", "S2")) == 1.0)
    assert m["engine_speed_min_radps"] > IDLE
    # Phase order: torque-first types hand the torque over before the engine speed moves,
    # inertia-first types move the engine speed before the on-coming clutch takes the torque.
    torque_half, speed_half = _phase_order(sc, p, r)
    print("torque handed over half", torque_half, "speed half way", speed_half)
    if st.torque_first:
        assert torque_half < speed_half
    else:
        assert speed_half < torque_half
    # The slip loop acts on the controlled clutch only: against the same shift without
    # feedback (kp = ki = 0), its pressure command differs, the other clutch's is the same
    # (until the first lock-up, whose time the loop moves).
    _, _, r_open, _ = run(name, params, kp=0.0, ki=0.0)
    t_end = min(t_lock, _first(_events(r_open), oc, EventKind.LOCK))
    window = np.asarray(r.ts) < t_end
    ctl, other = st.controlled, 1 - st.controlled
    first = len(ACTUATORS)
    diff = np.abs(
        np.asarray(r.actuators[window, first + 1 : first + 3])
        - np.asarray(r_open.actuators[window, first + 1 : first + 3])
    )
    print("loop on the controlled clutch", diff[:, ctl].max(), "on the other", diff[:, other].max())
    assert diff[:, ctl].max() > 0.05  # bar
    assert diff[:, other].max() < 1e-6  # bar: the same command to the solver's accuracy
    expected = {
        ShiftType.POWER_ON_UPSHIFT: CL2,
        ShiftType.POWER_ON_DOWNSHIFT: CL2,
        ShiftType.COAST_UPSHIFT: CL1,
        ShiftType.COAST_DOWNSHIFT: CL1,
    }
    assert ctl == expected[st]
    # Energy account.
    assert m["energy_residual_rel"] < 1e-6
    return sc, r, m


@pytest.mark.slow
def test_power_on_upshift_sequence(params):
    """Torque phase, then inertia phase on the on-coming CL2; CL1 breaks away first."""
    _check_sequence("upshift-power-on", params)


@pytest.mark.slow
def test_power_on_downshift_sequence(params):
    """Inertia phase first, on the off-going CL2 (the engine flares to the 3rd-gear speed),
    then the torque handover to CL1."""
    sc, r, m = _check_sequence("downshift-power-on", params)
    # The engine has flared from the 4th-gear speed to the 3rd-gear speed when CL1 locks.
    ts = np.asarray(r.ts)
    i = np.searchsorted(ts, m["end_s"])
    engine = np.asarray(r.speed("theta1"))
    plates1 = engine - np.asarray(r.coupling("slip", "CL1"))
    print("engine at CL1 lock-up", engine[i], "CL1 plates", plates1[i], "at start", engine[0])
    assert abs(engine[i] / plates1[i] - 1.0) < 0.02
    assert engine[i] - engine[0] > 0.9 * (plates1[0] - engine[0])


@pytest.mark.slow
def test_coast_downshift_sequence(params):
    """Torque phase first (CL1 takes the drag torque), then the inertia phase on the
    on-coming CL1 with a throttle blip."""
    _check_sequence("downshift-coast", params)


@pytest.mark.slow
def test_coast_upshift_sequence(params):
    """Inertia phase first on the off-going CL1 (the engine falls by its drag torque), then
    the torque handover to CL2."""
    _check_sequence("upshift-coast", params)


# --- closed loop against open loop -----------------------------------------------------------


def _robustness(name, params):
    rows = {}
    for gains in ("closed", "open"):
        extra = {} if gains == "closed" else dict(kp=0.0, ki=0.0)
        for mu in (0.8, 1.0, 1.2):
            sc, p, r, m = run(name, params, mu, **extra)
            assert m["engine_speed_min_radps"] > IDLE  # no stall
            assert np.all(np.asarray(r.coupling("locks", "S2")) == 1.0)  # no clash
            assert m["energy_residual_rel"] < 1e-6
            rows[gains, mu] = m
    for (gains, mu), m in rows.items():
        print(
            f"{name} {gains:6s} mu x{mu:.1f}: duration {m['shift_duration_s']:.4f} s, "
            f"tracking error max {m['slip_tracking_error_max_radps']:.2f} rad/s, "
            f"rms {m['slip_tracking_error_rms_radps']:.2f} rad/s"
        )

    def change(gains):
        nominal = rows[gains, 1.0]["shift_duration_s"]
        return max(abs(rows[gains, mu]["shift_duration_s"] - nominal) for mu in (0.8, 1.2))

    closed, open_ = change("closed"), change("open")
    print(f"{name}: duration change closed {closed:.4f} s, open {open_:.4f} s")
    assert np.isfinite(closed) and np.isfinite(open_)
    assert closed <= open_ / 3.0
    return rows


@pytest.mark.slow
def test_closed_loop_holds_the_upshift_duration_under_friction_change(params):
    _robustness("upshift-power-on", params)


@pytest.mark.slow
def test_closed_loop_holds_the_downshift_duration_under_friction_change(params):
    _robustness("downshift-power-on", params)


@pytest.mark.slow
def test_closed_loop_holds_the_coast_downshift_duration_under_friction_change(params):
    _robustness("downshift-coast", params)


@pytest.mark.slow
def test_closed_loop_holds_the_coast_upshift_duration_under_friction_change(params):
    """Measured 2026-12-24: durations 4.2560 / 4.2567 / 4.2571 s closed loop at friction x0.8 /
    x1 / x1.2, 5.6136 / 5.6255 / 5.6309 s open loop: changes 0.0006 s against 0.0119 s. With
    the target's peak rate below the engine's drag deceleration (inertia phase 5.5 s) the
    loop never saturates at CL1's kiss point, and the lock-up, where the engine crosses the
    4th-gear speed, follows the target; over 4.5 s it did not (0.025 s against 0.009 s)."""
    _robustness("upshift-coast", params)


@pytest.mark.slow
def test_closed_loop_tracks_the_coast_upshift_under_friction_change(params):
    """At +-20 % friction the closed loop's slip tracking error is under a third of the open
    loop's in the coast upshift, without stall or clash."""
    for mu in (0.8, 1.2):
        _, _, r_c, closed = run("upshift-coast", params, mu)
        _, _, r_o, open_ = run("upshift-coast", params, mu, kp=0.0, ki=0.0)
        print(
            f"mu x{mu}: tracking max closed {closed['slip_tracking_error_max_radps']:.2f}, "
            f"open {open_['slip_tracking_error_max_radps']:.2f} rad/s; shuffle closed "
            f"{closed['shuffle_amplitude_Nm']:.1f}, open {open_['shuffle_amplitude_Nm']:.1f} N m"
        )
        for m in (closed, open_):
            assert m["engine_speed_min_radps"] > IDLE
            assert m["energy_residual_rel"] < 1e-6
        assert closed["slip_tracking_error_max_radps"] < open_["slip_tracking_error_max_radps"] / 3


# --- throttle steps and launch ----------------------------------------------------------------


@pytest.mark.parametrize("name, sense", [("tip-in-3rd", 1.0), ("tip-out-3rd", -1.0)])
def test_tip_in_and_tip_out(params, name, sense):
    """The output torque follows the throttle step in its sense (tip-out: to the engine's
    drag, below zero), with a finite response time and a shuffle that settles."""
    sc, p, r, m = run(name, params)
    print({k: v for k, v in m.items() if isinstance(v, float)})
    assert sense * (m["torque_after_Nm"] - m["torque_before_Nm"]) > 50.0
    if sense < 0:
        assert m["torque_after_Nm"] < 0.0  # coast: the engine drags
    assert 0.0 < m["response_time_s"] < 0.2
    assert m["shuffle_amplitude_Nm"] > 0.0
    assert m["energy_residual_rel"] < 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("name", ["launch-3rd", "launch-3rd-half-throttle"])
def test_launch_from_rest_reaches_20_kmh(params, name):
    """Launch in 3rd on the paper's model: CL1 locks up, 20 km/h is reached, the engine never
    falls to idle; clutch energy and time reported."""
    sc, p, r, m = run(name, params)
    print({k: v for k, v in m.items() if isinstance(v, float)})
    speed = np.asarray(
        params.vehicle.wheel_radius * 0.5 * (r.speed("theta13") + r.speed("theta15"))
    )
    ts = np.asarray(r.ts)
    reached = ts[np.argmax(speed >= 20.0 / 3.6)] if np.any(speed >= 20.0 / 3.6) else np.inf
    print(
        f"{name}: 20 km/h at {reached:.3f} s, CL1 lock-up at {m['end_s']:.3f} s, "
        f"CL1 energy {m['clutch1_energy_J']:.0f} J"
    )
    assert np.isfinite(m["end_s"])
    assert reached < float(sc.t_end)
    assert m["engine_speed_min_radps"] > IDLE
    assert m["energy_residual_rel"] < 1e-6


def test_every_manoeuvre_is_registered():
    assert set(SHIFT_SCENARIOS) <= set(SCENARIOS)


# --- gradients ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_grad_wrt_gains_and_feedforward_matches_central_differences(params):
    """jax.grad of the power-on upshift's duration (the CL2 lock-up event time) plus its RMS
    jerk with respect to kp, ki, inertia_pressure and acceleration_feedforward matches central
    differences to 1e-3 relative."""
    sc0 = SCENARIOS["upshift-power-on"]()
    names = ("kp", "ki", "inertia_pressure", "acceleration_feedforward")
    x0 = jnp.asarray([float(getattr(sc0.schedule, n)) for n in names])
    config = dctjax.SolverConfig(n_phases=sc0.max_phases, fixed_step=5e-5, max_steps=20000)

    def cost(x):
        ctl = eqx.tree_at(lambda c: tuple(getattr(c, n) for n in names), sc0.schedule, tuple(x))
        sc = eqx.tree_at(lambda s: s.schedule, sc0, ctl)
        r = simulate(sc, params, config)
        t_lock = event_time(r, CL2, EventKind.LOCK, after=0.05)
        w = ((r.ts >= 0.05) & (r.ts <= 0.7)).astype(r.ts.dtype)
        jerk = dctjax.analysis._metrics.vehicle_jerk(r, params)
        rms = jnp.sqrt(jnp.sum(w * jerk**2) / jnp.sum(w))
        return t_lock + 1e-3 * rms

    f = jax.jit(cost)
    g = np.asarray(jax.jit(jax.grad(cost))(x0))
    for i, n in enumerate(names):
        h = 1e-4 * max(abs(float(x0[i])), 1e-2)
        fd = (float(f(x0.at[i].add(h))) - float(f(x0.at[i].add(-h)))) / (2 * h)
        print(f"{n:26s} grad {g[i]:+.6e} fd {fd:+.6e}")
        assert abs(g[i] - fd) <= 1e-3 * max(abs(fd), 1e-12)


def test_tracking_error_is_small_at_nominal_friction(params):
    """The slip loop tracks its target to a few rad/s on the power-on upshift."""
    sc, p, r, m = run("upshift-power-on", params)
    worst, rms = (float(x) for x in slip_tracking_error(r, sc.schedule, m["end_s"]))
    print("tracking error", worst, rms)
    assert worst < 5.0
    assert float(jnp.max(jnp.abs(output_torque(r, p)))) < 5e3


# --- the manoeuvres job ------------------------------------------------------------------------


def test_manoeuvres_cli_refuses_an_unknown_manoeuvre(tmp_path, capsys):
    assert main(["manoeuvres", "--out", str(tmp_path / "m"), "--only", "wheelie"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--only: allowed names" in err[0] and "wheelie" in err[0]
    assert not (tmp_path / "m").exists()


def test_manoeuvres_cli_writes_table_and_figures(tmp_path, params):
    """`dctjax manoeuvres --only tip-in-3rd,tip-out-3rd` (the compile the tip tests share)
    writes the table, the JSON with each manoeuvre's metrics and a figure each."""
    out = tmp_path / "m"
    assert main(["manoeuvres", "--out", str(out), "--only", "tip-in-3rd,tip-out-3rd"]) == 0
    record = json.loads((out / "metrics.json").read_text())
    assert set(record) >= {"tip-in-3rd", "tip-out-3rd", "provenance"}
    assert record["tip-out-3rd"]["torque_after_Nm"] < 0.0
    table = (out / "metrics.md").read_text()
    assert "| tip-in-3rd |" in table and "| tip-out-3rd |" in table
    for name in ("tip-in-3rd", "tip-out-3rd"):
        assert (out / f"{name}.png").stat().st_size > 10_000
