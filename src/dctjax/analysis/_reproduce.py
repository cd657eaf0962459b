"""`dctjax reproduce`: the paper's four studies, and a verdict on every statement it makes.

For each parameter set (`default`, with the structural shaft damping, and `paper-exact`, Table 3
alone) the four studies run and write `OUT/NAME/` (default set) or `OUT/paper-exact/NAME/`
(metrics.json, signals.csv, figures). `OUT/comparison.md` then holds, for every statement of the
paper's 'Numerical simulations' section and conclusion, the paper's words, the band we accept,
our figures and a verdict (reproduced / missed / not comparable, with the reason) for both sets
side by side; the studies' metrics; and the solver steps, events and forward time of each run.
The overlay figures compare the studies as the paper does: `fig7_negative_flank.png`,
`fig8_flanks.png`, `fig9_high_speed.png`, `fig10_late_sync.png`, and `fig2_engine_map.png`.
Every output is written atomically (`_report`): a study's folder, each figure and the table
appear complete or not at all, and every location is checked before the first solve.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
import time
from collections.abc import Callable

import numpy as np

from .._output import OutputContainer, write_text
from .._simulate import SCENARIOS, STUDIES, simulate
from ..hybrid import EVENT_KINDS
from ._metrics import PARTIAL_CLASH_SPEED
from ._plots import plot_engine_map, plot_flanks, plot_study_overlay
from ._report import run_and_write

PARAMETER_SET_FOLDERS = {"default": "", "paper-exact": "paper-exact"}
"""Where each parameter set's study folders go, relative to the output folder."""

FIGURES = (
    "fig8_flanks.png",
    "fig7_negative_flank.png",
    "fig9_high_speed.png",
    "fig10_late_sync.png",
    "fig2_engine_map.png",
)
"""The overlay figures that `reproduce` writes at the top of its output folder."""

JOB = "reproduce"
"""The job's name in its output folders' markers."""


def owned_entries(sets: tuple[str, ...] = ("default", "paper-exact")) -> tuple[str, ...]:
    """The entries of the output folder that `reproduce` writes (and replaces): the study
    folders, the parameter sets' folders, the figures and `comparison.md`."""
    tops = [PARAMETER_SET_FOLDERS[k] or name for k in sets for name in (STUDIES)]
    return tuple(dict.fromkeys(t.split(os.sep)[0] for t in tops)) + FIGURES + ("comparison.md",)


class Verdict(enum.Enum):
    REPRODUCED = "reproduced"
    MISSED = "missed"
    NOT_COMPARABLE = "not comparable"


def _finite(x) -> bool:
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)


def _ms(x):
    return f"{1e3 * x:.1f} ms" if _finite(x) else "-"


def _s(x):
    return f"{x:.3f} s" if _finite(x) else "-"


def _num(x, fmt, unit=""):
    return (format(x, fmt) + unit) if _finite(x) else "-"


B, N, H, L = "baseline", "negative-flank", "high-speed", "late-sync"


@dataclasses.dataclass(frozen=True)
class Statement:
    """One statement of the paper, checked on the four studies' metrics (`m[study][key]`).

    `check(m)` returns `(verdict, our figures as text, reason)`; the reason is empty when the
    verdict needs none.
    """

    paper: str
    band: str
    check: Callable[[dict[str, dict]], tuple[Verdict, str, str]]


def _yes(ok: bool) -> Verdict:
    return Verdict.REPRODUCED if ok else Verdict.MISSED


def _partial_clash(m):
    b = m[B]
    v = b["interlock_relative_speed_radps"]
    fig = (
        f"{b['sync_outcome']}; psi' at interlock {_num(v, '+.2f', ' rad/s')}, "
        f"impulse {_num(b['sync_lock_impulse_Nms'], '+.4f', ' N m s')}"
    )
    return (
        _yes(b["sync_outcome"] == "partial clash"),
        fig,
        (
            "psi' = theta8A'/gamma2 - theta9' (gear 2 minus hub); the paper states no sign, and the "
            f"class uses |psi'| > {PARTIAL_CLASH_SPEED} rad/s"
        ),
    )


def _speed_sync(m):
    v = m[B]["speed_sync_s"]
    return _yes(_finite(v) and 0.050 <= v <= 0.070), _ms(v), ""


