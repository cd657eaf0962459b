"""Shift optimisation, the job (`optimise_shift`, `dctjax optimise`): its re-simulations
(`exact_metrics`, `verify`), outputs and figures. The study's settings are in
`_optimise_study`, the problem (design, metrics, `Problem`) in `_optimise_problem`, the loop,
its stopping rules and checkpoint in `_optimise_algorithm`; the names other modules use are
imported here.

Shift optimisation: knot profiles of the CL1, CL2 and throttle commands and the synchroniser
timing `t_sync`, optimised with optax on a whole study (synchroniser + shift) under constraints.

The design (`DesignSpace`): the values of the CL1 and CL2 pressure commands and, optionally,
the throttle at `knots` knot times spread evenly over the shift window (`ProfileSchedule`; C2
smootherstep between knots, so the actuators' lags and the event guards see smooth commands),
and optionally `t_sync`. The start is the study's ramp schedule (the paper's Figure 5)
projected onto the knots by least squares (`project_schedule`); the metrics of both are
reported, so the cost of the projection is in view.

The objective (`Objective`) is a weighted sum of terms, each divided by its value at the start:
RMS vehicle jerk (m/s^3) and VDV (m/s^1.75) over the fixed cost window from the nominal shift
preparation to the horizon, the torque hole's area (N m s) and depth (N m) below the
pre-shift level from the preparation to the budget time (t_prep plus the duration budget, a
smooth edge there), and the post-shift shuffle (RMS of the detrended output torque, N m, over
a fixed window that starts after the latest allowed lock-up). Constraints (`Constraints`), all
`g <= 0`: the shift duration within its budget, as the CL2 slip at the budget time (zero once
CL2 holds), the CL2 friction energy up to the budget time within `cl2_energy_allowance` of the
start's, the knots' pressure rate within
`pressure_rate_limit`, the S2 lock at least `sync_margin` before the CL1 command starts to
fall; a clash of the synchroniser is checked on every accepted point. The linear ones, the
pressure limits [0, max_pressure] and the pressure-rate limit, are held exactly: every iterate
is projected onto their feasible set (`Problem.project`), the start included. The others enter
an augmented Lagrangian (Powell-Hestenes-Rockafellar), minimised by projected L-BFGS with a
backtracking line search (or projected Adam, `Optimiser.method`); the multipliers are updated
every `multiplier_interval` steps. With `Robust.alignments` K > 1 the terms are the mean (plus
`quantile_weight` times the `quantile`) over K chamfer alignments in one `vmap`, the
constraints the worst lane.

Every term and constraint is read at fixed times or over fixed windows, never at the CL2
lock-up: the lock-up time jumps where the CL2 slip grazes zero (a design that just misses the
lock locks some ms later), while the slip and the energies at a fixed time move continuously.
The run stops by the progress rule (`stalled`: the best feasible objective no lower by
`progress` over `window` steps), as well as by the classic test (`rtol`, `gtol`), which a
piecewise-smooth objective seldom meets.
"""

from __future__ import annotations

import dataclasses
import os
import time

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._output import (
    OutputError,
    WorkFolder,
    check_output,
    read_marker,
    work_path,
    write_json,
    write_text,
)
from .._simulate import Scenario, simulate
from ..analysis._metrics import (
    output_torque,
    scenario_metrics,
    vehicle_jerk,
)
from ..analysis._plots import subplots
from ..analysis._report import provenance
from ..components import _synchroniser as sy
from ..components._control import (
    PROFILES,
    ProfileSchedule,
    ShiftSchedule,
)
from ..dct._params import Params
from ..hybrid import SolverConfig, Status
from ._optimise_algorithm import CHECKPOINT, optimise, read_checkpoint
from ._optimise_algorithm import CHECKPOINT_ARRAYS as CHECKPOINT_ARRAYS
from ._optimise_algorithm import LbfgsState as LbfgsState
from ._optimise_algorithm import stalled as stalled
from ._optimise_problem import CONSTRAINTS, Problem
from ._optimise_problem import TERM_UNITS as TERM_UNITS
from ._optimise_problem import Design as Design
from ._optimise_problem import Windows as Windows
from ._optimise_problem import clash as clash
from ._optimise_problem import knot_grids as knot_grids
from ._optimise_problem import project_chain as project_chain
from ._optimise_problem import project_schedule as project_schedule
from ._optimise_study import METHOD_NAMES as METHOD_NAMES
from ._optimise_study import TERMS as TERMS
from ._optimise_study import Optimiser as Optimiser
from ._optimise_study import Study, load_study, study_dict, study_from_dict, study_toml

