"""The drive section: the wide-open-throttle drive of the six-speed set through its gears
(`analysis._gearbox_drive.drive`, 30 s; 2 s with --quick), forward and compile, beside the
baseline study's forward and compile measured in the same process."""

from __future__ import annotations

import time

import equinox as eqx
import jax
import numpy as np

from dctjax._simulate import SCENARIOS, simulate
from dctjax.analysis._gearbox_drive import DriveOptions, drive, energy_account
from dctjax.dct._shift_map import ShiftMap
from dctjax.dct._six_speed import six_speed_gearbox, six_speed_parameters
from dctjax.hybrid import SolverConfig


def _timed(f):
    t = time.perf_counter()
    out = f()
    jax.block_until_ready(jax.tree.leaves(eqx.filter(out, eqx.is_array)))
    return out, time.perf_counter() - t


def drive_section(res, params, quick, out):
    """The drive's first call (compile and run) and best of 2 later calls (forward: every
    solve, the segment mappings and the crossing roots, in Python between compiled solves),
    and the same for the baseline study; the report lines."""
    gb, six, shift_map = six_speed_gearbox(), six_speed_parameters(), ShiftMap()
    options = DriveOptions(t_end=2.0 if quick else 30.0)

    def run():
        return drive(gb, six, shift_map, options=options)

    d, first = _timed(run)
    forward = min(_timed(run)[1] for _ in range(2))
    study = SCENARIOS["baseline"]()
    config = SolverConfig(n_phases=study.max_phases)
    _, b_first = _timed(lambda: simulate(study, params, config))
    b_forward = min(_timed(lambda: simulate(study, params, config))[1] for _ in range(2))
    account = energy_account(d)
    res["drive"] = {
        "t_end_s": options.t_end,
        "pieces": len(d.pieces),
        "shifts": len(d.crossings),
        "solver_steps": int(
            sum(int(np.sum(np.asarray(p.result.hybrid.num_steps))) for p in d.pieces)
        ),
        "forward_s": forward,
        "compile_s": first - forward,
        "energy_residual_rel": account["energy_residual_rel"],
        "baseline_forward_s": b_forward,
        "baseline_compile_s": b_first - b_forward,
    }
    r = res["drive"]
    return [
        f"drive ({r['t_end_s']:g} s WOT, six-speed, {r['shifts']} shifts, {r['pieces']} solves, "
        f"{r['solver_steps']} steps): forward {r['forward_s']:.2f} s, compile "
        f"{r['compile_s']:.1f} s; baseline study: forward {r['baseline_forward_s']:.3f} s, "
        f"compile {r['baseline_compile_s']:.1f} s"
    ]
