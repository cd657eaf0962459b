"""Events that coincide, and runs that must say when they are wrong.

- Coincident events: on an engagement at 0.125 pitch with the Monte-Carlo solver settings and the
  `paper_exact` parameters (Table 3 damping alone, whose gearbox ringing moves S2 to its
  break-away), an S2 break-away and a ring re-seat fall on the same instant (t ~ 0.12381 s). One phase ends on one
  event; the other guard is settled at the next phase's start (`SolverConfig.event_sweeps`).
  Before, S2 stayed locked on the ring with its guard negative and never engaged.
- Status: a stuck guard, a non-finite state, a stalled phase and phases that run out are errors
  (`Status`), `simulate` raises `SimulationError` for them unless `check=False`.
- Traced parameters: a NaN set with `eqx.tree_at` fails at once, naming the field.

Agreement of single and batched runs: vmap changes the floating-point rounding of the solve
(the first event moves by ~3e-11 s), and the coincidence then resolves either way: break-away
first, or re-seat first (the sleeve snapped back onto the ring contact by up to
`RESEAT_MARGIN`, 1 um) then break-away. Both reach the lock; they differ by ~2e-7 s in the lock
time, as the default and the batch solver settings do. `LOCK_TIME_TOLERANCE` is that scale.
"""

import dataclasses
import json
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dctjax
from dctjax._simulate import PITCH, cruise_scenario, simulate, synchroniser_study
from dctjax._validate import checked
from dctjax.analysis._metrics import stage_time
from dctjax.analysis._report import status_text
from dctjax.components import _synchroniser as sy
from dctjax.dct._powertrain import DctPowertrain
from dctjax.hybrid import (
    EVENT_KINDS,
    EventKind,
    SimulationError,
    SolverConfig,
    Status,
    status_code,
    status_from_code,
    status_message,
)

BATCH = SolverConfig(max_steps=500, save_window=64, n_phases=64, solver="UnrolledBosh3")
"""The Monte-Carlo settings (benchmarks MC_CONFIG) with phases for a 0.25 s engagement."""
LOCK_TIME_TOLERANCE = 1e-6  # s (module docstring)

# The 0.05 s cruise that test_cli and test_bad_input compile too: one worker, one compile.
pytestmark = pytest.mark.xdist_group("short-cruise")


def _engagement(alignment=0.125 * PITCH):
    """S2 from t_sync = 0.05 s to its lock (~0.157 s), 0.25 s."""
    return dataclasses.replace(
        synchroniser_study("engagement", t_sync=0.05, alignment=alignment),
        t_end=0.25,
        max_phases=64,
    )


def _with_alignment(scenario, a):
    return eqx.tree_at(lambda s: s.chamfer_alignment, scenario, a)


@pytest.fixture(scope="module")
def exact():
    """Table 3 alone: the set on which the coincidence happens (module docstring)."""
    return dctjax.paper_exact_parameters()


@pytest.fixture(scope="module")
def coincident(exact):
    return simulate(_engagement(), exact, BATCH)


STATUS_ORDER = (
    "ok",
    "out_of_phases",
    "solver_failed",
    "non_finite",
    "stuck_guard",
    "no_progress",
    "unsaved_output",
)
"""`Status`'s members in code order: the codes are written to tables (Monte-Carlo's
samples.csv), so a reordering would change what old tables mean."""


