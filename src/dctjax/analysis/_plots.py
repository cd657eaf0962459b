"""Figures: speeds, shaft torques, energy account; for a shift, the paper's Figure 5 (control
signals) and Figure 6(a) (speeds, slips, output torque); for a synchroniser study, Figures
6(b), 8 and 4(b)."""

from __future__ import annotations

import os

import jax
import numpy as np
from matplotlib.figure import Figure

from ..components._control import clutch1_command, clutch2_command, throttle_command
from ..components._engine import engine_torque
from ..dct._powertrain import preparation_pressure
from ..dct._topology import COORDINATE_LABELS


def subplots(*args, figsize=None, **kwargs):
    """(figure, axes) as `matplotlib.pyplot.subplots`, on a `Figure` of its own: no pyplot
    state and no backend, so plotting works without a display and leaves a user's pyplot
    (an interactive backend, open figures) as it was."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kwargs)


def save_figure(fig, out: str, name: str) -> str:
    """Write `fig` as `out/name` (PNG, 120 dpi) and return the path."""
    path = os.path.join(out, name)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    return path


def plot_common(out: str, cols: dict[str, np.ndarray], params, marks=()) -> list[str]:
    """Speeds of the main elements, shaft torques and the energy account (PNG files)."""
    t = cols["time"]
    d = params.driveline
    g1, g2, g3 = float(d.gamma1), float(d.gamma2), float(d.gamma3)
    fig, ax = subplots(figsize=(9, 5))
    for name in ("theta1", "theta3", "theta4", "theta7", "theta8A"):
        ax.plot(t, cols[f"{name}_dot"], label=COORDINATE_LABELS[name])
    wheel = cols["theta13_dot"]
    ax.plot(t, wheel * g1 * g3, "k--", lw=0.8, label="wheel x 3rd-gear ratio")
    ax.plot(t, wheel * g2 * g3, "k:", lw=0.8, label="wheel x 4th-gear ratio")
    for tm, label in marks:
        ax.axvline(tm, color="grey", lw=0.6)
        ax.text(tm, ax.get_ylim()[1], label, rotation=90, va="top", fontsize=7)
    ax.set(xlabel="time (s)", ylabel="speed (rad/s)", title="Speeds of the main elements")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    files = [save_figure(fig, out, "speeds.png")]

    fig, ax = subplots(figsize=(9, 5))
    for name, label in (
        ("K2", "K2 flywheel-drum"),
        ("K3", "K3 input shaft 1"),
        ("K5", "K5 input shaft 2"),
        ("K7", "K7 output (final drive)"),
        ("K9", "K9 tyre 1"),
    ):
        ax.plot(t, cols[f"shaft_{name}"], label=label)
    ax.set(xlabel="time (s)", ylabel="torque (N m)", title="Shaft torques")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    files.append(save_figure(fig, out, "shaft_torques.png"))

    fig, (a1, a2) = subplots(
        2, 1, figsize=(9, 7), sharex=True, gridspec_kw={"height_ratios": [3, 1]}
    )
    a1.plot(t, cols["work_T_E"], label="engine work")
    a1.plot(t, -cols["work_T_V"], label="road load work")
    diss = [k for k in cols if k.startswith("dissipated_")]
    a1.plot(t, sum(cols[k] for k in diss), label="dissipated (dampers, clutches, impacts)")
    a1.plot(t, cols["kinetic_energy"] - cols["kinetic_energy"][0], label="kinetic energy change")
    a1.plot(t, cols["elastic_energy"] - cols["elastic_energy"][0], label="elastic energy change")
    a1.set(ylabel="energy (J)", title="Energy account")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3)
    a2.plot(t, cols["energy_residual"], color="k")
    a2.set(xlabel="time (s)", ylabel="residual (J)")
    a2.grid(alpha=0.3)
    files.append(save_figure(fig, out, "energy.png"))
    return files


def plot_shift(out: str, cols: dict, params, scenario, metrics: dict) -> list[str]:

    t = cols["time"]
    s = scenario.schedule
    t_lock = metrics.get("cl2_lock_s", float("nan"))
    t_lock_j = t_lock if np.isfinite(t_lock) else 1e6
    phases = [
        (float(s.t_prep), "1 prep"),
        (float(s.t_torque), "2 torque"),
        (float(s.t_torque) + metrics.get("torque_phase_s", 0.0), "3 inertia"),
        (t_lock, "4 lock-up"),
    ]

    def mark(ax):
        _time_marks(ax, phases)

    # One vectorised evaluation of the commands instead of an eager call per sample.
    p_slip = preparation_pressure(params, s, scenario.engine_speed)
    commands = jax.jit(
        jax.vmap(
            lambda x: (
                clutch1_command(s, x, p_slip),
                clutch2_command(s, x, t_lock_j),
                throttle_command(s, x, t_lock_j),
            )
        )
    )
    cmd1, cmd2, cmd_th = (np.asarray(c) for c in commands(t))
    fig, (a1, a2) = subplots(2, 1, figsize=(9, 6), sharex=True)
    a1.plot(t, cmd1, "C0--", lw=0.8, label="CL1 command")
    a1.plot(t, cmd2, "C1--", lw=0.8, label="CL2 command")
    a1.plot(t, cols["p_CL1"], "C0", label="CL1 pressure")
    a1.plot(t, cols["p_CL2"], "C1", label="CL2 pressure")
    a1.set(ylabel="pressure (bar)", title="Figure 5: clutch pressures and throttle")
    a1.legend(fontsize=8)
    a2.plot(t, 100 * cols["throttle"], "C2", label="throttle")
    a2.plot(t, 100 * cmd_th, "C2--", lw=0.8, label="throttle command")
    a2.set(xlabel="time (s)", ylabel="throttle (%)")
    a2.legend(fontsize=8)
    for ax in (a1, a2):
        mark(ax)
        ax.grid(alpha=0.3)
    files = [save_figure(fig, out, "fig5_control.png")]

    fig, (a1, a2, a3) = subplots(3, 1, figsize=(9, 10), sharex=True)
    g2 = float(params.driveline.gamma2)
    a1.plot(t, cols["theta1_dot"], label="engine")
    a1.plot(t, cols["theta3_dot"], label="clutch drum")
    a1.plot(t, cols["theta4_dot"], label="CL1")
    a1.plot(t, cols["theta7_dot"], label="CL2")
    a1.plot(t, cols["theta8A_dot"], label="gear 2")
    a1.plot(t, cols["theta9_dot"] * g2, label="S2 x gamma2")
    a1.set(ylabel="speed (rad/s)", title="Figure 6(a): speeds, slips and output torque")
    a1.legend(fontsize=8, ncol=3)
    a2.plot(t, cols["slip_CL1"], label="CL1 slip (drum - CL1)")
    a2.plot(t, cols["slip_CL2"], label="CL2 slip (drum - CL2)")
    a2.plot(t, cols["slip_S2"] * g2, label="S2 slip x gamma2")
    a2.set(ylabel="slip (rad/s)")
    a2.legend(fontsize=8)
    a3.plot(t, _output_torque(cols, params), "k", label="output torque (K7)")
    a3.plot(t, cols["T_C1"], label="CL1 torque")
    a3.plot(t, cols["T_C2"], label="CL2 torque")
    a3.set(xlabel="time (s)", ylabel="torque (N m)")
    a3.legend(fontsize=8)
    for ax in (a1, a2, a3):
        mark(ax)
        ax.grid(alpha=0.3)
    files.append(save_figure(fig, out, "fig6a_speeds.png"))
    return files


_STAGE_LETTERS = "abcdef"


def _stage_marks(ax, metrics: dict, t_sync: float):
    """Mark the synchroniser stages (a)-(f) as in the paper's Figure 6(b)."""
    starts = metrics.get("sync_stage_starts", {})
    keys = [(t_sync, "a free fly")] + [
        (starts.get(k), f"{_STAGE_LETTERS[i + 1]} {k}")
        for i, k in enumerate(
            ("speed synchronisation", "ring unblocking", "second free fly", "indexing", "locked")
        )
    ]
    _time_marks(ax, keys)