def _speed_sync_longer(m):
    b, h = m[B]["speed_sync_s"], m[H]["speed_sync_s"]
    ratio = h / b if _finite(b) and _finite(h) else float("nan")
    ok = _finite(ratio) and 1.2 <= ratio <= 2.0
    return (
        _yes(ok),
        f"{_ms(b)} -> {_ms(h)} ({ratio:.2f}x; paper 1.58x)",
        (
            ""
            if ratio > 1.45
            else "longer, by less than the paper's 95/60: the cone torque and drag "
            "of parameters.md s.5 (low confidence) set the rate"
        ),
    )


def _marginal_with_speed(m):
    du = m[H]["ring_unblock_s"] - m[B]["ring_unblock_s"]
    di = m[H]["indexing_s"] - m[B]["indexing_s"]
    ok = _finite(du) and _finite(di) and abs(du) <= 3e-3 and abs(di) <= 3e-3
    return (
        _yes(ok),
        (
            f"unblocking {_ms(m[B]['ring_unblock_s'])} -> {_ms(m[H]['ring_unblock_s'])}, "
            f"indexing {_ms(m[B]['indexing_s'])} -> {_ms(m[H]['indexing_s'])}"
        ),
        "",
    )


def _not_synchronised(m):
    v = m[B]["indexing_relative_speed_radps"]
    return (
        _yes(_finite(v) and abs(v) > PARTIAL_CLASH_SPEED),
        (f"psi' at the start of indexing {_num(v, '+.2f', ' rad/s')}"),
        "",
    )


def _indexing_short(m):
    v = m[B]["indexing_s"]
    return _yes(_finite(v) and v < 0.010), _ms(v), ""


def _engaged_at(m):
    v = m[B]["sync_lock_s"]
    return _yes(_finite(v) and 0.75 <= v <= 0.85), _s(v), ""


def _flank_opposes(m):
    n = m[N]
    v0, v1 = n["indexing_relative_speed_radps"], n["interlock_relative_speed_radps"]
    ok = n["contact_flank"] == "negative" and _finite(v0) and _finite(v1) and v0 * v1 < 0
    return (
        _yes(ok),
        (
            f"{n['contact_flank']} flank; psi' {_num(v0, '+.2f')} -> "
            f"{_num(v1, '+.2f', ' rad/s')} at interlock (through zero)"
        ),
        "",
    )


def _gear_slowed(m):
    n = m[N]
    v0 = n["indexing_relative_speed_radps"]
    g0, g1 = n.get("gear2_speed_indexing_radps"), n.get("gear2_speed_interlock_radps")
    slowed = _finite(g0) and _finite(g1) and g1 < g0
    fig = f"gear 2 {_num(g0, '.1f')} -> {_num(g1, '.1f', ' rad/s')}"
    reason = (
        ""
        if slowed
        else (
            f"gear 2 lags the hub when indexing starts (psi' = {_num(v0, '+.2f')} rad/s: the ring's "
            "back-rotation in unblocking outweighs the clutch drag's recovery in the ~10 ms second "
            "free fly), so the opposing flank torque speeds it up; the paper's gear leads the hub. "
            "Same physics (torque against psi'), other sign of the residual slip after unblocking: a "
            "modelling difference of magnitudes (unblocking kinematics and drag, parameters.md s.5 "
            "estimates), not a sign convention"
        )
    )
    return _yes(slowed), fig, reason


def _back_travel(m):
    n, b = m[N]["sleeve_max_backtravel_mm"], m[B]["sleeve_max_backtravel_mm"]
    return _yes(n > 0 and b == 0), f"negative {n:.3f} mm, baseline {b:.3f} mm", ""


def _alignment_changes_engagement(m):
    b, n = m[B]["sync_engagement_s"], m[N]["sync_engagement_s"]
    return (
        _yes(_finite(b) and _finite(n) and n - b > 2e-3),
        (f"engagement {_ms(b)} (positive) vs {_ms(n)} (negative)"),
        "",
    )


def _less_sync_vibration(m):
    b, h = m[B]["post_sync_vibration_rms_Nm"], m[H]["post_sync_vibration_rms_Nm"]
    return (
        _yes(_finite(b) and _finite(h) and h < b),
        (
            f"output-torque RMS, S2 lock to shift preparation: {_num(b, '.1f')} -> "
            f"{_num(h, '.1f', ' N m')}"
        ),
        "",
    )


