"""Monte-Carlo inputs: the distributions of `--vary`, the sampled inputs resolved like `--set`
names, the low-discrepancy or random points and the samples drawn from them (numpy, outside the
compiled batch)."""

from __future__ import annotations

import abc
import dataclasses
import math
import re
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import numpy as np
import scipy.stats

from .._overrides import OverrideNames, is_setting, with_overrides
from ..components import _synchroniser as sy

MAX_SAMPLES = 10_000_000
"""The most samples `monte_carlo` accepts (estimate: ~50 sims/s on 2 cores is 2 days; more is
more likely a typo than a study)."""

SAMPLERS = ("sobol", "kronecker", "random")


def check_run_arguments(n: Any, chunk_size: Any, seed: Any, sampler: Any) -> None:
    """ValueError naming the argument and its allowed values unless `n` is an integer 1 to
    `MAX_SAMPLES`, `chunk_size` an integer >= 1, `seed` an integer >= 0 and `sampler` one of
    `SAMPLERS` (the arguments every Monte-Carlo job takes)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= MAX_SAMPLES:
        raise ValueError(f"n: allowed an integer 1 to {MAX_SAMPLES}, got {n!r}")
    if (
        isinstance(chunk_size, bool)
        or not isinstance(chunk_size, (int, np.integer))
        or chunk_size < 1
    ):
        raise ValueError(f"chunk size: allowed an integer >= 1, got {chunk_size!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: allowed an integer >= 0, got {seed!r}")
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler: allowed {', '.join(SAMPLERS)}, got {sampler!r}")


# --- distributions -------------------------------------------------------------------------


class AbstractDistribution(eqx.Module):
    """A one-dimensional distribution, sampled by its quantile function from a uniform."""

    @abc.abstractmethod
    def ppf(self, u: np.ndarray) -> np.ndarray:
        """Quantile function on u in (0, 1), numpy in, numpy out."""

    @abc.abstractmethod
    def text(self) -> str:
        """The `--vary` spelling, e.g. `normal(0.12, 0.01)`."""


class Uniform(AbstractDistribution):
    """Uniform on [low, high)."""

    low: float
    high: float

    def __check_init__(self):
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.low < self.high):
            raise ValueError(f"uniform(a, b): needs finite a < b, got ({self.low}, {self.high})")

    def ppf(self, u):
        return self.low + (self.high - self.low) * np.asarray(u)

    def text(self):
        return f"uniform({self.low!r}, {self.high!r})"


class Normal(AbstractDistribution):
    """Normal with `mean` and standard deviation `std` (> 0)."""

    mean: float
    std: float

    def __check_init__(self):
        if not (math.isfinite(self.mean) and math.isfinite(self.std) and self.std > 0):
            raise ValueError(
                f"normal(mean, std): needs finite mean and std > 0, got ({self.mean}, {self.std})"
            )

    def ppf(self, u):
        # The low-discrepancy points can be exactly 0; keep them off the infinite tails.
        u = np.clip(np.asarray(u, float), 1e-12, 1 - 1e-12)
        return np.asarray(scipy.stats.norm.ppf(u, loc=self.mean, scale=self.std), float)

    def text(self):
        return f"normal({self.mean!r}, {self.std!r})"


_DISTRIBUTIONS = {"uniform": Uniform, "normal": Normal}
_CALL = re.compile(r"^\s*([a-z]+)\s*\((.*)\)\s*$")


def parse_distribution(text: str) -> AbstractDistribution:
    """`"normal(0.12, 0.01)"` or `"uniform(a, b)"` (numbers in the parameter's unit)."""
    m = _CALL.match(text)
    if not m or m.group(1) not in _DISTRIBUTIONS:
        raise ValueError(
            f"distribution {text!r}: expected one of "
            f"{', '.join(k + '(a, b)' for k in _DISTRIBUTIONS)}"
        )
    try:
        args = [float(a) for a in m.group(2).split(",")]
    except ValueError:
        raise ValueError(f"distribution {text!r}: the arguments must be numbers") from None
    if len(args) != 2:
        raise ValueError(f"distribution {text!r}: expected two numbers, got {len(args)}")
    return _DISTRIBUTIONS[m.group(1)](*args)


def as_distribution(name: str, dist: Any) -> AbstractDistribution:
    """`dist` of the input `name` of `--vary`: a distribution, or its text parsed; ValueError
    naming `--vary name` for anything else."""
    if isinstance(dist, str):
        try:
            dist = parse_distribution(dist)
        except ValueError as e:
            raise ValueError(f"--vary {name}: {e}") from None
    if not isinstance(dist, AbstractDistribution):
        raise ValueError(f"--vary {name}: expected a distribution, got {dist!r}")
    return dist


def parse_vary(items: Sequence[str]) -> dict[str, AbstractDistribution]:
    """CLI `--vary name=distribution` items into `{name: distribution}`."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--vary expects name=distribution, got {item!r}")
        name, dist = (p.strip() for p in item.split("=", 1))
        if not name:
            raise ValueError(f"--vary expects name=distribution, got {item!r} (no name)")
        try:
            out[name] = parse_distribution(dist)
        except ValueError as e:
            raise ValueError(f"--vary {name}: {e}") from None
    return out


# --- inputs --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Input:
    """A sampled input: where it lives (`"params"` or `"scenario"`), its field path, its
    dotted name, unit, declared bounds and distribution."""

    where: str
    path: tuple[str, ...]
    name: str
    unit: str
    bounds: tuple
    distribution: AbstractDistribution | None  # None: the alignment over one pitch

    @property
    def column(self) -> str:
        return self.name


def resolve_inputs(
    params,
    scenario,
    vary: Mapping[str, Any] | None,
    derived: Mapping[str, tuple[str, tuple]] | None = None,
) -> list[Input]:
    """The chamfer alignment (uniform over one pitch unless `vary` names it) then each input
    of `vary` ({name: distribution or its text}), resolved like `--set` names; settings
    (static) and non-scalar parameters are refused. A name of `derived` ({name: (unit,
    bounds)}: a quantity the job applies itself, not a field of the model) is an input
    `where="derived"`, placed after the model's inputs."""
    derived = derived or {}
    names = OverrideNames(params, scenario)
    inputs = [
        Input(
            "scenario",
            ("chamfer_alignment",),
            "chamfer_alignment",
            "rad",
            (-np.pi, np.pi, True),
            None,
        )
    ]
    for name, dist in (vary or {}).items():
        if name in derived:
            continue
        dist = as_distribution(name, dist)
        leaf = names.resolve(name, None)
        if is_setting(leaf):
            raise ValueError(
                f"--vary {name}: {leaf.label} is a static setting (it sets the "
                "shape or horizon of the solve) and cannot be sampled"
            )
        if np.ndim(leaf.current) != 0:
            raise ValueError(
                f"--vary {name}: {leaf.label} is an array; only scalar parameters can be sampled"
            )
        full, meta = ".".join(leaf.path), leaf.field.metadata
        inp = Input(leaf.where, leaf.path, full, meta["unit"], meta["bounds"], dist)
        if leaf.path == ("chamfer_alignment",):
            inputs[0] = inp
        elif any(i.path == inp.path and i.where == inp.where for i in inputs):
            raise ValueError(f"--vary {name}: {full} is given twice")
        else:
            inputs.append(inp)
    return inputs + [
        Input("derived", (name,), name, *derived[name], as_distribution(name, dist))
        for name, dist in (vary or {}).items()
        if name in derived
    ]


def _check_bounds(inp: Input, x: np.ndarray) -> None:
    lo, hi, inclusive = inp.bounds
    bad = ~np.isfinite(x) | (x > hi) | ((x < lo) if inclusive else (x <= lo))
    if bad.any():
        v = x[np.flatnonzero(bad)[0]]
        bracket = "[" if inclusive else "("
        raise ValueError(
            f"--vary {inp.name}: {int(bad.sum())} of {x.size} samples outside "
            f"the allowed range {bracket}{lo:g}, {hi:g}] {inp.unit} (e.g. {float(v)!r}); "
            "narrow the distribution"
        )


def uniforms(n: int, d: int, seed: int, sampler: str = "sobol") -> np.ndarray:
    """(n, d) points in [0, 1): scrambled Sobol (scipy), a Kronecker sequence (the
    generalised golden ratio, shifted by a seeded random offset: Cranley-Patterson rotation)
    or pseudo-random (numpy's PCG64), all reproducible from `seed`."""
    if sampler == "sobol":
        with warnings.catch_warnings():
            # n not a power of 2 loses Sobol's balance property, not its low discrepancy.
            warnings.filterwarnings("ignore", message=".*balance properties.*")
            return scipy.stats.qmc.Sobol(d, scramble=True, seed=seed).random(n)
    rng = np.random.default_rng(seed)
    if sampler == "kronecker":
        # phi_d: the root of x^(d+1) = x + 1 (Roberts' R_d sequence).
        phi = 2.0
        for _ in range(50):
            phi = (1.0 + phi) ** (1.0 / (d + 1))
        alpha = (1.0 / phi) ** np.arange(1, d + 1)
        k = np.arange(1, n + 1)[:, None]
        return np.mod(rng.random(d) + k * alpha, 1.0)
    if sampler == "random":
        return rng.random((n, d))
    raise ValueError(f"sampler: allowed {', '.join(SAMPLERS)}, got {sampler!r}")


def check_samples(params, scenario, inputs: Sequence[Input], values: np.ndarray) -> None:
    """Validate the samples that hold the smallest and largest value of each input (the
    modules' checks across fields, e.g. static >= dynamic cone friction): a `ValueError`
    naming the input. Not every sample is rebuilt (a few ms each), so a check that fails only
    inside the range is not seen."""
    for j, inp in enumerate(inputs):
        if inp.distribution is None:
            continue
        for row in (int(np.argmin(values[:, j])), int(np.argmax(values[:, j]))):
            given = {
                ("params." if i.where == "params" else "scenario.") + i.name: float(values[row, k])
                for k, i in enumerate(inputs)
                if i.distribution is not None
            }
            try:
                with_overrides(params, scenario, given)
            except ValueError as e:
                raise ValueError(
                    f"--vary {inp.name}: sample {row} is not a valid model "
                    f"({e}); narrow the distribution"
                ) from None


def draw(inputs: Sequence[Input], n: int, seed: int, sampler: str, pitch: float) -> np.ndarray:
    """(n, len(inputs)) sampled values in each input's unit."""
    u = uniforms(n, len(inputs), seed, sampler)
    cols = []
    for j, inp in enumerate(inputs):
        x = (u[:, j] - 0.5) * pitch if inp.distribution is None else inp.distribution.ppf(u[:, j])
        _check_bounds(inp, x)
        cols.append(np.asarray(x, np.float64))
    return np.stack(cols, axis=1)


def sample_inputs(
    params,
    scenario,
    vary: Mapping[str, Any] | None,
    n: int,
    seed: int,
    sampler: str,
    derived: Mapping[str, tuple[str, tuple]] | None = None,
) -> tuple[list[Input], np.ndarray]:
    """The inputs of `vary` (`resolve_inputs`, with the job's `derived` quantities) and their
    (n, len(inputs)) samples (`draw`: the alignment over one pitch of `params`' synchroniser),
    the model's inputs validated at their extremes (`check_samples`)."""
    inputs = resolve_inputs(params, scenario, vary, derived)
    values = draw(inputs, int(n), int(seed), sampler, float(sy.pitch(params.synchroniser)))
    model = [i for i in inputs if i.where != "derived"]
    check_samples(params, scenario, model, values[:, : len(model)])
    return inputs, values
