"""Calibration: fit parameters to measured experiments (Levenberg-Marquardt, forward mode).

**What is fitted.** Any parameter by the names `--set` takes (`driveline.K9`, `C7`,
`clutch2.mu_dynamic`; `_overrides`), each through a transform: `log` (default; value =
start * exp(x), for positive parameters, so x is the relative change) or `bounded` (value =
lo + (hi - lo) * sigmoid(x)); ties (`K11=K9`: K11 takes K9's fitted value); and sensor nuisance
parameters per channel, shared by the experiments that measure it (`delay` s, `gain`, `offset`
in the channel's unit): the model's channel is `gain * y(t - delay) + offset`.

**What it is fitted to.** Experiments, each a scenario (a TOML file: `scenario = "<name in
SCENARIOS>"`, optional `fit_window = [t0, t1]` (s), and any overrides `with_overrides` accepts)
and a measurement (`read_measurement`: CSV or MDF4). Channels (`CHANNELS`): coordinate speeds
(`theta1_dot` ...), `output_torque`, shaft torques (`shaft_K7` ...) and clutch slips
(`slip_CL1` ...), with the names and units of `signals.csv`. Each measured channel is checked
and resampled (linear interpolation) onto the model's output grid inside the fit window.

**How.** Residuals `(model - measured) / sigma` of every channel and experiment, concatenated;
sigma per channel given or estimated from the data (`estimate_noise`). optimistix's
Levenberg-Marquardt with a forward-mode Jacobian (`SolverConfig(adjoint="forward")`, constant
steps so that the cost is smooth to round-off). At the optimum: the Gauss-Newton covariance
scaled by the residual variance, standard errors, correlations, the Jacobian's singular values
and directions, a verdict per parameter (`verdict`), the Fisher information by channel, and the
residual structure per channel (RMS, lag-1 autocorrelation).

**Where.** The inputs (channels, readers, experiments, the fit specification) are in
`_calibrate_data`; this module assembles the problem, solves it, analyses the optimum and
writes the report (through the shared output module, `dctjax._output`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._output import OutputFolder, provenance, write_json, write_text
from .._overrides import with_overrides
from .._simulate import Scenario, output_grid, simulate
from ..analysis._plots import _pyplot, _save
from ..dct._params import Params
from ..hybrid import SolverConfig
from ._calibrate_data import CHANNELS as CHANNELS
from ._calibrate_data import NOISE_FLOOR as NOISE_FLOOR
from ._calibrate_data import UNITS as UNITS
from ._calibrate_data import Channel as Channel
from ._calibrate_data import Experiment as Experiment
from ._calibrate_data import FitParameter as FitParameter
from ._calibrate_data import Nuisance as Nuisance
from ._calibrate_data import Transform as Transform
from ._calibrate_data import _set
from ._calibrate_data import estimate_noise as estimate_noise
from ._calibrate_data import experiment as experiment
from ._calibrate_data import fit_parameters as fit_parameters
from ._calibrate_data import model_channel as model_channel
from ._calibrate_data import parse_fit as parse_fit
from ._calibrate_data import parse_nuisance as parse_nuisance
from ._calibrate_data import read_csv as read_csv
from ._calibrate_data import read_mdf as read_mdf
from ._calibrate_data import read_measurement as read_measurement
from ._calibrate_data import read_scenario as read_scenario
from ._calibrate_data import write_csv as write_csv

# --------------------------------------------------------------------------------------------
# The fit

FIXED_STEP = 1e-4
"""s: constant step of the calibration solves (`SolverConfig.fixed_step`): below Bosh3's
stability limit of 1.4e-4 s for the ~1.96 kHz shaft mode (`SolverConfig`), so the residuals are
smooth to round-off in the parameters; 5e-5 s changed the fitted values of the twin fit by
much less than their standard errors (estimate from the two-parameter fit) at twice the cost."""

IDENTIFIABLE_RSE = 0.10
"""Verdict thresholds (estimates: a parameter known to 10 % is usable for design; beyond 50 %
the data say little more than its order of magnitude). The relative standard error is that of
the value for a log transform and that of the fitted variable's natural scale otherwise
(delay: 1 ms, offset: the channel's noise level, bounded: the logit)."""
WEAKLY_RSE = 0.50
NULL_SINGULAR = 1e-8
"""Singular values below this fraction of the largest span a null space: parameters with a
loading > 0.5 on such a direction are not identifiable from these channels (estimate: ~sqrt of
float64's resolution through the Gauss-Newton matrix)."""


PRIOR_WEIGHT = 1e-3
"""Weight of a weak prior on the fitted variables: residual rows `PRIOR_WEIGHT * x` (a prior
standard deviation of 1000 in x: a factor e^1000 for a log transform). It leaves an identified
parameter unchanged (its data term is >= 1e4 times larger in the twin fits) but pins a
direction the data do not see, which LM otherwise wanders along without meeting its
termination test (seen with C3: 40 steps at the noise level without converging). The
report's standard errors and verdicts use the data's Jacobian alone."""

TOLERANCE = 1e-4
"""LM's rtol and atol (estimate): steps stop when the fitted variables change by < 1e-4 (a
relative 1e-4 for a log transform, far below any standard error worth reporting) and the
weighted residuals by < 1e-4 of a noise level. 1e-6 met round-off in the cost of the six-
parameter fit (rejected steps at a constant cost)."""


def verdict(rse: float, null_loading: float) -> str:
    """'identifiable', 'weakly identifiable' or 'not identifiable' (thresholds above)."""
    if null_loading > 0.5 or not np.isfinite(rse) or rse >= WEAKLY_RSE:
        return "not identifiable"
    return "identifiable" if rse < IDENTIFIABLE_RSE else "weakly identifiable"


class Problem(eqx.Module):
    """The assembled least-squares problem: experiments, fitted and nuisance parameters, noise
    levels per channel (`sigma`, channel unit) and the solver config."""

    experiments: tuple[Experiment, ...]
    fits: tuple[FitParameter, ...]
    nuisances: tuple[Nuisance, ...]
    sigma: dict
    config: SolverConfig

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.fits] + [n.name for n in self.nuisances]

    def x0(self) -> np.ndarray:
        return np.array(
            [f.transform.start(f.start) for f in self.fits] + [0.0] * len(self.nuisances)
        )

    def values(self, x):
        """Fitted values (model parameters then nuisances) from the variables x (p,)."""
        out = [f.transform.value(x[i], f.start) for i, f in enumerate(self.fits)]
        k = len(self.fits)
        for j, n in enumerate(self.nuisances):
            xi = x[k + j]
            if n.kind == "offset":
                out.append(self.sigma[n.channel] * xi)
            else:
                out.append(n.transform.value(xi, n.start))
        return out

    def apply(self, e: Experiment, values):
        p, s = e.params, e.scenario
        for f, v in zip(self.fits, values, strict=False):
            for where, path in ((f.where, f.path),) + tuple((w, pa) for _, w, pa in f.tied):
                if where == "params":
                    p = _set(p, path, jnp.asarray(v, jnp.float64))
                else:
                    s = _set(s, path, jnp.asarray(v, jnp.float64))
        return p, s

    def predict(self, e: Experiment, x) -> jax.Array:
        """Model channels of experiment `e` on its fit grid, sensor model applied, (nc, n)."""
        values = self.values(x)
        p, s = self.apply(e, values)
        result = simulate(s, p, self.config)
        ts = jnp.asarray(output_grid(e.scenario))
        sensor = {
            (n.channel, n.kind): v
            for n, v in zip(self.nuisances, values[len(self.fits) :], strict=True)
        }
        rows = []
        for c in e.channels:
            y = model_channel(result, p, c)
            delay = sensor.get((c, "delay"))
            if delay is not None:  # y(t - delay), held at the first value before the start
                y = jnp.interp(ts - delay, ts, y)
            y = y[e.index] * sensor.get((c, "gain"), 1.0) + sensor.get((c, "offset"), 0.0)
            rows.append(y)
        return jnp.stack(rows)

    def residuals(self, x) -> jax.Array:
        """Weighted residuals (model - measured) / sigma of every experiment, concatenated."""
        return jnp.concatenate(
            [
                (
                    (self.predict(e, x) - e.measured)
                    / jnp.array([self.sigma[c] for c in e.channels])[:, None]
                ).ravel()
                for e in self.experiments
            ]
        )

    def row_channels(self) -> list[tuple[int, str]]:
        """(experiment index, channel) of every residual row, in `residuals`' order."""
        return [(i, c) for i, e in enumerate(self.experiments) for c in e.channels for _ in e.index]


