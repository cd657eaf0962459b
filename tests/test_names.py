"""Results are read by name: the name tables agree with the network, the accessors with the
arrays, and the analysis modules index no signal by number."""

import pathlib
import re

import numpy as np
import pytest

import dctjax
from dctjax.dct._powertrain import ACTUATORS
from dctjax.dct._topology import LOCKS, SOURCES

SRC = pathlib.Path(dctjax.__file__).parent
ANALYSIS = tuple(
    str(p.relative_to(SRC)) for p in sorted([*SRC.glob("analysis/_*.py"), *SRC.glob("jobs/_*.py")])
) + ("_cli.py", "_simulate.py")
"""The modules that read results: they must read signals by name."""
SIGNALS = (
    "theta",
    "omega",
    "accelerations",
    "actuators",
    "source_torques",
    "lock_torques",
    "coupling_torques",
    "slip",
    "locks",
    "directions",
    "static_capacity",
    "shapes",
)
# A signal array indexed by a literal number in some axis: `omega[:, 11]`, `omega[last, 0]`.
RAW = re.compile(r"\b(?:" + "|".join(SIGNALS) + r")\[[^\]\n]*?(?<!-)\b\d+\s*\]")


def test_name_tables_match_the_network(params):
    net = dctjax.dct_network(params.driveline)
    assert net.coordinates == dctjax.COORDINATES
    assert net.source_names == SOURCES
    assert net.coupling_names == LOCKS


def test_raw_index_pattern_is_not_vacuous():
    for raw in ("omega[:, 11]", "r.actuators[last, 0]", "slip[2]"):
        assert RAW.search(raw), raw
    for named in (
        "omega[:, COORDINATE_INDEX['theta13']]",
        "omega[:, COORDINATES.index(name[:-4])]",
    ):
        assert not RAW.search(named), named


@pytest.mark.parametrize("module", ANALYSIS)
def test_no_raw_signal_index_in_analysis_code(module):
    text = (SRC / module).read_text()
    hits = [line.strip() for line in text.splitlines() if RAW.search(line)]
    assert not hits, hits


def test_accessors_read_the_named_columns(cruise):
    _, r = cruise
    for i, name in enumerate(dctjax.COORDINATES):
        np.testing.assert_array_equal(r.speed(name), r.omega[:, i])
        np.testing.assert_array_equal(r.angle(name), r.theta[:, i])
        np.testing.assert_array_equal(r.acceleration(name), r.accelerations[:, i])
    for i, name in enumerate(ACTUATORS):
        np.testing.assert_array_equal(r.actuator(name), r.actuators[:, i])
    for i, name in enumerate(SOURCES):
        np.testing.assert_array_equal(r.source_torque(name), r.source_torques[:, i])
    for i, name in enumerate(LOCKS):
        np.testing.assert_array_equal(r.coupling("slip", name), r.slip[:, i])
    with pytest.raises(ValueError, match="coordinate: allowed names"):
        r.speed("theta6")
    with pytest.raises(ValueError, match="actuator: allowed names"):
        r.actuator("p_CL3")
    with pytest.raises(ValueError, match="signal: allowed names"):
        r.coupling("temperature", "CL1")
