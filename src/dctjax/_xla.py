"""XLA settings made when `dctjax` is imported: the CPU compiler's classic fusion emitters.

A dctjax program is compiled once per scenario structure, and on the CPU its compile costs more
than its run (docs/design.md, "What the compile costs"). XLA's CPU backend has two code
generators for fused kernels: the MLIR fusion emitters (XLA's default) and the classic
elemental emitters. With the classic ones dctjax's programs compile in a quarter to two fifths
less time and run as fast. Their elementary functions (exp, log, tanh, ...) round differently,
so results differ from a run with XLA's default at the solver's accuracy, not more
(benchmarks/README.md, "Compile: XLA's CPU emitters").

`configure` adds `CPU_FLAG` to `XLA_FLAGS` when all of these hold:

- the environment variable `DCTJAX_XLA_DEFAULTS` is not `1` (set it to keep XLA's defaults);
- `XLA_FLAGS` does not name the option already (the user's setting wins);
- no JAX backend has started yet (XLA reads `XLA_FLAGS` once, when the first backend starts;
  import `dctjax` before the first JAX computation);
- the installed jaxlib knows the option (XLA aborts the process on an unknown flag).
"""

from __future__ import annotations

import enum
import mmap
import os
import pathlib

import jaxlib

try:  # private: whether a backend has started (so XLA_FLAGS is read already)
    from jax._src import xla_bridge
except ImportError:  # a JAX without the private module
    xla_bridge = None

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
"""The option `configure` adds (XLA's CPU backend; GPU compiles ignore it)."""

OPT_OUT = "DCTJAX_XLA_DEFAULTS"
"""Set this environment variable to 1 to leave `XLA_FLAGS` as it is."""


class Setting(enum.Enum):
    """What `configure` did, with the reason."""

    applied = "added to XLA_FLAGS"
    opted_out = f"not added: {OPT_OUT}=1"
    user_set = "not added: XLA_FLAGS already sets the option"
    backend_started = "not added: a JAX backend had started, so XLA_FLAGS is read already"
    unknown_option = "not added: the installed jaxlib does not know the option"


def _option_name(flag: str) -> str:
    return flag.lstrip("-").split("=")[0]


def jaxlib_knows(option: str) -> bool:
    """Whether `option` (an XLA flag name) appears in the installed jaxlib's shared libraries,
    where XLA's flag table is defined."""
    needle = option.encode()
    folder = pathlib.Path(jaxlib.__file__).parent
    libraries = sorted(p for ext in ("so", "dylib", "pyd", "dll") for p in folder.glob(f"*.{ext}"))
    for path in libraries:
        try:
            with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
                if m.find(needle) >= 0:
                    return True
        except (OSError, ValueError):  # unreadable or empty
            continue
    return False


def _backend_started() -> bool:
    if xla_bridge is None:  # a JAX without the private module: assume it started, add nothing
        return True
    started = getattr(xla_bridge, "backends_are_initialized", None)
    return True if started is None else bool(started())


def configure(environ=os.environ, backend_started=_backend_started, knows=jaxlib_knows) -> Setting:
    """Add `CPU_FLAG` to `environ["XLA_FLAGS"]` under the conditions of the module docstring;
    returns what was done. The arguments are for tests."""
    option = _option_name(CPU_FLAG)
    flags = environ.get("XLA_FLAGS", "")
    if environ.get(OPT_OUT, "") == "1":
        return Setting.opted_out
    if option in flags:
        return Setting.user_set
    if backend_started():
        return Setting.backend_started
    if not knows(option):
        return Setting.unknown_option
    environ["XLA_FLAGS"] = f"{flags} {CPU_FLAG}".strip()
    return Setting.applied


SETTING = configure()
"""What importing `dctjax` did to `XLA_FLAGS` (`Setting`)."""