def problem(
    experiments: Sequence[Experiment],
    fits,
    ties=(),
    nuisance: Sequence[str] = (),
    noise: dict | None = None,
    config: SolverConfig | None = None,
) -> Problem:
    """Assemble and check a `Problem` (no solve). `noise`: channel -> sigma in its unit
    (default: `estimate_noise` of the raw data, pooled over the experiments)."""
    if not experiments:
        raise ValueError("calibrate: no experiment (--experiment SCENARIO.toml:MEASURED)")
    if not fits:
        raise ValueError("calibrate: nothing to fit (--fit NAME)")
    e0 = experiments[0]
    fitted = fit_parameters(e0.params, e0.scenario, fits, ties)
    nuis: list[Nuisance] = []
    for text in nuisance:
        for n in parse_nuisance(text) if isinstance(text, str) else (text,):
            if n.name in [m.name for m in nuis]:
                raise ValueError(f"--nuisance {n.name}: given twice")
            if not any(n.channel in e.channels for e in experiments):
                raise ValueError(f"--nuisance {n.name}: no experiment measures {n.channel!r}")
            nuis.append(n)
    measured = sorted({c for e in experiments for c in e.channels})
    sigma = {}
    for c in measured:
        given = None if noise is None else noise.get(c)
        if given is not None:
            if not (isinstance(given, (int, float)) and np.isfinite(given) and given > 0):
                raise ValueError(f"--noise {c}: must be a finite number > 0, got {given!r}")
            sigma[c] = float(given)
        else:
            sigma[c] = float(
                np.median([estimate_noise(e.raw[c].values) for e in experiments if c in e.channels])
            )
    for c in noise or {}:
        if c not in measured:
            raise ValueError(
                f"--noise {c}: no experiment measures this channel (measured: "
                f"{', '.join(measured)})"
            )
    n_phases = max(e.scenario.max_phases for e in experiments)
    config = (
        SolverConfig(adjoint="forward", fixed_step=FIXED_STEP, n_phases=n_phases)
        if config is None
        else config
    )
    return Problem(tuple(experiments), fitted, tuple(nuis), sigma, config)


