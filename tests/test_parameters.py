"""Parameter modules: paper values, validation errors that name the field, pytree behaviour."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import pytest

import dctjax
from dctjax._overrides import parse_assignment, with_overrides
from dctjax._simulate import Scenario, cruise_scenario
from dctjax.components._clutch import WetClutch, kiss_pressure, mean_radius
from dctjax.components._control import ShiftSchedule


def test_float64_enabled_on_import():
    assert jnp.asarray(1.0).dtype == jnp.float64
    assert dctjax.Driveline().K9.dtype == jnp.float64


def test_paper_values():
    d = dctjax.Driveline()
    assert float(d.I13) == 67.56 and float(d.K1) == 94250.0 and float(d.C9) == 40.0
    assert (float(d.gamma1), float(d.gamma2), float(d.gamma3), float(d.gamma4)) == (
        1.45,
        1.08,
        3.14,
        3.14,
    )


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("I3", 0.0, "> 0"),
        ("I13", -1.0, "> 0"),
        ("K9", math.nan, "finite"),
        ("K4", math.inf, "finite"),
        ("C9", -0.1, ">= 0"),
        ("gamma2", 0.0, "> 0"),
        ("K9", [1.0, 2.0], "shape"),
    ],
)
def test_bad_driveline_value_names_the_field(field, value, words):
    with pytest.raises(ValueError, match=rf"Driveline\.{field}\b.*") as e:
        dctjax.Driveline(**{field: value})
    assert words in str(e.value)


def test_bad_vehicle_engine_clutch_schedule():
    with pytest.raises(ValueError, match="Vehicle.mass"):
        dctjax.Vehicle(mass=-3.0)
    with pytest.raises(ValueError, match="EngineMap.speeds"):
        dctjax.EngineMap(speeds=[100.0, 90.0] + [float(x) for x in range(200, 1400, 100)])
    with pytest.raises(ValueError, match="EngineMap.torque"):
        dctjax.EngineMap(torque=[[0.0] * 3] * 8)
    with pytest.raises(ValueError, match="WetClutch.r_inner"):
        WetClutch(r_inner=0.1)
    with pytest.raises(ValueError, match="WetClutch.mu_static"):
        WetClutch(mu_static=0.1)
    with pytest.raises(ValueError, match="ShiftSchedule.cl2_inertia_pressure"):
        ShiftSchedule(cl2_inertia_pressure=12.0)
    with pytest.raises(ValueError, match="ShiftSchedule.cl1_slip_margin"):
        ShiftSchedule(cl1_slip_margin=0.9)
    with pytest.raises(ValueError, match="ShiftSchedule.torque_duration"):
        ShiftSchedule(torque_duration=0.0)
    with pytest.raises(ValueError, match="out of order"):
        ShiftSchedule(t_prep=1.08)
    with pytest.raises(ValueError, match="Scenario.state"):
        Scenario(state=3)


def test_clutch_derived_values():
    c = WetClutch()
    assert float(mean_radius(c)) == pytest.approx(0.0854, abs=5e-5)  # parameters.md s.3
    assert float(kiss_pressure(c)) == pytest.approx(1.1667, abs=1e-4)


def test_leaves_are_differentiable_and_batchable():
    d = dctjax.Driveline()
    f = jax.grad(lambda k: dctjax.natural_frequencies(eqx.tree_at(lambda p: p.K9, d, k), 4)[0][2])
    assert jnp.isfinite(f(d.K9)) and f(d.K9) > 0  # stiffer tyre, higher shuffle mode
    freqs = jax.vmap(lambda k: dctjax.natural_frequencies(eqx.tree_at(lambda p: p.K9, d, k), 1)[0])(
        jnp.array([1e4, 2e4, 4e4])
    )
    assert freqs.shape == (3, 13) and bool(jnp.all(jnp.diff(freqs[:, 3]) > 0))


def test_overrides_by_name_path_and_errors():
    p, s = with_overrides(
        dctjax.Params(),
        cruise_scenario(),
        {"K9": 2.5e4, "schedule.throttle": 0.3, "t_end": 0.5, "vehicle.mass": 1600},
    )
    assert float(p.driveline.K9) == 2.5e4 and float(s.schedule.throttle) == 0.3
    assert s.t_end == 0.5 and float(p.vehicle.mass) == 1600.0
    with pytest.raises(ValueError, match="unknown parameter 'K99'"):
        with_overrides(dctjax.Params(), cruise_scenario(), {"K99": 1.0})
    with pytest.raises(ValueError, match="ambiguous parameter 'mu_static'"):
        with_overrides(dctjax.Params(), cruise_scenario(), {"mu_static": 0.2})
    with pytest.raises(ValueError, match="Driveline.K9"):
        with_overrides(dctjax.Params(), cruise_scenario(), {"K9": -1.0})
    assert parse_assignment("K9=2.5e4") == ("K9", 2.5e4)
    with pytest.raises(ValueError, match="name=value"):
        parse_assignment("K9")


def test_parameter_table_has_unit_and_source_for_every_value():
    rows = dctjax.parameter_table(dctjax.Params())
    assert len(rows) > 60
    for row in rows:
        assert row["unit"] and row["source"], row
