"""Independent transcription of the paper's equations of motion, checked against the package.

Walker & Zhang, "Modelling and simulation of gear synchronisation and shifting in DCT equipped
powertrains": eqs 1-13 (State 1), 14-15 (State 2), 16-17 (State 3), 18-20 (State 4), the CL2
lock torque of eqs 23-25 and the S2 lock torque of eq 27. Each state is written out below in
plain numpy, equation by equation, in its own reduced coordinates, with the typo resolution of
`shared/notes/parameters.md` section 6: K3 twists (theta4 - theta5A); the clutch-pack drag C2
acts on (theta4' - theta7'); eq 8 kept as printed; eq 27 with the C4 sign of eq 6; C8 unused.
"""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dctjax

jax.config.update("jax_enable_x64", True)

NAMES = (
    "th1",
    "th2",
    "th3",
    "th4",
    "th5A",
    "th7",
    "th8A",
    "th9",
    "th10B",
    "th11",
    "th12",
    "th13",
    "th14",
    "th15",
)
FIELDS = (
    [
        f"I{i}"
        for i in (
            "1",
            "2",
            "3",
            "4",
            "5A",
            "5B",
            "6",
            "7",
            "8A",
            "8B",
            "9",
            "10A",
            "10B",
            "10C",
            "11",
            "12",
            "13",
            "14",
            "15",
        )
    ]
    + [f"K{i}" for i in range(1, 12)]
    + [f"C{i}" for i in range(1, 11)]
    + [f"gamma{i}" for i in range(1, 5)]
)
LOCKS = {1: (1.0, 0.0, 0.0), 2: (1.0, 0.0, 1.0), 3: (0.0, 0.0, 1.0), 4: (0.0, 1.0, 1.0)}


def _ns(values):
    return SimpleNamespace(**dict(zip(NAMES, values, strict=True)))


def _lumped(q):
    """The lumped inertias of eqs 4, 6, 8/15 and 14/20 and the damping of eq 8."""
    return SimpleNamespace(
        G1=q.I5A + (q.I5B + q.I6) / q.gamma1**2,  # eq 4
        G2=q.I8A + q.I8B / q.gamma2**2,  # eq 6 / eq 27
        G2S=q.I8A + (q.I8B + q.I9) / q.gamma2**2,  # eqs 14, 20
        FD=q.I10B + q.gamma3**2 * q.I10A + q.gamma4**2 * q.I10C,  # eqs 8, 15
        CFD=q.gamma3 * q.C5 + q.gamma4 * q.C6,  # eqs 8, 15 (as printed)
    )


def _eqs_1_2(q, x, v, a, TE):
    a.th1 = (TE - q.K1 * (x.th1 - x.th2)) / q.I1  # eq 1
    a.th2 = (
        q.K1 * (x.th1 - x.th2) - q.K2 * (x.th2 - x.th3) - q.C1 * (v.th2 - v.th3)
    ) / q.I2  # eq 2


def _eq_4(q, x, v, a):
    L = _lumped(q)
    a.th5A = (
        q.K3 * (x.th4 - x.th5A)  # eq 4, K3(th4 - th5A) (= th3 - th5A in States 1-2)
        - q.K4 / q.gamma1 * (x.th5A / q.gamma1 - q.gamma3 * x.th10B)
        - q.C3 * v.th5A
    ) / L.G1


def _eq_8_15(q, x, v, a, th9):
    """Eq 8 with th9 = theta9 (S2 open), eq 15 with th9 = theta8A/gamma2 (S2 locked)."""
    L = _lumped(q)
    a.th10B = (
        q.gamma4 * q.K6 * (th9 - q.gamma4 * x.th10B)
        + q.gamma3 * q.K4 * (x.th5A / q.gamma1 - q.gamma3 * x.th10B)
        - L.CFD * v.th10B
        - q.K7 * (x.th10B - x.th11)
        - q.C7 * (v.th10B - v.th11)
    ) / L.FD


