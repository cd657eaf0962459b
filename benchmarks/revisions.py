"""Forward cost of this checkout against an earlier revision, timed in alternation.

    python -m benchmarks.revisions --against REV [--studies baseline,negative-flank]
        [--sets default,paper-exact] [--rounds 2] [--repeat 5]

A change that keeps the results bit-identical but makes the program smaller (fewer kernels per
model evaluation) shows as a lower cost per accepted step at the same step count; the old code
is then not an option of the new one, so this script runs it from a `git worktree` of `REV` in
a subprocess (`PYTHONPATH` put before the installed package), and this checkout in another,
alternating `--rounds` times so that a ratio does not mix two stretches of a machine whose speed
drifts. Each subprocess compiles once and reports the best of `--repeat` calls of `simulate`
per study and parameter set, its accepted steps (summed over phases) and the final engine speed
on the grid, which must agree between the revisions for the ratio to be a cost per step.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]

_CHILD = r"""
import json, sys, time
import jax
import numpy as np
import dctjax
from dctjax._simulate import SCENARIOS, simulate

studies, sets, repeat = sys.argv[1].split(","), sys.argv[2].split(","), int(sys.argv[3])
makers = {"default": dctjax.Params, "paper-exact": dctjax.paper_exact_parameters}
out = {}
for study in studies:
    for name in sets:
        scenario, params = SCENARIOS[study](), makers[name]()
        r = simulate(scenario, params)
        jax.block_until_ready(r.omega)
        best = float("inf")
        for _ in range(repeat):
            t = time.perf_counter()
            r = simulate(scenario, params)
            jax.block_until_ready(r.omega)
            best = min(best, time.perf_counter() - t)
        omega = np.asarray(r.omega[:, 0])
        out[f"{study}/{name}"] = {
            "forward_s": best,
            "steps": int(np.sum(np.asarray(r.hybrid.num_steps))),
            "final_engine_speed_radps": float(omega[np.isfinite(omega)][-1]),
        }
print("RESULT " + json.dumps(out))
"""


def _run(src: pathlib.Path, studies: str, sets: str, repeat: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src))
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, studies, sets, str(repeat)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT ")), None)
    if proc.returncode != 0 or line is None:
        raise RuntimeError(f"run of {src} failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
    return json.loads(line[len("RESULT ") :])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", required=True, help="git revision to compare with")
    ap.add_argument("--studies", default="baseline,negative-flank")
    ap.add_argument("--sets", default="default,paper-exact")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        old = pathlib.Path(tmp) / "old"
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old), args.against],
            check=True,
            capture_output=True,
        )
        try:
            runs = {"old": [], "new": []}
            for _ in range(args.rounds):
                runs["old"].append(_run(old / "src", args.studies, args.sets, args.repeat))
                runs["new"].append(_run(ROOT / "src", args.studies, args.sets, args.repeat))
        finally:
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)],
                check=False,
                capture_output=True,
            )
    print(f"forward cost, {args.against} against this checkout, best of {args.repeat} calls")
    print(f"{'study/set':28s} {'steps':>7s} {'old s':>16s} {'new s':>16s}  old/new per step")

    def joined(values):
        return " / ".join(f"{x:.2f}" for x in values)

    for key in runs["old"][0]:
        olds = [r[key] for r in runs["old"]]
        news = [r[key] for r in runs["new"]]
        pairs = list(zip(olds, news, strict=True))
        same = all(
            o["steps"] == n["steps"]
            and o["final_engine_speed_radps"] == n["final_engine_speed_radps"]
            for o, n in pairs
        )
        ratios = [(o["forward_s"] / o["steps"]) / (n["forward_s"] / n["steps"]) for o, n in pairs]
        old_s = joined(o["forward_s"] for o in olds)
        new_s = joined(n["forward_s"] for n in news)
        print(
            f"{key:28s} {news[0]['steps']:7d} {old_s:>16s} {new_s:>16s}  {joined(ratios)}"
            + ("" if same else "  (results differ: not a cost per step)")
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