# --- re-simulation, outputs and the product ------------------------------------------------

STUDY_FILE = "study.toml"
JOB = "optimise"
"""The job's name in the output marker (`_output.MARKER`)."""


def profile_scenario(scenario: Scenario, overrides: dict) -> Scenario:
    """`scenario` with a `ProfileSchedule` built from the knot values among `overrides`
    (`schedule.cl1_times`, `cl1_knots`, ... `throttle_knots`, flattened names), or
    unchanged if there are none; `ValueError` naming what is missing."""
    keys = tuple(f"{p}_{k}" for p in PROFILES for k in ("times", "knots"))
    found = {
        k: v
        for name, v in overrides.items()
        for k in keys
        if name in (k, f"schedule.{k}", f"scenario.schedule.{k}")
    }
    if not found:
        return scenario
    missing = [k for k in keys if k not in found]
    if missing:
        raise ValueError(
            f"a knot-profile schedule needs all of {', '.join(keys)}; missing {', '.join(missing)}"
        )
    s = scenario.schedule
    fields = {f.name: getattr(s, f.name) for f in dataclasses.fields(ShiftSchedule)}
    return dataclasses.replace(scenario, schedule=ProfileSchedule(**fields, **found))


def schedule_toml(
    study: Study, scenario: Scenario, schedule: ProfileSchedule, note: str = ""
) -> str:
    """A TOML file that `dctjax simulate --scenario STUDY --config FILE` runs: the horizon,
    grid and every schedule value (the knot profiles and the scalar fields)."""

    def fmt(v):
        a = np.asarray(v)
        if a.ndim:
            return "[" + ", ".join(f"{float(x):.12g}" for x in a) + "]"
        return f"{float(a):.12g}"

    lines = [
        f"# {note}" if note else "",
        f"# dctjax simulate --scenario {study.study} --config THIS_FILE",
        f'parameter_set = "{study.parameter_set}"',
        f"t_end = {scenario.t_end:.12g}",
        f"output_interval = {scenario.output_interval:.12g}",
        "",
        "[schedule]",
    ]
    for f in dataclasses.fields(schedule):
        lines.append(f"{f.name} = {fmt(getattr(schedule, f.name))}")
    return "\n".join(x for x in lines if x is not None) + "\n"


def exact_metrics(
    problem: Problem,
    schedule: ShiftSchedule,
    t_end: float | None = None,
    alignment: float | None = None,
):
    """(`scenario_metrics`, Result) of one run of the study with `schedule` at the
    study's solver settings (exact friction law, adaptive steps)."""
    sc = dataclasses.replace(problem.scenario, schedule=schedule)
    if t_end is not None:
        sc = dataclasses.replace(sc, t_end=t_end)
    if alignment is not None:
        sc = eqx.tree_at(lambda s: s.chamfer_alignment, sc, jnp.asarray(alignment))
    r = simulate(
        sc, problem.params, SolverConfig(n_phases=problem.config.n_phases + 100), check=False
    )
    m = scenario_metrics(r, problem.params, sc)
    m["status"] = Status[r.hybrid.status]
    return m, r


VERIFY_KEYS = (
    "rms_jerk_mps3",
    "torque_hole_area_Nms",
    "torque_hole_Nm",
    "vdv",
    "shift_duration_s",
    "clutch2_energy_J",
    "clutch1_energy_J",
    "post_shift_amplitude_radps",
    "cl1_stick_slip_s",
)