def test_status_is_an_enumeration_of_messages():
    """`Status` is a JAX enumeration whose values are the messages: one member per outcome,
    codes in a fixed order for tables, a message for each, and no integer aliases."""
    assert len(Status) == len(STATUS_ORDER)
    for k, name in enumerate(STATUS_ORDER):
        item = getattr(Status, name)
        assert int(status_code(item)) == k
        assert bool(status_from_code(k) == item) and bool(status_from_code(np.int32(k)) == item)
        assert Status[item] == status_message(k) and Status[item]
    assert Status[Status.ok] == "ok"
    assert "n_phases" in Status[Status.out_of_phases]
    assert bool(Status.ok != Status.non_finite)
    with pytest.raises(ValueError, match="allowed integers 0 to 6"):
        status_from_code(7)
    with pytest.raises(ValueError, match="allowed integers 0 to 6"):
        status_from_code(-1)
    with pytest.raises(ValueError):
        Status.ok == 0  # noqa: B015  (items compare only with items)
    batch = status_from_code(np.array([0, 4, 0]))
    np.testing.assert_array_equal(np.asarray(batch == Status.stuck_guard), [False, True, False])
    np.testing.assert_array_equal(np.asarray(status_code(batch)), [0, 4, 0])
    for alias in ("STATUS_OK", "STATUS_OUT_OF_PHASES", "STATUS_SOLVER_FAILED", "EVENT_LOCK"):
        assert not hasattr(dctjax.hybrid, alias), alias
    error = SimulationError("failed", 3, 0.5)
    assert bool(error.status == Status.non_finite) and error.t == 0.5
    assert dctjax.Status is Status and dctjax.SimulationError is SimulationError


def test_event_kinds_carry_their_messages():
    assert [int(k) for k in EventKind] == list(range(7))
    assert EventKind.LOCK.message == "lock" and EventKind.NONE.message == "no event"
    assert all(k.message for k in EventKind)
    assert EVENT_KINDS == {
        EventKind.LOCK: "lock",
        EventKind.BREAK: "break-away",
        EventKind.REVERSE: "slip reversal",
        EventKind.SYSTEM: "stage",
    }


# In the slow set: a compile of its own (the Table-3 engagement under the batch settings, ~27 s)
# for a run that no longer meets the tie (docstring); engagements that lock stay in the default
# set (the paper's studies, tests/test_findings.py).
@pytest.mark.slow
def test_engagement_at_the_coincident_alignment_engages(coincident):
    """The 0.125-pitch engagement with the batch settings ends ok and locks; its events are
    recorded in time order. (The exact coincidence of the S2 break-away and the ring re-seat
    at 0.12381 s was a round-off-level tie of the Table-3 model; later changes of the model's
    round-off moved the re-seat to 0.12407 s, so this run no longer exercises the tie itself.
    The settling of guards at a phase start is checked deterministically below.)"""
    h = coincident.hybrid
    assert bool(h.status == Status.ok)
    t_lock = float(stage_time(coincident, sy.LOCKED))
    print("lock", t_lock)
    assert 0.15 < t_lock < 0.16
    times, kinds = (np.asarray(x) for x in (h.event_times, h.event_kind))
    assert np.all(np.diff(times[kinds != 0]) >= 0)  # records in time order


STUCK_T_END = 0.037
"""The horizon of the cruise whose stage guard is stuck (`_stick_the_stage_guard`): one no other
module uses, since the patched method is traced into a compile of its own (shared by the two
tests here that run it)."""


def _stick_the_stage_guard(monkeypatch):
    """The stage guard forced to -1: at or below zero from the start, and no transition can
    clear it."""
    monkeypatch.setattr(
        DctPowertrain, "stage_guard", lambda self, t, y, mode, memory: jnp.asarray(-1.0)
    )


def test_stuck_guard_is_an_error_not_a_silent_run(params, monkeypatch):
    """A guard at or below zero at a phase start that no transition can clear (here a stage
    guard forced to -1, so no sign change is ever seen): the run stops there with
    `Status.stuck_guard` and `simulate` raises, instead of running on with its events blind."""
    _stick_the_stage_guard(monkeypatch)
    scenario = dataclasses.replace(cruise_scenario(), t_end=STUCK_T_END)
    with pytest.raises(SimulationError, match="guard") as info:
        simulate(scenario, params)
    assert bool(info.value.status == Status.stuck_guard)
    assert info.value.t == 0.0
    r = simulate(scenario, params, check=False)
    assert bool(r.hybrid.status == Status.stuck_guard)
    assert "guard" in status_text(r) and f"t = {float(r.hybrid.t_final):.6f} s" in status_text(r)
    assert np.all(np.isnan(np.asarray(r.omega)[1:]))  # nothing past the stop is reported


# -- parameters that bypassed their constructors ----------------------------------------------


@pytest.fixture(scope="module")
def short():
    return dataclasses.replace(cruise_scenario(), t_end=0.05)