def _post_shift_amplitude(m):
    b, h = m[B]["post_shift_amplitude_radps"], m[H]["post_shift_amplitude_radps"]
    ok = _finite(b) and _finite(h) and h < b
    return (
        _yes(ok),
        f"engine-speed amplitude {_num(b, '.2f')} -> {_num(h, '.2f', ' rad/s')}",
        (
            ""
            if ok
            else "the post-shift shuffle is set off by the step of the CL2 torque at lock-up "
            "(230 N m sliding to ~116 N m locked within 10 ms at both speeds: the schedule, not the "
            "speed, sets it); the paper's cause, clutch damping that grows with speed, is in none of "
            "eqs 1-25 (C2 is linear)"
        ),
    )


def _inertia_phase(m):
    v = m[B]["inertia_phase_s"]
    return _yes(_finite(v) and v > 0.200), _ms(v), ""


def _torque_phase(m):
    v = m[B]["torque_phase_s"]
    return _yes(_finite(v) and 0.040 <= v <= 0.060), _ms(v) + " (ends at the CL1 break-away)", ""


def _lockup(m):
    v = m[B]["cl2_lock_s"]
    ok = _finite(v) and abs(v - 1.35) <= 0.05
    return (
        _yes(ok),
        _s(v),
        ""
        if ok
        else (
            f"the inertia phase takes {_ms(m[B]['inertia_phase_s'])} at the CL2 level of "
            "parameters.md s.4 (5.85 bar, calibrated there to ~250 ms), which ends it after 1.35 s"
        ),
    )


def _shuffle(m):
    v = m[B]["post_shift_frequency_hz"]
    return (
        Verdict.NOT_COMPARABLE,
        _num(v, ".2f", " Hz"),
        (
            "Table 3 gives 7.4 Hz for the 4th-gear shuffle (6.1 Hz in 3rd); the paper's 6 Hz is "
            "its 3rd-gear value. Ours matches Table 3"
        ),
    )


def _inertia_speed(m):
    b, h = m[B]["inertia_phase_s"], m[H]["inertia_phase_s"]
    return _yes(_finite(b) and _finite(h) and h > 1.15 * b), f"{_ms(b)} -> {_ms(h)}", ""


def _cl1_stick_slip(m):
    late = m[L]["cl1_breaks_prep_to_torque"]
    others = {k: m[k]["cl1_breaks_lock_to_torque"] for k in (B, N, H)}
    times = m[L]["cl1_break_times_prep"]
    ok = any(0.95 <= t <= 1.10 for t in times) and not any(others.values())
    shown = ", ".join(f"{t:.3f}" for t in times[:4]) + (", ..." if len(times) > 4 else "")
    return (
        _yes(ok),
        (
            f"late-sync {late} break-aways ({shown} s); "
            + ", ".join(f"{k} {v}" for k, v in others.items())
            + " between the S2 lock and the torque phase"
        ),
        ""
        if ok
        else (
            "CL1 stick-slips after the S2 lock in the other studies too: their gearbox modes ring "
            "on (the structural damping is what stops it)"
        ),
    )


def _deeper_hole(m):
    b, late = m[B]["torque_hole_Nm"], m[L]["torque_hole_Nm"]
    ratio = late / b
    return (
        _yes(ratio >= 1.1),
        (
            f"depth {b:.1f} -> {late:.1f} N m ({ratio:.2f}x); preparation dip "
            f"{m[B]['preparation_dip_Nm']:.1f} -> {m[L]['preparation_dip_Nm']:.1f}, torque phase to "
            f"lock-up {m[B]['shift_hole_Nm']:.1f} -> {m[L]['shift_hole_Nm']:.1f} N m"
        ),
        (
            "'the beginning of shifting' read as from the shift preparation (phase 1 of Fig 5) to "
            "CL2 lock-up: the extra depth is CL1's stick-slip at ~1.0 s, in the preparation"
        ),
    )


def _larger_area(m):
    b, late = m[B]["torque_hole_area_Nms"], m[L]["torque_hole_area_Nms"]
    ok = late > b
    return (
        _yes(ok),
        f"{b:.3f} -> {late:.3f} N m s ({late / b:.2f}x)",
        ""
        if ok
        else (
            "the area is dominated by the trough of the 6 Hz shuffle that the S2 lock sets off, "
            "whose phase at the shift differs between the studies"
        ),
    )


