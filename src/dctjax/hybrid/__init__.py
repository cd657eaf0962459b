"""The generic hybrid engine: lumped torsional networks with exact Lagrange locks (`_network`),
friction laws (`_friction`), solver construction (`_solvers`), and the phase-scan hybrid solve
(`_solve`) with, each in its own module as diffrax lays them out, its status (`_status`), state
(`_state`), system interface (`_system`), events (`_event`), root finder (`_root_finder`),
step-size controllers (`_step_size_controller`) and configuration (`_config`). It knows no
component and no DCT."""

# The engine's public names, so that the layers below import them from the package and not
# from the module that happens to define them.
from ._config import BATCH_CONFIG as BATCH_CONFIG
from ._config import INTEGRAL_CONTROLLER as INTEGRAL_CONTROLLER
from ._config import SOLVER_PRESETS as SOLVER_PRESETS
from ._config import SolverConfig as SolverConfig
from ._config import controller_coefficients as controller_coefficients
from ._config import solver_preset as solver_preset
from ._event import EVENT_KINDS as EVENT_KINDS
from ._event import EventKind as EventKind
from ._event import EventRecord as EventRecord
from ._event import consistent_mode as consistent_mode
from ._event import event_transition as event_transition
from ._friction import DEFAULT_DETECTION as DEFAULT_DETECTION
from ._friction import AbstractFrictionLaw as AbstractFrictionLaw
from ._friction import Exact as Exact
from ._friction import Smoothed as Smoothed
from ._friction import Smoothing as Smoothing
from ._friction import law_arrays as law_arrays
from ._friction import parse_friction_law as parse_friction_law
from ._friction import regularised_torque as regularised_torque
from ._network import LOCK_TABLE_MAX_COUPLINGS as LOCK_TABLE_MAX_COUPLINGS
from ._network import Network as Network
from ._network import NetworkBuilder as NetworkBuilder
from ._network import RigidConstraints as RigidConstraints
from ._network import constrained_accelerations as constrained_accelerations
from ._network import constrained_basis as constrained_basis
from ._network import constrained_solution as constrained_solution
from ._network import damping_matrix as damping_matrix
from ._network import elastic_energy as elastic_energy
from ._network import free_forces as free_forces
from ._network import kinetic_energy as kinetic_energy
from ._network import lock_inverse_table as lock_inverse_table
from ._network import lock_velocity_reset as lock_velocity_reset
from ._network import network_accelerations as network_accelerations
from ._network import quasi_static_angles as quasi_static_angles
from ._network import rigid_constraints as rigid_constraints
from ._network import stiffness_matrix as stiffness_matrix
from ._root_finder import EventRootFinder as EventRootFinder
from ._solve import HybridSolution as HybridSolution
from ._solve import simulate_hybrid as simulate_hybrid
from ._solve import unsaved_output as unsaved_output
from ._solvers import SOLVERS as SOLVERS
from ._solvers import UnrolledBosh3 as UnrolledBosh3
from ._solvers import make_solver as make_solver
from ._state import NEVER as NEVER
from ._state import Memory as Memory
from ._state import Mode as Mode
from ._state import State as State
from ._state import angles as angles
from ._state import fresh_memory as fresh_memory
from ._status import SOLVER_RESULT_NAMES as SOLVER_RESULT_NAMES
from ._status import SimulationError as SimulationError
from ._status import Status as Status
from ._status import solver_result_code as solver_result_code
from ._status import solver_result_message as solver_result_message
from ._status import status_code as status_code
from ._status import status_from_code as status_from_code
from ._status import status_message as status_message
from ._step_size_controller import FinitePIDController as FinitePIDController
from ._step_size_controller import FixedSteps as FixedSteps
from ._system import AbstractSystem as AbstractSystem
from ._system import Evaluation as Evaluation
from ._system import evaluate as evaluate
from ._system import evaluate_pair as evaluate_pair
from ._system import event_guard as event_guard
from ._system import synchronised as synchronised
from ._system import vector_field as vector_field
from ._system import work_names as work_names