def _time_marks(ax, marks):
    """A dashed vertical line with a rotated label at each finite time of `marks` [(t s, label)]."""
    for tm, label in marks:
        if tm is not None and np.isfinite(tm):
            ax.axvline(tm, color="grey", lw=0.6, ls="--")
            ax.text(
                tm,
                1.0,
                label,
                transform=ax.get_xaxis_transform(),
                rotation=90,
                va="top",
                ha="right",
                fontsize=7,
            )


def sync_window(metrics: dict, t_sync: float) -> tuple[float, float]:
    end = metrics.get("sync_lock_s", float("nan"))
    end = end if np.isfinite(end) else t_sync + 0.2
    return t_sync - 0.02, end + 0.03


def plot_synchroniser(out: str, cols: dict, params, scenario, metrics: dict) -> list[str]:
    """Figure 6(b) (synchroniser speeds and slip, stages a-f), the sleeve displacement (one
    curve of Figure 8) and Figure 4(b) (chamber pressures)."""
    t = cols["time"]
    t_sync = float(scenario.schedule.t_sync)
    lo, hi = sync_window(metrics, t_sync)
    sel = (t >= lo) & (t <= hi)
    g2 = float(params.driveline.gamma2)
    fig, (a1, a2, a3) = subplots(3, 1, figsize=(9, 9), sharex=True)
    a1.plot(t[sel], cols["theta7_dot"][sel], label="CL2")
    a1.plot(t[sel], cols["theta8A_dot"][sel], label="gear 2")
    a1.plot(t[sel], cols["theta9_dot"][sel] * g2, label="sleeve 2 (S2 hub) x gamma2")
    a1.plot(t[sel], cols["theta3_dot"][sel], label="clutch drum")
    a1.set(ylabel="speed (rad/s)", title=f"Figure 6(b): synchroniser engagement ({scenario.name})")
    a1.legend(fontsize=8)
    a2.plot(t[sel], cols["slip_S2"][sel], "C3", label="S2 slip theta8A'/gamma2 - theta9' (eq. 28)")
    a2.set(ylabel="slip (rad/s)")
    a2.legend(fontsize=8)
    a3.plot(t[sel], cols["T_S2"][sel], "C4", label="S2 cone / chamfer friction or lock torque")
    a3.plot(t[sel], cols["T_I"][sel], "C5", label="chamfer drive T_I (eq. 29)")
    a3.set(xlabel="time (s)", ylabel="torque (N m)")
    a3.legend(fontsize=8)
    for ax in (a1, a2, a3):
        _stage_marks(ax, metrics, t_sync)
        ax.grid(alpha=0.3)
    files = [save_figure(fig, out, "fig6b_synchroniser.png")]

    fig, ax = subplots(figsize=(9, 4))
    ax.plot(t[sel], 1e3 * cols["sleeve_x"][sel], "k")
    ax.set(
        xlabel="time (s)",
        ylabel="sleeve displacement (mm)",
        title=f"Figure 8: sleeve displacement ({scenario.name}, "
        f"{metrics.get('contact_flank', '?')} flank)",
    )
    _stage_marks(ax, metrics, t_sync)
    ax.grid(alpha=0.3)
    files.append(save_figure(fig, out, "fig8_sleeve.png"))

    fig, ax = subplots(figsize=(9, 4))
    ax.plot(t[sel], cols["p_A"][sel], label="active chamber A")
    ax.plot(t[sel], cols["p_B"][sel], label="idle chamber B (back-pressure)")
    ax.set(xlabel="time (s)", ylabel="pressure (bar)", title="Figure 4(b): actuator pressures")
    ax.legend(fontsize=8)
    _stage_marks(ax, metrics, t_sync)
    ax.grid(alpha=0.3)
    files.append(save_figure(fig, out, "fig4b_pressures.png"))
    return files


