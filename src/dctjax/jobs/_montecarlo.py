"""Monte-Carlo over the chamfer alignment (and any other traced input) of a synchroniser study.

The alignment of a sleeve tooth against the dog-roof apex when the ring unblocks is not set by
the design: it is uniform over one tooth pitch. `monte_carlo` samples it (and, optionally,
other inputs by parameter name with a distribution), runs the samples as `jax.vmap` batches
("chunks", a bounded memory), sharded over the local devices, extracts the engagement metrics
inside the compiled batch (vectorised, from the event arrays and the final state) and writes
a per-sample table, a summary with confidence intervals and figures. The samples share the
study up to the solenoid command `t_sync` (the alignment acts only from ring unblocking), so
by default that part is solved once and every sample starts from its state (`prefix_start`,
where that provably changes nothing but the step sequence); the batch then solves 0.2 s of
engagement instead of 0.9 s of study.

A run with an output folder writes one file per chunk (`chunks/chunk_NNNNN.npz`, atomically)
beside a `manifest.json` of everything that sets the samples and the model; a run into a
folder with a matching manifest takes the finished chunks from it and computes only the rest,
so an interrupted run resumes. Processes (`process_index`, `process_count`; by default those
of `jax.distributed`) each take every `process_count`-th chunk into the same folder; the one
that finds every chunk present writes the table.

`expected_engagement` is the differentiable side: the mean engagement time over a fixed set
of samples (common random numbers) and a smooth surrogate of P(engagement > limit), a
function of design parameters that `jax.grad` passes through.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import math
import os
import re
import statistics
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..analysis._metrics import PARTIAL_CLASH_SPEED, EngagementOutcome, stage_time
from ..components import _synchroniser as sy
from ..dct._powertrain import (
    BACK,
    CL2,
    CONTACT_FLANK,
    CONTACT_SLIP,
    IMPULSE,
    INTERLOCK_SLIP,
)
from ..hybrid import BATCH_CONFIG, EVENT_LOCK, EVENT_SYSTEM, NEVER, SolverConfig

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

ENGAGEMENT_LIMIT = 0.12
"""s: engagement time (solenoid command to S2 lock) above which an engagement counts as slow
in the summary (estimate: the baseline's 0.106 s plus ~15 %)."""

SURROGATE_SCALE = 2e-3
"""s: scale of the smooth surrogate of P(engagement > limit),
mean(sigmoid((T - limit) / scale)) (estimate: ~2 % of the engagement time; the surrogate
differs from the step where |T - limit| < ~4 scale)."""

MAX_SAMPLES = 10_000_000
"""The most samples `monte_carlo` accepts (estimate: ~50 sims/s on 2 cores is 2 days; more is
more likely a typo than a study)."""

HORIZONS = ("engagement", "full")
SAMPLERS = ("sobol", "kronecker", "random")
OUTCOMES = tuple(EngagementOutcome)
"""Outcome codes of the table: the index into this tuple."""

FLANKS = {1.0: "positive", -1.0: "negative", 0.0: "none (tooth gap)"}

METRICS = (
    "first_free_fly_s",
    "speed_sync_s",
    "ring_unblock_s",
    "free_fly_s",
    "indexing_s",
    "sync_engagement_s",
    "sync_lock_s",
    "sync_lock_impulse_Nms",
    "sleeve_max_backtravel_mm",
    "contact_flank",
    "indexing_relative_speed_radps",
    "interlock_relative_speed_radps",
    "outcome",
    "status",
    "solver_steps",
)
"""Per-sample columns (`synchroniser_metrics`'s definitions and units); `contact_flank` is +1,
-1 or 0 (`FLANKS`), `outcome` an index into `OUTCOMES`, `status` the `STATUS_*` code. The table
adds `sample` (index) and the inputs before them and `warm_start` (1 where the sample started
from the shared state at `t_sync`) after them."""

SHIFT_METRICS = ("cl2_lock_s", "shift_duration_s")
"""Extra columns of the "full" horizon (s): CL2 lock-up after the torque phase starts, and
from the shift preparation to it."""

MANIFEST = "manifest.json"


# --- distributions -------------------------------------------------------------------------


class AbstractDistribution(eqx.Module):
    """A one-dimensional distribution, sampled by its quantile function from a uniform."""

    @abc.abstractmethod
    def ppf(self, u: np.ndarray) -> np.ndarray:
        """Quantile function on u in (0, 1), numpy in, numpy out."""

    @abc.abstractmethod
    def text(self) -> str:
        """The `--vary` spelling, e.g. `normal(0.12, 0.01)`."""


class Uniform(AbstractDistribution):
    """Uniform on [low, high)."""

    low: float
    high: float

    def __check_init__(self):
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.low < self.high):
            raise ValueError(f"uniform(a, b): needs finite a < b, got ({self.low}, {self.high})")

    def ppf(self, u):
        return self.low + (self.high - self.low) * np.asarray(u)

    def text(self):
        return f"uniform({self.low!r}, {self.high!r})"