def verify(
    problem: Problem, schedules: dict[str, ShiftSchedule], n: int = 64, extra_horizon: float = 0.5
) -> dict:
    """Re-simulate each schedule on the horizon + `extra_horizon` (s) over `n` chamfer
    alignments the optimisation did not use (midway between n even points of a pitch, offset
    from the study's), forward with the exact friction law; mean, max and the fraction of
    clean / partial-clash outcomes of each metric in `VERIFY_KEYS`."""
    pitch = float(sy.pitch(problem.params.synchroniser))
    a0 = float(problem.scenario.chamfer_alignment)
    alignments = a0 + pitch * (np.arange(n) + 0.5) / n + 0.1234 * pitch / n
    sc = dataclasses.replace(problem.scenario, t_end=problem.scenario.t_end + extra_horizon)
    config = SolverConfig(n_phases=problem.config.n_phases + 150)
    out = {"alignments": n, "extra_horizon_s": extra_horizon, "t_end_s": sc.t_end}
    for label, schedule in schedules.items():
        rows = []
        for a in alignments:
            s = eqx.tree_at(
                lambda x: (x.schedule, x.chamfer_alignment),
                dataclasses.replace(sc, schedule=schedule),
                (schedule, jnp.asarray(a)),
            )
            r = simulate(s, problem.params, config, check=False)
            m = scenario_metrics(r, problem.params, s)
            m["ok"] = bool(r.hybrid.status == Status.ok)
            rows.append(m)
        summary = {}
        for k in VERIFY_KEYS:
            v = np.array([float(r.get(k, np.nan)) for r in rows])
            fin = v[np.isfinite(v)]
            summary[k] = {
                "mean": float(np.mean(fin)) if fin.size else None,
                "max": float(np.max(fin)) if fin.size else None,
                "finite": int(fin.size),
            }
        outcomes = [r.get("sync_outcome", "n/a") for r in rows]
        summary["outcomes"] = {o: outcomes.count(o) for o in sorted(set(outcomes))}
        summary["solver_ok"] = int(sum(r["ok"] for r in rows))
        out[label] = summary
    return out


TABLE_KEYS = (
    "rms_jerk_mps3",
    "torque_hole_area_Nms",
    "torque_hole_Nm",
    "vdv",
    "shift_duration_s",
    "cl2_lock_s",
    "clutch2_energy_J",
    "clutch1_energy_J",
    "post_shift_amplitude_radps",
    "cl1_stick_slip_s",
    "sync_lock_s",
    "sync_outcome",
    "shift_cost",
    "solver_steps",
)


def metrics_table(columns: dict[str, dict]) -> str:
    """A Markdown table of `TABLE_KEYS` for each labelled `scenario_metrics`, with the change
    of the last column against the first."""
    labels = list(columns)
    head = "| metric | " + " | ".join(labels) + " | change |\n|---|" + "---|" * (len(labels) + 1)
    rows = [head]
    for k in TABLE_KEYS:
        vals = [columns[c].get(k, float("nan")) for c in labels]

        def f(v):
            return v if isinstance(v, str) else f"{float(v):.5g}"

        change = ""
        a, b = vals[0], vals[-1]
        if not isinstance(a, str) and np.isfinite(a) and np.isfinite(b) and a != 0:
            change = f"{100 * (b - a) / abs(a):+.1f} %"
        rows.append(f"| {k} | " + " | ".join(f(v) for v in vals) + f" | {change} |")
    return "\n".join(rows) + "\n"


