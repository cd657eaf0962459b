"""Shared fixtures: compiled runs are reused across tests (JAX compiles are the cost)."""

import pytest

import dctjax  # noqa: F401  (enables float64)
from dctjax._control import cruise_schedule
from dctjax._simulate import Scenario, cruise_scenario, simulate


@pytest.fixture(scope="session")
def params():
    return dctjax.Params()


@pytest.fixture(scope="session")
def cruise(params):
    """The 1 s cruise of the foundation issue: (scenario, result)."""
    scenario = cruise_scenario()
    return scenario, simulate(scenario, params)


@pytest.fixture(scope="session")
def short_cruise():
    """A 0.3 s cruise for gradient and vmap checks (same model, shorter horizon)."""
    return Scenario(name="cruise", state=1, t_end=0.3, output_interval=0.01,
                    schedule=cruise_schedule(0.2))