class Normal(AbstractDistribution):
    """Normal with `mean` and standard deviation `std` (> 0)."""

    mean: float
    std: float

    def __check_init__(self):
        if not (math.isfinite(self.mean) and math.isfinite(self.std) and self.std > 0):
            raise ValueError(
                f"normal(mean, std): needs finite mean and std > 0, got ({self.mean}, {self.std})"
            )

    def ppf(self, u):
        inv = np.vectorize(statistics.NormalDist(self.mean, self.std).inv_cdf, otypes=[float])
        # The low-discrepancy points can be exactly 0; keep them off the infinite tails.
        return inv(np.clip(np.asarray(u, float), 1e-12, 1 - 1e-12))

    def text(self):
        return f"normal({self.mean!r}, {self.std!r})"


_DISTRIBUTIONS = {"uniform": Uniform, "normal": Normal}
_CALL = re.compile(r"^\s*([a-z]+)\s*\((.*)\)\s*$")


def parse_distribution(text: str) -> AbstractDistribution:
    """`"normal(0.12, 0.01)"` or `"uniform(a, b)"` (numbers in the parameter's unit)."""
    m = _CALL.match(text)
    if not m or m.group(1) not in _DISTRIBUTIONS:
        raise ValueError(
            f"distribution {text!r}: expected one of "
            f"{', '.join(k + '(a, b)' for k in _DISTRIBUTIONS)}"
        )
    try:
        args = [float(a) for a in m.group(2).split(",")]
    except ValueError:
        raise ValueError(f"distribution {text!r}: the arguments must be numbers") from None
    if len(args) != 2:
        raise ValueError(f"distribution {text!r}: expected two numbers, got {len(args)}")
    return _DISTRIBUTIONS[m.group(1)](*args)


