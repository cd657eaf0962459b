"""The MSL CoupledClutches example on the generic hybrid engine, against Dymola 2016.

Model: Modelica Standard Library `Modelica.Mechanics.Rotational.Examples.CoupledClutches`
(`dctjax.rigs._coupled_clutches`). Reference: the Dymola 2016 FMI 1.0 co-simulation results in
`modelica/fmi-cross-check`, commit b34eb2e7dae04502886d70765c70c802252ebaac, folder
`fmus/1.0/cs/c-code/Dymola/2016/CoupledClutches/` (`CoupledClutches_ref.csv`, copied unchanged to
`tests/data/coupled_clutches/dymola2016_ref.csv`; see the README there).

The FMU integrates inline with a 1 ms step and detects events at the 1 ms communication points,
so the reference carries O(1 ms) errors: a 5 Hz, 10 N m torque on a 1 kg m^2 inertia already
gives a ~h/2 * 10 rad/s^2 = 5e-3 rad/s first-order error, and lock/break-away instants are
shifted to the grid. The acceptance bound is 0.02 rad/s on every sample of every speed.

The reference repeats 12 times (a row before and one after an event); at each of them the two
rows are identical (checked below), so the comparison uses the 1501 unique grid times.
"""

import hashlib
from pathlib import Path

import numpy as np
import pytest

import dctjax  # noqa: F401  (enables float64)
from dctjax.rigs._coupled_clutches import simulate_coupled_clutches

DATA = Path(__file__).parent / "data" / "coupled_clutches"
SHA256 = {
    "dymola2016_ref.csv": "83b8188cf93d3f5f6400c8071e4b4bb3481f5f7adec0515b30c288aff8bb3879",
    "dymola2016_in.csv": "fcc4dc544b490cbb81ba1151448d067083f0d5dc687c4ee616a0b2ae1e0847ad",
}
TOLERANCE = 0.02  # rad/s, the agreement asked of the stick-slip engine
STEP_TIMES = (0.4, 0.9)  # s, clutch2 and clutch3 normal-force steps

# The reference's clutch events, at its 1 ms resolution, read off its repeated times and speeds:
# 0.71 clutch2 sticks (J2 = J3), 0.792 clutch1 sticks (J1 = J2 = J3), 0.832/0.833 clutch1
# breaks away (Modelica's Stuck -> startForward -> Forward: two event rows), 0.906 clutch1
# sticks again, 1.001/1.002 it breaks away again, 1.145 clutch3 sticks (J2 = J3 = J4). The other
# repeated times are the steps (0.4, 0.9), clutch1 becoming free at fn <= 0 (1.251; in the
# engine a slipping coupling whose capacity falls continuously to 0 needs no event) and the end
# (1.5).
REFERENCE_EVENTS = [
    (0.710, "lock", "clutch2"),
    (0.792, "lock", "clutch1"),
    (0.832, "break-away", "clutch1"),
    (0.906, "lock", "clutch1"),
    (1.001, "break-away", "clutch1"),
    (1.145, "lock", "clutch3"),
]
OTHER_REPEATED = (0.4, 0.833, 0.9, 1.002, 1.251, 1.5)
EVENT_TIME_TOLERANCE = 2e-3  # s: two reference steps (detection at 1 ms points, O(h) slips)


@pytest.fixture(scope="module")
def reference():
    data = np.genfromtxt(DATA / "dymola2016_ref.csv", delimiter=",", skip_header=1)
    assert data.shape == (1513, 5)
    return data


@pytest.fixture(scope="module")
def run(reference):
    """One compiled run, sampled at the reference's unique times (reused by every test)."""
    ts = np.unique(reference[:, 0])
    return simulate_coupled_clutches(ts)


def test_reference_files_are_the_upstream_copies():
    for name, digest in SHA256.items():
        assert hashlib.sha256((DATA / name).read_bytes()).hexdigest() == digest, name


def test_repeated_reference_rows_are_identical(reference):
    t = reference[:, 0]
    first = np.flatnonzero(np.diff(t) == 0)
    assert len(first) == 12
    np.testing.assert_array_equal(reference[first], reference[first + 1])
    repeated = np.round(t[first], 3)
    expected = sorted([e[0] for e in REFERENCE_EVENTS] + list(OTHER_REPEATED))
    np.testing.assert_allclose(repeated, expected, atol=1e-6)


def test_speeds_match_dymola(reference, run):
    ts, idx = np.unique(reference[:, 0], return_index=True)
    # np.unique keeps the first row of a repeated time; both rows are equal (test above).
    ref = reference[idx, 1:]
    assert len(ts) == 1501
    assert np.all(run["status"] == 0), run["status"]
    ours = np.stack([run[f"w{i}"] for i in range(1, 5)], axis=1)
    assert np.all(np.isfinite(ours))
    dev = np.abs(ours - ref)
    k, j = np.unravel_index(np.argmax(dev), dev.shape)
    print(
        f"\nmax |w - w_ref| = {dev[k, j]:.5f} rad/s at t = {ts[k]:.3f} s on J{j + 1} "
        f"(ours {ours[k, j]:.5f}, Dymola {ref[k, j]:.5f})"
    )
    for i in range(4):
        print(
            f"  J{i + 1}: max {dev[:, i].max():.5f} rad/s at t = {ts[np.argmax(dev[:, i])]:.3f} s,"
            f" rms {np.sqrt(np.mean(dev[:, i] ** 2)):.5f} rad/s"
        )
    assert dev.max() < TOLERANCE


def test_event_sequence(run):
    events = list(zip(run["event_time"], run["event_kind"], run["event_coupling"], strict=True))
    print("\nevents (ours | Dymola, 1 ms resolution):")
    for (t, kind, coupling), (t_ref, _, _) in zip(events, REFERENCE_EVENTS, strict=False):
        print(f"  {t:.6f} s  {kind:<10} {coupling} | {t_ref:.3f} s")
    assert [(k, c) for _, k, c in events] == [(k, c) for _, k, c in REFERENCE_EVENTS]
    times = np.array([e[0] for e in events])
    assert np.all(np.diff(times) > 0)
    np.testing.assert_allclose(times, [e[0] for e in REFERENCE_EVENTS], atol=EVENT_TIME_TOLERANCE)
    # No event coincides with a step: the steps are segment boundaries, not events.
    assert np.min(np.abs(times[:, None] - np.array(STEP_TIMES)[None, :])) > 1e-3


def test_energy_balance(run):
    """Kinetic energy change = source work - clutch dissipation - lock-impact losses."""
    work = run["work"]  # (N, 5): source, clutch1..3, lock impacts
    residual = run["energy_residual"]
    scale = np.max(np.abs(work[:, 0]))
    print(
        f"\nsource work {work[-1, 0]:.6f} J (max |.| {scale:.6f} J), dissipated "
        f"{work[-1, 1:4].round(6)} J, impacts {work[-1, 4]:.3e} J; "
        f"max |residual| {np.max(np.abs(residual)):.3e} J"
    )
    assert np.all(work[-1, 1:] >= -1e-9)
    assert np.max(np.abs(residual)) <= 1e-6 * scale


def test_locked_clutch_keeps_zero_slip(run):
    """Clutch2 is locked from 0.71 s on; neighbouring locks must not give it a slip."""
    t = run["time"]
    after = t > 1.2  # clutch1 has locked twice and clutch3 once since clutch2 locked
    slip2 = run["w2"][after] - run["w3"][after]
    slip3 = run["w3"][after] - run["w4"][after]
    assert np.max(np.abs(slip2)) < 1e-10
    assert np.max(np.abs(slip3)) < 1e-10