def _k9(params, value):
    return eqx.tree_at(lambda p: p.driveline.K9, params, jnp.asarray(value, jnp.float64))


def test_nan_k9_via_tree_at_fails_at_once_naming_it(params, short):
    simulate(short, params)  # compile
    start = time.perf_counter()
    with pytest.raises(Exception, match=r"Params\.driveline\.K9: must be finite"):
        simulate(short, _k9(params, np.nan))
    assert time.perf_counter() - start < 5.0  # no solve: the check runs first
    with pytest.raises(Exception, match=r"Params\.driveline\.K9"):
        simulate(short, _k9(params, np.nan), check=False)
    # The check is in the compiled program, on traced parameters (`simulate` is jit-compiled
    # with the parameters as arguments), so it holds under a user's jax.jit too; checked alone
    # under jit (the whole solve under an outer jit would be a compile of its own):
    with pytest.raises(Exception, match=r"Params\.driveline\.K9"):
        jax.block_until_ready(
            jax.jit(lambda p: checked(p, (p, "Params")).driveline.K9)(_k9(params, np.nan))
        )
    # Out of the declared range, not only NaN.
    with pytest.raises(Exception, match=r"Params\.driveline\.K9"):
        simulate(short, _k9(params, -1.0))


def test_huge_k9_stops_at_the_first_non_finite_step(params, short):
    simulate(short, params)  # compile
    start = time.perf_counter()
    with pytest.raises(SimulationError, match="non-finite") as info:
        simulate(short, _k9(params, 1e308))
    assert time.perf_counter() - start < 5.0
    assert bool(info.value.status == Status.non_finite)
    r = simulate(short, _k9(params, 1e308), check=False)
    assert bool(r.hybrid.status == Status.non_finite)
    assert int(np.sum(np.asarray(r.hybrid.num_steps))) < 10
    assert "non-finite" in status_text(r)


def test_stalled_phase_is_no_progress(params, short):
    """A phase that spends max_steps steps advancing ~1e-12 s is an error, not a phase end.
    The step is held at dt0 = 1e-16 s by a controller that never grows it (zero PID
    coefficients; diffrax does not shrink an accepted step), all traced settings: the run
    reuses the compiled solve of `short`."""
    config = SolverConfig(n_phases=short.max_phases, dt0=1e-16, pcoeff=0.0, icoeff=0.0)
    r = simulate(short, params, config, check=False)
    assert bool(r.hybrid.status == Status.no_progress)
    assert int(np.sum(np.asarray(r.hybrid.num_steps))) == config.max_steps
    assert float(r.hybrid.t_final) < 1e-9
    with pytest.raises(SimulationError, match="without advancing time"):
        simulate(short, params, config)


def test_cli_reports_a_failed_run_without_traceback(capsys, tmp_path, monkeypatch):
    """A real run that does not finish (the cruise with its stage guard stuck, the compile of
    `test_stuck_guard_is_an_error_not_a_silent_run`): exit status 1, one line saying what
    stopped it and where, no traceback; the output folder holds the run up to there."""
    from dctjax import _cli

    _stick_the_stage_guard(monkeypatch)
    out = tmp_path / "o"
    code = _cli.main(
        ["simulate", "--scenario", "cruise", "--set", f"t_end={STUCK_T_END}", "--out", str(out)]
    )
    err = capsys.readouterr().err
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "guard" in err and "stopped at t = " in err and str(out) in err, err
    assert "Traceback" not in err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] != "ok" and "guard" in metrics["status"], metrics["status"]


# -- single runs against batches --------------------------------------------------------------


def _lock_times(scenario, params, config, alignments, batched):
    def one(a):
        return stage_time(simulate(_with_alignment(scenario, a), params, config), sy.LOCKED)

    if batched:
        return np.asarray(jax.jit(jax.vmap(one))(alignments))
    return np.asarray(jax.jit(lambda xs: jax.lax.map(one, xs))(alignments))