def _lag1(r: np.ndarray) -> float:
    r = r - r.mean()
    d = float(r @ r)
    return float(r[1:] @ r[:-1] / d) if d > 0 else float("nan")


def analyse(prob: Problem, x: np.ndarray, jac: np.ndarray, res: np.ndarray) -> dict:
    """The report at the optimum x (p,): estimates, standard errors, correlations, singular
    values and directions, verdicts, Fisher information by channel, residual structure."""
    m, p = jac.shape
    u, sv, vt = np.linalg.svd(jac, full_matrices=False)
    null = sv < NULL_SINGULAR * sv[0]
    # Residual variance (1 if the noise levels are right) on m - rank degrees of freedom: a
    # direction the data do not see (a null column) fits nothing and takes none.
    dof = max(m - int(np.sum(~null)), 1)
    s2 = float(res @ res) / dof
    inv = np.where(null, 0.0, 1.0 / np.where(null, 1.0, sv) ** 2)
    cov_x = s2 * (vt.T * inv) @ vt  # pseudo-inverse of J^T J, scaled
    se_x = np.sqrt(np.diag(cov_x))
    null_loading = (vt[null] ** 2).sum(axis=0) if null.any() else np.zeros(p)
    values = [float(v) for v in prob.values(jnp.asarray(x))]
    # d value / d x for the standard errors of the values (delta method).
    dvdx = np.asarray(jax.jacfwd(lambda z: jnp.stack(prob.values(z)))(jnp.asarray(x))).diagonal()
    se_v = np.abs(dvdx) * se_x
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.sqrt(np.diag(cov_x))
        corr = cov_x / np.outer(d, d)
    kinds = [f.transform.kind for f in prob.fits] + [n.transform.kind for n in prob.nuisances]
    rse = np.where(np.array(kinds) == "log", se_v / np.maximum(np.abs(values), 1e-300), se_x)
    rse = np.where(null_loading > 0.5, np.inf, rse)
    rows = prob.row_channels()
    channels = sorted({c for _, c in rows})
    fisher = {}
    for c in channels:
        sel = np.array([rc == c for _, rc in rows])
        fisher[c] = np.einsum("ij,ij->j", jac[sel], jac[sel])
    total = sum(fisher.values())
    residual_structure = []
    start = 0
    for i, e in enumerate(prob.experiments):
        for c in e.channels:
            r = res[start : start + e.index.size]
            start += e.index.size
            residual_structure.append(
                {
                    "experiment": e.source,
                    "channel": c,
                    "samples": int(r.size),
                    "weighted_rms": float(np.sqrt(np.mean(r**2))),
                    "rms": float(np.sqrt(np.mean(r**2)) * prob.sigma[c]),
                    "mean": float(np.mean(r) * prob.sigma[c]),
                    "lag1_autocorrelation": _lag1(r),
                    "unit": CHANNELS[c],
                    "index": i,
                }
            )
    names = prob.names
    params = {}
    for j, n in enumerate(names):
        params[n] = {
            "estimate": values[j],
            "start": (
                prob.fits[j].start
                if j < len(prob.fits)
                else prob.nuisances[j - len(prob.fits)].start
            ),
            "std_error": float(se_v[j]),
            "relative_std_error": float(rse[j]),
            "transform": kinds[j],
            "verdict": verdict(float(rse[j]), float(null_loading[j])),
            "tied": [t for t, _, _ in prob.fits[j].tied] if j < len(prob.fits) else [],
            "fisher_share_by_channel": {
                c: float(fisher[c][j] / total[j]) if total[j] > 0 else 0.0 for c in channels
            },
        }
    return {
        "parameters": params,
        "names": names,
        "correlation": corr.tolist(),
        "singular_values": sv.tolist(),
        "condition_number": float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf"),
        # Without the null directions: how well the parameters the data see are determined.
        "condition_number_without_null": float(sv[0] / sv[~null][-1]),
        "singular_directions": [
            {
                "singular_value": float(sv[k]),
                "direction": dict(zip(names, vt[k].tolist(), strict=True)),
            }
            for k in range(p)
        ],
        "residual_variance": s2,
        "weighted_rms_residual": float(np.sqrt(np.mean(res**2))),
        "residuals": int(m),
        "residual_structure": residual_structure,
        "noise": dict(prob.sigma),
        "thresholds": {
            "identifiable_rse": IDENTIFIABLE_RSE,
            "weakly_rse": WEAKLY_RSE,
            "null_singular": NULL_SINGULAR,
        },
    }


