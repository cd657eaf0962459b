"""The gearbox as a value and as a network: the paper's layout as one configuration (the same
network as `dct_network`, bit for bit), the six-speed set's lock sets and modes against an
independent eigen-computation, the interlock, and TOML loading with its errors."""

from __future__ import annotations

import dataclasses
import itertools
import json
import re

import jax
import numpy as np
import pytest
import scipy.linalg

from dctjax._cli import main
from dctjax.analysis._modes import network_damping_ratios, network_modes
from dctjax.components._vehicle import Vehicle
from dctjax.dct._driveline import Driveline
from dctjax.dct._gearbox import Gear, Gearbox, InterlockError, Sleeve, load_gearbox, replace_gear
from dctjax.dct._gearbox_network import (
    PAPER_STATES,
    coupling_names,
    gearbox_coordinates,
    gearbox_network,
    lock_flags,
    locked_couplings,
    paper_gearbox,
)
from dctjax.dct._six_speed import SixSpeedData, six_speed_gearbox, six_speed_parameters
from dctjax.dct._topology import STATE_LOCKS, dct_network
from dctjax.hybrid import network_accelerations

NETWORK_ARRAYS = (
    "inertia",
    "spring_weights",
    "stiffness",
    "damper_weights",
    "damping",
    "source_weights",
    "coupling_weights",
    "lock_inverses",
)
DRIVELINES = {"default": Driveline(), "paper-exact": Driveline(shaft_damping_ratio=0.0)}


@pytest.mark.parametrize("which", sorted(DRIVELINES))
def test_paper_gearbox_is_the_paper_network_bit_for_bit(which):
    d = DRIVELINES[which]
    paper, built = dct_network(d), gearbox_network(paper_gearbox(d))
    assert built.coupling_eliminates == paper.coupling_eliminates
    assert len(built.coordinates) == len(paper.coordinates) == 14
    assert built.coupling_names == paper.coupling_names == ("CL1", "CL2", "S2")
    for name in NETWORK_ARRAYS:
        np.testing.assert_array_equal(np.asarray(getattr(built, name)), getattr(paper, name))


@pytest.mark.parametrize("which", sorted(DRIVELINES))
def test_paper_gearbox_accelerations_agree_in_every_lock_state(which):
    d = DRIVELINES[which]
    paper, built = dct_network(d), gearbox_network(paper_gearbox(d))
    rng = np.random.default_rng(3)
    for locks in itertools.product((0.0, 1.0), repeat=3):
        theta = rng.normal(scale=1e-3, size=14)
        omega = rng.normal(scale=50.0, size=14) + 300.0
        sources = rng.normal(scale=100.0, size=3)
        couplings = rng.normal(scale=100.0, size=3)
        a = network_accelerations(paper, theta, omega, sources, couplings, np.asarray(locks))
        b = network_accelerations(built, theta, omega, sources, couplings, np.asarray(locks))
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(np.asarray(y), np.asarray(x))


def test_paper_states_are_configurations():
    gb = paper_gearbox()
    for state, (clutches, engaged) in PAPER_STATES.items():
        np.testing.assert_array_equal(lock_flags(gb, clutches, engaged), STATE_LOCKS[state])


def test_paper_gearbox_is_differentiable_like_the_paper_network():
    """d(inertia of the gear-4 line)/d(gamma2) through the builder is the paper's."""

    def lumped(g2, build):
        return build(Driveline(gamma2=g2)).inertia[6]

    g = jax.grad(lambda g2: lumped(g2, lambda d: gearbox_network(paper_gearbox(d))))(1.08)
    ref = jax.grad(lambda g2: lumped(g2, dct_network))(1.08)
    assert float(g) == float(ref) == pytest.approx(-2 * 0.0013 / 1.08**3, rel=1e-12)


# -- the six-speed set ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def six():
    return six_speed_gearbox()


