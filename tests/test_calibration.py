"""dctjax.calibrate on the twin examples of calibration/ (slow: forward-mode Jacobians)."""

import json
import time
import tomllib

import numpy as np
import pytest

from calibration import calibrate_driveline as ex
from calibration import make_example_data as data
from dctjax._cli import main
from dctjax._overrides import with_overrides
from dctjax._simulate import clutch_shift_scenario
from dctjax.dct._params import Params

TWIN_COVERAGE = 0.9545
"""Probability content of +-2 standard errors of one normal estimate (2 Phi(2) - 1). The
six-parameter twin fit is checked with the joint confidence region of this content: with
correct standard errors and correlations, z = (estimate - truth) / SE of its k parameters has
d2 = z^T R^-1 z ~ chi2(k) (R: the report's correlation matrix), so d2 <= chi2.ppf(0.9545, k)
(12.9 for k = 6) is "within 2 standard errors" for all of them together. Six separate 2-SE
bounds would fail on correct standard errors a quarter of the time (1 - 0.9545^6 = 0.24 for
independent ones), and a bound per parameter widened until the shipped data pass (2.5 SE
before) checks nothing."""
FIT_TIME_LIMIT = 300.0
"""s: the six-parameter, two-experiment fit on the project's 2-core CPU (acceptance target;
the machine is shared, so a busy one can exceed it)."""


def _within(report, k_se, rel=None):
    for name, truth in data.TRUTH.items():
        r = report["parameters"].get(name)
        if r is None or r["verdict"] != "identifiable":
            continue
        err = r["estimate"] - truth
        print(
            f"{name}: truth {truth:.6g} fitted {r['estimate']:.6g} +- {r['std_error']:.3g}"
            f" ({err / r['std_error']:+.2f} SE)"
        )
        if rel is None:
            assert abs(err) <= k_se * r["std_error"], name
        else:
            assert abs(err) <= rel * truth, name