def _worse_shift(m):
    b, late = m[B]["shift_cost"], m[L]["shift_cost"]
    jb, jl = m[B]["rms_jerk_mps3"], m[L]["rms_jerk_mps3"]
    ok = late >= 1.02 * b
    return (
        _yes(ok),
        (
            f"shift cost {b:.1f} -> {late:.1f} ({100 * (late / b - 1):+.1f} %); RMS "
            f"jerk {jb:.1f} -> {jl:.1f} m/s^3"
        ),
        ""
        if ok
        else (
            f"the RMS jerk ({jb:.1f} of the {b:.1f}) is set by the inertia phase and the lock-up, "
            "which the synchroniser timing does not change; the hole area, the part that follows "
            "the paper, is the smaller part of the cost"
        ),
    )


def _limited_impact(m):
    b = m[B]["shift_cost"]
    rel = {k: m[k]["shift_cost"] / b - 1 for k in (N, H)}
    ok = all(abs(v) <= 0.15 for v in rel.values())
    return (
        _yes(ok),
        ", ".join(f"{k} {100 * v:+.1f} %" for k, v in rel.items())
        + " shift cost against the baseline",
        "",
    )


def _timing_matters_more(m):
    b = m[B]
    d = {k: m[k]["torque_hole_Nm"] / b["torque_hole_Nm"] - 1 for k in (N, H, L)}
    ok = abs(d[L]) > max(abs(d[N]), abs(d[H]))
    return (
        _yes(ok),
        "hole depth " + ", ".join(f"{k} {100 * v:+.0f} %" for k, v in d.items()),
        ("" if ok else "the hole depth moves more with speed or alignment than with timing"),
    )


def _energy(m):
    worst = max(m[k]["energy_residual_rel"] for k in m)
    return (
        Verdict.NOT_COMPARABLE,
        f"largest |residual| / engine work {worst:.1e}",
        ("a check of the solution, not a statement of the paper"),
    )


STATEMENTS: tuple[Statement, ...] = (
    Statement(
        "'creates an impulse at the completion of indexing as dog gears interlock ... "
        "while there is still a relative velocity ... partial clash' (Fig 6b)",
        f"baseline: partial clash, |psi'| > {PARTIAL_CLASH_SPEED} rad/s at interlock",
        _partial_clash,
    ),
    Statement("speed synchronisation 60 ms (Fig 6b)", "50-70 ms", _speed_sync),
    Statement(
        "'the gear enters the second free-fly period without synchronisation'",
        f"|psi'| > {PARTIAL_CLASH_SPEED} rad/s when indexing starts",
        _not_synchronised,
    ),
    Statement("'an indexing period of less than 10 ms'", "< 10 ms", _indexing_short),
    Statement(
        "synchronisation 'from 0.7 s to approximately 0.8 s'", "S2 lock in 0.75-0.85 s", _engaged_at
    ),
    Statement(
        "'the negative contact flank produces a torque that opposes the relative speed' (Fig 7b)",
        "negative flank; psi' falls through zero while indexing",
        _flank_opposes,
    ),
    Statement(
        "'at the beginning of indexing, the gear speed is slowed' (Fig 7b)",
        "gear-2 speed at interlock below that at the start of indexing",
        _gear_slowed,
    ),
    Statement(
        "'the sleeve is forced backwards in the negative alignment case' (Fig 8b)",
        "back-travel > 0 with the negative flank, 0 with the positive",
        _back_travel,
    ),
    Statement(
        "'variation in alignment results in discrepancy in engagement times'",
        "negative-flank engagement > 2 ms longer",
        _alignment_changes_engagement,
    ),
    Statement(
        "400 rad/s: 'speed synchronisation is increased from 60 ms ... to 95 ms'",
        "1.2-2.0x the baseline's",
        _speed_sync_longer,
    ),
    Statement(
        "400 rad/s: ring unblocking and indexing: 'only a marginal variation'",
        "each within 3 ms of the baseline's",
        _marginal_with_speed,
    ),
    Statement(
        "400 rad/s: 'a noticeable reduction in the vibration resulting from synchroniser "
        "engagement'",
        "output-torque RMS from the S2 lock to the shift preparation below the baseline's",
        _less_sync_vibration,
    ),
    Statement(
        "400 rad/s: 'a reduction in vibration amplitude of the 6 Hz mode beyond 1.4 s'",
        "post-shift shuffle amplitude below the baseline's",
        _post_shift_amplitude,
    ),
    Statement(
        "'the speed-matching phase ... is highly dependent on the vehicle speed, as is "
        "the inertia phase' (conclusion)",
        "400 rad/s inertia phase > 1.15x the baseline's",
        _inertia_speed,
    ),
    Statement(
        "torque phase ~50 ms, ending 'with the initiation of slip in CL1'",
        "40-60 ms",
        _torque_phase,
    ),
    Statement("'the inertia phase lasts over 200 ms'", "> 200 ms", _inertia_phase),
    Statement(
        "'gear shifting occurs from 1.1 s to approximately 1.35 s'",
        "CL2 lock-up in 1.30-1.40 s",
        _lockup,
    ),
    Statement("'the powertrain vibrates at the main shuffle frequency of 6 Hz'", "6 Hz", _shuffle),
    Statement(
        "late sync: 'a brief period of stick-slip ... between CL1 and the clutch drum at "
        "approximately 1s' (Fig 10)",
        "late-sync: CL1 break-away in 0.95-1.10 s; the other "
        "studies: none between the S2 lock and the torque phase",
        _cl1_stick_slip,
    ),
    Statement(
        "late sync: 'increased torque hole at the beginning of shifting'",
        "hole depth >= 1.1x the baseline's",
        _deeper_hole,
    ),
    Statement(
        "late sync: increased torque hole (its area)",
        "hole area above the baseline's",
        _larger_area,
    ),
    Statement(
        "late sync: 'reducing the overall shift quality'",
        "shift cost (RMS jerk + hole area) >= 1.02x the baseline's",
        _worse_shift,
    ),
    Statement(
        "'chamfer alignment and vehicle speed have limited impact on the overall shift "
        "quality' (conclusion)",
        "shift cost within 15 % of the baseline's",
        _limited_impact,
    ),
    Statement(
        "'synchroniser timing can have a more significant influence on shift quality' (conclusion)",
        "late-sync's change of hole depth larger than alignment's and speed's",
        _timing_matters_more,
    ),
    Statement("(energy account)", "< 1e-6 of the engine work", _energy),
)