def test_six_speed_values_and_sources(six):
    data = SixSpeedData()
    assert [float(g.ratio) for g in six.gears] == [3.78, 2.18, 1.43, 1.03, 0.935, 0.84]
    assert all(float(o.final_drive_ratio) == 3.7 for o in six.output_shafts)
    assert six.served_by("S13") == ("1", "3") and six.served_by("S24") == ("2", "4")
    params = six_speed_parameters()
    assert float(params.vehicle.mass) == 1600.0
    c = params.clutch1
    assert (float(c.n_surfaces), float(c.mu_dynamic), float(c.mu_static)) == (4.0, 0.30, 0.31)
    r_eff = (2 / 3) * (c.r_outer**3 - c.r_inner**3) / (c.r_outer**2 - c.r_inner**2)
    assert float(r_eff) == pytest.approx(0.130, abs=1e-3)
    # The half vehicle of 1600 kg at the paper's wheel radius, plus the paper's tyre.
    half = 800.0 * Vehicle().wheel_radius ** 2 + 0.06
    assert float(six.driveline.I13) == pytest.approx(float(half), rel=1e-15)
    for f in dataclasses.fields(data):
        meta = f.metadata
        assert meta["unit"] and meta["source"], f.name
        assert (
            "MathWorks" in meta["source"]
            or "estimate" in meta["source"]
            or "parameters.md" in (meta["source"])
        ), f.name


def test_six_speed_network_structure(six):
    net = gearbox_network(six)
    assert net.coordinates == gearbox_coordinates(six)
    # engine side 3, two plates, six gears, two hubs, final drive and wheel side 6.
    assert net.size == 3 + 2 + 6 + 2 + 6
    assert net.coupling_names == ("CL1", "CL2", "S13:1", "S13:3", "S5", "S24:2", "S24:4", "S6")
    assert coupling_names(six) == net.coupling_names
    assert len(set(net.coupling_eliminates)) == 8
    for odd, even in itertools.product(("1", "3", "5"), ("2", "4", "6")):
        for clutch in ("CL1", "CL2"):
            locked = locked_couplings(six, (clutch,), (odd, even))
            assert len(locked) == 3  # DOF = 19 - 3, from the configuration


