"""quadload_jax: differentiable, vectorised simulator of a quadrotor with an uncertain slung load.

World frame z up, SI units.  The public API::

    from quadload_jax import make_params, square_mission, hover_state, simulate, SimConfig
    from quadload_jax import get_controller, sweep_load_masses, compute_metrics, episodes
"""

from .simulation.metrics import METRIC_NAMES, compute_metrics, episodes
from .missions.square import Mission, Reference, reference, square_mission
from .model.params import Params, make_params, max_liftable_load, max_total_thrust
from .model.plant import (STATUS_FATAL, STATUS_LOAD_ABOVE, STATUS_NONFINITE, STATUS_SATURATED, STATUS_SLACK,
                          STATUS_TILT, State, describe_status, hover_state, vector_field)
# the model's modules as attributes of the package too (``from quadload_jax import plant``)
from .model import cable, cable_events, environment, params, plant, rotors, sensing, wind  # noqa: F401
from .simulation.rollout import Conditions, Log, Output, RolloutResult, SimConfig, rollout, simulate
from .simulation.batch import batch_params, run_batch, sweep_load_masses
from .controllers.registry import get_controller
from .paper import PAPER_MASSES

__all__ = [
    "METRIC_NAMES", "compute_metrics", "episodes", "Mission", "Reference", "reference", "square_mission",
    "Params", "make_params", "max_liftable_load", "max_total_thrust", "STATUS_FATAL", "STATUS_LOAD_ABOVE",
    "STATUS_NONFINITE", "STATUS_SATURATED", "STATUS_SLACK", "STATUS_TILT", "State", "describe_status",
    "hover_state", "vector_field", "Log", "RolloutResult", "SimConfig", "Conditions", "Output", "rollout", "simulate", "PAPER_MASSES",
    "batch_params", "get_controller", "run_batch", "sweep_load_masses",
]
__version__ = "0.1.0"