def _eqs_9_13(q, x, v, a, TV):
    a.th11 = (
        q.K7 * (x.th10B - x.th11)
        + q.C7 * (v.th10B - v.th11)
        - q.K8 * (x.th11 - x.th12)
        - q.K10 * (x.th11 - x.th14)
    ) / q.I11  # eq 9
    a.th12 = (
        q.K8 * (x.th11 - x.th12) - q.K9 * (x.th12 - x.th13) - q.C9 * (v.th12 - v.th13)
    ) / q.I12  # eq 10
    a.th13 = (q.K9 * (x.th12 - x.th13) + q.C9 * (v.th12 - v.th13) - TV / 2) / q.I13  # eq 11
    a.th14 = (
        q.K10 * (x.th11 - x.th14) - q.K11 * (x.th14 - x.th15) - q.C10 * (v.th14 - v.th15)
    ) / q.I14  # eq 12
    a.th15 = (q.K11 * (x.th14 - x.th15) + q.C10 * (v.th14 - v.th15) - TV / 2) / q.I15  # eq 13


def _eq_14(q, x, v, a, th7):
    """Eq 14 (th7 = theta7), eq 20 in State 4 (th7 = theta3)."""
    L = _lumped(q)
    a.th8A = (
        q.K5 * (th7 - x.th8A)
        - q.K6 / q.gamma2 * (x.th8A / q.gamma2 - q.gamma4 * x.th10B)
        - q.C4 * v.th8A
    ) / L.G2S


def _cl1_lock(q, x, v, a):
    return q.I4 * a.th4 + q.K3 * (x.th4 - x.th5A) + q.C2 * (v.th4 - v.th7)  # eq 17 rearranged


def _s2_lock(q, x, v, a):
    """S2 lock torque from eq 7 rearranged, cross-checked with eq 27 (C4 sign of eq 6)."""
    L = _lumped(q)
    ts2 = q.I9 * a.th9 + q.K6 * (x.th9 - q.gamma4 * x.th10B)  # eq 7
    t27 = -q.gamma2 * (L.G2 * a.th8A + q.K5 * (x.th8A - x.th7) + q.C4 * v.th8A)  # eq 27 fixed
    np.testing.assert_allclose(ts2, t27, rtol=1e-10, atol=1e-10 * (abs(ts2) + 1.0))
    return ts2


def state1(q, x, v, T):
    """CL1 (and S1) closed, CL2 and S2 open: 13 unknowns (theta4 = theta3)."""
    TE, _TC1, TC2, TS2, TV = T  # T_C1 is carried by the lock
    L, a = _lumped(q), SimpleNamespace()
    _eqs_1_2(q, x, v, a, TE)
    a.th3 = (
        q.K2 * (x.th2 - x.th3)
        + q.C1 * (v.th2 - v.th3)
        - q.K3 * (x.th3 - x.th5A)
        - q.C2 * (v.th3 - v.th7)
        - TC2
    ) / (q.I3 + q.I4)  # eq 3
    a.th4 = a.th3  # CL1 locked
    _eq_4(q, x, v, a)
    a.th7 = (TC2 - q.K5 * (x.th7 - x.th8A) + q.C2 * (v.th3 - v.th7)) / q.I7  # eq 5
    a.th8A = (q.K5 * (x.th7 - x.th8A) - TS2 / q.gamma2 - q.C4 * v.th8A) / L.G2  # eq 6
    a.th9 = (TS2 - q.K6 * (x.th9 - q.gamma4 * x.th10B)) / q.I9  # eq 7
    _eq_8_15(q, x, v, a, x.th9)  # eq 8
    _eqs_9_13(q, x, v, a, TV)
    return a, (_cl1_lock(q, x, v, a), 0.0, 0.0)


