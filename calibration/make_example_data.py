"""Write the synthetic example measurements of `calibration/examples/` (twin data).

    python -m calibration.make_example_data [--mismatch]

The model of each example scenario at `TRUTH` (overrides on the default parameters), sampled
every `SAMPLE_INTERVAL` s, plus seeded Gaussian noise of `NOISE` per channel, written in the
CSV convention of `dctjax.jobs._calibrate.read_csv` (`time [s]`, `output_torque [N m]`, ...).
`--mismatch` writes the structurally mismatched variant: a 5 ms delay and a 15 N m offset on
the torque sensor and a gearbox damping (`driveline.shaft_damping_ratio`) of 0.04 instead of
the model's 0.02.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dctjax.jobs import _calibrate as cal

HERE = Path(__file__).parent / "examples"
EXPERIMENTS = {"clutch_shift": HERE / "clutch_shift.toml", "tip_in": HERE / "tip_in.toml"}
CHANNELS = ("output_torque", "theta1_dot")

TRUTH = {
    "driveline.K7": 488000.0 * 1.2,
    "driveline.K8": 49000.0 * 0.8,
    "driveline.K10": 49000.0 * 0.8,
    "driveline.K9": 20000.0 * 1.25,
    "driveline.K11": 20000.0 * 1.25,
    "driveline.C7": 10.0 * 1.5,
    "driveline.C9": 40.0 * 0.7,
    "driveline.C10": 40.0 * 0.7,
    "clutch2.mu_dynamic": 0.13,
}
"""The twin's values (estimates: 20-50 % away from the defaults, so a fit has to move)."""

NOISE = {"output_torque": 2.0, "theta1_dot": 0.05}
"""Noise per channel: N m (estimate: ~1 % of the ~200 N m signal, a strain-gauge shaft) and
rad/s (estimate: a 60-tooth crank wheel at 1 kHz)."""

SAMPLE_INTERVAL = 2e-3
"""s: the measured files' sampling (estimate: 500 Hz logging; twice the model's 1 ms grid, so
the files stay a few hundred rows and the import interpolates)."""

MISMATCH = {
    "delay": {"output_torque": 5e-3},
    "offset": {"output_torque": 15.0},
    "truth": {"driveline.shaft_damping_ratio": 0.04},
}
"""The structurally mismatched variant (`--mismatch`)."""


def known_scenario(name: str, path: Path, fitted: tuple[str, ...]) -> str:
    """Write a scenario TOML for experiment `name` that sets every `TRUTH` value not in
    `fitted` (the parameters a smaller fit takes as known); returns its path."""
    text = EXPERIMENTS[name].read_text()
    lines = [f"{k} = {v!r}" for k, v in TRUTH.items() if k not in fitted]
    head, _, rest = text.partition("\n[")  # top-level keys must precede any table
    body = head + "\n" + "\n".join(lines) + "\n" + (("[" + rest) if rest else "")
    path.write_text(body)
    return str(path)


def measurement(name: str, seed: int, mismatch: bool = False):
    """`(ts, channels)` of one example experiment, sampled every SAMPLE_INTERVAL."""
    truth = dict(TRUTH, **(MISMATCH["truth"] if mismatch else {}))
    ts, data = cal.twin_data(
        str(EXPERIMENTS[name]),
        CHANNELS,
        truth,
        NOISE,
        seed=seed,
        delay=MISMATCH["delay"] if mismatch else None,
        offset=MISMATCH["offset"] if mismatch else None,
    )
    k = int(round(SAMPLE_INTERVAL / (ts[1] - ts[0])))
    return ts[::k], {c: v[::k] for c, v in data.items()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mismatch", action="store_true")
    p.add_argument("--out", type=Path, default=HERE)
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    for seed, name in enumerate(EXPERIMENTS):
        ts, data = measurement(name, seed, a.mismatch)
        path = a.out / (name + ("_mismatch" if a.mismatch else "") + ".csv")
        cal.write_csv(str(path), ts, data)
        print(f"wrote {path} ({ts.size} rows)")


if __name__ == "__main__":
    main()