def jacobian_once(f: Callable) -> Callable:
    """`f` (x (p,) -> r (m,)) with a custom JVP that forms the whole forward-mode Jacobian
    (`jax.jacfwd`: one solve carrying p tangents) and applies it to the tangent.

    optimistix's LM linearises the residuals at every step (`jax.linearize`) and then
    materialises the Jacobian from the linear function (a vmap over p tangents), so its
    compiled step held the solve three times over (primal, linearisation, vmapped tangents;
    ~3.5 min of compile for the six-parameter fit). With this JVP the step holds one jacfwd
    of the solve and a matrix product."""
    jf = jax.jacfwd(lambda x: (f(x),) * 2, has_aux=True)

    @jax.custom_jvp
    def g(x):
        return f(x)

    @g.defjvp
    def g_jvp(primals, tangents):
        (x,), (t,) = primals, tangents
        jac, r = jf(x)
        return r, jac @ t

    return g


def _progress(**kw):
    jax.debug.print(
        "  LM step {}: cost {} (accepted {})",
        kw["num_steps"][1],
        kw["loss_last_accepted_step"][1],
        kw["accepted_steps"][1],
    )


class CalibrationError(RuntimeError):
    """Levenberg-Marquardt did not converge or a solve failed (the report is not written)."""


def solve(
    prob: Problem,
    max_steps: int = 100,
    rtol: float = TOLERANCE,
    atol: float = TOLERANCE,
    progress: bool | Callable = True,
) -> tuple[dict, np.ndarray]:
    """Fit `prob`; return the report (`analyse`) with the fit's statistics (`converged`: False
    if LM used `max_steps` without meeting its tolerances; the report is then that of the last
    accepted values), and the weighted residuals (m,) there. Raises `CalibrationError` if a
    residual or the Jacobian is not finite (a model solve stopped early or diverged)."""
    t0 = time.perf_counter()
    verbose = (_progress if progress is True else progress) if progress else False
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, verbose=verbose)
    residuals = jacobian_once(prob.residuals)
    sol = optx.least_squares(
        lambda x, _: jnp.concatenate([residuals(x), PRIOR_WEIGHT * x]),
        solver,
        jnp.asarray(prob.x0()),
        max_steps=max_steps,
        throw=False,
    )
    x = np.asarray(sol.value)
    # The Jacobian at the last accepted values from LM's own linearisation (its tangent part
    # only: a second jacfwd of the residuals compiled for ~70 s in the six-parameter fit).
    info = sol.state.f_info
    m = info.residual.size - x.size  # without the prior rows
    jac = np.asarray(eqx.filter_jit(lambda op: op.as_matrix())(info.jac))[:m]
    res = np.asarray(info.residual)[:m]
    if not (np.all(np.isfinite(res)) and np.all(np.isfinite(jac))):
        raise CalibrationError(
            "non-finite residuals or Jacobian at the optimum: a model solve "
            "stopped early (raise the scenario's max_phases) or diverged"
        )
    report = analyse(prob, x, jac, res)
    report["converged"] = bool(sol.result == optx.RESULTS.successful)
    report["lm_result"] = str(sol.result)
    report["iterations"] = int(sol.stats["num_steps"])
    report["fit_time_s"] = time.perf_counter() - t0
    report["x"] = x.tolist()
    return report, res


