"""Monte-Carlo over a manoeuvre (`manoeuvre_monte_carlo`, `dctjax montecarlo --study NAME` with
a manoeuvre of `MANOEUVRE_SCENARIOS`): the chamfer alignment (uniform over one pitch), both
clutches' friction coefficients together (`friction`, a factor) and any scalar parameter by
its `--set` name (the clutches' own coefficients `clutch1.mu_dynamic`, ..., their actuation
lag `clutch1.pressure_lag`, which delays the fill to the kiss point, the controller's values
`schedule.kp`, `schedule.kiss_pressure`, ...), solved as `jax.vmap` batches of whole runs, with
the comfort metrics of `manoeuvre_metrics` extracted inside the compiled batch
(`manoeuvre_lane_metrics`). The summary holds each metric's mean, spread and quantiles and
the stall, clash and solver-failure counts.

The paper's model has no fill dead time: its actuation is a first-order lag from command to
pressure, and the piston fill is the return spring's preload (`_clutch`); the lag
`clutchN.pressure_lag` is the fill quantity it has.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from .._output import WorkFolder, provenance, save_npz, write_csv, write_json
from .._simulate import SCENARIOS, SHIFT_SCENARIOS, simulate
from ..analysis._metrics import (
    SHUFFLE_WINDOW,
    clutch_energies,
    jerk_measures,
    manoeuvre_window,
    output_torque,
    shuffle_measures,
    torque_level,
)
from ..dct._params import Params
from ..hybrid import NEVER, Status, status_code
from ._montecarlo_batch import apply_inputs
from ._montecarlo_sampling import check_run_arguments, sample_inputs
from ._montecarlo_summary import CONFIDENCE, wilson_interval
from ._optimise_manoeuvre import with_clutch_friction

MANOEUVRE_SCENARIOS = SHIFT_SCENARIOS
"""The manoeuvres `dctjax montecarlo --study` accepts besides the paper's studies."""
JOB = "montecarlo"
IDLE = 80.0
"""rad/s: the engine's idle (parameters.md s.2), below which a sample counts as stalled."""
FRICTION = "friction"
"""The derived quantity: a factor (-) on both clutches' static and dynamic friction
coefficients (the +-20 % of the closed-loop robustness checks)."""
FRICTION_BOUNDS = (0.0, 5.0, False)
"""-: the friction factor's allowed range (estimate: positive, at most 5 times nominal)."""

METRICS = (
    "shift_duration_s",
    "rms_jerk_mps3",
    "peak_jerk_mps3",
    "vdv_mps175",
    "torque_hole_Nm",
    "torque_hole_area_Nms",
    "clutch1_energy_J",
    "clutch2_energy_J",
    "engine_speed_min_radps",
    "shuffle_amplitude_Nm",
    "energy_residual_rel",
)
"""The per-sample metrics (the names of `manoeuvre_metrics`)."""


def manoeuvre_lane_metrics(result, params: Params, scenario) -> dict[str, jax.Array]:
    """`METRICS` of one run as jnp scalars, traceable under `vmap` (the definitions of
    `manoeuvre_metrics`), with `status`, `stalled` (engine below `IDLE`) and `clash` (S2,
    locked at the start, left its lock)."""
    ts = result.ts
    valid = result.valid
    last = jnp.max(jnp.where(valid, jnp.arange(ts.shape[0]), 0))
    t_last = ts[last]
    start, end, _ = manoeuvre_window(result, scenario)
    done = end < NEVER
    stop = jnp.where(done, jnp.minimum(end, t_last), t_last)
    before = torque_level(result, params, (jnp.maximum(0.0, start - 0.05), start))
    after_end = jnp.minimum(stop + SHUFFLE_WINDOW, t_last)
    peak, rms, vdv = jerk_measures(result, params, start, after_end)
    w = ((ts >= start) & (ts <= stop)).astype(ts.dtype)
    below = jnp.maximum(before - jnp.nan_to_num(output_torque(result, params)), 0.0)
    dt = ts[1] - ts[0]
    e1, e2 = clutch_energies(result)
    amp, _ = shuffle_measures(result, params, stop, after_end)
    engine = jnp.where(valid, result.speed("theta1"), jnp.inf)
    work = result.work[last, list(result.work_names).index("work_T_E")]
    s2_lock = result.coupling("locks", "S2")  # (time,) 1 where S2 is locked
    shift = hasattr(scenario.schedule, "shift_type")
    return {
        "shift_duration_s": jnp.where(done & shift, end - start, jnp.nan),
        "rms_jerk_mps3": rms,
        "peak_jerk_mps3": peak,
        "vdv_mps175": vdv,
        "torque_hole_Nm": jnp.max(below * w),
        "torque_hole_area_Nms": jnp.sum(below * w) * dt,
        "clutch1_energy_J": e1,
        "clutch2_energy_J": e2,
        "engine_speed_min_radps": jnp.min(engine),
        "shuffle_amplitude_Nm": amp,
        "energy_residual_rel": jnp.abs(result.energy_residual[last]) / jnp.abs(work),
        "status": jnp.asarray(status_code(result.hybrid.status), jnp.float64),
        "stalled": jnp.asarray(jnp.min(engine) <= IDLE, jnp.float64),
        # A clash: S2, engaged at the start, lets go of its lock within the run.
        "clash": jnp.asarray((s2_lock[0] == 1.0) & jnp.any(valid & (s2_lock != 1.0)), jnp.float64),
    }