# The studies' metrics, one row a quantity (the per-study table of comparison.md).
METRIC_ROWS = [
    ("S2 outcome", lambda m: m["sync_outcome"]),
    ("contact flank at indexing", lambda m: m["contact_flank"]),
    ("speed synchronisation", lambda m: _ms(m["speed_sync_s"])),
    ("ring unblocking", lambda m: _ms(m["ring_unblock_s"])),
    ("second free fly", lambda m: _ms(m["free_fly_s"])),
    ("indexing", lambda m: _ms(m["indexing_s"])),
    (
        "psi' at the start of indexing",
        lambda m: _num(m["indexing_relative_speed_radps"], "+.2f", " rad/s"),
    ),
    ("psi' at interlock", lambda m: _num(m["interlock_relative_speed_radps"], "+.2f", " rad/s")),
    ("S2 engaged at", lambda m: _s(m["sync_lock_s"])),
    ("S2 lock impulse", lambda m: _num(m["sync_lock_impulse_Nms"], "+.4f", " N m s")),
    ("sleeve back-travel", lambda m: _num(m["sleeve_max_backtravel_mm"], ".3f", " mm")),
    (
        "post-sync vibration (output torque RMS)",
        lambda m: _num(m["post_sync_vibration_rms_Nm"], ".1f", " N m"),
    ),
    ("first CL1 stick-slip before the inertia phase", lambda m: _s(m["cl1_stick_slip_s"])),
    ("torque phase", lambda m: _ms(m["torque_phase_s"])),
    ("inertia phase", lambda m: _ms(m["inertia_phase_s"])),
    ("CL2 lock-up", lambda m: _s(m["cl2_lock_s"])),
    ("torque level before the shift", lambda m: _num(m["torque_level_Nm"], ".1f", " N m")),
    (
        "torque hole depth (preparation to lock-up)",
        lambda m: _num(m["torque_hole_Nm"], ".1f", " N m"),
    ),
    ("  of it: preparation dip", lambda m: _num(m["preparation_dip_Nm"], ".1f", " N m")),
    ("  of it: torque phase to lock-up", lambda m: _num(m["shift_hole_Nm"], ".1f", " N m")),
    ("torque hole area", lambda m: _num(m["torque_hole_area_Nms"], ".3f", " N m s")),
    ("RMS jerk", lambda m: _num(m["rms_jerk_mps3"], ".2f", " m/s^3")),
    ("shift cost", lambda m: _num(m["shift_cost"], ".2f")),
    ("post-shift shuffle", lambda m: _num(m["post_shift_frequency_hz"], ".2f", " Hz")),
    (
        "post-shift amplitude (engine)",
        lambda m: _num(m["post_shift_amplitude_radps"], ".2f", " rad/s"),
    ),
    ("energy residual / engine work", lambda m: _num(m["energy_residual_rel"], ".1e")),
    ("solver status", lambda m: m.get("status", "-")),
]