def state2(q, x, v, T):
    """CL1 and S2 closed: 12 unknowns (theta4 = theta3, theta9 = theta8A/gamma2)."""
    TE, _TC1, TC2, _TS2, TV = T  # T_C1, T_S2 carried by the locks
    a = SimpleNamespace()
    _eqs_1_2(q, x, v, a, TE)
    a.th3 = (
        q.K2 * (x.th2 - x.th3)
        + q.C1 * (v.th2 - v.th3)
        - q.K3 * (x.th3 - x.th5A)
        - q.C2 * (v.th3 - v.th7)
        - TC2
    ) / (q.I3 + q.I4)  # eq 3
    a.th4 = a.th3  # CL1 locked
    _eq_4(q, x, v, a)
    a.th7 = (TC2 - q.K5 * (x.th7 - x.th8A) + q.C2 * (v.th3 - v.th7)) / q.I7  # eq 5
    _eq_14(q, x, v, a, x.th7)  # eq 14
    a.th9 = a.th8A / q.gamma2  # S2 locked
    _eq_8_15(q, x, v, a, x.th8A / q.gamma2)  # eq 15
    _eqs_9_13(q, x, v, a, TV)
    return a, (_cl1_lock(q, x, v, a), 0.0, _s2_lock(q, x, v, a))


def state3(q, x, v, T):
    """S2 closed, CL1 and CL2 slipping: 13 unknowns (theta9 = theta8A/gamma2)."""
    TE, TC1, TC2, _TS2, TV = T
    a = SimpleNamespace()
    _eqs_1_2(q, x, v, a, TE)
    a.th3 = (q.K2 * (x.th2 - x.th3) + q.C1 * (v.th2 - v.th3) - TC1 - TC2) / q.I3  # eq 16
    a.th4 = (TC1 - q.K3 * (x.th4 - x.th5A) - q.C2 * (v.th4 - v.th7)) / q.I4  # eq 17 (fixed K3)
    _eq_4(q, x, v, a)
    a.th7 = (TC2 - q.K5 * (x.th7 - x.th8A) + q.C2 * (v.th4 - v.th7)) / q.I7  # eq 5 (C2 on th4)
    _eq_14(q, x, v, a, x.th7)  # eq 14
    a.th9 = a.th8A / q.gamma2  # S2 locked
    _eq_8_15(q, x, v, a, x.th8A / q.gamma2)  # eq 15
    _eqs_9_13(q, x, v, a, TV)
    return a, (0.0, 0.0, _s2_lock(q, x, v, a))


def state4(q, x, v, T):
    """CL2 and S2 closed, CL1 open: 12 unknowns (theta7 = theta3, theta9 = theta8A/gamma2)."""
    TE, TC1, _TC2, _TS2, TV = T
    a = SimpleNamespace()
    _eqs_1_2(q, x, v, a, TE)
    a.th3 = (
        q.K2 * (x.th2 - x.th3)
        + q.C1 * (v.th2 - v.th3)
        - q.K5 * (x.th3 - x.th8A)
        + q.C2 * (v.th4 - v.th3)
        - TC1
    ) / (q.I3 + q.I7)  # eq 18
    a.th7 = a.th3  # CL2 locked
    a.th4 = (TC1 - q.K3 * (x.th4 - x.th5A) - q.C2 * (v.th4 - v.th3)) / q.I4  # eq 19 (fixed K3)
    _eq_4(q, x, v, a)
    _eq_14(q, x, v, a, x.th3)  # eq 20
    a.th9 = a.th8A / q.gamma2  # S2 locked
    _eq_8_15(q, x, v, a, x.th8A / q.gamma2)  # eq 15
    _eqs_9_13(q, x, v, a, TV)
    tc2a = q.K2 * (x.th2 - x.th3) + q.C1 * (v.th2 - v.th3) - TC1 - q.I3 * a.th3  # eq 24
    tc2b = q.I7 * a.th7 + q.K5 * (x.th7 - x.th8A) - q.C2 * (v.th4 - v.th7)  # eq 25
    np.testing.assert_allclose(tc2a, tc2b, rtol=1e-10, atol=1e-10 * (abs(tc2a) + 1.0))
    return a, (0.0, (tc2a + tc2b) / 2, _s2_lock(q, x, v, a))  # eq 23


TRANSCRIPTIONS = {1: state1, 2: state2, 3: state3, 4: state4}


def _paper_values():
    p = dctjax.Driveline()
    return {n: float(getattr(p, n)) for n in FIELDS}


