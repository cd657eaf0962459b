"""The optimisation loop of `dctjax optimise`: projected L-BFGS (`LbfgsState`, the two-loop
direction by optax, a backtracking line search on the projected path with a gradient-sampling
fallback at kinks) or projected Adam (optax) on the augmented Lagrangian of a `Problem`, the
progress rule that stops it, and its checkpoint (JSON and a NumPy .npz read without
pickle)."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import re
import time
import zipfile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from .._output import replace_file, strict_json
from ._optimise_problem import Problem, clash
from ._optimise_study import Study, study_dict

# --- the optimisation loop -----------------------------------------------------------------

CHECKPOINT = "checkpoint.json"
CHECKPOINT_ARRAYS = "checkpoint.npz"


def _projected_gradient(u, g, project) -> float:
    """Norm of the projected-gradient step u - P(u - g) (zero at a KKT point of the feasible
    set of the linear constraints, `Problem.project`)."""
    return float(np.linalg.norm(u - project(u - g)))


def _runtime_reason(error: Exception) -> str:
    """The message of the run-time check that failed inside a compiled function (the
    paragraph after an equinox error's name), else the error's first line."""
    text = str(error)
    m = re.search(r"EquinoxRuntimeError: (.*?)(?:\n\s*\n|$)", text, re.DOTALL)
    if m:
        return " ".join(m.group(1).split())
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[0] if lines else type(error).__name__


@jax.jit
def _lbfgs_direction(g, s, y):
    """P g by `optax.scale_by_lbfgs` for the pairs (s, y) ((m, n) each, oldest first): the
    older pairs in its memory, its previous point and gradient such that its update at
    (0, g) adds the newest pair itself (compiled once per memory length)."""
    m = s.shape[0]
    rho = jnp.concatenate([1.0 / jnp.sum(s[:-1] * y[:-1], axis=1), jnp.zeros(1)])
    state = optax.ScaleByLBFGSState(
        count=jnp.asarray(m, jnp.int32),  # memory index 0: the update fills slot m - 1
        params=-s[-1],
        updates=g - y[-1],
        diff_params_memory=s.at[-1].set(0.0),
        diff_updates_memory=y.at[-1].set(0.0),
        weights_memory=rho,
    )
    return optax.scale_by_lbfgs(memory_size=m).update(g, state, jnp.zeros_like(g))[0]


def _two_loop(g, pairs) -> np.ndarray:
    """-H g: the L-BFGS direction from the curvature `pairs` [(s, y), ...], oldest first, with
    the initial matrix (s'y / y'y) I of the newest pair (Nocedal and Wright, 2006, alg. 7.4),
    by `optax.scale_by_lbfgs` (`_lbfgs_direction`). Which pairs are kept (positive
    curvature, none across a multiplier update, none after a failed search) stays this
    module's rule: optax's state is rebuilt from them at each step."""
    s = jnp.asarray(np.array([p[0] for p in pairs], float))
    y = jnp.asarray(np.array([p[1] for p in pairs], float))
    return -np.asarray(_lbfgs_direction(jnp.asarray(np.asarray(g, float)), s, y))


def min_norm_element(gradients) -> np.ndarray:
    """The shortest vector of the convex hull of the rows of `gradients` ((m, n), m small):
    the gradient-sampling direction's negative (Burke, Lewis and Overton, SIAM J. Optim. 15,
    2005), solved exactly over the hull's faces (each subset's affine least-squares point, kept
    where its weights are non-negative)."""
    g = np.asarray(gradients, float)
    m = g.shape[0]
    best, best_norm = g[int(np.argmin(np.linalg.norm(g, axis=1)))], np.inf
    for mask in range(1, 2**m):
        idx = [i for i in range(m) if mask >> i & 1]
        sub = g[idx]
        # min |sub' w|^2 subject to sum w = 1: the KKT system of the equality-constrained form.
        k = len(idx)
        a = np.zeros((k + 1, k + 1))
        a[:k, :k] = sub @ sub.T
        a[:k, k] = a[k, :k] = 1.0
        rhs = np.zeros(k + 1)
        rhs[k] = 1.0
        w = np.linalg.lstsq(a, rhs, rcond=None)[0][:k]
        if np.all(w >= -1e-12):
            v = np.maximum(w, 0.0) / np.sum(np.maximum(w, 0.0)) @ sub
            if np.linalg.norm(v) < best_norm:
                best, best_norm = v, float(np.linalg.norm(v))
    return best


SAMPLES = 3
"""Gradients sampled around a point where the line search failed (estimate: with the point's
own, a hull of four gradients spans the two or three kinks that meet there, a clutch lock
and a stick-slip, measured on the robust study 2026-12-24)."""

SAMPLE_RADIUS = 1e-3
"""Design units (0.01 bar, 0.1 ms of t_sync, 1e-3 throttle): the radius of the sampled
neighbourhood (estimate: the line search's accepted steps near the kinks were 1e-4 to 1e-3
design units, and 2e-5 moved the CL2 lock-up by 3.5 ms, so the kinks lie this close)."""


class LbfgsState(eqx.Module):
    """The state of projected L-BFGS between steps: the kept curvature pairs `pairs` ((s, y),
    oldest first, each (n,) in design units), the point and gradient of the last accepted
    step (`u_prev`, `g_prev`, (n,) or None before the first) and whether the pair they make
    with the next gradient may be kept (`pair_valid`: False across a multiplier update)."""

    pairs: tuple = ()
    u_prev: np.ndarray | None = None
    g_prev: np.ndarray | None = None
    pair_valid: bool = False


def _sampled_gradient(problem, u, grad, mult, step: int, cl2_speed_scale=None):
    """The min-norm element of the hull of `grad` and the Lagrangian's gradients at `SAMPLES`
    points drawn uniformly in the box of half-width `SAMPLE_RADIUS` around u (projected),
    and how many gradients that took. The draw is seeded by the step, so a resumed run draws
    the same points."""
    opt = problem.study.optimiser
    rng = np.random.default_rng([0x6473, step])
    gradients = [np.asarray(grad)]
    for _ in range(SAMPLES):
        x = problem.project(u + SAMPLE_RADIUS * rng.uniform(-1.0, 1.0, np.shape(u)))
        try:
            gx = np.asarray(problem.value_and_grad(x, mult, opt.penalty, cl2_speed_scale)[1])
        except jax.errors.JaxRuntimeError:
            continue  # a run-time check failed at the sample: leave it out
        if np.all(np.isfinite(gx)):
            gradients.append(gx)
    return min_norm_element(np.stack(gradients)), len(gradients) - 1


def _lbfgs_step(problem, u, al, grad, mult, state: LbfgsState, step: int = 0, cl2_speed_scale=None):
    """One projected L-BFGS step from u (Lagrangian `al`, gradient `grad`) at step `step`:
    the direction from the kept pairs (steepest descent scaled to `initial_step` if none),
    trials P(u + a d) for a = 1, 1/2, ... accepted on sufficient decrease (Armijo, on the
    decrease the projected step predicts), each a forward run; if none is accepted the pairs
    are dropped and the steepest descent is tried; if that fails too, the gradient-sampling
    direction (`_sampled_gradient`: the min-norm element of the gradients around u, which
    points downhill across a kink where the gradient at u alone does not), with Armijo on the
    decrease that element predicts. Returns (new u, new `LbfgsState`, line-search record);
    the new u is u itself when no trial decreased the Lagrangian. Every run is under CL2's
    law at `cl2_speed_scale` (None: exact; `Problem.value_and_grad`)."""
    opt = problem.study.optimiser
    pairs = list(state.pairs)

    def scaled(v):
        return -v * (opt.initial_step / max(float(np.max(np.abs(v))), 1e-300))

    d = _two_loop(grad, pairs) if pairs else scaled(grad)
    slope = grad
    forwards = gradients = 0
    attempts = ("quasi-newton", "steepest", "sampled") if pairs else ("steepest", "sampled")
    for attempt in attempts:
        if attempt == "steepest" and pairs:
            pairs, d = [], scaled(grad)
        if attempt == "sampled":
            pairs = []
            slope, gradients = _sampled_gradient(problem, u, grad, mult, step, cl2_speed_scale)
            d = scaled(slope)
        a = 1.0
        for _ in range(opt.backtracks + 1):
            trial = problem.project(u + a * d)
            predicted = float(np.dot(slope, trial - u))
            if not predicted < 0.0:
                break  # not a descent direction once projected: no smaller step helps
            try:
                value = float(problem.lagrangian(trial, mult, opt.penalty, cl2_speed_scale)[0])
            except jax.errors.JaxRuntimeError:
                value = np.nan  # a run-time check failed at the trial: reject it
            forwards += 1
            if np.isfinite(value) and value <= float(al) + opt.armijo * predicted:
                new = LbfgsState(tuple(pairs), u, grad, True)
                return (
                    trial,
                    new,
                    {
                        "forward_evaluations": forwards,
                        "sampled_gradients": gradients,
                        "step": a,
                        "kind": attempt,
                    },
                )
            a *= 0.5
    return (
        u,
        LbfgsState(),
        {
            "forward_evaluations": forwards,
            "sampled_gradients": gradients,
            "step": 0.0,
            "kind": "none",
        },
    )


def _add_pair(state: LbfgsState, u, grad, memory) -> LbfgsState:
    """The state with the pair (u - u_prev, grad - g_prev) kept if its curvature is positive
    (s'y > 1e-10 |s| |y|, so that H stays positive definite)."""
    if not state.pair_valid or state.u_prev is None:
        return state
    s, y = np.asarray(u) - state.u_prev, np.asarray(grad) - state.g_prev
    pairs = state.pairs
    if float(np.dot(s, y)) > 1e-10 * float(np.linalg.norm(s) * np.linalg.norm(y)):
        pairs = (pairs + ((s, y),))[-memory:]
    return dataclasses.replace(state, pairs=pairs)


CHECKPOINT_FORMAT = "dctjax-optimise-checkpoint/1"
"""The `format` of checkpoint.json: a checkpoint of another format is refused."""


def _checkpoint_arrays(ck: dict) -> dict[str, np.ndarray]:
    """The float arrays of a checkpoint by name (for checkpoint.npz)."""
    st = ck["state"]
    arrays = {"u": ck["u"], "u0": ck["u0"]}
    arrays.update({f"multiplier.{k}": v for k, v in ck["multipliers"].items()})
    if isinstance(st, LbfgsState):
        n = np.size(ck["u"])
        arrays["lbfgs.s"] = np.array([p[0] for p in st.pairs]).reshape(-1, n)
        arrays["lbfgs.y"] = np.array([p[1] for p in st.pairs]).reshape(-1, n)
        if st.u_prev is not None:
            arrays["lbfgs.u_prev"], arrays["lbfgs.g_prev"] = st.u_prev, st.g_prev
    else:
        for i, leaf in enumerate(jax.tree_util.tree_leaves(st)):
            arrays[f"adam.{i}"] = leaf
    return {k: np.asarray(v) for k, v in arrays.items()}


def _save_checkpoint(folder: str, ck: dict) -> None:
    """Write the checkpoint as data that runs no code when read: checkpoint.npz (the arrays,
    NumPy's format without pickled objects) and checkpoint.json (the step, history and study,
    and the SHA-256 of the .npz, so that a pair from two different runs is refused); each
    atomically, the .npz first."""
    arrays = _checkpoint_arrays(ck)
    npz = os.path.join(folder, CHECKPOINT_ARRAYS)
    replace_file(npz, lambda p: np.savez(p, **arrays))  # p ends in .npz: no name added
    with open(npz, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    st = ck["state"]
    meta = {
        "format": CHECKPOINT_FORMAT,
        "method": "lbfgs" if isinstance(st, LbfgsState) else "adam",
        "pair_valid": bool(st.pair_valid) if isinstance(st, LbfgsState) else None,
        "step": int(ck["step"]),
        "seconds": float(ck["seconds"]),
        "stage": int(ck.get("stage", 0)),
        "stage_start": int(ck.get("stage_start", 0)),
        "study": ck["study"],
        "arrays_sha256": digest,
        "history": strict_json(ck["history"])[0],
    }
    text = json.dumps(meta, allow_nan=False)

    def write(p):
        with open(p, "w", encoding="utf-8") as f:
            f.write(text)

    replace_file(os.path.join(folder, CHECKPOINT), write)


def read_checkpoint(
    folder: str, study: Study, label: str | None = None
) -> tuple[dict, dict[str, np.ndarray]]:
    """(checkpoint.json's content, checkpoint.npz's arrays) of the checkpoint in `folder`,
    checked against `study` (format, study, the .npz the .json was written with, numeric
    arrays); a `ValueError` naming the file and `--resume` for a missing, damaged, truncated
    or foreign one. Nothing in it is executed: JSON, and arrays read with
    `allow_pickle=False`. Needs no compiled problem, so a bad folder is refused at once.
    `label` begins the messages (default `--resume FOLDER`)."""
    label = f"--resume {folder}" if label is None else label
    path = os.path.join(folder, CHECKPOINT)
    npz = os.path.join(folder, CHECKPOINT_ARRAYS)
    if not os.path.isfile(path):
        raise ValueError(
            f"{label}: no {CHECKPOINT} in {folder} (its run stopped before the first "
            "step); remove the folder to start again"
        )

    def refuse(file, why):
        return ValueError(f"{label}: {file} is not a checkpoint of this study: {why}")

    try:
        with open(path, encoding="utf-8") as f:
            meta = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise refuse(path, f"unreadable ({type(e).__name__}: {e})") from None
    keys = {"format", "method", "pair_valid", "step", "seconds", "study", "arrays_sha256"}
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
        raise refuse(path, f"its format is not {CHECKPOINT_FORMAT!r}")
    if not keys | {"history"} <= set(meta):
        raise refuse(path, f"it lacks {sorted(keys | {'history'} - set(meta))}")
    history, step = meta["history"], meta["step"]
    if not (
        isinstance(history, list)
        and all(isinstance(h, dict) for h in history)
        and isinstance(step, int)
        and isinstance(meta["seconds"], (int, float))
        and 0 <= step <= len(history)
    ):
        raise refuse(path, "its step, seconds or history are not those of a run")
    if meta["study"] != json.loads(json.dumps(study_dict(study))):
        raise refuse(path, "it is of another study (a different configuration)")
    # (a checkpoint written before the continuation has no stage: its one stage, exact)
    meta.setdefault("stage", 0)
    meta.setdefault("stage_start", 0)
    stages = len(study.continuation.cl2_speed_scales)
    if not (
        isinstance(meta["stage"], int)
        and isinstance(meta["stage_start"], int)
        and 0 <= meta["stage"] <= stages
        and 0 <= meta["stage_start"] <= step
    ):
        raise refuse(path, "its continuation stage is not one of this study's")
    if meta["method"] != study.optimiser.method:
        raise refuse(path, f"it is of method {meta['method']!r}")
    try:
        with open(npz, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise refuse(npz, f"unreadable ({e.strerror or e})") from None
    if hashlib.sha256(raw).hexdigest() != meta["arrays_sha256"]:
        raise refuse(npz, f"it is not the one {CHECKPOINT} was written with")
    try:
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise refuse(npz, f"unreadable ({type(e).__name__}: {e})") from None
    if any(v.dtype.kind not in "fiub" for v in arrays.values()):
        raise refuse(npz, "it holds arrays that are not numbers")
    return meta, arrays


def _load_checkpoint(folder: str, problem: Problem, adam_skeleton) -> dict:
    """The checkpoint in `folder` (`read_checkpoint`), checked against `problem` (its start
    and the shape of every array, the method's state among them) and restored onto the
    skeleton the study defines (`adam_skeleton`: the Adam state of the start)."""
    meta, arrays = read_checkpoint(folder, problem.study)
    npz = os.path.join(folder, CHECKPOINT_ARRAYS)

    def refuse(why):
        return ValueError(f"--resume {folder}: {npz} is not a checkpoint of this study: {why}")

    n = problem.u0.shape
    expected = {"u": n, "u0": n}
    expected.update(
        {f"multiplier.{k}": np.shape(v) for k, v in problem.initial_multipliers().items()}
    )
    if meta["method"] == "adam":
        leaves = jax.tree_util.tree_leaves(adam_skeleton)
        expected.update({f"adam.{i}": np.shape(x) for i, x in enumerate(leaves)})
    else:
        m = arrays.get("lbfgs.s", np.zeros((0,))).shape[:1]
        expected.update({"lbfgs.s": m + n, "lbfgs.y": m + n})
        if "lbfgs.u_prev" in arrays:
            expected.update({"lbfgs.u_prev": n, "lbfgs.g_prev": n})
    got = {k: v.shape for k, v in arrays.items()}
    if got != expected:
        raise refuse(f"its arrays are {got}, the study's {expected}")
    if not np.array_equal(arrays["u0"], problem.u0):
        raise refuse("it starts from another point (a different configuration or start)")
    if meta["method"] == "adam":
        treedef = jax.tree_util.tree_structure(adam_skeleton)
        state = jax.tree_util.tree_unflatten(
            treedef, [jnp.asarray(arrays[f"adam.{i}"]) for i in range(len(leaves))]
        )
    else:
        pairs = tuple(zip(arrays["lbfgs.s"], arrays["lbfgs.y"], strict=True))
        state = LbfgsState(
            pairs, arrays.get("lbfgs.u_prev"), arrays.get("lbfgs.g_prev"), bool(meta["pair_valid"])
        )
    return {
        "u": arrays["u"],
        "state": state,
        "multipliers": {k: arrays[f"multiplier.{k}"] for k in problem.initial_multipliers()},
        "history": meta["history"],
        "step": int(meta["step"]),
        "seconds": float(meta["seconds"]),
        "stage": meta["stage"],
        "stage_start": meta["stage_start"],
    }


def _record(k, f, al, terms, g, gnorm, pgnorm, mult, u, problem, seconds, lanes):
    return {
        "step": k,
        "objective": float(f),
        "lagrangian": float(al),
        "terms": {t: float(v) for t, v in terms.items()},
        "constraints": {c: float(np.max(np.asarray(v))) for c, v in g.items()},
        "multipliers": {c: float(np.max(np.asarray(v))) for c, v in mult.items()},
        "violation": problem.violation(g),
        "gradient_norm": gnorm,
        "projected_gradient_norm": pgnorm,
        "clash": clash(lanes),
        "t_lock_s": float(np.max(np.asarray(lanes["t_lock"]))),
        "x": (np.asarray(u) * problem.design.scales()).tolist(),
        "seconds": seconds,
        "forward_evaluations": 0,
    }


def stalled(history: list[dict], window: int, progress: float, feasibility_tol: float) -> bool:
    """The progress rule: whether the best feasible objective of the last `window` steps is
    less than `progress` (relative) below the best feasible one before them, with the latest
    step feasible (a normalised violation at most `feasibility_tol` and no clash).

    A stationarity test for a piecewise-smooth objective: where the lock-up or a stick-slip
    starts, the gradient does not vanish at the best point (it jumps across the kink), so a
    test on the gradient's norm does not fire; the progress of the objective over a window of
    steps does not depend on the gradient being continuous. It needs `window` steps before
    the window, so it cannot fire before step 2 `window`."""

    def ok(h):
        return h["violation"] <= feasibility_tol and not h["clash"]

    if len(history) < 2 * window or not ok(history[-1]):
        return False
    before = [h["objective"] for h in history[:-window] if ok(h)]
    recent = [h["objective"] for h in history[-window:] if ok(h)]
    if not before:
        return False
    best = min(before)
    return min(recent) > best - progress * abs(best)


def stage_summary(history: list[dict], scales: list[float]) -> list[dict]:
    """One row a stage that ran: its CL2 speed scale (rad/s, None: exact), its first and
    last step, why it ended (None: the run ended in it), its last record's objective and
    violation, and its wall time (s, from the run's clock at its first record to the next
    stage's: its first step holds the compile of its law's gradient)."""
    out = []
    for h in history:
        stage = h.get("stage", len(scales))
        if not out or out[-1]["stage"] != stage:
            if out:
                out[-1]["seconds"] = h["seconds"] - out[-1]["start_seconds"]
            out.append(
                {
                    "stage": stage,
                    "cl2_speed_scale": h.get("cl2_speed_scale"),
                    "first_step": h["step"],
                    "start_seconds": h["seconds"],
                }
            )
        out[-1].update(
            last_step=h["step"],
            objective=h["objective"],
            violation=h["violation"],
            end=h.get("stage_end"),
            seconds=h["seconds"] - out[-1]["start_seconds"],
        )
    return out


FAILED_SEARCHES = 3
"""Line searches in a row without a decrease after which a run stops, feasible or not
(estimate: each failure at an infeasible point raises the multipliers; where three raises
make no step possible, the point is a kink of the Lagrangian, measured on the robust study
2026-12-24, not a matter of weight)."""


def optimise(
    problem: Problem,
    steps: int | None = None,
    folder: str | None = None,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    seconds: float | None = None,
) -> dict:
    """Minimise the augmented Lagrangian of `problem` over the feasible set of its linear
    constraints (`Problem.project`) by `Optimiser.method`: projected L-BFGS with a
    backtracking line search (`_lbfgs_step`) or projected Adam; returns the run's record
    (history, best point, stop reason). With `folder`, a checkpoint (design vector, the
    method's state, multipliers, history) is written there atomically after every step, and
    `resume` continues from it exactly. `stop_after` (steps) ends the call early as an
    interruption would (for tests of the resume). `seconds`: a wall-clock budget (s, from the
    call), checked after each step ("time budget").

    A step is one value-and-gradient; an L-BFGS step adds the forward runs of its line
    search (`forward_evaluations` in its record). If no trial decreases the Lagrangian, not
    even along the steepest descent, the multipliers are updated at once while a constraint
    is violated, and the run stops ("line search failed") once every constraint holds, or
    after `FAILED_SEARCHES` failed line searches in a row."""
    t_call = time.perf_counter()
    opt = problem.study.optimiser
    steps = opt.max_steps if steps is None else steps
    adam = optax.adam(opt.learning_rate)

    def fresh_state():
        if opt.method == "adam":
            return adam.init(jnp.asarray(problem.u0))
        return LbfgsState()

    # The continuation's stages: one a smoothed CL2 speed scale, then the exact law (the
    # last stage, `len(scales)`; the only one without a continuation).
    cont = problem.study.continuation
    scales = list(cont.cl2_speed_scales)
    exact = len(scales)

    def stage_scale(stage):
        return scales[stage] if stage < exact else None

    if resume:
        ck = _load_checkpoint(folder, problem, adam.init(jnp.asarray(problem.u0)))
        u, state, mult, history = ck["u"], ck["state"], ck["multipliers"], ck["history"]
        k0, elapsed = ck["step"], ck["seconds"]
        stage, stage_start = ck["stage"], ck["stage_start"]
    else:
        u, state = problem.u0.copy(), fresh_state()
        mult, history, k0, elapsed = problem.initial_multipliers(), [], 0, 0.0
        stage, stage_start = 0, 0
    bar = None
    if progress:
        bar = tqdm(total=steps, initial=min(k0, steps), desc="optimise", unit="step")
    t_start = time.perf_counter() - elapsed
    reason = "step cap"
    k = k0
    done = 0
    while True:
        try:
            (al, (f, terms, g, lanes)), grad = problem.value_and_grad(
                u, mult, opt.penalty, stage_scale(stage)
            )
        except jax.errors.JaxRuntimeError as e:
            raise FloatingPointError(
                f"optimise: the value and gradient at step {k} failed inside the compiled "
                f"solve ({_runtime_reason(e)}); "
                + (
                    f"the checkpoint keeps the {k} steps before it"
                    if folder is not None and k > 0
                    else "no step was taken"
                )
            ) from None
        grad = np.asarray(grad)
        if not (np.isfinite(float(al)) and np.all(np.isfinite(grad))):
            raise FloatingPointError(f"optimise: Lagrangian or gradient not finite at step {k}")
        if opt.method == "lbfgs":
            state = _add_pair(state, u, grad, opt.memory)
        pg = _projected_gradient(np.asarray(u), grad, problem.project)
        rec = _record(
            k,
            f,
            al,
            terms,
            g,
            float(np.linalg.norm(grad)),
            pg,
            mult,
            u,
            problem,
            time.perf_counter() - t_start,
            lanes,
        )
        rec["stage"], rec["cl2_speed_scale"] = stage, stage_scale(stage)
        if len(history) > k:  # resumed exactly at a recorded step
            history = history[:k]
        history.append(rec)
        if bar is not None:
            bar.set_postfix(cost=f"{rec['objective']:.4f}", violation=f"{rec['violation']:.2e}")
        # Each stage is judged on its own records: its law is another function.
        own = history[stage_start:]
        prev = own[-2]["lagrangian"] if len(own) > 1 else None
        converged = (
            prev is not None
            and abs(prev - rec["lagrangian"]) <= opt.rtol * abs(prev)
            and pg <= opt.gtol
            and rec["violation"] <= opt.feasibility_tol
            and not rec["clash"]
        )
        end = None
        if converged:
            end = "converged"
        elif stalled(own, opt.window, opt.progress, opt.feasibility_tol):
            end = "no progress"
        elif k >= steps:
            end = "step cap"
        elif stage < exact and k - stage_start >= cont.stage_steps:
            end = "stage steps"
        if seconds is not None and time.perf_counter() - t_call >= seconds and end is None:
            reason = "time budget"
            break
        update_now = False
        if end is None and opt.method == "adam":
            updates, state = adam.update(jnp.asarray(grad), state, jnp.asarray(u))
            u = problem.project(np.asarray(optax.apply_updates(jnp.asarray(u), updates)))
        elif end is None:
            u, state, search = _lbfgs_step(
                problem, np.asarray(u), al, grad, mult, state, k, stage_scale(stage)
            )
            rec["line_search"] = search
            rec["forward_evaluations"] = search["forward_evaluations"]
            if search["kind"] == "none":
                failed = [h.get("line_search", {}).get("kind") for h in own[-FAILED_SEARCHES:]]
                if rec["violation"] <= opt.feasibility_tol or failed == ["none"] * FAILED_SEARCHES:
                    end = "line search failed"
                else:
                    update_now = True
        if end is not None and stage == exact:
            reason = end
            break
        if end is not None:
            # The stage ends at u: the next law starts there. The multipliers carry over
            # (they price constraints that stay the same; reset, the next stage would first
            # fall back into the violations they had removed); the L-BFGS pairs do not (the
            # curvature of the Lagrangian near the lock-up grows like 1/v, so the last
            # stage's pairs describe another function). A step cap goes to the exact law.
            rec["stage_end"] = end
            stage = exact if end == "step cap" else stage + 1
            stage_start = k + 1
            state = fresh_state()
        k += 1
        if update_now or k % opt.multiplier_interval == 0:
            mult = problem.update_multipliers(mult, g, opt.penalty)
            if opt.method == "lbfgs":
                # The Lagrangian changed: a pair across the update would mix two functions.
                state = dataclasses.replace(state, pair_valid=False)
        if bar is not None:
            bar.update(1)
        if folder is not None:
            _save_checkpoint(
                folder,
                {
                    "u": u,
                    "state": jax.device_get(state),
                    "multipliers": mult,
                    "history": history,
                    "step": k,
                    "seconds": time.perf_counter() - t_start,
                    "u0": problem.u0,
                    "study": json.loads(json.dumps(study_dict(problem.study))),
                    "stage": stage,
                    "stage_start": stage_start,
                },
            )
        done += 1
        if stop_after is not None and done >= stop_after:
            reason = "interrupted"
            break
    if bar is not None:
        bar.close()
    # The result is a point under the exact law: the smoothed stages' objectives are of
    # another model (records of earlier versions have no stage: exact).
    pool = [h for h in history if h.get("cl2_speed_scale") is None] or history
    feasible = [h for h in pool if h["violation"] <= opt.feasibility_tol and not h["clash"]]
    best = min(feasible or pool, key=lambda h: h["objective"])
    return {
        "history": history,
        "stages": stage_summary(history, scales),
        "best": best,
        "stop_reason": reason,
        "feasible_best": bool(feasible),
        "steps": history[-1]["step"],
        "method": opt.method,
        "forward_evaluations": sum(h["forward_evaluations"] for h in history),
        "seconds": time.perf_counter() - t_start,
        "multipliers": {c: np.asarray(v).tolist() for c, v in mult.items()},
    }