@pytest.mark.slow
def test_quick_twin_fit_through_the_cli_writes_a_loadable_toml(tmp_path, capsys):
    """K9 = K11 and C9 = C10 from the shift: recovered within 2 SE; calibrated.toml loads."""
    ((_, csv),) = ex.experiments(("clutch_shift",))
    toml = data.known_scenario("clutch_shift", tmp_path / "known.toml", ex.QUICK_KNOWN)
    out = tmp_path / "cal"
    assert (
        main(
            [
                "calibrate",
                "--experiment",
                f"{toml}:{csv}",
                "--fit",
                "driveline.K9",
                "--fit",
                "driveline.C9",
                "--tie",
                "K11=K9",
                "--tie",
                "C10=C9",
                "--noise",
                "output_torque=2.0",
                "--noise",
                "theta1_dot=0.05",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    print(capsys.readouterr().out)
    report = json.loads((out / "calibration.json").read_text())
    _within(report, 2.0)
    assert {"driveline.K9", "driveline.C9"} <= {
        k for k, r in report["parameters"].items() if r["verdict"] == "identifiable"
    }
    overrides = tomllib.loads((out / "calibrated.toml").read_text())
    params, _ = with_overrides(Params(), clutch_shift_scenario(), overrides)
    k9 = report["parameters"]["driveline.K9"]["estimate"]
    assert float(params.driveline.K9) == float(params.driveline.K11) == pytest.approx(k9)
    assert (out / "correlation.png").exists() and (out / "fit_1.png").exists()


def _joint_z(report):
    """(names, z, d2) over the parameters with a twin value that the report does not call
    not identifiable: z = (estimate - truth) / SE, d2 = z^T R^-1 z."""
    names = [
        n
        for n in report["names"]
        if n in data.TRUTH and report["parameters"][n]["verdict"] != "not identifiable"
    ]
    z = np.array(
        [
            (report["parameters"][n]["estimate"] - data.TRUTH[n])
            / report["parameters"][n]["std_error"]
            for n in names
        ]
    )
    j = [report["names"].index(n) for n in names]
    corr = np.array(report["correlation"], float)[np.ix_(j, j)]
    return names, z, float(z @ np.linalg.solve(corr, z))


@pytest.mark.slow
def test_six_parameter_two_experiment_twin_fit(tmp_path):
    """(a) + (c): K7, K8 = K10, K9 = K11, C7, C9 = C10, mu_dynamic (and C8) from the shift and
    the tip-in: converged, all six jointly within the 2-SE region of the truth
    (`TWIN_COVERAGE`), C8 (in no equation) flagged, within 5 min.

    On the shipped data (noise seeds 0 and 1) C9 is at +2.17 SE (K7 -1.28, K8 -0.26, K9 +0.92,
    C7 -1.15, mu_dynamic +0.40): d2 = 7.7 on 6 degrees of freedom (P(chi2 > 7.7) = 0.26). That
    is this noise: the Gauss-Newton step from the truth on the same noise, with a central
    finite-difference Jacobian, predicts C9 at +2.18 SE; the same Jacobian gives every
    standard error to 0.1 %; at the optimum the Gauss-Newton step is < 2e-5 SE (converged).
    Refits on three further pairs of noise seeds (10/11, 20/21, 30/31, chosen before the
    fits): largest |z| 0.97, 1.55 and 1.36 SE, d2 = 1.6, 5.6 and 3.8; with the shipped data
    one of 24 deviations beyond 2 SE (1.1 expected) and a pooled d2 of 18.7 on 24 (P = 0.77):
    the standard errors are not too small, and the 2.17 is chance."""
    from scipy.stats import chi2

    t0 = time.perf_counter()
    report = ex.run(str(tmp_path / "cal"))
    elapsed = time.perf_counter() - t0
    print(f"fit time {elapsed:.1f} s")
    from dctjax.jobs._calibrate import summary

    print(summary(report))
    names, z, d2 = _joint_z(report)
    for n, zn in zip(names, z, strict=True):
        r = report["parameters"][n]
        print(
            f"{n}: truth {data.TRUTH[n]:.6g} fitted {r['estimate']:.6g} +- "
            f"{r['std_error']:.3g} ({zn:+.2f} SE, {r['verdict']})"
        )
    limit = chi2.ppf(TWIN_COVERAGE, len(names))
    print(
        f"d2 = {d2:.2f} on {len(names)} parameters (limit {limit:.2f}; "
        f"P(chi2 > d2) = {chi2.sf(d2, len(names)):.2f})"
    )
    assert report["converged"]
    assert len(names) == 6 and d2 <= limit
    verdicts = {k: r["verdict"] for k, r in report["parameters"].items()}
    assert verdicts["driveline.C8"] == "not identifiable"
    assert sum(v == "identifiable" for v in verdicts.values()) >= 4
    # The fit's wall time (the 5-minute target) is reported, not asserted: it depends on the
    # machine's load, and speed is measured by benchmarks, not by timed assertions.
    print(f"six-parameter two-experiment fit: {elapsed:.0f} s (target {FIT_TIME_LIMIT:.0f} s)")


@pytest.mark.slow
def test_structural_mismatch_with_sensor_nuisances(tmp_path):
    """(b): data with a 5 ms torque delay, a 15 N m offset and twice the model's gearbox
    damping; with delay and offset fitted, the stiffnesses come back within 5 % and the
    report shows the residual structure per channel."""
    report = ex.run(str(tmp_path / "cal"), nuisance=("output_torque:delay,offset",), mismatch=True)
    from dctjax.jobs._calibrate import summary

    print(summary(report))
    for s in report["residual_structure"]:
        print(s)
    # Measured on the shipped data: K7 -3.0 %, K8 +0.5 %, K9 -0.07 %; delay 5.06 ms, offset
    # 14.8 N m; C7 takes up the missing gearbox damping (119 N m s/rad against 15).
    for name in ("driveline.K7", "driveline.K8", "driveline.K9"):
        r = report["parameters"][name]
        assert r["estimate"] == pytest.approx(data.TRUTH[name], rel=0.05), name
    delay = report["parameters"]["output_torque.delay"]["estimate"]
    assert delay == pytest.approx(5e-3, abs=1e-3)
    assert report["parameters"]["output_torque.offset"]["estimate"] == pytest.approx(15.0, abs=2.0)
    assert all(np.isfinite(s["lag1_autocorrelation"]) for s in report["residual_structure"])
    # The structure the model cannot fit shows in the shift's torque (measured: 1.76 x the
    # noise; the other channels ~1).
    shift_torque = next(
        s
        for s in report["residual_structure"]
        if s["channel"] == "output_torque" and s["index"] == 0
    )
    assert shift_torque["weighted_rms"] > 1.3
