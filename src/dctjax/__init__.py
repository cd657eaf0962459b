"""dctjax: differentiable simulation of DCT gear synchronisation and clutch-to-clutch shifts.

A JAX (diffrax, equinox, optax) reimplementation and extension of P.D. Walker and N. Zhang,
"Modelling and simulation of gear synchronisation and shifting in dual-clutch transmission
equipped powertrains", Proc IMechE Part C (2013). float64 is enabled on import.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from ._dct import COORDINATE_LABELS as COORDINATE_LABELS  # noqa: E402
from ._dct import COORDINATES as COORDINATES
from ._dct import LOCKS as LOCKS
from ._dct import STATE_LOCKS as STATE_LOCKS
from ._dct import TORQUE_INPUTS as TORQUE_INPUTS
from ._dct import dct_network as dct_network
from ._dct import powertrain_accelerations as powertrain_accelerations
from ._dct import rigid_speeds as rigid_speeds
from ._dct import state_locks as state_locks
from ._driveline import Driveline as Driveline  # noqa: E402
from ._engine import EngineMap as EngineMap  # noqa: E402
from ._engine import engine_torque as engine_torque
from ._modes import natural_frequencies as natural_frequencies  # noqa: E402,E501
from ._modes import network_modes as network_modes
from ._modes import shuffle_frequency as shuffle_frequency
from ._network import Network as Network  # noqa: E402
from ._network import NetworkBuilder as NetworkBuilder
from ._network import constrained_accelerations as constrained_accelerations
from ._network import lock_velocity_reset as lock_velocity_reset
from ._network import network_accelerations as network_accelerations
from ._parameter import parameter_table as parameter_table  # noqa: E402
from ._params import Params as Params  # noqa: E402
from ._params import paper_parameters as paper_parameters
from ._vehicle import Vehicle as Vehicle  # noqa: E402,E501
from ._vehicle import road_load as road_load
from ._vehicle import vehicle_speed as vehicle_speed

__version__ = "0.1.0"