def parse_vary(items: Sequence[str]) -> dict[str, AbstractDistribution]:
    """CLI `--vary name=distribution` items into `{name: distribution}`."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--vary expects name=distribution, got {item!r}")
        name, dist = (p.strip() for p in item.split("=", 1))
        if not name:
            raise ValueError(f"--vary expects name=distribution, got {item!r} (no name)")
        try:
            out[name] = parse_distribution(dist)
        except ValueError as e:
            raise ValueError(f"--vary {name}: {e}") from None
    return out


# --- inputs --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Input:
    """A sampled input: where it lives (`"params"` or `"scenario"`), its field path, its
    dotted name, unit, declared bounds and distribution."""

    where: str
    path: tuple[str, ...]
    name: str
    unit: str
    bounds: tuple
    distribution: AbstractDistribution | None  # None: the alignment over one pitch

    @property
    def column(self) -> str:
        return self.name


def resolve_inputs(params, scenario, vary: Mapping[str, Any] | None) -> list[Input]:
    """The chamfer alignment (uniform over one pitch unless `vary` names it) then each input
    of `vary` ({name: distribution or its text}), resolved like `--set` names; settings
    (static) and non-scalar parameters are refused."""
    from .._overrides import _Names

    names = _Names(params, scenario)
    inputs = [
        Input(
            "scenario",
            ("chamfer_alignment",),
            "chamfer_alignment",
            "rad",
            (-np.pi, np.pi, True),
            None,
        )
    ]
    for name, dist in (vary or {}).items():
        if isinstance(dist, str):
            try:
                dist = parse_distribution(dist)
            except ValueError as e:
                raise ValueError(f"--vary {name}: {e}") from None
        if not isinstance(dist, AbstractDistribution):
            raise ValueError(f"--vary {name}: expected a distribution, got {dist!r}")
        leaf = names.resolve(name, None)
        meta = leaf.field.metadata
        if "kind" in meta or "unit" not in meta:
            raise ValueError(
                f"--vary {name}: {leaf.label} is a static setting (it sets the "
                "shape or horizon of the solve) and cannot be sampled"
            )
        if np.ndim(leaf.current) != 0:
            raise ValueError(
                f"--vary {name}: {leaf.label} is an array; only scalar parameters can be sampled"
            )
        full = ".".join(leaf.path)
        inp = Input(leaf.where, leaf.path, full, meta["unit"], meta["bounds"], dist)
        if leaf.path == ("chamfer_alignment",):
            inputs[0] = inp
        elif any(i.path == inp.path and i.where == inp.where for i in inputs):
            raise ValueError(f"--vary {name}: {full} is given twice")
        else:
            inputs.append(inp)
    return inputs


def _check_bounds(inp: Input, x: np.ndarray) -> None:
    lo, hi, inclusive = inp.bounds
    bad = ~np.isfinite(x) | (x > hi) | ((x < lo) if inclusive else (x <= lo))
    if bad.any():
        v = x[np.flatnonzero(bad)[0]]
        bracket = "[" if inclusive else "("
        raise ValueError(
            f"--vary {inp.name}: {int(bad.sum())} of {x.size} samples outside "
            f"the allowed range {bracket}{lo:g}, {hi:g}] {inp.unit} (e.g. {float(v)!r}); "
            "narrow the distribution"
        )


def uniforms(n: int, d: int, seed: int, sampler: str = "sobol") -> np.ndarray:
    """(n, d) points in [0, 1): scrambled Sobol (scipy), a Kronecker sequence (the
    generalised golden ratio, shifted by a seeded random offset: Cranley-Patterson rotation)
    or pseudo-random (numpy's PCG64), all reproducible from `seed`."""
    if sampler == "sobol":
        try:
            from scipy.stats import qmc
        except ImportError:
            raise ValueError(
                "sampler 'sobol' needs scipy; install it or use sampler='kronecker'"
            ) from None
        with warnings.catch_warnings():
            # n not a power of 2 loses Sobol's balance property, not its low discrepancy.
            warnings.filterwarnings("ignore", message=".*balance properties.*")
            return qmc.Sobol(d, scramble=True, seed=seed).random(n)
    rng = np.random.default_rng(seed)
    if sampler == "kronecker":
        # phi_d: the root of x^(d+1) = x + 1 (Roberts' R_d sequence).
        phi = 2.0
        for _ in range(50):
            phi = (1.0 + phi) ** (1.0 / (d + 1))
        alpha = (1.0 / phi) ** np.arange(1, d + 1)
        k = np.arange(1, n + 1)[:, None]
        return np.mod(rng.random(d) + k * alpha, 1.0)
    if sampler == "random":
        return rng.random((n, d))
    raise ValueError(f"sampler: allowed {', '.join(SAMPLERS)}, got {sampler!r}")


def check_samples(params, scenario, inputs: Sequence[Input], values: np.ndarray) -> None:
    """Validate the samples that hold the smallest and largest value of each input (the
    modules' checks across fields, e.g. static >= dynamic cone friction): a `ValueError`
    naming the input. Not every sample is rebuilt (a few ms each), so a check that fails only
    inside the range is not seen."""
    from .._overrides import with_overrides

    for j, inp in enumerate(inputs):
        if inp.distribution is None:
            continue
        for row in (int(np.argmin(values[:, j])), int(np.argmax(values[:, j]))):
            given = {
                ("params." if i.where == "params" else "scenario.") + i.name: float(values[row, k])
                for k, i in enumerate(inputs)
                if i.distribution is not None
            }
            try:
                with_overrides(params, scenario, given)
            except ValueError as e:
                raise ValueError(
                    f"--vary {inp.name}: sample {row} is not a valid model "
                    f"({e}); narrow the distribution"
                ) from None


def draw(inputs: Sequence[Input], n: int, seed: int, sampler: str, pitch: float) -> np.ndarray:
    """(n, len(inputs)) sampled values in each input's unit."""
    u = uniforms(n, len(inputs), seed, sampler)
    cols = []
    for j, inp in enumerate(inputs):
        x = (u[:, j] - 0.5) * pitch if inp.distribution is None else inp.distribution.ppf(u[:, j])
        _check_bounds(inp, x)
        cols.append(np.asarray(x, np.float64))
    return np.stack(cols, axis=1)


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
    scalars: the definitions of `_metrics.synchroniser_metrics` written with `jnp.where`, so
    that they trace under `vmap`. The held actuator values and the stage are those of the
    final state (`y_final`, `mode_final`; the same as the last valid output row, as they
    change only at events). NaN where undefined (no lock: no engagement time)."""
    t_sync = schedule.t_sync
    h = hybrid

    def first(stage):
        hit = (h.event_kind == EVENT_SYSTEM) & (h.event_stage == stage) & (h.event_times >= t_sync)
        return jnp.min(jnp.where(hit, h.event_times, NEVER))

    t = {k: first(k) for k in range(1, 6)}
    nan = jnp.nan

    def span(a, b):
        return jnp.where((a < NEVER) & (b < NEVER), b - a, nan)

    acts = h.y_final.actuators
    locked = t[sy.LOCKED] < NEVER
    chamfer = t[sy.INDEXING] < NEVER
    unblocked = t[sy.RING_UNBLOCK] < NEVER
    final_stage = h.mode_final.stage
    interlock = jnp.where(locked, acts[INTERLOCK_SLIP], nan)
    code = {o: OUTCOMES.index(o) for o in OUTCOMES}
    outcome = jnp.where(
        locked & ~unblocked,
        code[EngagementOutcome.CLASH],
        jnp.where(
            locked,
            jnp.where(
                jnp.abs(interlock) > PARTIAL_CLASH_SPEED,
                code[EngagementOutcome.PARTIAL_CLASH],
                code[EngagementOutcome.CLEAN],
            ),
            jnp.where(
                final_stage == sy.SPEED_SYNC,
                code[EngagementOutcome.BLOCK_OUT],
                code[EngagementOutcome.NOT_ENGAGED],
            ),
        ),
    )
    m = {
        "first_free_fly_s": span(t_sync, t[sy.SPEED_SYNC]),
        "speed_sync_s": span(t[sy.SPEED_SYNC], t[sy.RING_UNBLOCK]),
        "ring_unblock_s": span(t[sy.RING_UNBLOCK], t[sy.SECOND_FREE_FLY]),
        "free_fly_s": span(t[sy.SECOND_FREE_FLY], jnp.where(chamfer, t[sy.INDEXING], t[sy.LOCKED])),
        "indexing_s": jnp.where(
            chamfer, span(t[sy.INDEXING], t[sy.LOCKED]), jnp.where(locked, 0.0, nan)
        ),
        "sync_engagement_s": span(t_sync, t[sy.LOCKED]),
        "sync_lock_s": jnp.where(locked, t[sy.LOCKED], nan),
        "sync_lock_impulse_Nms": jnp.where(locked, acts[IMPULSE], nan),
        "sleeve_max_backtravel_mm": acts[BACK] * 1e3,
        "contact_flank": acts[CONTACT_FLANK],
        "indexing_relative_speed_radps": jnp.where(locked | chamfer, acts[CONTACT_SLIP], nan),
        "interlock_relative_speed_radps": interlock,
        "outcome": outcome,
        "status": h.status,
        "solver_steps": jnp.sum(h.num_steps),
    }
    if full:
        hit = (
            (h.event_coupling == CL2)
            & (h.event_kind == EVENT_LOCK)
            & (h.event_times >= schedule.t_torque)
        )
        t_lock = jnp.min(jnp.where(hit, h.event_times, NEVER))
        m["cl2_lock_s"] = jnp.where(t_lock < NEVER, t_lock, nan)
        m["shift_duration_s"] = jnp.where(t_lock < NEVER, t_lock - schedule.t_prep, nan)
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
    from ..dct._powertrain import initial_state, make_powertrain
    from ..hybrid._solve import fresh_memory, simulate_hybrid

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
    from .._simulate import simulate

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
    from ..hybrid._solve import STATUS_OK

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
    if int(status) != STATUS_OK or bool(events):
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


# --- summary -------------------------------------------------------------------------------


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval (95 % by default) of a binomial proportion k / n."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def non_finite_counts(table: Mapping[str, np.ndarray]) -> dict:
    """Non-finite values (NaN, +-inf) in the metric columns of `table` (`METRICS`, and
    `SHIFT_METRICS` where present): `{"total": values, "samples": samples with at least one,
    "by_metric": {column: values}}`. A metric is NaN where it is undefined (no lock: no
    engagement time), so on a run in which every sample engages the total is 0; the inputs,
    `sample` and `warm_start` are not metrics and are not counted."""
    cols = [c for c in METRICS + SHIFT_METRICS if c in table]
    if not cols:
        return {"total": 0, "samples": 0, "by_metric": {}}
    bad = np.stack([~np.isfinite(np.asarray(table[c], float)) for c in cols])
    return {
        "total": int(bad.sum()),
        "samples": int(bad.any(axis=0).sum()),
        "by_metric": {c: int(b.sum()) for c, b in zip(cols, bad, strict=True)},
    }


def summarise(table: Mapping[str, np.ndarray], limit: float = ENGAGEMENT_LIMIT) -> dict:
    """Mean, std, 5/50/95 % quantiles of every numeric column (over its finite values, with
    their count and the 95 % CI of the mean), outcome probabilities with Wilson 95 %
    intervals: each outcome, negative flank, engagement longer than `limit` s (not engaged
    counts as longer), and the count of non-finite metric values (`non_finite_counts`)."""
    n = len(next(iter(table.values())))
    stats = {}
    for k, v in table.items():
        if k in ("sample", "outcome", "status", "contact_flank", "warm_start"):
            continue
        x = np.asarray(v, float)
        x = x[np.isfinite(x)]
        if x.size == 0:
            stats[k] = {"count": 0}
            continue
        sd = float(np.std(x, ddof=1)) if x.size > 1 else float("nan")
        q = np.quantile(x, [0.05, 0.5, 0.95])
        half = 1.959963984540054 * sd / math.sqrt(x.size)
        stats[k] = {
            "count": int(x.size),
            "mean": float(np.mean(x)),
            "std": sd,
            "mean_ci95": [float(np.mean(x)) - half, float(np.mean(x)) + half],
            "q05": float(q[0]),
            "q50": float(q[1]),
            "q95": float(q[2]),
        }

    def prob(mask):
        k = int(np.sum(mask))
        lo, hi = wilson_interval(k, n)
        return {"count": k, "p": k / n, "ci95": [lo, hi]}

    outcome = np.asarray(table["outcome"]).astype(int)
    eng = np.asarray(table["sync_engagement_s"], float)
    probs = {o.value: prob(outcome == i) for i, o in enumerate(OUTCOMES)}
    probs["negative flank"] = prob(np.asarray(table["contact_flank"]) < 0)
    probs[f"engagement > {limit:g} s"] = prob(~(eng <= limit))
    return {
        "n": n,
        "engagement_limit_s": limit,
        "solver_ok": int(np.sum(np.asarray(table["status"]) == 0)),
        "non_finite": non_finite_counts(table),
        "metrics": stats,
        "probabilities": probs,
    }


# --- the run -------------------------------------------------------------------------------


@dataclasses.dataclass
class MonteCarloResult:
    """`table`: {column: (n,) numpy} (the sampled inputs, then `METRICS`), `summary` (see
    `summarise`), `complete` (False when this process left chunks to others), `out` folder."""

    table: dict[str, np.ndarray]
    summary: dict | None
    complete: bool
    out: str | None = None


def _study(study, params):
    from .._simulate import SCENARIOS, STUDIES

    if isinstance(study, str):
        if study not in STUDIES:
            raise ValueError(f"study: allowed names {list(STUDIES)}, got {study!r}")
        study = SCENARIOS[study]()
    if study.state != 1:
        raise ValueError(
            f"study: a synchroniser study starts in State 1 (S2 open), got state {study.state}"
        )
    return study


def _manifest(study, scenario, params, config, inputs, n, seed, sampler, chunk, horizon, limit):
    from ..analysis._report import provenance, strict_json

    data = {
        "kind": "dctjax monte-carlo",
        "study": study.name,
        "n": n,
        "seed": seed,
        "sampler": sampler,
        "chunk_size": chunk,
        "horizon": horizon,
        "engagement_limit_s": limit,
        "inputs": {
            i.name: ("uniform over one pitch" if i.distribution is None else i.distribution.text())
            for i in inputs
        },
        "provenance": provenance(scenario, params, config, None),
    }
    # A resumed run may follow an upgrade or other XLA flags (results to the solver's accuracy).
    data["provenance"].pop("dctjax_version")
    data["provenance"].pop("xla_flags")
    return strict_json(data)[0]


def _chunk_path(out, k):
    return os.path.join(out, "chunks", f"chunk_{k:05d}.npz")


def _load_chunk(path, index):
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError):
        return None  # unreadable: computed again
    if "sample" not in data or not np.array_equal(data["sample"], index):
        return None
    return data


def monte_carlo(
    study="baseline",
    n: int = 1024,
    *,
    vary: Mapping[str, Any] | None = None,
    seed: int = 0,
    chunk_size: int = 256,
    sampler: str = "sobol",
    horizon: str = "engagement",
    params=None,
    config: SolverConfig | None = None,
    out: str | None = None,
    progress: bool = True,
    engagement_limit: float = ENGAGEMENT_LIMIT,
    process_index: int | None = None,
    process_count: int | None = None,
    on_chunk: Callable[[int, int], None] | None = None,
    figures: bool = True,
    warm_start: bool = True,
) -> MonteCarloResult:
    """Monte-Carlo of a synchroniser study over the chamfer alignment.

    - `study`: a name in `STUDIES` or a State 1 `Scenario`; `params`: `Params` (default set);
    - `n` samples: the alignment (rad) uniform over one tooth pitch (2 pi / N_C, centred on
      the roof apex), plus each input of `vary`, `{name: distribution}` (a `--set` name, e.g.
      `"synchroniser.cone_friction"`, and `Normal(mean, std)`, `Uniform(a, b)` or their text
      `"normal(0.12, 0.01)"`) in the parameter's unit; samples outside a parameter's allowed
      range are refused;
    - `sampler`: "sobol" (scrambled, scipy), "kronecker" or "random", seeded by `seed`;
    - `horizon`: "engagement" (to `ENGAGEMENT_MARGIN` after `t_sync`) or "full";
    - `chunk_size`: samples per compiled `vmap` batch (rounded up to a multiple of the local
      devices; the last chunk is padded, so every chunk has one shape and compiles once);
    - `config`: the solver (default `batch_config`, from `BATCH_CONFIG`);
    - `out`: a folder for `manifest.json`, `chunks/`, `samples.csv` (and `samples.parquet`
      with pyarrow), `summary.json` and figures; a folder with a matching manifest resumes;
    - `process_index`, `process_count`: this process takes chunks k with
      k % count == index (default `jax.process_index()`, `jax.process_count()`); only with
      `out`, where the chunks of all processes meet;
    - `on_chunk(k, n_chunks)`: called after chunk k is done (written, with `out`);
    - `warm_start`: start every sample from the state at `t_sync` of one run of the study
      (`prefix_start`; used only where it provably changes nothing but the solver's step
      sequence: no events before `t_sync`, and no sampled input changes that state), so the
      batch solves only the engagement. The same samples to the solver's accuracy (~1e-8 s
      in event times, the adaptive steps restart at t_sync); False runs each from t = 0.

    Returns a `MonteCarloResult`; `table` holds the chunks this process can see.
    """
    from ..dct._params import Params

    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= MAX_SAMPLES:
        raise ValueError(f"n: allowed an integer 1 to {MAX_SAMPLES}, got {n!r}")
    if (
        isinstance(chunk_size, bool)
        or not isinstance(chunk_size, (int, np.integer))
        or chunk_size < 1
    ):
        raise ValueError(f"chunk size: allowed an integer >= 1, got {chunk_size!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: allowed an integer >= 0, got {seed!r}")
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler: allowed {', '.join(SAMPLERS)}, got {sampler!r}")
    params = Params() if params is None else params
    study = _study(study, params)
    scenario = horizon_scenario(study, horizon)
    config = batch_config(scenario, horizon) if config is None else config
    inputs = resolve_inputs(params, scenario, vary)
    pitch = float(sy.pitch(params.synchroniser))
    values = draw(inputs, int(n), int(seed), sampler, pitch)
    check_samples(params, scenario, inputs, values)
    n_dev = len(jax.local_devices())
    chunk = int(math.ceil(min(chunk_size, n) / n_dev) * n_dev)
    n_chunks = math.ceil(n / chunk)
    index = process_index if process_index is not None else jax.process_index()
    count = process_count if process_count is not None else jax.process_count()
    if not (
        isinstance(count, int) and count >= 1 and isinstance(index, int) and 0 <= index < count
    ):
        raise ValueError(f"process {index!r} of {count!r}: needs 0 <= index < count")
    if count > 1 and out is None:
        raise ValueError("several processes need an output folder to meet in (out=)")
    full = horizon == "full"
    if out is not None:
        manifest = _manifest(
            study,
            scenario,
            params,
            config,
            inputs,
            int(n),
            int(seed),
            sampler,
            chunk,
            horizon,
            engagement_limit,
        )
        manifest["warm_start"] = bool(warm_start)
        _prepare(out, manifest)
    mine = [k for k in range(n_chunks) if k % count == index]
    start = None
    if warm_start and any(
        not (out is not None and os.path.isfile(_chunk_path(out, k))) for k in mine
    ):
        start = prefix_start(params, scenario, inputs, values)
    results: dict[int, dict[str, np.ndarray]] = {}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(mine), desc=f"monte-carlo {study.name}", unit="chunk")
    for k in range(n_chunks):
        idx = np.arange(k * chunk, min((k + 1) * chunk, n))
        if out is not None:
            done = _load_chunk(_chunk_path(out, k), idx)
            if done is not None:
                results[k] = done
                if bar is not None and k in mine:
                    bar.update(1)
                continue
        if k not in mine:
            continue
        x = values[idx]
        if x.shape[0] < chunk:  # pad with the last sample: one shape, one compile
            x = np.concatenate([x, np.repeat(x[-1:], chunk - x.shape[0], axis=0)])
        m = run_batch(params, scenario, inputs, x, config, full, start)
        data = {"sample": idx} | {i.column: values[idx, j] for j, i in enumerate(inputs)}
        data |= {key: v[: idx.size] for key, v in m.items()}
        data["warm_start"] = np.full(idx.size, float(start is not None))
        if out is not None:
            _save_chunk(_chunk_path(out, k), data)
        results[k] = data
        if bar is not None:
            bar.update(1)
        if on_chunk is not None:
            on_chunk(k, n_chunks)
    if bar is not None:
        bar.close()
    complete = len(results) == n_chunks
    columns = (
        ["sample"]
        + [i.column for i in inputs]
        + list(METRICS)
        + (list(SHIFT_METRICS) if full else [])
        + ["warm_start"]
    )
    table = {
        c: np.concatenate([results[k][c] for k in sorted(results)]) if results else np.zeros(0)
        for c in columns
    }
    summary = summarise(table, engagement_limit) if complete else None
    if complete and out is not None:  # whichever process completes it (atomic writes)
        write_outputs(out, table, summary, pitch, figures=figures)
    return MonteCarloResult(table, summary, complete, out)


def _prepare(out: str, manifest: dict) -> None:
    """Create `out` (with `chunks/`) and its manifest, or check that an existing one matches.
    A folder that is not empty and holds no manifest is refused, as is a different run's."""
    from ..analysis._report import OutputError, replace_file

    path = os.path.join(out, MANIFEST)
    if os.path.lexists(out) and not os.path.isdir(out):
        raise OutputError(f"--out {out}: exists and is not a folder")
    if os.path.isfile(path):
        with open(path) as f:
            try:
                old = json.load(f)
            except json.JSONDecodeError:
                old = None
        if old != manifest:
            diff = sorted(
                k for k in manifest if not isinstance(old, dict) or old.get(k) != manifest[k]
            )
            raise OutputError(
                f"--out {out}: holds a different Monte-Carlo run (differs in "
                f"{', '.join(diff)}); choose a new folder or remove it"
            )
    elif os.path.isdir(out) and [
        f for f in os.listdir(out) if not f.startswith(f".{MANIFEST}.partial-")
    ]:
        # (another process of the same run may be writing the manifest right now)
        raise OutputError(
            f"--out {out}: exists and is not a Monte-Carlo output (no "
            f"{MANIFEST}); choose a new or empty folder"
        )
    try:
        os.makedirs(out, exist_ok=True)
        if not os.path.isfile(path):

            def write(tmp):
                with open(tmp, "w") as f:
                    json.dump(manifest, f, indent=2, allow_nan=False)

            replace_file(path, write)  # first: a folder with chunks/ always has its manifest
        os.makedirs(os.path.join(out, "chunks"), exist_ok=True)
    except OSError as e:
        raise OutputError(f"--out {out}: cannot write in it: {e.strerror or e}") from None


