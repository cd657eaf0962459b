"""Shared fixtures: compiled runs are reused across tests (JAX compiles are the cost)."""

import pytest

import dctjax  # noqa: F401  (enables float64)
from dctjax._simulate import (
    SCENARIOS,
    STUDIES,
    Scenario,
    clutch_shift_scenario,
    cruise_scenario,
    simulate,
)
from dctjax.analysis._metrics import scenario_metrics
from dctjax.analysis._reproduce import study_extras
from dctjax.components._control import cruise_schedule


@pytest.fixture(scope="session")
def params():
    return dctjax.Params()


@pytest.fixture(scope="session")
def cruise(params):
    """The 1 s cruise in 3rd gear: (scenario, result)."""
    scenario = cruise_scenario()
    return scenario, simulate(scenario, params)


@pytest.fixture(scope="session")
def clutch_shift(params):
    """The 3rd-to-4th clutch-to-clutch shift (1 s, default solver): (scenario, result)."""
    scenario = clutch_shift_scenario()
    return scenario, simulate(scenario, params)


@pytest.fixture(scope="session")
def short_cruise():
    """A 0.3 s cruise for gradient and vmap checks (same model, shorter horizon)."""
    return Scenario(
        name="cruise", state=1, t_end=0.3, output_interval=0.01, schedule=cruise_schedule(0.2)
    )


@pytest.fixture(scope="session")
def studies(params):
    """The paper's four studies on the default parameters, one compiled function:
    {name: (scenario, result, metrics)}, the metrics with `study_extras`."""
    out = {}
    for name in STUDIES:
        scenario = SCENARIOS[name]()
        result = simulate(scenario, params)
        m = scenario_metrics(result, params, scenario)
        m.update(study_extras(result, m, scenario.schedule))
        out[name] = (scenario, result, m)
    for name, (_, _, m) in out.items():
        print(
            name,
            {
                k: m[k]
                for k in (
                    "sync_outcome",
                    "speed_sync_s",
                    "ring_unblock_s",
                    "free_fly_s",
                    "indexing_s",
                    "sync_lock_s",
                    "sleeve_max_backtravel_mm",
                    "torque_hole_Nm",
                    "torque_hole_area_Nms",
                    "cl1_stick_slip_s",
                    "energy_residual_rel",
                    "solver_steps",
                )
            },
        )
    return out


# Parallel runs (`make test` runs pytest-xdist with `--dist loadgroup`): each module stays on one
# worker, so its module-scoped fixtures and the functions it compiles are built once; the modules
# that read the `studies` (or the `cruise`, or the `clutch_shift`) fixture share a worker, so it is
# solved once (and tests there that run its structure with other values reuse that compile). A module may name
# its group itself (`pytestmark = pytest.mark.xdist_group(...)`) to share a compile with another.
# A slow test is its own group: each compiles its own programs for minutes, and a module's slow
# tests kept on one worker would leave the other idle (a test may still name a group itself).
SHARED_FIXTURE_GROUPS = ("studies", "cruise", "clutch_shift")


def pytest_collection_modifyitems(config, items):
    # Slow tests first (a stable sort: collection order otherwise). In a run of both sets with
    # `--no-loadscope-reorder` (`.ci/run`) the workers take the long slow tests first and the
    # default set's many short groups fill the end, where one worker would otherwise wait for
    # the other's last slow test. (With xdist's default reorder, groups go largest first.)
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
    module_group = {}
    for item in items:
        module = item.nodeid.split("::")[0]
        fixtures = getattr(item, "fixturenames", ())
        shared = next((name for name in SHARED_FIXTURE_GROUPS if name in fixtures), None)
        if shared or module not in module_group:
            module_group[module] = shared or module_group.get(module, module)
    for item in items:
        if item.get_closest_marker("slow"):
            if not any(m.name == "xdist_group" for m in item.own_markers):
                item.add_marker(pytest.mark.xdist_group(item.nodeid))
        elif not item.get_closest_marker("xdist_group"):
            item.add_marker(pytest.mark.xdist_group(module_group[item.nodeid.split("::")[0]]))