@eqx.filter_jit
def _batch(params, scenario, keys, values, friction):
    def one(v, f):
        p, sc = apply_inputs(params, scenario, keys, v)
        p = with_clutch_friction(p, f)
        r = simulate(sc, p, check=False)
        return manoeuvre_lane_metrics(r, p, sc)

    return jax.vmap(one)(values, friction)


def _summary(table: Mapping[str, np.ndarray]) -> dict:
    n = int(table["status"].size)
    ok = table["status"] == status_code(Status.ok)
    out: dict[str, Any] = {"n": n, "solver_ok": int(ok.sum()), "metrics": {}}
    for k in METRICS:
        v = np.asarray(table[k], float)[ok]
        fin = v[np.isfinite(v)]
        out["metrics"][k] = (
            {
                "mean": float(np.mean(fin)),
                "std": float(np.std(fin, ddof=1)) if fin.size > 1 else 0.0,
                "min": float(np.min(fin)),
                "q05": float(np.quantile(fin, 0.05)),
                "q50": float(np.quantile(fin, 0.5)),
                "q95": float(np.quantile(fin, 0.95)),
                "max": float(np.max(fin)),
                "finite": int(fin.size),
            }
            if fin.size
            else {"finite": 0}
        )
    for k in ("stalled", "clash"):
        count = int(np.sum(table[k] > 0))
        lo, hi = wilson_interval(count, n)
        out[k] = {"count": count, "p": count / n, "interval": [lo, hi], "confidence": CONFIDENCE}
    return out


def manoeuvre_monte_carlo(
    study: str,
    n: int = 64,
    *,
    vary: Mapping[str, Any] | None = None,
    seed: int = 0,
    chunk_size: int = 16,
    sampler: str = "sobol",
    params: Params | None = None,
    out: str | None = None,
    progress: bool = True,
) -> tuple[dict[str, np.ndarray], dict]:
    """Monte-Carlo of the manoeuvre `study` (a name in `MANOEUVRE_SCENARIOS`): `n` samples of
    the chamfer alignment (uniform over one pitch) and each input of `vary` ({name:
    distribution or its text}: `FRICTION`, or a `--set` name of a scalar parameter), in
    compiled `vmap` batches of `chunk_size` whole runs (the last padded). With `out`, writes
    `samples.csv`, `summary.json` and `chunks/` through the shared output module. Returns
    (table, summary)."""
    if study not in MANOEUVRE_SCENARIOS:
        raise ValueError(
            f"study: a manoeuvre is one of {', '.join(MANOEUVRE_SCENARIOS)}, got {study!r}"
        )
    check_run_arguments(n, chunk_size, seed, sampler)
    params = Params() if params is None else params
    scenario = SCENARIOS[study]()
    inputs, values = sample_inputs(
        params, scenario, vary, n, seed, sampler, {FRICTION: ("-", FRICTION_BOUNDS)}
    )
    model = [i for i in inputs if i.where != "derived"]
    keys = tuple((i.where, i.path) for i in model)
    factor = values[:, len(model)] if len(inputs) > len(model) else np.ones(n)
    chunk = int(min(chunk_size, n))
    work = None
    if out is not None:
        manifest = {
            "kind": "dctjax monte-carlo of a manoeuvre",
            "study": study,
            "n": int(n),
            "seed": int(seed),
            "sampler": sampler,
            "chunk_size": chunk,
            "inputs": {
                i.name: "uniform over one pitch"
                if i.distribution is None
                else i.distribution.text()
                for i in inputs
            },
        }
        work = WorkFolder(out, JOB, manifest)
    rows: list[dict[str, np.ndarray]] = []
    n_chunks = math.ceil(n / chunk)
    bar = tqdm(total=n_chunks, desc=f"monte-carlo {study}", unit="chunk") if progress else None
    for k in range(n_chunks):
        idx = np.arange(k * chunk, min((k + 1) * chunk, n))
        x, f = values[idx, : len(model)], factor[idx]
        if idx.size < chunk:  # pad with the last sample: one shape, one compile
            x = np.concatenate([x, np.repeat(x[-1:], chunk - idx.size, axis=0)])
            f = np.concatenate([f, np.repeat(f[-1:], chunk - idx.size)])
        m = _batch(params, scenario, keys, jnp.asarray(x), jnp.asarray(f))
        data = {"sample": idx} | {i.column: values[idx, j] for j, i in enumerate(inputs)}
        data |= {key: np.asarray(v)[: idx.size] for key, v in m.items()}
        rows.append(data)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    table = {c: np.concatenate([r[c] for r in rows]) for c in rows[0]}
    summary = _summary(table)
    summary["provenance"] = provenance(
        scenario,
        params,
        None,
        None,
        study=study,
        n=int(n),
        seed=int(seed),
        sampler=sampler,
        inputs={i.name: str(i.distribution.text() if i.distribution else "pitch") for i in inputs},
    )
    if work is not None:

        def write(folder):
            write_csv(f"{folder}/samples.csv", table)
            write_json(f"{folder}/summary.json", summary)
            save_npz(f"{folder}/samples.npz", table)

        work.finish(write)
    return table, summary
