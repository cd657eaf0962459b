"""Figures of a shift like the paper's Figure 5 (control signals) and Figure 6(a) (speeds, slips)."""

from __future__ import annotations

import os

import numpy as np


def plot_shift(out: str, cols: dict, params, scenario, metrics: dict) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._control import clutch1_command, clutch2_command, throttle_command

    t = cols["time"]
    s = scenario.schedule
    t_lock = metrics.get("cl2_lock_s", float("nan"))
    t_lock_j = t_lock if np.isfinite(t_lock) else 1e6
    phases = [(float(s.t_prep), "1 prep"), (float(s.t_torque), "2 torque"),
              (float(s.t_torque) + metrics.get("torque_phase_s", 0.0), "3 inertia"),
              (t_lock, "4 lock-up")]
    files = []

    def mark(ax):
        for tm, label in phases:
            if np.isfinite(tm):
                ax.axvline(tm, color="grey", lw=0.6, ls="--")
                ax.text(tm, 1.0, label, transform=ax.get_xaxis_transform(), rotation=90,
                        va="top", ha="right", fontsize=7)

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    a1.plot(t, [float(clutch1_command(s, x)) for x in t], "C0--", lw=0.8, label="CL1 command")
    a1.plot(t, [float(clutch2_command(s, x, t_lock_j)) for x in t], "C1--", lw=0.8,
            label="CL2 command")
    a1.plot(t, cols["p_CL1"], "C0", label="CL1 pressure")
    a1.plot(t, cols["p_CL2"], "C1", label="CL2 pressure")
    a1.set(ylabel="pressure (bar)", title="Figure 5: clutch pressures and throttle")
    a1.legend(fontsize=8)
    a2.plot(t, 100 * cols["throttle"], "C2", label="throttle")
    a2.plot(t, [100 * float(throttle_command(s, x, t_lock_j)) for x in t], "C2--", lw=0.8,
            label="throttle command")
    a2.set(xlabel="time (s)", ylabel="throttle (%)")
    a2.legend(fontsize=8)
    for ax in (a1, a2):
        mark(ax)
        ax.grid(alpha=0.3)
    files.append(os.path.join(out, "fig5_control.png"))
    fig.savefig(files[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(9, 10), sharex=True)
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
    d = params.driveline
    out_tq = (float(d.K7) * (cols["theta10B"] - cols["theta11"])
              + float(d.C7) * (cols["theta10B_dot"] - cols["theta11_dot"]))
    a3.plot(t, out_tq, "k", label="output torque (K7)")
    a3.plot(t, cols["T_C1"], label="CL1 torque")
    a3.plot(t, cols["T_C2"], label="CL2 torque")
    a3.set(xlabel="time (s)", ylabel="torque (N m)")
    a3.legend(fontsize=8)
    for ax in (a1, a2, a3):
        mark(ax)
        ax.grid(alpha=0.3)
    files.append(os.path.join(out, "fig6a_speeds.png"))
    fig.savefig(files[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)
    return files