def _save_chunk(path: str, data: dict) -> None:
    from ..analysis._report import replace_file

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **data)

    replace_file(path, write)


def write_outputs(
    out: str, table: dict, summary: dict, pitch: float, figures: bool = True
) -> list[str]:
    """`samples.csv` (and `samples.parquet` if pyarrow is installed), `summary.json` and the
    figures, each written atomically; returns the paths."""
    from ..analysis._report import replace_file, strict_json

    written = []
    cols = dict(table)
    cols["outcome"] = np.array([OUTCOMES[int(c)].value for c in table["outcome"]])
    cols["contact_flank"] = np.array(
        [FLANKS.get(float(c), "none (tooth gap)") for c in table["contact_flank"]]
    )

    def write_csv(tmp):
        import csv

        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(cols.keys())
            for row in zip(*cols.values(), strict=True):
                w.writerow(
                    [
                        f"{v:.12g}"
                        if isinstance(v, (float, np.floating))
                        else str(int(v))
                        if isinstance(v, (int, np.integer))
                        else str(v)
                        for v in row
                    ]
                )

    path = os.path.join(out, "samples.csv")
    replace_file(path, write_csv)
    written.append(path)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        pass
    else:
        path = os.path.join(out, "samples.parquet")
        replace_file(
            path,
            lambda tmp: pq.write_table(pa.table({k: np.asarray(v) for k, v in cols.items()}), tmp),
        )
        written.append(path)

    def write_summary(tmp):
        clean, bad = strict_json(summary)
        clean["non_finite_keys"] = bad
        with open(tmp, "w") as f:
            f.write(json.dumps(clean, indent=2, allow_nan=False) + "\n")

    path = os.path.join(out, "summary.json")
    replace_file(path, write_summary)
    written.append(path)
    if figures:
        written += plot_monte_carlo(out, table, summary, pitch)
    return written


