"""The XLA settings made on import: when the CPU emitter option is added, when it is not, and
that results with and without it agree to the solver's accuracy."""

import os
import subprocess
import sys

import numpy as np
import pytest

from dctjax import _xla
from dctjax._xla import CPU_FLAG, OPT_OUT, Setting, configure


def _configure(environ, started=False, known=True):
    return configure(environ, backend_started=lambda: started, knows=lambda option: known)


def test_added_to_empty_or_existing_flags():
    env = {}
    assert _configure(env) is Setting.applied and env["XLA_FLAGS"] == CPU_FLAG
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert _configure(env) is Setting.applied
    assert env["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=2 {CPU_FLAG}"


@pytest.mark.parametrize(
    "env, started, known, setting",
    [
        ({OPT_OUT: "1"}, False, True, Setting.opted_out),
        ({"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}, False, True, Setting.user_set),
        ({}, True, True, Setting.backend_started),
        ({}, False, False, Setting.unknown_option),
    ],
)
def test_not_added(env, started, known, setting):
    before = dict(env)
    assert _configure(env, started, known) is setting
    assert env == before


def test_option_lookup_in_jaxlib():
    assert _xla.jaxlib_knows("xla_dump_to")  # a flag every XLA has
    assert not _xla.jaxlib_knows("xla_no_such_option_in_any_release")


def test_this_process_got_the_setting_before_its_backend_started():
    # conftest imports dctjax before any JAX computation, as a user script should.
    assert _xla.SETTING is not Setting.backend_started
    if _xla.SETTING is Setting.applied:
        assert CPU_FLAG in os.environ["XLA_FLAGS"]


_RUN = """
import json, sys
import numpy as np
import dctjax
from dctjax import _xla
from dctjax._simulate import Scenario, simulate
from dctjax.components._control import cruise_schedule
sc = Scenario(name="cruise", state=1, t_end=0.3, output_interval=0.01,
              schedule=cruise_schedule(0.2))
r = simulate(sc, dctjax.Params())
print(json.dumps({"setting": _xla.SETTING.name, "omega": np.asarray(r.omega).tolist()}))
"""


@pytest.mark.slow  # two processes, each compiling the short cruise
def test_results_with_and_without_the_option_agree_to_the_solver_accuracy():
    import json

    runs = {}
    for label, extra in (("default", {OPT_OUT: "1"}), ("classic", {})):
        env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", OPT_OUT)}
        env.update(extra)
        out = subprocess.run(
            [sys.executable, "-c", _RUN], env=env, capture_output=True, text=True, check=True
        )
        runs[label] = json.loads(out.stdout.strip().splitlines()[-1])
    assert runs["default"]["setting"] == "opted_out"
    if runs["classic"]["setting"] != "applied":
        pytest.skip(f"this jaxlib: {Setting[runs['classic']['setting']].value}")
    a, b = (np.asarray(runs[k]["omega"]) for k in ("default", "classic"))
    # Elementary functions round differently: agreement to the solver's tolerance (rtol 1e-8
    # a step), not to round-off.
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
