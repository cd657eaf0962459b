"""`dctjax drive`: a drive through the gears of a gearbox (`analysis._gearbox_drive`) as a named
run, written through the shared output module.

A subcommand rather than a `simulate --scenario`: a drive is a chain of runs over a gearbox
and a shift map (one projection of the gearbox a shift), not one `Scenario` of one parameter
set, and its inputs (the gearbox, the map, the start speed) are none of `simulate`'s.

Output folder: `metrics.json` (per shift and for the run, with provenance), `metrics.md` (the
per-shift table and the run's figures), `signals.csv` (the figure's signals) and `drive.png`
(speeds, gear and vehicle speed, clutch pressures, output torque).
"""

from __future__ import annotations

import os
from collections.abc import Callable

from .._output import OutputFolder, provenance, write_csv, write_json, write_text
from ..analysis._gearbox_drive import (
    DriveOptions,
    drive,
    drive_columns,
    drive_metrics,
    plot_drive,
)
from ..analysis._plots import save_figure
from ..dct._shift_map import ShiftMap, load_shift_map
from ..dct._six_speed import six_speed_gearbox, six_speed_parameters
from ._manoeuvres import markdown_table, metric_cells

JOB = "drive"

DRIVES = {"wot-six-speed": "the six-speed set at wide-open throttle from 10 km/h in 1st"}
"""The named drives: the gearbox, parameters and start of each."""

HELP = (
    "drive the six-speed gearbox through its gears (wide-open throttle from 10 km/h in 1st, "
    "to 6th or --t-end) and write per-shift metrics, the run's metrics and a figure into --out"
)

TABLE = (
    ("shift", "shift", "{}"),
    ("crossing_s", "crossing s", "{:.3f}"),
    ("preselect_lock_time_s", "sleeve in s", "{:.3f}"),
    ("preselect_sync_outcome", "pre-selection (first piece)", "{}"),
    ("torque_phase_s", "torque phase s", "{:.3f}"),
    ("inertia_phase_s", "inertia phase s", "{:.3f}"),
    ("peak_jerk_mps3", "peak jerk m/s^3", "{:.1f}"),
    ("torque_hole_Nm", "torque hole N m", "{:.0f}"),
    ("clutch1_energy_J", "off-going clutch J", "{:.0f}"),
    ("clutch2_energy_J", "on-coming clutch J", "{:.0f}"),
)


def table_markdown(shifts: list[dict], run: dict) -> str:
    """The per-shift table and the run's metrics as Markdown."""
    lines = markdown_table([h for _, h, _ in TABLE], [metric_cells(TABLE, m) for m in shifts])
    lines.append("")
    lines += [f"- {k}: {v:.6g}" if isinstance(v, float) else f"- {k}: {v}" for k, v in run.items()]
    return "\n".join(lines) + "\n"


def write_drive(
    out: str, t_end: float = 30.0, shift_map: ShiftMap | None = None, name: str = "wot-six-speed"
):
    """Run the named drive to `t_end` (s) with `shift_map` (None: the default `ShiftMap`) and
    write `out` (module docstring); returns `(shifts, run)` metrics."""
    if name not in DRIVES:
        raise ValueError(f"drive: allowed names {sorted(DRIVES)}, got {name!r}")
    shift_map = ShiftMap() if shift_map is None else shift_map
    options = DriveOptions(t_end=t_end)
    folder = OutputFolder(out, JOB)  # an unwritable --out is refused before the solves
    try:
        gb, params = six_speed_gearbox(), six_speed_parameters()
        result = drive(gb, params, shift_map, options=options)
        shifts, run = drive_metrics(result)
        cols = drive_columns(result, gb)
    except BaseException:
        folder.discard()
        raise
    with folder:
        tmp = folder.path
        save_figure(plot_drive(cols, f"{name}: {DRIVES[name]}"), tmp, "drive.png")
        record = {
            "shifts": shifts,
            "run": run,
            "provenance": provenance(params=params, drive=name, t_end_s=t_end),
        }
        write_json(os.path.join(tmp, "metrics.json"), record)
        write_text(os.path.join(tmp, "metrics.md"), table_markdown(shifts, run))
        write_csv(os.path.join(tmp, "signals.csv"), cols)
    return shifts, run


def run(args, error: Callable[..., int]) -> int:
    try:
        if not 0.0 < args.t_end <= 60.0:
            raise ValueError(f"--t-end: allowed range (0, 60] s, got {args.t_end:g}")
        shift_map = load_shift_map(args.shift_map) if args.shift_map else None
        OutputFolder(args.out, JOB).discard()  # an unwritable --out is found before the solves
    except (ValueError, OSError) as e:
        return error(e)
    shifts, run_metrics = write_drive(args.out, args.t_end, shift_map, args.name)
    print(table_markdown(shifts, run_metrics))
    return 0


def register(sub, error: Callable[..., int]) -> None:
    """Add the `drive` subcommand to the subparsers `sub` of `dctjax`."""
    p = sub.add_parser("drive", help=HELP, description=HELP)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--name", default="wot-six-speed", choices=sorted(DRIVES), help="the drive")
    p.add_argument("--t-end", type=float, default=30.0, help="end of the drive, s (default 30)")
    p.add_argument("--shift-map", help="shift map TOML file (default: the built-in six-speed map)")
    p.set_defaults(func=lambda args: run(args, error))