def _hand_matrices(gb: Gearbox, clutches, engaged):
    """M, K, C and the constraint matrix of the six-speed configuration, assembled here from
    the gearbox's values with numpy (not through the builder): the independent model."""
    d = gb.driveline
    f = lambda x: float(x)  # noqa: E731
    gears = {g.name: g for g in gb.gears}
    names = ["e", "fw", "drum", "p1", "p2", "h1", "h2", "fd", "diff", "wh1", "t1", "wh2", "t2"]
    names += [f"g{n}" for n in gears]
    ix = {n: i for i, n in enumerate(names)}
    n = len(names)
    m = np.zeros(n)
    m[ix["e"]], m[ix["fw"]], m[ix["drum"]] = f(d.I1), f(d.I2), f(d.I3)
    m[ix["p1"]] = f(gb.input_shafts[0].plates_inertia)
    m[ix["p2"]] = f(gb.input_shafts[1].plates_inertia)
    for k in (1, 2):
        m[ix[f"h{k}"]] = sum(
            f(gb.sleeve(s).hub_inertia)
            for s in {g.sleeve for g in gears.values() if g.output_shaft == k}
        )
    m[ix["fd"]] = f(d.I10B) + sum(
        f(o.final_drive_ratio) ** 2 * f(o.pinion_inertia) for o in gb.output_shafts
    )
    for key, value in (("diff", d.I11), ("wh1", d.I12), ("t1", d.I13), ("wh2", d.I14)):
        m[ix[key]] = f(value)
    m[ix["t2"]] = f(d.I15)
    for name, g in gears.items():
        m[ix[f"g{name}"]] = f(g.drive_inertia) + f(g.driven_inertia) / f(g.ratio) ** 2
    beta = 2 * f(d.shaft_damping_ratio) / (2 * np.pi * f(d.shaft_damping_frequency))
    K, C = np.zeros((n, n)), np.zeros((n, n))

    def element(matrix, value, pairs):
        w = np.zeros(n)
        for key, weight in pairs:
            w[ix[key]] += weight
        matrix += value * np.outer(w, w)

    def shaft(value, pairs, damped=True):
        element(K, value, pairs)
        if damped:
            element(C, beta * value, pairs)

    shaft(f(d.K1), [("e", 1), ("fw", -1)])
    shaft(f(d.K2), [("fw", 1), ("drum", -1)])
    for name, g in gears.items():
        shaft(f(g.input_stiffness), [(f"p{g.input_shaft}", 1), (f"g{name}", -1)])
        element(C, f(g.loss_damping), [(f"g{name}", 1)])
    for k, o in enumerate(gb.output_shafts, 1):
        shaft(f(o.stiffness), [(f"h{k}", 1), ("fd", -f(o.final_drive_ratio))])
        element(C, f(o.final_drive_ratio) * f(o.final_drive_damping), [("fd", 1)])
    shaft(f(d.K7), [("fd", 1), ("diff", -1)])
    shaft(f(d.K8), [("diff", 1), ("wh1", -1)], damped=False)
    shaft(f(d.K9), [("wh1", 1), ("t1", -1)], damped=False)
    shaft(f(d.K10), [("diff", 1), ("wh2", -1)], damped=False)
    shaft(f(d.K11), [("wh2", 1), ("t2", -1)], damped=False)
    element(C, f(d.C1), [("fw", 1), ("drum", -1)])
    element(C, f(d.C2), [("p1", 1), ("p2", -1)])
    element(C, f(d.C7), [("fd", 1), ("diff", -1)])
    element(C, f(d.C9), [("wh1", 1), ("t1", -1)])
    element(C, f(d.C10), [("wh2", 1), ("t2", -1)])
    rows = []
    for c in clutches:
        row = np.zeros(n)
        row[ix["drum"]], row[ix[f"p{c[-1]}"]] = 1.0, -1.0
        rows.append(row)
    for name in engaged:
        g = gears[name]
        row = np.zeros(n)
        row[ix[f"g{name}"]], row[ix[f"h{g.output_shaft}"]] = 1.0 / f(g.ratio), -1.0
        rows.append(row)
    return np.diag(m), K, C, np.array(rows)


def _hand_modes(gb, clutches, engaged):
    M, K, C, A = _hand_matrices(gb, clutches, engaged)
    N = scipy.linalg.null_space(A)
    Mr, Kr, Cr = (N.T @ X @ N for X in (M, K, C))
    lam = scipy.linalg.eigh(Kr, Mr, eigvals_only=True)
    elastic = lam > 1e-9 * lam.max()
    freq = np.sqrt(lam[elastic]) / (2 * np.pi)
    dof = Mr.shape[0]
    state = np.block(
        [[np.zeros((dof, dof)), np.eye(dof)], [-np.linalg.solve(Mr, Kr), -np.linalg.solve(Mr, Cr)]]
    )
    mu = scipy.linalg.eigvals(state)
    mu = mu[mu.imag > 1e-9 * np.abs(mu).max()]
    return freq, np.sort(-mu.real / np.abs(mu)), dof


ENGAGED_PAIRS = [
    (clutch, (odd, even))
    for odd, even in itertools.product(("1", "3", "5"), ("2", "4", "6"))
    for clutch in ("CL1", "CL2")
]


@pytest.mark.parametrize("clutch,engaged", ENGAGED_PAIRS)
def test_modes_of_every_engaged_pair_match_an_independent_eigen_computation(six, clutch, engaged):
    net = gearbox_network(six)
    locked = locked_couplings(six, (clutch,), engaged)
    freq, _, rigid = (np.asarray(x) for x in network_modes(net, locked))
    zeta = network_damping_ratios(net, locked)
    ref_freq, ref_zeta, dof = _hand_modes(six, (clutch,), engaged)
    assert freq.size == dof == net.size - len(locked)
    assert int(rigid.sum()) == 1  # the car rolls: one rigid-body mode
    np.testing.assert_allclose(np.sort(freq[~rigid]), ref_freq, rtol=1e-9)
    np.testing.assert_allclose(np.sort(zeta[~np.isnan(zeta)]), ref_zeta, rtol=1e-9, atol=1e-13)


