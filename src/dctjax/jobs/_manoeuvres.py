"""`dctjax manoeuvres`: every manoeuvre of the paper's 3/4 model (or of the six-speed
gearbox), its comfort metrics and a figure each.

Runs the scenarios of `SHIFT_SCENARIOS` (the four clutch-to-clutch shift types under
closed-loop control, tip-in and tip-out in 3rd, the launch from rest in 3rd at full and half
throttle), or with `gearbox` those of `GEARBOX_SCENARIOS` (the six-speed set's power-on
downshifts, coast shifts, the 6->3 skip shift and the launch in 1st, each on the paper's 3/4
slots with its own parameters), and writes, through the shared output module (atomically,
with the package's marker):

- `metrics.json`: for each manoeuvre its `manoeuvre_metrics` and status, with provenance;
- `metrics.md` and `metrics.csv`: the table of the main metrics, one row a manoeuvre;
- `NAME.png`: speeds (engine, CL1 and CL2 plates), clutch pressures, engine torque, output
  torque and vehicle jerk against time, with the manoeuvre's start and end marked.
"""

from __future__ import annotations

import os

import numpy as np
from matplotlib.figure import Figure

from .._output import OutputFolder, provenance, write_csv, write_json, write_text
from .._simulate import SCENARIOS, SHIFT_SCENARIOS, simulate, status_text
from ..analysis._gearbox_manoeuvres import GEARBOX_SCENARIOS, gearbox_manoeuvre_metrics
from ..analysis._metrics import manoeuvre_metrics, output_torque, vehicle_jerk
from ..dct._params import Params

JOB = "manoeuvres"

TABLE = (
    ("shift_duration_s", "duration s", "{:.3f}"),
    ("response_time_s", "response s", "{:.3f}"),
    ("peak_jerk_mps3", "peak jerk m/s^3", "{:.1f}"),
    ("rms_jerk_mps3", "RMS jerk m/s^3", "{:.2f}"),
    ("vdv_mps175", "VDV m/s^1.75", "{:.3f}"),
    ("torque_hole_Nm", "hole N m", "{:.1f}"),
    ("torque_hole_area_Nms", "hole area N m s", "{:.2f}"),
    ("clutch1_energy_J", "CL1 J", "{:.0f}"),
    ("clutch2_energy_J", "CL2 J", "{:.0f}"),
    ("engine_flare_radps", "flare rad/s", "{:.2f}"),
    ("shuffle_amplitude_Nm", "shuffle N m", "{:.1f}"),
    ("settling_time_s", "settling s", "{:.3f}"),
    ("slip_tracking_error_max_radps", "tracking max rad/s", "{:.2f}"),
    ("energy_residual_rel", "energy residual", "{:.1e}"),
)
"""The columns of the metrics table: key of `manoeuvre_metrics`, header, format."""


MANOEUVRES = SHIFT_SCENARIOS + tuple(GEARBOX_SCENARIOS)
"""Every manoeuvre the job knows: the paper model's, then the six-speed gearbox's."""


def check_names(names) -> tuple[str, ...]:
    """`names` if each is a manoeuvre of `MANOEUVRES`; ValueError naming the allowed."""
    names = tuple(names)
    for n in names:
        if n not in MANOEUVRES:
            raise ValueError(f"--only: allowed names {list(MANOEUVRES)}, got {n!r}")
    return names


def run_manoeuvres(names=SHIFT_SCENARIOS, params: Params | None = None) -> dict:
    """Simulate each manoeuvre of `names`: {name: (scenario, result, metrics, params)}; a
    run that stops early is kept with its status (`metrics["status"]`). The paper model's
    manoeuvres run with `params` (None: the paper's), the gearbox's with their own."""
    params = Params() if params is None else params
    runs = {}
    for name in check_names(names):
        if name in GEARBOX_SCENARIOS:
            scenario, p = GEARBOX_SCENARIOS[name]()
            result = simulate(scenario, p, check=False)
            metrics = gearbox_manoeuvre_metrics(result, p, scenario)
        else:
            scenario, p = SCENARIOS[name](), params
            result = simulate(scenario, p, check=False)
            metrics = manoeuvre_metrics(result, p, scenario)
        metrics["status"] = status_text(result)
        runs[name] = (scenario, result, metrics, p)
    return runs