def plot_flanks(out: str, runs: list[tuple[str, dict, dict, float]]) -> str:
    """Figure 8: sleeve displacement of several studies (name, cols, metrics, t_sync)."""
    fig, ax = subplots(figsize=(9, 4))
    for name, cols, metrics, t_sync in runs:
        t = cols["time"]
        lo, hi = sync_window(metrics, t_sync)
        sel = (t >= lo) & (t <= hi)
        ax.plot(
            t[sel] - t_sync,
            1e3 * cols["sleeve_x"][sel],
            label=f"{name} ({metrics.get('contact_flank', '?')} flank)",
        )
    ax.set(
        xlabel="time from synchroniser start (s)",
        ylabel="sleeve displacement (mm)",
        title="Figure 8: sleeve displacement for both chamfer flanks",
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return save_figure(fig, out, "fig8_flanks.png")


def _output_torque(cols: dict, params) -> np.ndarray:
    d = params.driveline
    return float(d.K7) * (cols["theta10B"] - cols["theta11"]) + float(d.C7) * (
        cols["theta10B_dot"] - cols["theta11_dot"]
    )


def plot_study_overlay(
    out: str,
    name: str,
    title: str,
    runs: list[tuple[str, dict]],
    params,
    window: tuple[float, float] | None = None,
) -> str:
    """Two or more studies on the same axes, as the paper compares them: engine and gear-2
    speeds, S2 slip, CL1 slip and output torque against time. `runs` is (label, cols)."""
    fig, axes = subplots(4, 1, figsize=(9, 11), sharex=True)
    g2 = float(params.driveline.gamma2)
    for k, (label, cols) in enumerate(runs):
        t = cols["time"]
        sel = np.ones_like(t, bool) if window is None else (t >= window[0]) & (t <= window[1])
        c = f"C{k}"
        axes[0].plot(t[sel], cols["theta1_dot"][sel], c, label=f"{label}: engine")
        axes[0].plot(t[sel], cols["theta8A_dot"][sel], c, ls="--", lw=0.8, label=f"{label}: gear 2")
        axes[1].plot(t[sel], cols["slip_S2"][sel] * g2, c, label=label)
        axes[2].plot(t[sel], cols["slip_CL1"][sel], c, label=label)
        axes[3].plot(t[sel], _output_torque(cols, params)[sel], c, label=label)
    axes[0].set(ylabel="speed (rad/s)", title=title)
    axes[1].set(ylabel="S2 slip x gamma2 (rad/s)")
    axes[2].set(ylabel="CL1 slip (rad/s)")
    axes[3].set(xlabel="time (s)", ylabel="output torque (N m)")
    for ax in axes:
        ax.legend(fontsize=7, ncol=2)
        ax.grid(alpha=0.3)
    return save_figure(fig, out, name)


def plot_engine_map(out: str, params) -> str:
    """Figure 2: the engine's mean torque against speed at each throttle of the map, with the
    table points."""

    e = params.engine
    speeds = np.asarray(e.speeds)
    fine = np.linspace(speeds[0], speeds[-1], 300)
    curve = jax.jit(jax.vmap(lambda w, th: engine_torque(e, w, th), in_axes=(0, None)))
    fig, ax = subplots(figsize=(8, 5))
    for k, th in enumerate(np.asarray(e.throttles)):
        ax.plot(fine, np.asarray(curve(fine, th)), f"C{k % 10}", label=f"{100 * th:.0f} %")
        ax.plot(speeds, np.asarray(e.torque)[k], f"C{k % 10}o", ms=3)
    ax.set(
        xlabel="engine speed (rad/s)",
        ylabel="mean engine torque (N m)",
        title="Figure 2: engine map (PCHIP through the table points)",
    )
    ax.legend(title="throttle", fontsize=8)
    ax.grid(alpha=0.3)
    return save_figure(fig, out, "fig2_engine_map.png")
