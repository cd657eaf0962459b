"""Where the RMS jerk of a `dctjax optimise` result comes from: its start and best schedules
re-simulated (exact friction law, the study's horizon) on the study's chamfer alignments, and
each lane's mean-square jerk over the cost window split by the shift's phases (preparation,
torque phase, inertia phase, after the CL2 lock-up), with the synchroniser's lock and the
time of the largest jerk.

    python -m optimise.jerk_sources out/optimise-robust
"""

from __future__ import annotations

import argparse
import dataclasses
import os

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import dctjax
from dctjax._overrides import toml_overrides, with_overrides
from dctjax._simulate import SCENARIOS
from dctjax.analysis._metrics import shift_times, stage_time, vehicle_jerk
from dctjax.components import _synchroniser as sy
from dctjax.dct._params import parameter_set
from dctjax.hybrid import NEVER
from dctjax.jobs._optimise import load_study, profile_scenario

PHASES = ("preparation", "torque", "inertia", "after lock-up")


def schedule_scenario(path: str, scenario):
    """The scenario with the knot-profile schedule of the schedule TOML at `path`."""
    overrides, origins = toml_overrides(path)
    overrides.pop("parameter_set", None)
    _, sc = with_overrides(
        dctjax.Params(), profile_scenario(scenario, overrides), overrides, origins
    )
    return sc


def lanes(sc, params, alignments, t_end):
    """Per alignment: RMS jerk over [t_prep, t_end] (m/s^3), the share of its mean square in
    each of `PHASES`, the S2 lock (s), the time of the largest |jerk| (s)."""
    rows = []
    for a in alignments:
        s = eqx.tree_at(lambda x: x.chamfer_alignment, sc, jnp.asarray(a))
        s = dataclasses.replace(s, t_end=t_end)
        r = dctjax.simulate(s, params)
        ts, jerk = np.asarray(r.ts), np.asarray(vehicle_jerk(r, params))
        t_torque, t_break, t_lock = (float(x) for x in shift_times(r, s.schedule))
        t_prep = float(s.schedule.t_prep)
        t_break = t_break if t_break < NEVER else t_torque
        edges = [t_prep, t_torque, t_break, t_lock, t_end + 1.0]
        w = ts >= t_prep
        total = float(np.sum(jerk[w] ** 2))
        shares = [
            float(np.sum(jerk[(ts >= lo) & (ts < hi)] ** 2)) / total
            for lo, hi in zip(edges[:-1], edges[1:], strict=True)
        ]
        peak = float(ts[w][np.argmax(np.abs(jerk[w]))])
        rows.append(
            {
                "alignment": float(a),
                "rms_jerk": float(np.sqrt(np.mean(jerk[w] ** 2))),
                "shares": shares,
                "t_s2_lock": float(stage_time(r, sy.LOCKED, after=0.0)),
                "t_lock": t_lock,
                "peak_t": peak,
            }
        )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="a completed `dctjax optimise` output folder")
    args = ap.parse_args(argv)
    study = load_study(os.path.join(args.out, "study.toml"))
    params = parameter_set(study.parameter_set)
    scenario = dataclasses.replace(
        SCENARIOS[study.study](), output_interval=study.solver.output_interval
    )
    pitch = float(sy.pitch(params.synchroniser))
    k = study.robust.alignments
    alignments = float(scenario.chamfer_alignment) + pitch * np.arange(k) / k
    t_end = study.solver.horizon
    for label in ("start", "best"):
        sc = schedule_scenario(os.path.join(args.out, f"{label}_schedule.toml"), scenario)
        rows = lanes(sc, params, alignments, t_end)
        print(
            f"\n{label}: lane, RMS jerk, share of mean-square jerk by phase, S2 lock, lock-up, peak"
        )
        print(
            "| lane | RMS jerk (m/s^3) | "
            + " | ".join(PHASES)
            + " | S2 lock (s) | CL2 lock (s) | peak |jerk| at (s) |"
        )
        print("|---" * (len(PHASES) + 5) + "|")
        for i, r in enumerate(rows):
            shares = " | ".join(f"{100 * x:.1f} %" for x in r["shares"])
            print(
                f"| {i} | {r['rms_jerk']:.2f} | {shares} | {r['t_s2_lock']:.4f} | "
                f"{r['t_lock']:.4f} | {r['peak_t']:.4f} |"
            )
        v = np.array([r["rms_jerk"] for r in rows])
        print(
            f"mean {v.mean():.2f}, q90 {np.quantile(v, 0.9):.2f}, argmax lane {int(np.argmax(v))}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