def plot_history(path: str, record: dict) -> None:
    """Objective and Lagrangian, constraints and multipliers against the step (PNG)."""
    h = record["history"]
    steps = [r["step"] for r in h]
    fig, ax = subplots(1, 3, figsize=(15, 4))
    ax[0].plot(steps, [r["objective"] for r in h], "o-", label="objective")
    ax[0].plot(steps, [r["lagrangian"] for r in h], ".--", label="augmented Lagrangian")
    ax[0].set(xlabel="step", ylabel="(start = sum of weights)", title="cost")
    ax[0].legend()
    for c in CONSTRAINTS:
        ax[1].plot(steps, [r["constraints"][c] for r in h], label=c)
        ax[2].plot(steps, [r["multipliers"][c] for r in h], label=c)
    ax[1].axhline(0.0, color="k", lw=0.5)
    ax[1].set(xlabel="step", ylabel="g (<= 0 feasible; s or -)", title="constraints")
    ax[2].set(xlabel="step", ylabel="multiplier", title="multipliers")
    ax[1].legend(fontsize=7)
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_overlay(path: str, params: Params, runs: dict) -> None:
    """Pressures, throttle, speeds, output torque and jerk of each labelled Result (PNG)."""
    fig, ax = subplots(3, 2, figsize=(14, 11))
    ax = ax.ravel()
    for (label, r), style in zip(runs.items(), ("-", "--", ":"), strict=False):
        t = np.asarray(r.ts)
        ax[0].plot(t, np.asarray(r.actuator("p_CL1")), style, label=f"CL1 {label}")
        ax[0].plot(t, np.asarray(r.actuator("p_CL2")), style, label=f"CL2 {label}")
        ax[1].plot(t, np.asarray(r.actuator("throttle")), style, label=label)
        ax[2].plot(t, np.asarray(r.speed("theta1")), style, label=f"engine {label}")
        ax[3].plot(t, np.asarray(r.actuator("sleeve_x")) * 1e3, style, label=label)
        ax[4].plot(t, np.asarray(output_torque(r, params)), style, label=label)
        ax[5].plot(t, np.asarray(vehicle_jerk(r, params)), style, label=label)
    titles = [
        ("clutch pressures (lagged)", "bar"),
        ("throttle", "-"),
        ("engine speed", "rad/s"),
        ("S2 sleeve", "mm"),
        ("output torque", "N m"),
        ("vehicle jerk", "m/s^3"),
    ]
    for a, (title, unit) in zip(ax, titles, strict=True):
        a.set(title=title, ylabel=unit, xlabel="t (s)")
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _work_folder(out: str, study: Study | None, resume: bool) -> tuple[WorkFolder, Study]:
    """The run's work folder (`_output.WorkFolder`, `PARENT/.NAME.work` for `out` =
    PARENT/NAME) and its study, checked before anything is compiled or written: `out` must
    be new, empty or an earlier dctjax optimise output (`check_output`); a new run (`--out`)
    is refused while an unfinished run of `out` has a work folder, a resumed one
    (`--resume`) needs that work folder, its study (the saved one when `study` is None)
    and a checkpoint that reads (`read_checkpoint`). A new run's work folder is created
    with the manifest (the study) and study.toml."""
    option = "--resume" if resume else "--out"
    path = work_path(out)
    if not (resume and not os.path.lexists(out)):
        check_output(out, JOB, option)  # (a missing `out` to resume: no parent is created)
    if resume:
        marker = read_marker(path) if os.path.isdir(path) else None
        if not os.path.lexists(path):
            complete = os.path.isdir(out) and read_marker(os.path.realpath(out)) is not None
            raise OutputError(
                f"--resume {out}: no unfinished optimisation of it (no work folder {path}"
                + ("; its run completed" if complete else "")
                + ")"
            )
        if study is None:
            ours = marker is not None and marker["job"] == JOB and marker["state"] == "work"
            study = load_study(os.path.join(path, STUDY_FILE)) if ours else Study()
    elif os.path.lexists(path):
        raise OutputError(
            f"--out {out}: an unfinished optimisation of it is in {path}; continue it with "
            f"--resume {out}, or remove {path}"
        )
    study = Study() if study is None else study
    work = WorkFolder(out, JOB, {"study": study_dict(study)}, option)
    if resume:
        read_checkpoint(work.path, study, f"--resume {out}")
    else:
        try:
            write_text(work.piece(STUDY_FILE), study_toml(study))
        except BaseException:
            work.remove()
            raise
    return work, study


def _write_output(folder: str, record: dict, problem: Problem, best, runs, figures: bool):
    """Fill the output folder `folder` (the `OutputFolder` of the completed run)."""
    study = problem.study
    write_json(os.path.join(folder, "optimise.json"), record)
    write_text(os.path.join(folder, STUDY_FILE), study_toml(study))
    for name, sched, note in (
        ("best_schedule.toml", best, "best schedule found"),
        ("start_schedule.toml", problem.start, "the paper's schedule projected onto the knots"),
    ):
        write_text(os.path.join(folder, name), schedule_toml(study, problem.scenario, sched, note))
    metrics = record["metrics"]
    table = metrics_table(
        {
            "paper schedule": metrics["paper_schedule"],
            "projected start": metrics["projected_start"],
            "best": metrics["best"],
        }
    )
    write_text(os.path.join(folder, "metrics.md"), table)
    if figures:
        plot_history(os.path.join(folder, "history.png"), record)
        plot_overlay(os.path.join(folder, "overlay.png"), problem.params, runs)


