"""Calibrate driveline stiffness and damping to measured shift data (Levenberg-Marquardt).

    python -m calibration.calibrate_driveline --measured shift.csv --out out/calibration
    python -m calibration.calibrate_driveline --synthetic --out out/calibration

Fits scale factors on the tyre/half-vehicle stiffness K9 = K11 and damping C9 = C10 (paper
Table 3; together they set the frequency and decay of the post-shift shuffle, the mode a
driveline engineer tunes) so that the `clutch-shift` scenario reproduces measured output torque
(N m) and engine speed (rad/s). Residuals are weighted by the measurement noise (`--torque-sigma`,
`--speed-sigma`); the fit is optimistix's Levenberg-Marquardt on the log of the factors, its
Jacobian by forward-mode autodiff through the hybrid solve with constant steps (`CONFIG`).
Standard errors come from the Gauss-Newton covariance at the optimum.

The measured file is a CSV with a header and the columns `t_s`, `output_torque_Nm`,
`engine_speed_radps`, sampled on any grid inside the scenario's [0, 1] s (interpolated onto the
1 ms output grid). No measured data ships with the project: `--synthetic` writes a twin
measurement (the model at SYNTHETIC_TRUTH plus seeded Gaussian noise) and fits it, which checks
the workflow and the identifiability of the two parameters.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import dctjax
from dctjax import SolverConfig, clutch_shift_scenario, output_torque, simulate
from dctjax._simulate import output_grid

PARAMETERS = ("tyre_stiffness", "tyre_damping")
"""Fitted factors on (K9 = K11, N m/rad) and (C9 = C10, N m s/rad)."""

SYNTHETIC_TRUTH = (1.25, 0.7)
"""Factors of the synthetic twin measurement (estimate: a stiffer tyre and a less damped one,
well away from the start at 1, 1)."""

TORQUE_SIGMA = 2.0
"""N m: output-torque noise (estimate: ~1 % of the ~200 N m signal, a strain-gauge shaft)."""

SPEED_SIGMA = 0.05
"""rad/s: engine-speed noise (estimate: a 60-tooth crank wheel at 1 kHz)."""

FIT_FROM = 0.3
"""s: residuals from here to the end (the torque phase, lock-up and shuffle; before it the run
is steady and carries no information on the tyre)."""

CONFIG = SolverConfig(adjoint="forward", fixed_step=5e-5)
"""Forward mode for the Jacobian; constant steps (5e-5 s, below Bosh3's stability limit of
1.4e-4 s for the 1.96 kHz shaft mode) make the residuals smooth to round-off in the factors.
With adaptive steps their ~1e-8 noise stalled Levenberg-Marquardt's termination test (30 steps
at the right factors, 1.2501 and 0.6997, without converging)."""


def model(factors, params=None):
    """(output torque (N,) N m, engine speed (N,) rad/s) of the clutch shift on its output grid
    (`output_grid`), with the tyre stiffness and damping scaled by `factors` (2,)."""
    params = dctjax.Params() if params is None else params
    d = params.driveline
    params = eqx.tree_at(lambda p: (p.driveline.K9, p.driveline.K11, p.driveline.C9,
                                    p.driveline.C10), params,
                         (d.K9 * factors[0], d.K11 * factors[0], d.C9 * factors[1],
                          d.C10 * factors[1]))
    scenario = clutch_shift_scenario()
    r = simulate(scenario, params, CONFIG)
    return output_torque(r, params), r.omega[:, 0]


def synthetic_measurement(seed=0, truth=SYNTHETIC_TRUTH):
    """Twin measurement: the model at `truth` plus Gaussian noise (TORQUE_SIGMA, SPEED_SIGMA)."""
    torque, speed = (np.asarray(a) for a in jax.jit(model)(jnp.asarray(truth)))
    ts = output_grid(clutch_shift_scenario())
    rng = np.random.default_rng(seed)
    return {"t_s": ts, "output_torque_Nm": torque + TORQUE_SIGMA * rng.standard_normal(ts.size),
            "engine_speed_radps": speed + SPEED_SIGMA * rng.standard_normal(ts.size)}


def read_measurement(path) -> dict:
    """Columns of a measured CSV (see the module docstring)."""
    data = np.genfromtxt(path, delimiter=",", names=True)
    missing = {"t_s", "output_torque_Nm", "engine_speed_radps"} - set(data.dtype.names or ())
    if missing:
        raise ValueError(f"{path}: missing columns {sorted(missing)}; need t_s, "
                         "output_torque_Nm, engine_speed_radps")
    return {k: np.asarray(data[k], float) for k in data.dtype.names}


def write_measurement(path, m):
    cols = ("t_s", "output_torque_Nm", "engine_speed_radps")
    np.savetxt(path, np.column_stack([m[c] for c in cols]), delimiter=",",
               header=",".join(cols), comments="")


def fit(measured: dict, torque_sigma=TORQUE_SIGMA, speed_sigma=SPEED_SIGMA, max_steps=30):
    """Levenberg-Marquardt fit of the factors; returns a dict with the factors, their standard
    errors, the fitted parameter values, the weighted RMS residual and the iterations."""
    for name, v in (("torque_sigma", torque_sigma), ("speed_sigma", speed_sigma)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"calibrate: {name} must be a finite value > 0, got {v}")
    ts = output_grid(clutch_shift_scenario())
    t = np.asarray(measured["t_s"])
    if t.min() > FIT_FROM or t.max() < ts[-1] - 0.1:
        raise ValueError(f"calibrate: the measurement covers {t.min():g}..{t.max():g} s; it must "
                         f"cover {FIT_FROM:g}..{ts[-1] - 0.1:g} s of the clutch shift")
    sel = (ts >= FIT_FROM) & (ts <= t.max())
    tq = np.interp(ts[sel], t, measured["output_torque_Nm"])
    w = np.interp(ts[sel], t, measured["engine_speed_radps"])
    idx = np.flatnonzero(sel)

    def residuals(log_factors, _):
        torque, speed = model(jnp.exp(log_factors))
        return jnp.concatenate([(torque[idx] - tq) / torque_sigma, (speed[idx] - w) / speed_sigma])

    solver = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6)
    sol = optx.least_squares(residuals, solver, jnp.zeros(2), max_steps=max_steps, throw=False)
    if sol.result != optx.RESULTS.successful:
        raise RuntimeError(f"calibrate: Levenberg-Marquardt did not converge in {max_steps} "
                           f"steps ({sol.result}); last factors {np.exp(np.asarray(sol.value))}")
    log_f = sol.value
    # Jacobian and residual at the optimum from one compiled forward-mode pass.
    jac, res = (np.asarray(a) for a in jax.jit(jax.jacfwd(
        lambda x: (residuals(x, None),) * 2, has_aux=True))(log_f))
    cov = np.linalg.inv(jac.T @ jac)
    factors = np.exp(np.asarray(log_f))
    d = dctjax.Params().driveline
    return {
        "parameters": list(PARAMETERS),
        "factors": factors.tolist(),
        # Standard errors of the factors from those of their logs (delta method).
        "factor_std_errors": (factors * np.sqrt(np.diag(cov))).tolist(),
        "K9_K11_Nm_per_rad": float(d.K9) * float(factors[0]),
        "C9_C10_Nms_per_rad": float(d.C9) * float(factors[1]),
        "weighted_rms_residual": float(np.sqrt(np.mean(res**2))),
        "iterations": int(sol.stats["num_steps"]),
        "samples": int(idx.size),
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--measured", type=Path, help="CSV: t_s, output_torque_Nm, engine_speed_radps")
    src.add_argument("--synthetic", action="store_true", help="fit a twin measurement")
    p.add_argument("--torque-sigma", type=float, default=TORQUE_SIGMA)
    p.add_argument("--speed-sigma", type=float, default=SPEED_SIGMA)
    p.add_argument("--out", type=Path, default=Path("out/calibration"))
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.synthetic:
        measured = synthetic_measurement()
        write_measurement(a.out / "synthetic_measurement.csv", measured)
    else:
        measured = read_measurement(a.measured)
    result = fit(measured, a.torque_sigma, a.speed_sigma)
    if a.synthetic:
        result["synthetic_truth"] = list(SYNTHETIC_TRUTH)
    (a.out / "calibration.json").write_text(json.dumps(result, indent=1))
    for n, f, e in zip(PARAMETERS, result["factors"], result["factor_std_errors"], strict=True):
        print(f"{n}: factor {f:.5f} +- {e:.5f}")
    print(f"weighted RMS residual {result['weighted_rms_residual']:.3f} "
          f"({result['samples']} samples x 2, {result['iterations']} iterations); "
          f"wrote {a.out}/calibration.json")
    return result


if __name__ == "__main__":
    main()