def verdicts(metrics: dict[str, dict]) -> list[tuple[Statement, Verdict, str, str]]:
    """Every statement checked on the four studies' metrics (`reproduce`'s extended metrics)."""
    return [(st, *st.check(metrics)) for st in STATEMENTS]


def study_extras(result, metrics: dict, schedule) -> dict:
    """Metrics the statements need beyond `scenario_metrics` of a synchroniser study: CL1
    break-aways by window and gear-2 speeds (rad/s) at the start of indexing and at interlock;
    `t_sync` (s) for the figures."""
    from ..components import _synchroniser as sy
    from ._metrics import stage_time
    from ._report import events

    t_prep, t_torque, t_sync = (
        float(schedule.t_prep),
        float(schedule.t_torque),
        float(schedule.t_sync),
    )
    lock = metrics["sync_lock_s"]
    breaks = [e["t"] for e in events(result) if e["name"] == "CL1 break-away"]
    ts = np.asarray(result.ts)
    gear2 = np.asarray(result.speed("theta8A"))
    t_idx = float(stage_time(result, sy.INDEXING, after=t_sync))

    def at(t):
        return float(np.interp(t, ts, gear2)) if _finite(t) and t < ts[-1] else float("nan")

    return {
        "t_sync_s": t_sync,
        "cl1_break_times_prep": [t for t in breaks if t_prep <= t < t_torque],
        "cl1_breaks_prep_to_torque": sum(t_prep <= t < t_torque for t in breaks),
        "cl1_breaks_lock_to_torque": sum(
            (lock if _finite(lock) else t_prep) < t < t_torque for t in breaks
        ),
        "gear2_speed_indexing_radps": at(t_idx),
        # just before the lock impact (one output interval before the lock event)
        "gear2_speed_interlock_radps": at(lock - result.output_interval)
        if _finite(lock)
        else float("nan"),
    }


def _run_set(staging, out: str, set_name: str, params, keep_cols: dict) -> tuple[dict, dict]:
    """Run the four studies with one parameter set into the `OutputContainer` `staging` of
    the output folder `out`; return (metrics, solver statistics)."""
    metrics, stats = {}, {}
    sub = PARAMETER_SET_FOLDERS[set_name]
    folder = staging.folder(sub) if sub else staging.path
    for name in STUDIES:
        scenario = SCENARIOS[name]()
        keep: dict = {}
        m = run_and_write(
            scenario,
            params,
            os.path.join(folder, name),
            keep,
            job=JOB,
            shown_as=os.path.join(out, sub, name),
        )
        t0 = time.perf_counter()
        result = simulate(scenario, params, check=False)  # its status is in m["status"]
        result.omega.block_until_ready()
        seconds = time.perf_counter() - t0
        m.update(study_extras(result, m, scenario.schedule))
        kinds = np.asarray(result.hybrid.event_kind)
        stats[name] = {
            "steps": m["solver_steps"],
            "forward_s": seconds,
            **{label: int(np.sum(kinds == k)) for k, label in EVENT_KINDS.items()},
        }
        metrics[name] = m
        keep_cols[(set_name, name)] = keep["cols"]
    return metrics, stats


