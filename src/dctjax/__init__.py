"""dctjax: differentiable simulation of DCT gear synchronisation and clutch-to-clutch shifts.

A JAX (diffrax, equinox, optax) reimplementation and extension of P.D. Walker and N. Zhang,
"Modelling and simulation of gear synchronisation and shifting in dual-clutch transmission
equipped powertrains", Proc IMechE Part C (2013). float64 is enabled on import, and on the CPU
XLA's classic fusion emitters, which compile dctjax's programs faster (`_xla`).

Layout and dependency rule (`tests/test_architecture.py`): the engine knows no component.
Each layer imports only from the layers above it in this list, and the import graph has no
cycle:

1. generic types and checks: `_custom_types`, `_parameter` (values with units, sources and
   ranges), `_validate`, `_overrides`; `_xla` (the XLA settings made on import); `_output`
   (every job's output folder: its marker, atomic writes, work folders for resumable jobs,
   the JSON, CSV and Parquet writers, provenance);
2. `hybrid/`: the generic engine (lumped networks with exact locks, solvers, the friction
   laws, exact or smoothed, the phase-scan hybrid solve, events, status); it imports nothing
   of the model;
3. `components/`: clutch, synchroniser, engine, vehicle, controller; they know only engine
   types;
4. `dct/`: the paper's DCT as wiring of the components; `rigs/`: test rigs built from the same
   engine and components;
5. `_simulate`: scenarios and the compiled run;
6. `analysis/`: metrics, modes, report, plots, the paper's studies; results are read by name;
7. `jobs/`: optimise, calibrate, Monte-Carlo;
8. `_cli`: the `dctjax` command.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import _xla as _xla  # noqa: E402  (before any array exists: XLA_FLAGS is read at start)
from ._overrides import with_overrides as with_overrides  # noqa: E402
from ._parameter import parameter_table as parameter_table  # noqa: E402
from ._simulate import SCENARIOS as SCENARIOS  # noqa: E402
from ._simulate import STUDIES as STUDIES
from ._simulate import Result as Result
from ._simulate import Scenario as Scenario
from ._simulate import Start as Start
from ._simulate import baseline_scenario as baseline_scenario
from ._simulate import clutch_shift_scenario as clutch_shift_scenario
from ._simulate import cruise_scenario as cruise_scenario
from ._simulate import default_config as default_config
from ._simulate import simulate as simulate
from ._simulate import start_of as start_of
from ._simulate import synchroniser_study as synchroniser_study
from .analysis._gearbox_drive import DriveOptions as DriveOptions  # noqa: E402
from .analysis._gearbox_drive import DrivePlan as DrivePlan
from .analysis._gearbox_drive import DriveResult as DriveResult
from .analysis._gearbox_drive import drive as drive
from .analysis._gearbox_drive import drive_metrics as drive_metrics
from .analysis._gearbox_drive import rms_jerk as rms_jerk
from .analysis._gearbox_runs import gearbox_modes as gearbox_modes  # noqa: E402
from .analysis._gearbox_runs import simulate_upshift as simulate_upshift
from .analysis._gearbox_runs import upshift_metrics as upshift_metrics
from .analysis._metrics import engagement_time as engagement_time  # noqa: E402
from .analysis._metrics import output_torque as output_torque
from .analysis._metrics import scenario_metrics as scenario_metrics
from .analysis._metrics import shift_cost as shift_cost
from .analysis._metrics import shift_times as shift_times
from .analysis._metrics import stage_time as stage_time
from .analysis._metrics import sync_lock_impulse as sync_lock_impulse
from .analysis._metrics import torque_hole as torque_hole
from .analysis._metrics import vehicle_acceleration as vehicle_acceleration
from .analysis._metrics import vehicle_jerk as vehicle_jerk
from .analysis._modes import damping_ratios as damping_ratios  # noqa: E402
from .analysis._modes import natural_frequencies as natural_frequencies
from .analysis._modes import network_modes as network_modes
from .analysis._modes import shuffle_frequency as shuffle_frequency
from .analysis._reproduce import reproduce as reproduce  # noqa: E402
from .components._clutch import WetClutch as WetClutch  # noqa: E402
from .components._control import ProfileSchedule as ProfileSchedule  # noqa: E402
from .components._control import ShiftSchedule as ShiftSchedule
from .components._control import cruise_schedule as cruise_schedule
from .components._engine import EngineMap as EngineMap  # noqa: E402
from .components._engine import engine_torque as engine_torque
from .components._synchroniser import STAGE_NAMES as STAGE_NAMES  # noqa: E402
from .components._synchroniser import Synchroniser as Synchroniser
from .components._vehicle import Vehicle as Vehicle  # noqa: E402,E501
from .components._vehicle import road_load as road_load
from .components._vehicle import vehicle_speed as vehicle_speed
from .dct._driveline import Driveline as Driveline  # noqa: E402
from .dct._friction import FrictionLaws as FrictionLaws  # noqa: E402
from .dct._friction import friction_laws as friction_laws
from .dct._gearbox import Gear as Gear  # noqa: E402
from .dct._gearbox import Gearbox as Gearbox
from .dct._gearbox import InputShaft as InputShaft
from .dct._gearbox import InterlockError as InterlockError
from .dct._gearbox import OutputShaft as OutputShaft
from .dct._gearbox import Sleeve as Sleeve
from .dct._gearbox import load_gearbox as load_gearbox
from .dct._gearbox_network import gearbox_network as gearbox_network  # noqa: E402
from .dct._gearbox_network import lock_flags as lock_flags
from .dct._gearbox_network import paper_gearbox as paper_gearbox
from .dct._gearbox_shift import shift_driveline as shift_driveline  # noqa: E402
from .dct._params import PARAMETER_SETS as PARAMETER_SETS
from .dct._params import Params as Params  # noqa: E402
from .dct._params import paper_exact_parameters as paper_exact_parameters
from .dct._params import paper_parameters as paper_parameters
from .dct._params import parameter_set as parameter_set
from .dct._shift_map import ShiftMap as ShiftMap  # noqa: E402
from .dct._shift_map import load_shift_map as load_shift_map
from .dct._shift_map import next_gear as next_gear
from .dct._six_speed import GEARBOXES as GEARBOXES  # noqa: E402
from .dct._six_speed import SixSpeedData as SixSpeedData
from .dct._six_speed import named_gearbox as named_gearbox
from .dct._six_speed import six_speed_gearbox as six_speed_gearbox
from .dct._six_speed import six_speed_parameters as six_speed_parameters
from .dct._topology import COORDINATE_LABELS as COORDINATE_LABELS  # noqa: E402
from .dct._topology import COORDINATES as COORDINATES
from .dct._topology import LOCKS as LOCKS
from .dct._topology import STATE_LOCKS as STATE_LOCKS
from .dct._topology import TORQUE_INPUTS as TORQUE_INPUTS
from .dct._topology import dct_network as dct_network
from .dct._topology import powertrain_accelerations as powertrain_accelerations
from .dct._topology import rigid_speeds as rigid_speeds
from .dct._topology import state_locks as state_locks
from .hybrid import BATCH_CONFIG as BATCH_CONFIG  # noqa: E402
from .hybrid import INTEGRAL_CONTROLLER as INTEGRAL_CONTROLLER
from .hybrid import SOLVER_PRESETS as SOLVER_PRESETS
from .hybrid import AbstractFrictionLaw as AbstractFrictionLaw  # noqa: E402
from .hybrid import Exact as Exact
from .hybrid import Network as Network  # noqa: E402
from .hybrid import NetworkBuilder as NetworkBuilder
from .hybrid import SimulationError as SimulationError
from .hybrid import Smoothed as Smoothed
from .hybrid import SolverConfig as SolverConfig
from .hybrid import Status as Status
from .hybrid import constrained_accelerations as constrained_accelerations
from .hybrid import lock_velocity_reset as lock_velocity_reset
from .hybrid import network_accelerations as network_accelerations
from .hybrid import solver_preset as solver_preset
from .jobs._calibrate import calibrate as calibrate  # noqa: E402
from .jobs._compare_friction import friction_bias as friction_bias  # noqa: E402
from .jobs._compare_friction import write_friction_bias as write_friction_bias
from .jobs._drive_cli import write_drive as write_drive  # noqa: E402
from .jobs._montecarlo import Normal as Normal  # noqa: E402
from .jobs._montecarlo import Uniform as Uniform
from .jobs._montecarlo import engagement_gradients as engagement_gradients
from .jobs._montecarlo import expected_engagement as expected_engagement
from .jobs._montecarlo import monte_carlo as monte_carlo
from .jobs._optimise import Study as Study  # noqa: E402
from .jobs._optimise import load_study as load_study
from .jobs._optimise import optimise_shift as optimise_shift

__version__ = "0.1.0"