def test_shuffle_frequency_falls_with_the_gear(six):
    """A physics check of the modes: the shuffle (the elastic mode in which the two tyres swing
    most in phase, as `analysis._modes.shuffle_frequency`; the 2.2 Hz mode of the tyres in
    anti-phase is the same in every gear) falls as the gear ratio rises, since the engine side
    reflected to the wheels grows with the ratio squared."""
    net = gearbox_network(six)
    tyres = [net.coordinates.index(c) for c in ("tyre1", "tyre2")]
    shuffle = []
    for odd in ("1", "3", "5"):
        freq, shapes, rigid = (
            np.asarray(x) for x in network_modes(net, locked_couplings(six, ("CL1",), (odd, "2")))
        )
        in_phase = np.where(rigid, 0.0, (shapes[tyres[0]] + shapes[tyres[1]]) ** 2)
        shuffle.append(float(freq[np.argmax(in_phase)]))
    assert shuffle[0] < shuffle[1] < shuffle[2]
    assert 1.0 < shuffle[0] and shuffle[2] < 15.0  # the paper's 3-100 Hz band's low end


# -- the interlock -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "clutches,engaged,message",
    [
        (("CL1",), ("1", "3"), "sleeve S13 cannot engage both"),
        (("CL1",), ("1", "5"), "input shaft 1"),
        (("CL2",), ("2", "6"), "input shaft 2"),
        (("CL1", "CL2"), ("3", "4"), "tie-up"),
        (("CL3",), ("3",), "allowed names"),
        (("CL1",), ("7",), "gear: allowed names"),
        (("CL1",), ("3", "3"), "at most once"),
    ],
)
def test_interlock_refuses_a_bad_request_before_any_build(six, clutches, engaged, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        lock_flags(six, clutches, engaged)


def test_interlock_accepts_pre_selection_and_the_paper_fixed_gear(six):
    np.testing.assert_array_equal(lock_flags(six, ("CL1",), ("3", "4")), [1, 0, 0, 1, 0, 0, 1, 0])
    np.testing.assert_array_equal(lock_flags(six, ("CL1", "CL2"), ("3",)), [1, 1, 0, 1, 0, 0, 0, 0])
    paper = paper_gearbox()
    with pytest.raises(InterlockError, match="tie-up"):  # gear 3 is always engaged
        lock_flags(paper, ("CL1", "CL2"), ("4",))


# -- validation and TOML -------------------------------------------------------------------


def test_gearbox_structure_errors_name_the_gear(six):
    with pytest.raises(ValueError, match=r"Gear 3.input_shaft: gear 3 sits on input shaft 1"):
        replace_gear(six, "3", input_shaft=2)
    with pytest.raises(ValueError, match=r"Gear 2.sleeve: allowed names"):
        replace_gear(six, "2", sleeve="S9")
    with pytest.raises(ValueError, match=r"Sleeve S13: its gears \('1', '3'\) must be on one"):
        replace_gear(six, "3", output_shaft=2)
    with pytest.raises(ValueError, match="only gear of output shaft 1"):
        replace_gear(six, "5", sleeve="")
    three = dataclasses.replace(six.gear("5"), name="7", sleeve="S13")
    with pytest.raises(ValueError, match="Sleeve S13: serves one gear or two"):
        dataclasses.replace(six, gears=six.gears + (three,))
    with pytest.raises(ValueError, match=r"Gear.ratio: allowed range > 0, got -1"):
        Gear(name="1", ratio=-1.0)
    with pytest.raises(ValueError, match="Sleeve.hub_inertia"):
        Sleeve(name="S1", hub_inertia=0.0)


SIX_SPEED_TOML = """\
name = "six-speed"

[driveline]
I13 = {half}
I15 = {half}

[input_shaft.2]
plates_inertia = 0.0125

[output_shaft.1]
stiffness = 560000.0
final_drive_ratio = 3.7
pinion_inertia = 0.0028
final_drive_damping = 0.01

[output_shaft.2]
final_drive_ratio = 3.7

{gears}
[sleeve.S13]
[sleeve.S24]
[sleeve.S5]
[sleeve.S6]
"""


def _six_speed_toml(six) -> str:
    gears = []
    for g in six.gears:
        odd = g.input_shaft == 1
        lines = [
            f"[gear.{g.name}]",
            f"ratio = {float(g.ratio)!r}",
            f"input_shaft = {g.input_shaft}",
            f"output_shaft = {g.output_shaft}",
            f'sleeve = "{g.sleeve}"',
        ]
        if odd:
            lines += [
                "drive_inertia = 0.0145",
                "driven_inertia = 0.0025",
                "input_stiffness = 210000.0",
                "loss_damping = 0.0044",
            ]
        gears.append("\n".join(lines) + "\n")
    half = float(six.driveline.I13)
    return SIX_SPEED_TOML.format(half=repr(half), gears="\n".join(gears))


def test_toml_gearbox_is_the_six_speed_network(six, tmp_path):
    path = tmp_path / "six.toml"
    path.write_text(_six_speed_toml(six))
    loaded = load_gearbox(str(path))
    assert loaded.name == "six-speed"
    a, b = gearbox_network(six), gearbox_network(loaded)
    assert a.coordinates == b.coordinates and a.coupling_names == b.coupling_names
    for name in NETWORK_ARRAYS:
        np.testing.assert_array_equal(np.asarray(getattr(b, name)), getattr(a, name))


@pytest.mark.parametrize(
    "replace,message",
    [
        ("ratio = 2.18", "ratio = -2.18"),
        ("ratio = 2.18", "ratia = 2.18"),
        ("input_shaft = 2", "input_shaft = 2.5"),
        ("[sleeve.S6]", '[sleeve.S6]\nhub_inertia = "heavy"'),
    ],
)
def test_toml_errors_name_file_line_and_field(six, tmp_path, replace, message):
    text = _six_speed_toml(six)
    assert replace in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(replace, message, 1))
    with pytest.raises(ValueError) as info:
        load_gearbox(str(path))
    text = str(info.value)
    assert str(path) in text
    assert re.search(r"line \d+", text) or "Sleeve" in text, text
    field = message.split("=")[0].strip().split("\n")[-1]
    assert field in text or "ratia" in text, text


