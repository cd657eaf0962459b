"""The Monte-Carlo summary: statistics of every column, outcome probabilities with Wilson
intervals (scipy), and the count of non-finite metric values."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import scipy.stats

from ..analysis._metrics import EngagementOutcome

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
-1 or 0 (`FLANKS`), `outcome` an index into `OUTCOMES`, `status` the `Status` code
(`status_code`). The table adds `sample` (index) and the inputs before them and `warm_start`
(1 where the sample started from the shared state at `t_sync`) after them."""

SHIFT_METRICS = ("cl2_lock_s", "shift_duration_s")
"""Extra columns of the "full" horizon (s): CL2 lock-up after the torque phase starts, and
from the shift preparation to it."""

ENGAGEMENT_LIMIT = 0.12
"""s: engagement time (solenoid command to S2 lock) above which an engagement counts as slow
in the summary (estimate: the baseline's 0.106 s plus ~15 %)."""


CONFIDENCE = 0.95
"""Level of the summary's intervals: the mean's (normal) and the probabilities' (Wilson)."""


def wilson_interval(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k / n (scipy's `binomtest`); NaN for
    n = 0."""
    if n == 0:
        return float("nan"), float("nan")
    ci = scipy.stats.binomtest(int(k), int(n)).proportion_ci(confidence, method="wilson")
    return float(ci.low), float(ci.high)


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
        half = float(scipy.stats.norm.ppf(0.5 + CONFIDENCE / 2)) * sd / math.sqrt(x.size)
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