@pytest.mark.slow
@pytest.mark.parametrize("config", [SolverConfig(n_phases=64), BATCH], ids=["default", "batch"])
def test_coincident_case_single_vmap_and_batches_agree(exact, config):
    """The 0.125-pitch engagement: a single jitted run, and batches of 1 and 64 lanes (all at
    this alignment) give the same lock time (module docstring: tolerance)."""
    params = exact
    scenario = _engagement()
    single = float(stage_time(simulate(scenario, params, config), sy.LOCKED))
    assert 0.15 < single < 0.16
    for n in (1, 64):
        lanes = _lock_times(scenario, params, config, jnp.full(n, 0.125 * PITCH), True)
        print(n, single, lanes.min(), lanes.max())
        np.testing.assert_allclose(lanes, single, rtol=0, atol=LOCK_TIME_TOLERANCE)


@pytest.mark.slow
@pytest.mark.parametrize(
    "config, lanes",
    [
        (BATCH, 256),
        (SolverConfig(max_steps=400, save_window=32, n_phases=96), 64),
        (SolverConfig(max_steps=100, checkpoints=100, n_phases=240, solver="Bosh3"), 64),
    ],
    ids=["monte-carlo", "short-phases", "gradient"],
)
def test_random_alignments_single_equals_batched(exact, config, lanes):
    """Random alignments over one pitch (256 with the Monte-Carlo settings, 64 with the
    others: the one-at-a-time runs cost ~0.5 s each): run one at a time (`lax.map`) and as
    one batch, every run ends ok and the lock times agree."""
    params = exact
    scenario = _engagement()
    rng = np.random.default_rng(20261216)
    alignments = jnp.asarray(rng.uniform(-0.5, 0.5, lanes) * PITCH)
    single = _lock_times(scenario, params, config, alignments, False)
    batched = _lock_times(scenario, params, config, alignments, True)
    worst = int(np.argmax(np.abs(single - batched)))
    print(
        f"max |single - batched| = {abs(single[worst] - batched[worst]):.3e} s at "
        f"{float(alignments[worst]) / PITCH:.4f} pitch; lock times {single.min():.4f}.."
        f"{single.max():.4f} s"
    )
    assert np.all(single < 0.25) and np.all(batched < 0.25)  # every lane engaged
    np.testing.assert_allclose(batched, single, rtol=0, atol=LOCK_TIME_TOLERANCE)


# In the slow set: a compile of its own (the dense output grid, ~10 s); the rig's events stay
# in the default set (test_coupled_clutches_never_restart_from_a_cut_off_segment).
@pytest.mark.slow
def test_coupled_clutches_dense_grid_equals_the_1ms_grid():
    """On a 0.1 ms grid (15001 points, 59 save windows) the phases are sized from the grid:
    the run ends ok and matches the 1 ms grid where they share points."""
    from dctjax.rigs._coupled_clutches import simulate_coupled_clutches

    coarse_ts = np.linspace(0.0, 1.5, 1501)
    fine_ts = np.linspace(0.0, 1.5, 15001)
    coarse = simulate_coupled_clutches(coarse_ts)
    fine = simulate_coupled_clutches(fine_ts)
    assert np.all(coarse["status"] == 0) and np.all(fine["status"] == 0)
    for i in range(1, 5):
        w = fine[f"w{i}"][::10]
        assert np.all(np.isfinite(w))
        np.testing.assert_allclose(w, coarse[f"w{i}"], rtol=0, atol=1e-6)


def test_coupled_clutches_never_restart_from_a_cut_off_segment():
    """Too few phases: the first segment runs out; the run is an error (raised, or with
    check=False NaN from there on), never a later segment restarted from where it stopped."""
    from dctjax.rigs._coupled_clutches import simulate_coupled_clutches

    ts = np.linspace(0.0, 1.5, 1501)
    config = SolverConfig(rtol=1e-10, atol=1e-10, n_phases=1, max_steps=10)
    with pytest.raises(SimulationError, match="phases"):
        simulate_coupled_clutches(ts, config=config)
    run = simulate_coupled_clutches(ts, config=config, check=False)
    assert np.all(run["status"] == int(status_code(Status.out_of_phases)))
    t_stop = run["t_final"][0]
    assert t_stop < 0.4
    assert np.all(np.isnan(run["w1"][ts > t_stop]))
