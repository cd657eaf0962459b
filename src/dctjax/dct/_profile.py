"""Step profile of a run: where the solver's steps go, phase by phase of the hybrid scan.

Each phase of `hybrid._solve.simulate_hybrid` is one diffrax solve in a fixed mode. The profile lists,
for every phase that ran, its simulated span (s), the steps it accepted and rejected, the
transitions that settled its start, and what ended it: an event (named as in `events`: the
coupling and `EventKind`, or the synchroniser stage entered), the end of its output window,
`SolverConfig.max_steps`, or the end of the run.

Wall time cannot be read per phase inside one compiled scan. Given the measured time of the
whole forward solve, the profile splits it in proportion to the steps (an estimate: it assumes
every step costs the same and puts the per-phase overhead, settling and transitions, into the
steps), and says so in its table.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..components import _synchroniser as sy
from ..hybrid import SOLVER_RESULT_NAMES, EventKind
from ._topology import LOCKS

S2 = LOCKS.index("S2")


def event_name(coupling: int, kind: int, stage: int, previous: int | None) -> str:
    """Name of one event: `"CL2 lock"`, `"S2 ring unblocking"` (a stage entered), `"S2 (speed
    synchronisation) slip reversal"` (a cone event before the lock). `stage` is the synchroniser
    stage after the event, `previous` the one after the event before it (None for the first)."""
    if kind == EventKind.SYSTEM:
        if previous == stage == sy.INDEXING:
            return "S2 roof apex crossed (flank change)"
        return f"S2 {sy.STAGE_NAMES[stage]}"
    name = f"{LOCKS[coupling]} {EventKind(kind).message}"
    if coupling == S2 and previous is not None and previous < sy.LOCKED:
        name = f"S2 ({sy.STAGE_NAMES[stage]}) {EventKind(kind).message}"
    return name


@dataclasses.dataclass(frozen=True)
class PhaseProfile:
    """One phase: `index` in the scan, simulated `t_start`, `t_end` (s), steps `accepted` and
    `rejected`, the transitions that `settled` its start (names), what `ended` it, and
    `wall_ms_estimate` (ms; None without a measured forward time)."""

    index: int
    t_start: float
    t_end: float
    accepted: int
    rejected: int
    settled: tuple[str, ...]
    ended: str
    wall_ms_estimate: float | None


@dataclasses.dataclass(frozen=True)
class StepProfile:
    """The phases that ran (`phases`), the scan's length `n_phases`, and the measured forward
    time `forward_s` (s) the wall-time estimates split (None: not measured)."""

    phases: tuple[PhaseProfile, ...]
    n_phases: int
    forward_s: float | None = None

    @property
    def accepted(self) -> int:
        return sum(p.accepted for p in self.phases)

    @property
    def rejected(self) -> int:
        return sum(p.rejected for p in self.phases)

    @property
    def steps(self) -> int:
        return self.accepted + self.rejected

    def by_end(self) -> dict[str, dict[str, float]]:
        """Phases, accepted and rejected steps and simulated time (s) summed by what ended the
        phase (an event's name, "window end", ...)."""
        out: dict[str, dict[str, float]] = {}
        for p in self.phases:
            row = out.setdefault(
                p.ended, {"phases": 0, "accepted": 0, "rejected": 0, "simulated_s": 0.0}
            )
            row["phases"] += 1
            row["accepted"] += p.accepted
            row["rejected"] += p.rejected
            row["simulated_s"] += p.t_end - p.t_start
        return out

    def to_dict(self) -> dict:
        """JSON-ready: totals, the sums by end, and one record per phase."""
        return {
            "n_phases": self.n_phases,
            "phases_run": len(self.phases),
            "accepted": self.accepted,
            "rejected": self.rejected,
            "forward_s": self.forward_s,
            "wall_time": (
                "estimate: forward_s split in proportion to the steps"
                if self.forward_s is not None
                else "not measured"
            ),
            "by_end": self.by_end(),
            "phases": [dataclasses.asdict(p) for p in self.phases],
        }

    def table(self) -> str:
        """The profile as a fixed-width text table, one line per phase, then the sums."""
        est = self.forward_s is not None
        head = (
            f"{'phase':>5} {'t_start s':>10} {'t_end s':>10} {'accepted':>8} {'rejected':>8}"
            + (f" {'est. ms':>8}" if est else "")
            + "  ended by (settled at start)"
        )
        lines = [head]
        for p in self.phases:
            extra = f" {p.wall_ms_estimate:8.2f}" if est else ""
            settled = f"  ({', '.join(p.settled)})" if p.settled else ""
            lines.append(
                f"{p.index:5d} {p.t_start:10.6f} {p.t_end:10.6f} {p.accepted:8d} "
                f"{p.rejected:8d}{extra}  {p.ended}{settled}"
            )
        total = (
            f"{len(self.phases)} of {self.n_phases} phases, {self.accepted} accepted and "
            f"{self.rejected} rejected steps"
        )
        if est:
            total += (
                f"; forward {self.forward_s * 1e3:.1f} ms measured, "
                f"{self.forward_s / max(self.steps, 1) * 1e6:.1f} us a step "
                "(est. ms: that time split in proportion to the steps, an estimate)"
            )
        lines.append(total)
        lines.append("by end:")
        for name, row in self.by_end().items():
            lines.append(
                f"  {name:<40} {row['phases']:4d} phases {row['accepted']:7d} accepted "
                f"{row['rejected']:5d} rejected {row['simulated_s']:9.6f} s"
            )
        return "\n".join(lines)


def step_profile(result, forward_s: float | None = None) -> StepProfile:
    """The `StepProfile` of a `Result` (concrete arrays, not under `jit`); `forward_s` the
    measured time (s) of its forward solve, for the wall-time estimate."""
    h = result.hybrid
    n_phases = int(np.asarray(h.num_steps).shape[0])
    per = np.asarray(h.event_times).shape[0] // n_phases
    ecoupling = np.asarray(h.event_coupling).reshape(n_phases, per)
    ekind = np.asarray(h.event_kind).reshape(n_phases, per)
    estage = np.asarray(h.event_stage).reshape(n_phases, per)
    steps = np.asarray(h.num_steps)
    rejected = np.asarray(h.num_rejected_steps)
    start = np.asarray(h.phase_start)
    end = np.asarray(h.phase_end)
    codes = np.asarray(h.solver_results)
    t1 = float(np.asarray(result.ts)[-1])
    total = max(int(np.sum(steps)), 1)
    previous = None
    phases = []
    for k in range(n_phases):
        names = []
        for j in range(per):
            kind = int(ekind[k, j])
            if kind == EventKind.NONE:
                continue
            stage = int(estage[k, j])
            names.append(event_name(int(ecoupling[k, j]), kind, stage, previous))
            previous = stage
        ran = end[k] > start[k] or steps[k] > 0 or names
        if not ran:
            continue
        fired = int(ekind[k, per - 1]) != EventKind.NONE
        settled = tuple(names[:-1] if fired else names)
        if fired:
            ended = names[-1]
        elif codes[k] == SOLVER_RESULT_NAMES.index("max_steps_reached"):
            ended = "max_steps"
        elif codes[k] == 0 and end[k] >= t1:
            ended = "end of run"
        elif codes[k] == 0:
            ended = "window end"
        else:
            code = int(codes[k])
            ended = f"solver: {SOLVER_RESULT_NAMES[code] if code >= 0 else 'other result'}"
        phases.append(
            PhaseProfile(
                index=k,
                t_start=float(start[k]),
                t_end=float(end[k]),
                accepted=int(steps[k] - rejected[k]),
                rejected=int(rejected[k]),
                settled=settled,
                ended=ended,
                wall_ms_estimate=None if forward_s is None else forward_s * 1e3 * steps[k] / total,
            )
        )
    return StepProfile(tuple(phases), n_phases, forward_s)