def plot_manoeuvre(path: str, name: str, result, params, metrics: dict) -> None:
    """The figure of one manoeuvre (see the module docstring) as a PNG at `path`."""
    t = np.asarray(result.ts)
    fig = Figure(figsize=(9, 11))
    axes = fig.subplots(5, 1, sharex=True)
    engine = np.asarray(result.speed("theta1"))
    # A gearbox shift names its slots' clutches as the gearbox's (2->3: its CL2 in CL1's slot).
    slots = _slot_names(metrics)
    for k, slot in enumerate(("CL1", "CL2")):
        slip = np.asarray(result.coupling("slip", slot))
        axes[0].plot(t, engine - slip, label=f"{slots[k]} plates")
        axes[1].plot(t, np.asarray(result.actuator(f"p_{slot}")), label=slots[k])
    axes[0].plot(t, engine, label="engine")
    axes[0].set(ylabel="speed (rad/s)", title=f"{name}: {metrics.get('model', '')}")
    axes[1].set(ylabel="pressure (bar)")
    axes[2].plot(t, np.asarray(result.source_torque("T_E")), label="engine torque")
    axes[2].plot(t, 100.0 * np.asarray(result.actuator("throttle")), "--", label="throttle (%)")
    axes[2].set(ylabel="N m, %")
    axes[3].plot(t, np.asarray(output_torque(result, params)), label="output torque")
    axes[3].set(ylabel="output torque (N m)")
    axes[4].plot(t, np.asarray(vehicle_jerk(result, params)), label="vehicle jerk")
    axes[4].set(ylabel="jerk (m/s^3)", xlabel="time (s)")
    for ax in axes:
        for key in ("start_s", "end_s"):
            if np.isfinite(metrics.get(key, np.nan)):
                ax.axvline(metrics[key], color="0.5", lw=0.8, ls=":")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    fig.savefig(path, dpi=110, bbox_inches="tight")


def _slot_names(metrics: dict) -> tuple[str, str]:
    """The gearbox's names of the clutches in the CL1 and CL2 slots of a run ("CL1", "CL2"
    for the paper model's)."""
    return tuple(metrics.get("slot_clutches", "CL1, CL2").split(", "))


def metric_cells(columns, metrics: dict) -> list[str]:
    """The cells of `metrics` in `columns` ((key, header, format) each, as `TABLE`): each
    value formatted, "-" for a key `metrics` lacks."""
    return [fmt.format(metrics[k]) if k in metrics else "-" for k, _, fmt in columns]


def markdown_table(headers, rows) -> list[str]:
    """The lines of a Markdown table: the row of `headers`, the rule, a line per row of
    `rows` (cells as text)."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    return lines + ["| " + " | ".join(cells) + " |" for cells in rows]


def table_markdown(runs: dict) -> str:
    """The metrics table (`TABLE`) of `runs` as Markdown."""
    headers = ["manoeuvre", *(h for _, h, _ in TABLE), "status"]
    rows = [[name, *metric_cells(TABLE, m), m["status"]] for name, (_, _, m, _) in runs.items()]
    return "\n".join(markdown_table(headers, rows)) + "\n"


def write_manoeuvres(out: str, names=SHIFT_SCENARIOS, params: Params | None = None) -> dict:
    """Run the manoeuvres and write `out` (see the module docstring); returns the runs."""
    params = Params() if params is None else params
    names = check_names(names)
    folder = OutputFolder(out, JOB)  # an unwritable --out is refused before the solves
    try:
        runs = run_manoeuvres(names, params)
    except BaseException:
        folder.discard()
        raise
    with folder:
        tmp = folder.path
        for name, (_, result, metrics, p) in runs.items():
            plot_manoeuvre(os.path.join(tmp, f"{name}.png"), name, result, p, metrics)
        record = {name: m for name, (_, _, m, _) in runs.items()}
        record["provenance"] = provenance(params=params, manoeuvres=list(names))
        write_json(os.path.join(tmp, "metrics.json"), record)
        write_text(os.path.join(tmp, "metrics.md"), table_markdown(runs))
        cols = {"manoeuvre": list(runs)}
        for key, _, _ in TABLE:
            cols[key] = [m.get(key, float("nan")) for _, _, m, _ in runs.values()]
        write_csv(os.path.join(tmp, "metrics.csv"), cols)
    return runs