def _param_sets():
    paper = _paper_values()
    rng = np.random.default_rng(20240607)
    scaled = {n: val * rng.uniform(0.5, 2.0) for n, val in paper.items()}
    return {"paper": paper, "scaled": scaled}


def _random_state(rng, q, locks):
    """Angles: common rotation + 1e-3 rad twists; speeds: a driving speed + slips; then locks."""
    out = 1.0 / (q.gamma1 * q.gamma3)  # output-shaft turns per engine turn in 3rd gear
    ratio = dict.fromkeys(NAMES[:5], 1.0)  # engine .. gear 1
    ratio.update(dict.fromkeys(NAMES[8:], out))  # final drive .. wheels
    ratio["th9"] = q.gamma4 * out
    ratio["th8A"] = ratio["th7"] = q.gamma2 * q.gamma4 * out
    r = np.array([ratio[n] for n in NAMES])
    theta = rng.uniform(-30.0, 30.0) * r + 1e-3 * rng.standard_normal(14)
    omega = rng.uniform(100.0, 600.0) * r + 5.0 * rng.standard_normal(14)
    i = {n: k for k, n in enumerate(NAMES)}
    cl1, cl2, s2 = locks
    for y in (theta, omega):
        if cl1:
            y[i["th4"]] = y[i["th3"]]
        if cl2:
            y[i["th7"]] = y[i["th3"]]
        if s2:
            y[i["th9"]] = y[i["th8A"]] / q.gamma2
    torques = 100.0 * rng.standard_normal(5)
    return theta, omega, torques


def _reference(state, q, theta, omega, torques, beta=0.0):
    """Accelerations and lock torques of the transcription; with `beta` > 0 (s), plus the
    structural dampers beta K_i across K1-K7: by linearity, the transcription of the springs
    K1-K7 alone (every other stiffness and damping zero, no torques) at angles beta * omega
    gives their generalised forces, accelerations and lock torques."""
    a, lock = TRANSCRIPTIONS[state](q, _ns(theta), _ns(omega), torques)
    acc, lock = np.array([getattr(a, n) for n in NAMES]), np.array(lock, dtype=float)
    if beta:
        shafts = dict(vars(q))
        shafts.update({f"K{i}": 0.0 for i in range(8, 12)})
        shafts.update({f"C{i}": 0.0 for i in range(1, 11)})
        a2, lock2 = TRANSCRIPTIONS[state](
            SimpleNamespace(**shafts), _ns(beta * omega), _ns(0.0 * omega), 0.0 * torques
        )
        acc = acc + np.array([getattr(a2, n) for n in NAMES])
        lock = lock + np.array(lock2, dtype=float)
    return acc, lock


def test_coordinates_and_paper_values():
    assert tuple(dctjax.COORDINATES) == tuple("theta" + n[2:] for n in NAMES)
    p = dctjax.Driveline()
    assert all(jnp.asarray(getattr(p, n)).dtype == jnp.float64 for n in FIELDS)
    v = _paper_values()
    assert (v["I13"], v["K5"], v["C2"], v["gamma2"], v["gamma3"]) == (
        67.56,
        870000.0,
        0.049,
        1.08,
        3.14,
    )


