"""TRANSITIONAL: becomes the sweep package.  Old names of the batch API."""
from .batch import BatchResult, batch_params, hover_states, run_batch, slice_log, sweep_load_masses  # noqa: F401
from .controllers.registry import controller_family, controller_names, get_controller, with_load_estimate  # noqa: F401
from .paper import PAPER_MASSES  # noqa: F401
