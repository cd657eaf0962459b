"""The compiled Monte-Carlo batch: the sampled inputs put into the model, one engagement per
lane solved under `jax.vmap` (sharded over the local devices), its metrics extracted inside the
compiled program, the shared warm start at the solenoid command, and the differentiable
expected engagement time (`expected_engagement`, `engagement_gradients`)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._overrides import _Names
from .._simulate import SCENARIOS, STUDIES, simulate
from ..analysis._metrics import stage_time, synchroniser_quantities
from ..components import _synchroniser as sy
from ..dct._params import Params
from ..dct._powertrain import CL2, S2_STATES, initial_state, make_powertrain
from ..hybrid import (
    BATCH_CONFIG,
    NEVER,
    EventKind,
    SolverConfig,
    Status,
    fresh_memory,
    simulate_hybrid,
    status_code,
)
from ._montecarlo_sampling import Input
from ._montecarlo_summary import ENGAGEMENT_LIMIT

ENGAGEMENT_MARGIN = 0.2
"""s: the "engagement" horizon ends this long after the solenoid command `t_sync`. An estimate:
the baseline engages in 0.106 s (paper's Figure 6 timeline, `out/baseline/metrics.json`) and
the 16-alignment scan locks every lane within 0.16 s; 0.2 s leaves room for a slow
negative-flank indexing and ends before the shift preparation (0.95 s in the studies)."""

ENGAGEMENT_INTERVAL = 5e-3
"""s: output interval of the "engagement" horizon. The metrics come from event times and the
held actuator values on the last output row, not from the grid, so a coarse grid costs only
memory saved; 5 ms is 41 points over the horizon."""

EVENT_ALLOWANCE = 40
"""Phases kept for events on the engagement horizon (estimate: an engagement is 5 stage
events plus the CL1/S2 lock and slip events, ~10 in the 16-alignment scan; 4x margin).
The full study adds them to its own `max_phases` (192)."""

HORIZONS = ("engagement", "full")


SURROGATE_SCALE = 2e-3
"""s: scale of the smooth surrogate of P(engagement > limit),
mean(sigmoid((T - limit) / scale)) (estimate: ~2 % of the engagement time; the surrogate
differs from the step where |T - limit| < ~4 scale)."""


# --- the batch -----------------------------------------------------------------------------


def _get(module, path):
    for p in path:
        module = getattr(module, p)
    return module


def apply_inputs(params, scenario, keys: tuple[tuple[str, tuple[str, ...]], ...], values):
    """`(params, scenario)` with the traced `values` (d,) put at `keys` ((where, path), ...)."""
    for (where, path), v in zip(keys, values, strict=True):
        if where == "params":
            params = eqx.tree_at(lambda m, p=path: _get(m, p), params, v)
        else:
            scenario = eqx.tree_at(lambda m, p=path: _get(m, p), scenario, v)
    return params, scenario


def engagement_metrics(hybrid, schedule, full: bool = False) -> dict[str, jax.Array]:
    """`METRICS` (and `SHIFT_METRICS` if `full`) of one run (its `HybridSolution`) as jnp
    scalars, traceable under `vmap`: `_metrics.synchroniser_quantities` (the definitions and
    the outcome rule of `synchroniser_metrics`) on the final state's held actuator values and
    stage (`y_final`, `mode_final`; the same as the last valid output row, as they change only
    at events), with the solver's status and step count. NaN where undefined (no lock: no
    engagement time)."""
    h = hybrid
    m = synchroniser_quantities(
        h, schedule.t_sync, h.y_final.actuators[S2_STATES], h.mode_final.stage
    )
    m["status"] = status_code(h.status)
    m["solver_steps"] = jnp.sum(h.num_steps)
    if full:
        hit = (
            (h.event_coupling == CL2)
            & (h.event_kind == EventKind.LOCK)
            & (h.event_times >= schedule.t_torque)
        )
        t_lock = jnp.min(jnp.where(hit, h.event_times, NEVER))
        m["cl2_lock_s"] = jnp.where(t_lock < NEVER, t_lock, jnp.nan)
        m["shift_duration_s"] = jnp.where(t_lock < NEVER, t_lock - schedule.t_prep, jnp.nan)
    return {k: jnp.asarray(v, jnp.float64) for k, v in m.items()}


class Start(eqx.Module):
    """Where the batch's runs start: time (s), state and mode. The cold start is t = 0 from
    the study's steady initial state; a warm start is the state of one run of the study to
    `t_sync` (`prefix_start`), shared by every sample."""

    t0: jax.Array
    y0: Any
    mode0: Any


def _lane(params, scenario, config, start: Start | None, n_points: int):
    """The hybrid solve of one sample, without the output-grid evaluation of `simulate` (the
    metrics need the events and the final state only)."""

    system = make_powertrain(
        params, scenario.schedule, scenario.chamfer_alignment, scenario.engine_speed
    )
    if start is None:
        t0 = jnp.asarray(0.0)
        net = system.network
        y0, mode0 = initial_state(
            system,
            scenario.state,
            scenario.engine_speed,
            t0,
            fresh_memory(len(net.coupling_names), net.size),
        )
    else:
        t0, y0, mode0 = start.t0, start.y0, start.mode0
    ts = jnp.linspace(t0, scenario.t_end, n_points)
    return simulate_hybrid(system, y0, mode0, t0, scenario.t_end, ts, config)


@eqx.filter_jit
def _batch(params, scenario, config, keys, full, start, n_points, values):
    def one(v):
        p, sc = apply_inputs(params, scenario, keys, v)
        return engagement_metrics(_lane(p, sc, config, start, n_points), sc.schedule, full)

    return jax.vmap(one)(values)


@eqx.filter_jit
def _prefix_run(params, scenario, keys, v):

    p, s = apply_inputs(params, scenario, keys, v)
    h = simulate(s, p).hybrid
    return Start(h.t_final, h.y_final, h.mode_final), h.status, jnp.any(h.event_kind != 0)


def prefix_scenario(study):
    """The study to its solenoid command `t_sync` (the part every sample shares)."""
    t_sync = float(study.schedule.t_sync)
    points = max(2, math.ceil(t_sync / 0.04) + 1)
    return dataclasses.replace(
        study, t_end=t_sync, output_interval=t_sync / (points - 1), max_phases=24
    )


def prefix_start(params, study, inputs: Sequence[Input] = (), values=None) -> Start | None:
    """The warm start: the state at `t_sync` of one run of the study to there, or None
    (start cold) if the study has events before `t_sync` (their memory would be lost), the
    run did not finish, or a sampled input changes that state (checked by running the
    prefix again at the smallest and largest sample of each input: the state must be the
    same to the bit)."""

    if float(study.schedule.t_sync) <= 0.0:
        return None
    sc = prefix_scenario(study)
    keys = tuple((i.where, i.path) for i in inputs)

    def run(v):
        return _prefix_run(params, sc, keys, v)

    nominal = jnp.asarray(
        [float(_get(params if i.where == "params" else sc, i.path)) for i in inputs]
    )
    ref, status, events = run(nominal)
    if bool(status != Status.ok) or bool(events):
        return None
    if values is not None:
        for j in range(len(inputs)):
            for row in (int(np.argmin(values[:, j])), int(np.argmax(values[:, j]))):
                trial = nominal.at[j].set(values[row, j])
                other = run(trial)[0]
                same = jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), ref, other)
                if not all(jax.tree.leaves(same)):
                    return None
    return ref


def horizon_scenario(study, horizon: str = "engagement"):
    """The study cut to the engagement (`ENGAGEMENT_MARGIN` after `t_sync`, on the
    `ENGAGEMENT_INTERVAL` grid), or the whole study ("full")."""
    if horizon not in HORIZONS:
        raise ValueError(f"horizon: allowed {', '.join(HORIZONS)}, got {horizon!r}")
    if horizon == "full":
        return study
    dt = ENGAGEMENT_INTERVAL
    t_end = math.ceil(round((float(study.schedule.t_sync) + ENGAGEMENT_MARGIN) / dt, 6)) * dt
    t_end = min(t_end, study.t_end)
    points = round(t_end / dt) + 1
    return dataclasses.replace(
        study,
        t_end=t_end,
        output_interval=t_end / (points - 1),
        max_phases=EVENT_ALLOWANCE + 1 + math.ceil(points / 8),
    )


def batch_config(scenario, horizon: str = "engagement") -> SolverConfig:
    """`BATCH_CONFIG` sized for `scenario`'s grid: windows of ~32-40 ms, phases for every
    window and the events (the study's own `max_phases` for the full horizon)."""
    points = round(scenario.t_end / scenario.output_interval) + 1
    window = max(2, min(64, round(0.04 / scenario.output_interval)))
    events = EVENT_ALLOWANCE if horizon == "engagement" else scenario.max_phases
    return dataclasses.replace(
        BATCH_CONFIG, save_window=window, n_phases=events + 1 + math.ceil(points / window)
    )


def _mesh():
    devices = np.asarray(jax.local_devices())
    return jax.sharding.Mesh(devices, ("batch",), axis_types=(jax.sharding.AxisType.Auto,))


def run_batch(
    params,
    scenario,
    inputs: Sequence[Input],
    values: np.ndarray,
    config: SolverConfig,
    full: bool = False,
    start: Start | None = None,
) -> dict[str, np.ndarray]:
    """Metrics (numpy, (B,)) of the samples `values` (B, d), one compiled `vmap`, the batch
    sharded over the local devices (B a multiple of their number); from `start` (a
    `prefix_start`) or, if None, from t = 0."""
    keys = tuple((i.where, i.path) for i in inputs)
    mesh = _mesh()
    x = jnp.asarray(values, jnp.float64)
    if mesh.size > 1:
        x = jax.device_put(
            x, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch", None))
        )
    t0 = 0.0 if start is None else float(scenario.schedule.t_sync)
    n_points = max(2, round((scenario.t_end - t0) / scenario.output_interval) + 1)
    out = _batch(params, scenario, config, keys, full, start, n_points, x)
    return {k: np.asarray(v) for k, v in out.items()}


def _study(study, params):

    if isinstance(study, str):
        if study not in STUDIES:
            raise ValueError(f"study: allowed names {list(STUDIES)}, got {study!r}")
        study = SCENARIOS[study]()
    if study.state != 1:
        raise ValueError(
            f"study: a synchroniser study starts in State 1 (S2 open), got state {study.state}"
        )
    return study


# --- differentiable Monte-Carlo ------------------------------------------------------------


def expected_engagement(
    design: Mapping[str, Any],
    study,
    alignments,
    params=None,
    config: SolverConfig | None = None,
    limit: float = ENGAGEMENT_LIMIT,
    scale: float = SURROGATE_SCALE,
    horizon: str = "engagement",
):
    """(mean engagement time s, smooth P(engagement > limit)) over the fixed `alignments`
    (rad, (B,): common random numbers) at the design values `design` ({name: value}, names as
    `--set`, values traced), a differentiable function of the design:

        E[T] ~ mean(T_i),   P(T > limit) ~ mean(sigmoid((T_i - limit) / scale)).

    T_i is censored at the horizon (a lane that does not lock counts as `t_end - t_sync`, and
    its derivative is 0). `jax.grad` of either passes through the batch (`vmap` inside, the
    mean outside). For derivatives to compare with finite differences use constant steps
    (`SolverConfig(fixed_step=...)`: the adaptive solution is smooth only to ~rtol).
    """

    params = Params() if params is None else params
    study = _study(study, params)
    scenario = horizon_scenario(study, horizon)
    config = batch_config(scenario, horizon) if config is None else config
    keys, x = _design_keys(design, params, scenario)
    return _expected(
        params, scenario, config, keys, x, jnp.asarray(alignments, jnp.float64), limit, scale
    )


def _design_keys(design, params, scenario):

    names = _Names(params, scenario)
    keys = []
    for name in design:
        leaf = names.resolve(name, None)
        keys.append((leaf.where, leaf.path))
    x = (
        jnp.stack([jnp.asarray(v, jnp.float64) for v in design.values()])
        if design
        else jnp.zeros(0)
    )
    return tuple(keys) + (("scenario", ("chamfer_alignment",)),), x


def _times(params, scenario, config, keys, x, alignments):
    """Engagement times (s, (B,)) of the alignments, censored at the horizon."""

    def one(a):
        p, sc = apply_inputs(params, scenario, keys, jnp.concatenate([x, a[None]]))
        r = simulate(sc, p, config)
        t_lock = jnp.minimum(stage_time(r, sy.LOCKED, after=sc.schedule.t_sync), sc.t_end)
        return t_lock - sc.schedule.t_sync

    return jax.vmap(one)(alignments)


def _expected(params, scenario, config, keys, x, alignments, limit, scale):
    t = _times(params, scenario, config, keys, x, alignments)
    return jnp.mean(t), jnp.mean(jax.nn.sigmoid((t - limit) / scale))


def engagement_gradients(
    design: Mapping[str, Any],
    study,
    alignments,
    params=None,
    config: SolverConfig | None = None,
    horizon: str = "engagement",
):
    """Per-sample engagement times T_i (s, (B,)) over the fixed `alignments` (rad, (B,)) and
    their derivatives dT_i/d design (B, len(design)), in s per unit of each design value
    (`design`: {name: value}, names as `--set`), in forward mode (`jax.jacfwd`: one batch
    carrying a tangent per design value; `config` gets `adjoint="forward"`). The samples'
    gradients whose mean `expected_engagement`'s `jax.grad` gives; T_i censored as there.
    """

    params = Params() if params is None else params
    study = _study(study, params)
    scenario = horizon_scenario(study, horizon)
    config = batch_config(scenario, horizon) if config is None else config
    config = dataclasses.replace(config, adjoint="forward")
    keys, x = _design_keys(design, params, scenario)
    return _gradients(params, scenario, config, keys, x, jnp.asarray(alignments, jnp.float64))


@eqx.filter_jit
def _gradients(params, scenario, config, keys, x, alignments):
    def f(z):
        t = _times(params, scenario, config, keys, z, alignments)
        return t, t

    jac, t = jax.jacfwd(f, has_aux=True)(x)
    return t, jac