@pytest.mark.parametrize("pset", ["paper", "scaled", "structural"])
@pytest.mark.parametrize("state", [1, 2, 3, 4])
def test_accelerations_match_paper_equations(state, pset):
    """The paper's equations with Table 3 alone ('paper', 'scaled': shaft_damping_ratio 0) and
    with the default structural damping across K1-K7 ('structural')."""
    values = _param_sets()["scaled" if pset == "scaled" else "paper"]
    q = SimpleNamespace(**values)
    ratio, f_ref = (0.02, 100.0) if pset == "structural" else (0.0, 100.0)
    beta = 2 * ratio / (2 * np.pi * f_ref)  # stiffness-proportional, Driveline docstring
    params = dctjax.Driveline(**values, shaft_damping_ratio=ratio, shaft_damping_frequency=f_ref)
    locks = LOCKS[state]
    rng = np.random.default_rng(1000 * state + (pset == "scaled"))
    jitted = jax.jit(dctjax.powertrain_accelerations)
    for _ in range(12):
        theta, omega, torques = _random_state(rng, q, locks)
        args = (jnp.asarray(theta), jnp.asarray(omega), jnp.asarray(torques), jnp.asarray(locks))
        acc, lock = (np.asarray(y) for y in dctjax.powertrain_accelerations(params, *args))
        ref_acc, ref_lock = _reference(state, q, theta, omega, torques, beta)
        assert acc.shape == (14,) and lock.shape == (3,)
        np.testing.assert_allclose(acc, ref_acc, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref_acc)))
        np.testing.assert_allclose(
            lock, ref_lock, rtol=1e-9, atol=1e-9 * (np.max(np.abs(ref_lock)) + 1.0)
        )
        for flag, torque in zip(locks, lock, strict=True):
            if not flag:
                assert torque == 0.0  # unlocked coupling: no lock torque
        i = {n: k for k, n in enumerate(NAMES)}
        if locks[0]:
            assert acc[i["th4"]] == pytest.approx(acc[i["th3"]], rel=1e-12, abs=1e-9)
        if locks[1]:
            assert acc[i["th7"]] == pytest.approx(acc[i["th3"]], rel=1e-12, abs=1e-9)
        if locks[2]:
            assert acc[i["th9"]] == pytest.approx(acc[i["th8A"]] / q.gamma2, rel=1e-12, abs=1e-9)
        j_acc, j_lock = (np.asarray(y) for y in jitted(params, *args))
        np.testing.assert_allclose(j_acc, acc, rtol=1e-12, atol=1e-12 * np.max(np.abs(acc)))
        np.testing.assert_allclose(
            j_lock, lock, rtol=1e-12, atol=1e-12 * (np.max(np.abs(lock)) + 1.0)
        )


def test_friction_of_locked_coupling_is_ignored():
    """Changing the friction torque of a locked coupling changes nothing (State 2: CL1, S2)."""
    q = SimpleNamespace(**_paper_values())
    rng = np.random.default_rng(7)
    theta, omega, torques = _random_state(rng, q, LOCKS[2])
    p, x, v, locks = (
        dctjax.Driveline(),
        jnp.asarray(theta),
        jnp.asarray(omega),
        jnp.asarray(LOCKS[2]),
    )
    a0, l0 = (np.asarray(y) for y in dctjax.powertrain_accelerations(p, x, v, torques, locks))
    torques[[1, 3]] += 500.0  # T_C1 and T_S2
    a1, l1 = (np.asarray(y) for y in dctjax.powertrain_accelerations(p, x, v, torques, locks))
    np.testing.assert_allclose(a1, a0, rtol=1e-12, atol=1e-12 * np.max(np.abs(a0)))
    np.testing.assert_allclose(l1, l0, rtol=1e-12, atol=1e-12 * (np.max(np.abs(l0)) + 1.0))


@pytest.mark.parametrize(
    ("locked", "opened", "slot"),
    [(2, 1, 3), (2, 3, 1), (4, 3, 2)],  # release S2 / CL1 / CL2 (torque slots T_S2, T_C1, T_C2)
)
def test_lock_torque_reproduces_locked_motion(locked, opened, slot):
    """Opening a lock and applying its lock torque as the friction torque keeps the motion."""
    q = SimpleNamespace(**_paper_values())
    rng = np.random.default_rng(11 + locked + opened)
    p = dctjax.Driveline()
    for _ in range(5):
        theta, omega, torques = _random_state(rng, q, (1.0, 1.0, 1.0))
        x, v = jnp.asarray(theta), jnp.asarray(omega)
        a0, l0 = dctjax.powertrain_accelerations(
            p, x, v, jnp.asarray(torques), jnp.asarray(LOCKS[locked])
        )
        torques[slot] = float(l0[slot - 1])  # lock index = torque index - 1
        a1, _ = dctjax.powertrain_accelerations(
            p, x, v, jnp.asarray(torques), jnp.asarray(LOCKS[opened])
        )
        a0 = np.asarray(a0)
        np.testing.assert_allclose(np.asarray(a1), a0, rtol=1e-9, atol=1e-9 * np.max(np.abs(a0)))