# --------------------------------------------------------------------------------------------
# Outputs


def calibrated_overrides(prob: Problem, report: dict) -> dict[str, float]:
    """Dotted names (those `with_overrides` accepts) -> fitted values, ties included."""
    out = {}
    for f in prob.fits:
        v = report["parameters"][f.name]["estimate"]
        out[".".join(f.path)] = v
        for _, _, path in f.tied:
            out[".".join(path)] = v
    return out


def _toml(prob: Problem, report: dict, overrides: dict[str, float]) -> str:
    lines = [
        "# Calibrated parameters (dctjax calibrate); load with",
        "# dctjax simulate --config calibrated.toml. Standard errors in calibration.json.",
    ]
    notes = {}
    for f in prob.fits:
        r = report["parameters"][f.name]
        note = f"  # {r['verdict']}, std error {r['std_error']:.3g}"
        if r["verdict"] == "not identifiable":
            note += " (the data do not move it: about its start value)"
        for path in (f.path,) + tuple(p for _, _, p in f.tied):
            notes[".".join(path)] = note
    tables: dict[str, list[str]] = {}
    for name, v in overrides.items():
        head, _, last = name.rpartition(".")
        tables.setdefault(head, []).append(f"{last} = {v!r}{notes.get(name, '')}")
    for head, body in tables.items():
        lines += [""] + ([f"[{head}]"] if head else []) + body
    return "\n".join(lines) + "\n"


def plot(prob: Problem, report: dict, residuals: np.ndarray, folder: str) -> list[str]:
    """Figures: measured vs fitted and residuals per experiment and channel (the fitted
    channels from the weighted `residuals` at the optimum, so no solve); correlations."""
    plt = _pyplot()
    files = []
    start = 0
    for i, e in enumerate(prob.experiments):
        n = e.index.size * len(e.channels)
        r = residuals[start : start + n].reshape(len(e.channels), -1)
        start += n
        fitted = e.measured + r * np.array([prob.sigma[c] for c in e.channels])[:, None]
        nc = len(e.channels)
        fig, axes = plt.subplots(2, nc, figsize=(5 * nc, 6), squeeze=False, sharex=True)
        for j, c in enumerate(e.channels):
            axes[0, j].plot(e.ts, e.measured[j], ".", ms=2, label="measured")
            axes[0, j].plot(e.ts, fitted[j], "-", label="fitted")
            axes[0, j].set_title(f"{e.name}: {c}")
            axes[0, j].set_ylabel(f"{c} [{CHANNELS[c]}]")
            axes[0, j].legend()
            axes[1, j].plot(e.ts, e.measured[j] - fitted[j], lw=0.7)
            axes[1, j].set_ylabel(f"residual [{CHANNELS[c]}]")
            axes[1, j].set_xlabel("time [s]")
        files.append(_save(fig, folder, f"fit_{i + 1}.png"))
    corr = np.array(report["correlation"], float)
    names = report["names"]
    fig, ax = plt.subplots(figsize=(1 + 0.7 * len(names), 0.8 + 0.6 * len(names)))
    im = ax.imshow(np.nan_to_num(corr), vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(len(names)), names, rotation=60, ha="right")
    ax.set_yticks(range(len(names)), names)
    fig.colorbar(im, ax=ax, label="correlation")
    ax.set_title("Parameter correlations")
    files.append(_save(fig, folder, "correlation.png"))
    return files