def plot_monte_carlo(out: str, table: dict, summary: dict, pitch: float) -> list[str]:
    """`engagement_distribution.png` (histogram and ECDF of the engagement time),
    `times_vs_alignment.png` (engagement and indexing time against the alignment in pitches)
    and `outcome_vs_alignment.png`."""
    from matplotlib.figure import Figure

    from ..analysis._report import replace_file

    eng = np.asarray(table["sync_engagement_s"], float) * 1e3
    idx = np.asarray(table["indexing_s"], float) * 1e3
    a = np.asarray(table["chamfer_alignment"], float) / pitch
    outcome = np.asarray(table["outcome"]).astype(int)
    ok = np.isfinite(eng)
    paths = []

    def save(fig, name):
        path = os.path.join(out, name)
        replace_file(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
        paths.append(path)

    fig = Figure(figsize=(9, 3.5), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    if ok.any():
        ax1.hist(eng[ok], bins=min(50, max(5, int(np.sqrt(ok.sum())))), color="C0")
        xs = np.sort(eng[ok])
        ax2.step(xs, np.arange(1, xs.size + 1) / eng.size, where="post")
    limit = summary["engagement_limit_s"] * 1e3
    for ax in (ax1, ax2):
        ax.axvline(limit, color="C3", ls="--", lw=1, label=f"limit {limit:g} ms")
        ax.set_xlabel("engagement time (ms)")
    ax1.set_ylabel("samples")
    ax2.set_ylabel("ECDF (of all samples)")
    ax2.legend()
    fig.suptitle(f"Engagement time over {eng.size} samples")
    save(fig, "engagement_distribution.png")

    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.subplots()
    ax.plot(a, eng, ".", ms=3, label="engagement")
    ax.plot(a, idx, ".", ms=3, label="indexing")
    ax.set_xlabel("chamfer alignment (pitches)")
    ax.set_ylabel("time (ms)")
    ax.legend()
    save(fig, "times_vs_alignment.png")

    fig = Figure(figsize=(7, 3), layout="constrained")
    ax = fig.subplots()
    for i, o in enumerate(OUTCOMES):
        sel = outcome == i
        ax.plot(a[sel], np.full(sel.sum(), i), "|", ms=12, label=o.value)
    ax.set_yticks(range(len(OUTCOMES)), [o.value for o in OUTCOMES])
    ax.set_xlabel("chamfer alignment (pitches)")
    save(fig, "outcome_vs_alignment.png")
    return paths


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
    from ..dct._params import Params

    params = Params() if params is None else params
    study = _study(study, params)
    scenario = horizon_scenario(study, horizon)
    config = batch_config(scenario, horizon) if config is None else config
    keys, x = _design_keys(design, params, scenario)
    return _expected(
        params, scenario, config, keys, x, jnp.asarray(alignments, jnp.float64), limit, scale
    )


def _design_keys(design, params, scenario):
    from .._overrides import _Names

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
    from .._simulate import simulate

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
    from ..dct._params import Params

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
