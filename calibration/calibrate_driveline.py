"""Calibrate driveline stiffness and damping to shift and tip-in data (`dctjax.calibrate`).

    python -m calibration.calibrate_driveline --out out/calibration            # the examples
    python -m calibration.calibrate_driveline --quick --out out/calibration    # 2 parameters

The example experiments are `examples/clutch_shift.toml` (the 3rd-to-4th upshift) and
`examples/tip_in.toml` (a throttle step from cruise), with the twin measurements that
`make_example_data` writes (the model at its `TRUTH` plus noise; generated here if absent).
The full fit is the six driveline and clutch parameters of `FIT` with their ties, plus the
damping C8, which Table 3 lists but no equation uses (the report must call it not
identifiable); `--quick` fits the tyre stiffness and damping (K9 = K11, C9 = C10) from the
shift alone. The same as a command:

    dctjax calibrate --experiment calibration/examples/clutch_shift.toml:calibration/examples/clutch_shift.csv \\
        --fit driveline.K9 --fit driveline.C9 --tie K11=K9 --tie C10=C9 --out out/calibration
"""

from __future__ import annotations

import argparse
from pathlib import Path

from calibration import make_example_data as data
from dctjax.jobs import _calibrate as cal

FIT = (
    "driveline.K7",
    "driveline.K8",
    "driveline.K9",
    "driveline.C7",
    "driveline.C9",
    "clutch2.mu_dynamic:bounded:0.05:0.3",
    "driveline.C8",
)
"""Fitted parameters (log transform unless bounded; mu_dynamic within 0.05-0.3, estimate: the
range of wet-clutch linings in ATF)."""

TIES = ("K10=K8", "K11=K9", "C10=C9")
"""The two half-shafts and tyres are alike (paper Table 3 gives them equal values)."""

QUICK_FIT = ("driveline.K9", "driveline.C9")
QUICK_TIES = ("K11=K9", "C10=C9")
QUICK_KNOWN = ("driveline.K9", "driveline.K11", "driveline.C9", "driveline.C10")
"""The quick fit's parameters with their ties: the others are set to the twin's values."""


def experiments(names, folder: Path = data.HERE, mismatch: bool = False):
    """(scenario.toml, measured.csv) pairs; the CSVs are generated if absent."""
    suffix = "_mismatch" if mismatch else ""
    pairs = []
    for seed, name in enumerate(data.EXPERIMENTS):
        if name not in names:
            continue
        csv = folder / f"{name}{suffix}.csv"
        if not csv.exists():
            ts, channels = data.measurement(name, seed, mismatch)
            cal.write_csv(str(csv), ts, channels)
        pairs.append((str(data.EXPERIMENTS[name]), str(csv)))
    return pairs


def run(
    out: str | None, quick: bool = False, nuisance=(), mismatch: bool = False, max_steps: int = 100
) -> dict:
    """The example fit (`FIT` from both experiments, or `QUICK_FIT` from the shift)."""
    names = ("clutch_shift",) if quick else tuple(data.EXPERIMENTS)
    pairs = experiments(names, mismatch=mismatch)
    if quick:  # the other twin values are known: a scenario that sets them
        import tempfile

        known = Path(tempfile.mkdtemp(prefix="dctjax-quick-")) / "clutch_shift_known.toml"
        pairs = [(data.known_scenario("clutch_shift", known, QUICK_KNOWN), pairs[0][1])]
    return cal.calibrate(
        pairs,
        QUICK_FIT if quick else FIT,
        QUICK_TIES if quick else TIES,
        nuisance,
        noise=data.NOISE,
        out=out,
        max_steps=max_steps,
    )


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument(
        "--mismatch",
        action="store_true",
        help="fit the mismatched data (sensor "
        "delay and offset, another gearbox damping) with delay and offset nuisances",
    )
    p.add_argument("--out", default="out/calibration")
    a = p.parse_args(argv)
    report = run(a.out, a.quick, ("output_torque:delay,offset",) if a.mismatch else (), a.mismatch)
    print(cal.summary(report))
    for name, value in data.TRUTH.items():
        r = report["parameters"].get(name)
        if r is not None:
            print(
                f"{name}: truth {value:.6g}, fitted {r['estimate']:.6g} +- "
                f"{r['std_error']:.3g} ({(r['estimate'] - value) / r['std_error']:+.2f} SE)"
            )
    return report


if __name__ == "__main__":
    main()
