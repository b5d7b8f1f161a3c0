"""Environments for learning over the closed loop: a functional API with gymnax's conventions
(:func:`make`, ``env.reset``, ``env.step``, spaces) and, where gymnasium is installed, its registrations
(``quadload/PaperSquare-v0``, ``quadload/Lemniscate-v0``, ``quadload/Pickup-v0``, ``quadload/Hover-v0``;
:mod:`quadload_jax.env.gym`).  docs/env.md documents the tasks, actions, observations, reward, termination and
randomisation."""

from __future__ import annotations

from .core import TERMINAL_BITS, Environment, EnvState, make
from .inner import ACTION_MODES, OBS_NAMES
from .policy import held_controller, policy_controller
from .randomise import HOVER_MARGIN, draw_params, flyable
from .spaces import Box
from .tasks import TASKS, EnvParams

#: The gymnasium ids and their tasks.
GYM_IDS = {"quadload/PaperSquare-v0": "paper-square", "quadload/Lemniscate-v0": "lemniscate",
           "quadload/Pickup-v0": "pickup", "quadload/Hover-v0": "hover"}


def register_gymnasium() -> bool:
    """Register :data:`GYM_IDS` with gymnasium (once); False where gymnasium cannot be imported."""
    try:
        import gymnasium
    except ImportError:
        return False
    for env_id, task in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="quadload_jax.env.gym:QuadloadEnv", kwargs={"task": task},
                               vector_entry_point="quadload_jax.env.gym:QuadloadVectorEnv")
    return True


register_gymnasium()

__all__ = ["ACTION_MODES", "Box", "EnvParams", "EnvState", "Environment", "GYM_IDS", "HOVER_MARGIN", "OBS_NAMES",
           "TASKS", "TERMINAL_BITS", "draw_params", "flyable", "held_controller", "make", "policy_controller",
           "register_gymnasium"]