def run_in_work_folder(
    make_problem, study, params, problem, out, resume, steps, progress, stop_after
):
    """The optimisation step every optimise job shares: the work folder of `out` (None: no
    folder; `resume` continues its checkpoint), the problem (`make_problem(study, params)`
    unless `problem` is given), the run, and the best design decoded. A run that fails before
    its first checkpoint removes its work folder (it has nothing to resume). Returns
    `(study, problem, work, record, best)`, `best` None when the run was interrupted."""
    work = None
    if out is not None:
        work, study = _work_folder(out, study, resume)
    try:
        t0 = time.perf_counter()
        problem = make_problem(study, params) if problem is None else problem
        setup_s = time.perf_counter() - t0
        folder = None if work is None else work.path
        record = optimise(problem, steps, folder, resume, progress, stop_after)
    except BaseException:
        if work is not None and not os.path.isfile(os.path.join(work.path, CHECKPOINT)):
            work.remove()
        raise
    record["setup_seconds"] = setup_s
    if record["stop_reason"] == "interrupted":
        return study, problem, work, record, None
    best = problem.design.schedule(
        jnp.asarray(np.asarray(record["best"]["x"]) / problem.design.scales())
    )
    return study, problem, work, record, best


def optimise_shift(
    study: Study | str | dict | None = None,
    out: str | None = None,
    *,
    resume: bool = False,
    steps: int | None = None,
    progress: bool = True,
    params: Params | None = None,
    verify_alignments: int = 0,
    figures: bool = True,
    stop_after: int | None = None,
    problem: Problem | None = None,
) -> dict:
    """Optimise the shift of `study` (a `Study`, a study TOML path, nested tables, or the
    name of a study, with the defaults; None: the baseline study, or with `resume` the
    study the run started with) and, with `out`, write the folder `out` through
    `_output`: while the run goes, its checkpoint (after every step) and study.toml are in
    the work folder `PARENT/.NAME.work`; once it completes, `out` appears with the marker,
    `optimise.json`, `study.toml`, `best_schedule.toml`, `start_schedule.toml`,
    `metrics.md`, `manifest.json` and the figures, replacing only an earlier dctjax
    optimise output, and the work folder is removed. `resume=True` continues the run of
    `out` from its work folder. `steps` overrides the study's step cap; `verify_alignments`
    > 0 re-simulates start and best over that many unseen alignments on the horizon +
    0.5 s; `problem`, the study's compiled `Problem` if one is at hand. Returns the record
    written to optimise.json (an interrupted run, `stop_after`, writes no output)."""
    if isinstance(study, str) and study.endswith(".toml"):
        study = load_study(study)
    elif isinstance(study, str):
        study = study_from_dict({"study": study})
    elif isinstance(study, dict):
        study = study_from_dict(study)
    if out is None and study is None:
        study = Study()
    t0 = time.perf_counter()  # wall_seconds: setup, run and verification
    study, problem, work, record, best = run_in_work_folder(
        Problem, study, params, problem, out, resume, steps, progress, stop_after
    )
    if best is None:
        return record
    m_ramp, r_ramp = exact_metrics(problem, problem.ramp)
    m_start, r_start = exact_metrics(problem, problem.start)
    m_best, r_best = exact_metrics(problem, best)
    record.update(
        {
            "study": study_dict(study),
            "design_variables": problem.design.names(),
            "design_scales": problem.design.scales().tolist(),
            "start_x": (problem.u0 * problem.design.scales()).tolist(),
            "duration_budget_s": problem.duration_budget,
            "windows": problem.windows._asdict(),
            "metrics": {"paper_schedule": m_ramp, "projected_start": m_start, "best": m_best},
            "simulations": simulation_count(record["history"]),
            "provenance": provenance(problem.scenario, problem.params, problem.config, None),
            "wall_seconds": time.perf_counter() - t0,
        }
    )
    if verify_alignments > 0:
        record["verification"] = verify(
            problem, {"projected_start": problem.start, "best": best}, verify_alignments
        )
    if work is not None:
        runs = {"paper": r_ramp, "start": r_start, "best": r_best}
        work.finish(lambda folder: _write_output(folder, record, problem, best, runs, figures))
    return record


def simulation_count(history, gradient_ratio: float | None = None) -> dict:
    """Simulations an optimisation used: each gradient step is one simulation plus its
    measured cost ratio (gradient time / forward time), if given, as is each gradient a
    line search sampled, and each forward run of a line search one."""
    n = len(history) + sum(h.get("line_search", {}).get("sampled_gradients", 0) for h in history)
    forwards = sum(h.get("forward_evaluations", 0) for h in history)
    return {
        "gradient_evaluations": n,
        "forward_evaluations": forwards,
        "gradient_ratio": gradient_ratio,
        "equivalent_simulations": n * (1.0 + gradient_ratio) + forwards if gradient_ratio else None,
    }