def calibrate(
    experiments: Sequence[Experiment | tuple[str, str]],
    fit: Sequence,
    tie: Sequence[str] = (),
    nuisance: Sequence[str] = (),
    noise: dict | None = None,
    out: str | None = None,
    channels: Sequence[str] | None = None,
    params: Params | None = None,
    max_steps: int = 100,
    progress=True,
    figures: bool = True,
    config: SolverConfig | None = None,
) -> dict:
    """Fit parameters to experiments; write the report into `out` (if given).

    `experiments`: `Experiment`s or `(scenario.toml, measured.csv|.mf4)` pairs; `fit`: names
    (`parse_fit`); `tie`: `"K11=K9"`; `nuisance`: `"output_torque:delay,offset"`; `noise`:
    channel -> sigma (default: estimated). `out`: a folder that receives `calibration.json`
    (strict JSON: estimates, standard errors, correlations, verdicts, provenance),
    `calibrated.toml` (`dctjax simulate --config`) and the figures, written atomically: every
    input and the folder are checked before any solve, and nothing is written if the fit
    fails. Returns the report. `ValueError` for a bad input, `CalibrationError` for a fit that
    fails, `OutputError` for an output folder that cannot be written.
    """
    exps = [
        e if isinstance(e, Experiment) else experiment(e[0], e[1], channels, params)
        for e in experiments
    ]
    prob = problem(exps, fit, tie, nuisance, noise, config)
    folder = OutputFolder(out, "calibrate") if out is not None else None  # checked now
    try:
        report, residuals = solve(prob, max_steps=max_steps, progress=progress)
    except BaseException:
        if folder is not None:
            folder.discard()
        raise
    overrides = calibrated_overrides(prob, report)
    report["calibrated_overrides"] = overrides
    report["provenance"] = provenance(
        config=prob.config,
        experiments=[e.source for e in exps],
        fit=[f if isinstance(f, str) else f[0] for f in fit],
        tie=list(tie),
        nuisance=[n if isinstance(n, str) else n.name for n in nuisance],
        noise_given=dict(noise or {}),
    )
    if folder is None:
        return report
    with folder:
        files = plot(prob, report, residuals, folder.path) if figures else []
        report["figures"] = [os.path.join(out, os.path.basename(f)) for f in files]
        write_text(os.path.join(folder.path, "calibrated.toml"), _toml(prob, report, overrides))
        write_json(os.path.join(folder.path, "calibration.json"), report)
    return report


def summary(report: dict) -> str:
    """A table of estimates, standard errors and verdicts for the console."""
    lines = [f"{'parameter':<28} {'estimate':>12} {'std error':>11} {'rel':>7}  verdict"]
    for n, r in report["parameters"].items():
        lines.append(
            f"{n:<28} {r['estimate']:>12.6g} {r['std_error']:>11.3g} "
            f"{r['relative_std_error']:>7.2g}  {r['verdict']}"
        )
    if not report.get("converged", True):
        lines.append(
            f"NOT CONVERGED: {report['lm_result']} after {report['iterations']} "
            "steps; the values are the last accepted ones"
        )
    lines.append(
        f"condition number {report['condition_number']:.3g}; weighted RMS residual "
        f"{report['weighted_rms_residual']:.3f}; {report['iterations']} LM steps; "
        f"{report['fit_time_s']:.1f} s"
    )
    return "\n".join(lines)


def _model_data(
    scenario: Scenario, params: Params, channels: Sequence[str], config: SolverConfig | None = None
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Model channels on the output grid (for twin data): `(ts, {name: values})`."""
    config = (
        SolverConfig(fixed_step=FIXED_STEP, n_phases=scenario.max_phases)
        if config is None
        else config
    )
    r = simulate(scenario, params, config)
    return (output_grid(scenario), {c: np.asarray(model_channel(r, params, c)) for c in channels})


def twin_data(
    scenario_path: str,
    channels: Sequence[str],
    truth: dict[str, Any],
    noise: dict[str, float],
    seed: int = 0,
    delay: dict | None = None,
    offset: dict | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A synthetic measurement: the model of a scenario TOML at `truth` (overrides), with a
    sensor `delay` (s) and `offset` per channel and seeded Gaussian noise (sigma per channel)."""
    p, sc, _, _ = read_scenario(scenario_path)
    p, sc = with_overrides(p, sc, truth)
    ts, data = _model_data(sc, p, channels)
    rng = np.random.default_rng(seed)
    out = {}
    for c in channels:
        y = data[c]
        if delay and c in delay:
            y = np.interp(ts - delay[c], ts, y)
        y = y + (offset or {}).get(c, 0.0)
        out[c] = y + noise[c] * rng.standard_normal(ts.size)
    return ts, out