def comparison_markdown(results: dict[str, tuple[dict, dict]]) -> str:
    """comparison.md: verdicts for each parameter set side by side, metrics, solver figures."""
    sets = list(results)
    checked = {k: verdicts(results[k][0]) for k in sets}
    lines = [
        "# The paper's findings: verdicts for every statement",
        "",
        "Paper: Walker and Zhang (2013), 'Numerical simulations' and 'Conclusion' "
        "(shared/notes/parameters.md section 7a). Generated by `dctjax reproduce`. "
        "Parameter sets: `default` (Tables 1-3 completed, with structural damping of the "
        "shafts K1-K7, parameters.md section 8) and `paper-exact` (Table 3 alone). "
        "Sign convention: psi' = theta8A'/gamma2 - theta9' (gear 2 minus the S2 hub, the "
        "S2 slip of eq. 28); the paper states none.",
        "",
    ]
    head = (
        "| # | the paper | band we accept | "
        + " | ".join(f"{k}: our figure | {k}: verdict" for k in sets)
        + " |"
    )
    lines += [head, "|---|---|---|" + "---|---|" * len(sets)]
    notes = []
    for i, st in enumerate(STATEMENTS, 1):
        cells = []
        for k in sets:
            _, verdict, figure, reason = checked[k][i - 1]
            mark = verdict.value
            if reason:
                notes.append(f"- [{i}, {k}] {reason}")
                mark += f" [{i}]"
            cells += [figure, mark]
        lines.append(f"| {i} | {st.paper} | {st.band} | " + " | ".join(cells) + " |")
    counts = {k: {v.value: sum(c[1] is v for c in checked[k]) for v in Verdict} for k in sets}
    lines += [
        "",
        "Counts: "
        + "; ".join(
            f"{k}: " + ", ".join(f"{n} {v}" for v, n in c.items()) for k, c in counts.items()
        ),
        "",
        "## Reasons",
        "",
    ] + notes
    for k in sets:
        metrics, stats = results[k]
        names = list(metrics)
        lines += [
            "",
            f"## The studies' metrics, {k} parameters",
            "",
            "| quantity | " + " | ".join(names) + " |",
            "|---|" + "---|" * len(names),
        ]
        lines += [
            f"| {label} | " + " | ".join(str(f(metrics[n])) for n in names) + " |"
            for label, f in METRIC_ROWS
        ]
    kinds = list(EVENT_KINDS.values())  # the exact law's event kinds
    lines += [
        "",
        "## Solver steps, events and forward time (second call, compiled)",
        "",
        "| parameter set | study | steps | " + " | ".join(kinds) + " | forward (s) |",
        "|---|---|---|" + "---|" * len(kinds) + "---|",
    ]
    for k in sets:
        for name, s in results[k][1].items():
            lines.append(
                f"| {k} | {name} | {s['steps']} | "
                + " | ".join(str(s[v]) for v in kinds)
                + f" | {s['forward_s']:.2f} |"
            )
    return "\n".join(lines) + "\n"


def reproduce(out: str, sets: tuple[str, ...] = ("default", "paper-exact")) -> dict:
    """Run the four studies for each parameter set in `sets`, write their outputs, the overlay
    figures and comparison.md. Returns `{set: (metrics by study, solver stats by study)}`."""
    from ..dct._params import parameter_set

    with OutputContainer(out, JOB, owned_entries(sets)) as staging:  # checked before a solve
        results, cols = {}, {}
        for k in sets:
            results[k] = _run_set(staging, out, k, parameter_set(k), cols)
        first = sets[0]
        params = parameter_set(first)
        m = results[first][0]
        lo, hi = m[B]["t_sync_s"] - 0.02, max(m[B]["sync_lock_s"], m[N]["sync_lock_s"]) + 0.03
        tmp = staging.path
        plot_flanks(tmp, [(n, cols[(first, n)], m[n], m[n]["t_sync_s"]) for n in (B, N)])
        plot_study_overlay(
            tmp,
            "fig7_negative_flank.png",
            "Figure 7: positive and negative chamfer flank (synchroniser engagement)",
            [(n, cols[(first, n)]) for n in (B, N)],
            params,
            (lo, hi),
        )
        plot_study_overlay(
            tmp,
            "fig9_high_speed.png",
            "Figure 9: 300 and 400 rad/s",
            [(n, cols[(first, n)]) for n in (B, H)],
            params,
        )
        plot_study_overlay(
            tmp,
            "fig10_late_sync.png",
            "Figure 10: synchroniser from 0.7 s and from 0.9 s",
            [(n, cols[(first, n)]) for n in (B, L)],
            params,
            (0.6, 1.8),
        )
        plot_engine_map(tmp, params)
        write_text(os.path.join(tmp, "comparison.md"), comparison_markdown(results))
    return results