def test_toml_unknown_table_is_refused(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('name = "x"\n[gears.1]\nratio = 1.0\n')
    with pytest.raises(ValueError, match=r"unknown tables \['gears'\]"):
        load_gearbox(str(path))


# -- the command line ----------------------------------------------------------------------


def test_cli_modes_of_a_gearbox_configuration(capsys):
    assert (
        main(["modes", "--gearbox", "six-speed", "--engaged", "3,4", "--clutch", "CL1", "--json"])
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    freq, _, _ = (
        np.asarray(x)
        for x in network_modes(
            gearbox_network(six_speed_gearbox()),
            locked_couplings(six_speed_gearbox(), ("CL1",), ("3", "4")),
        )
    )
    assert out["dof"] == 16 and out["engaged"] == ["3", "4"]
    np.testing.assert_allclose(out["frequencies_hz"], freq, rtol=1e-12)
    # The paper's gearbox in State 2 gives the frequencies of `dctjax modes --state 2`.
    assert main(["modes", "--gearbox", "paper", "--engaged", "4", "--clutch", "CL1", "--json"]) == 0
    paper = json.loads(capsys.readouterr().out)
    assert main(["modes", "--state", "2", "--json"]) == 0
    state2 = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(paper["frequencies_hz"], state2["frequencies_hz"], rtol=1e-9)


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--gearbox", "six-speed", "--engaged", "1,3", "--clutch", "CL1"], "sleeve S13"),
        (["--gearbox", "nine-speed"], "allowed names ['paper', 'six-speed']"),
        (["--gearbox", "six-speed", "--state", "2"], "not with --gearbox"),
        ([], "give --state N"),
    ],
)
def test_cli_modes_refuses_bad_requests_in_one_line(capsys, argv, message):
    assert main(["modes", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
