"""dctjax: differentiable simulation of DCT gear synchronisation and clutch-to-clutch shifts.

A JAX (diffrax, equinox, optax) reimplementation and extension of P.D. Walker and N. Zhang,
"Modelling and simulation of gear synchronisation and shifting in dual-clutch transmission
equipped powertrains", Proc IMechE Part C (2013). float64 is enabled on import.

Dependency rule (`tests/test_architecture.py`): the engine knows no component. The generic
engine (`_network`: lumped torsional networks with exact locks; `_solvers`; `_friction`: the
friction laws, exact or smoothed; `_hybrid`: the
phase-scan hybrid solve, events, status) imports nothing of the DCT; the components (`_clutch`,
`_synchroniser`, `_engine`, `_vehicle`, `_control`) know only parameter and engine types; the
DCT (`_driveline`, `_dct`, `_powertrain`, `_params`) wires them; `_simulate`, the analysis
(`_metrics`, `_modes`, `_report`, `_plots`, `_reproduce`) and the command line read results by
name. The import graph has no cycle.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from ._calibrate import calibrate as calibrate  # noqa: E402
from ._clutch import WetClutch as WetClutch  # noqa: E402
from ._compare_friction import friction_bias as friction_bias  # noqa: E402
from ._compare_friction import write_friction_bias as write_friction_bias
from ._control import ProfileSchedule as ProfileSchedule  # noqa: E402
from ._control import ShiftSchedule as ShiftSchedule
from ._control import cruise_schedule as cruise_schedule
from ._dct import COORDINATE_LABELS as COORDINATE_LABELS  # noqa: E402
from ._dct import COORDINATES as COORDINATES
from ._dct import LOCKS as LOCKS
from ._dct import STATE_LOCKS as STATE_LOCKS
from ._dct import TORQUE_INPUTS as TORQUE_INPUTS
from ._dct import dct_network as dct_network
from ._dct import powertrain_accelerations as powertrain_accelerations
from ._dct import rigid_speeds as rigid_speeds
from ._dct import state_locks as state_locks
from ._dct_friction import FrictionLaws as FrictionLaws  # noqa: E402
from ._dct_friction import friction_laws as friction_laws
from ._driveline import Driveline as Driveline  # noqa: E402
from ._engine import EngineMap as EngineMap  # noqa: E402
from ._engine import engine_torque as engine_torque
from ._friction import AbstractFrictionLaw as AbstractFrictionLaw  # noqa: E402
from ._friction import Exact as Exact
from ._friction import Smoothed as Smoothed
from ._hybrid import BATCH_CONFIG as BATCH_CONFIG  # noqa: E402
from ._hybrid import SOLVER_PRESETS as SOLVER_PRESETS
from ._hybrid import SimulationError as SimulationError
from ._hybrid import SolverConfig as SolverConfig
from ._hybrid import Status as Status
from ._hybrid import solver_preset as solver_preset
from ._metrics import engagement_time as engagement_time  # noqa: E402
from ._metrics import output_torque as output_torque
from ._metrics import scenario_metrics as scenario_metrics
from ._metrics import shift_cost as shift_cost
from ._metrics import shift_times as shift_times
from ._metrics import stage_time as stage_time
from ._metrics import sync_lock_impulse as sync_lock_impulse
from ._metrics import torque_hole as torque_hole
from ._metrics import vehicle_acceleration as vehicle_acceleration
from ._metrics import vehicle_jerk as vehicle_jerk
from ._modes import damping_ratios as damping_ratios  # noqa: E402
from ._modes import natural_frequencies as natural_frequencies
from ._modes import network_modes as network_modes
from ._modes import shuffle_frequency as shuffle_frequency
from ._montecarlo import Normal as Normal  # noqa: E402
from ._montecarlo import Uniform as Uniform
from ._montecarlo import engagement_gradients as engagement_gradients
from ._montecarlo import expected_engagement as expected_engagement
from ._montecarlo import monte_carlo as monte_carlo
from ._network import Network as Network  # noqa: E402
from ._network import NetworkBuilder as NetworkBuilder
from ._network import constrained_accelerations as constrained_accelerations
from ._network import lock_velocity_reset as lock_velocity_reset
from ._network import network_accelerations as network_accelerations
from ._optimise import Study as Study  # noqa: E402
from ._optimise import load_study as load_study
from ._optimise import optimise_shift as optimise_shift
from ._overrides import with_overrides as with_overrides  # noqa: E402
from ._parameter import parameter_table as parameter_table  # noqa: E402
from ._params import PARAMETER_SETS as PARAMETER_SETS
from ._params import Params as Params  # noqa: E402
from ._params import paper_exact_parameters as paper_exact_parameters
from ._params import paper_parameters as paper_parameters
from ._params import parameter_set as parameter_set
from ._reproduce import reproduce as reproduce  # noqa: E402
from ._simulate import SCENARIOS as SCENARIOS  # noqa: E402
from ._simulate import STUDIES as STUDIES
from ._simulate import Result as Result
from ._simulate import Scenario as Scenario
from ._simulate import baseline_scenario as baseline_scenario
from ._simulate import clutch_shift_scenario as clutch_shift_scenario
from ._simulate import cruise_scenario as cruise_scenario
from ._simulate import simulate as simulate
from ._simulate import synchroniser_study as synchroniser_study
from ._synchroniser import STAGE_NAMES as STAGE_NAMES  # noqa: E402
from ._synchroniser import Synchroniser as Synchroniser
from ._vehicle import Vehicle as Vehicle  # noqa: E402,E501
from ._vehicle import road_load as road_load
from ._vehicle import vehicle_speed as vehicle_speed

__version__ = "0.1.0"
