"""Batched closed loops: one jitted, vmapped rollout over a batch of plant parameters (load masses, cable
lengths, thrust limits) and, optionally, of gains; metrics computed inside the same jitted call.

The controller registry lives here too, so that the CLI, the sweeps and the notebooks build controllers
the same way.
"""

from __future__ import annotations

import functools
import importlib
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import plant
from .metrics import Episodes, episodes
from .mission import Mission
from .params import Params
from .rollout import RolloutResult, SimConfig, rollout

#: The paper's eleven load masses, kg (Sec. 4.1).
PAPER_MASSES = (0.005, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5)

# name -> (module, factory, gains constructor, factory options)
_REGISTRY = {
    "pd": ("quadload_jax.controllers.pd", "make_pd", "pd_gains", {}),
    "smc": ("quadload_jax.controllers.smc", "make_smc", "smc_gains", {}),
    "mpc": ("quadload_jax.controllers.mpc", "make_mpc", "mpc_gains", {}),
    # variants, so that one sweep can compare them
    "smc-sat": ("quadload_jax.controllers.smc", "make_smc", "smc_gains", {"switching": "sat"}),
    "smc-tanh": ("quadload_jax.controllers.smc", "make_smc", "smc_gains", {"switching": "tanh"}),
    "mpc-plain": ("quadload_jax.controllers.mpc", "make_mpc", "mpc_gains", {"estimator": "plain"}),
}


def controller_names() -> tuple:
    """Names accepted by :func:`get_controller`."""
    return tuple(_REGISTRY)


def get_controller(name: str, dtype=None, **options):
    """``(controller, default_gains)`` for a registered controller name: 'pd', 'smc', 'mpc', or the variants
    'smc-sat', 'smc-tanh' (boundary-layer switching) and 'mpc-plain' (estimator without the disturbance
    state).

    ``options`` are passed to the controller factory (e.g. ``switching='sat'`` for SMC,
    ``physics_dt=0.002`` for MPC when the physics step is not 1 ms).
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown controller {name!r}; choose from {', '.join(_REGISTRY)}")
    mod_name, factory, gains_fn, preset = _REGISTRY[name]
    mod = importlib.import_module(mod_name)
    return getattr(mod, factory)(**{**preset, **options}), getattr(mod, gains_fn)(dtype=dtype)


def controller_family(name: str) -> str:
    """'pd', 'smc' or 'mpc' for a registered name (variants included)."""
    return name.split("-")[0]


def with_load_estimate(gains, estimate):
    """Copy of ``gains`` with ``load_mass_estimate`` replaced (kg; may be batched)."""
    return gains._replace(load_mass_estimate=jnp.asarray(estimate, dtype=gains.load_mass_estimate.dtype))


def batch_params(base: Params, **overrides) -> Params:
    """Broadcast ``base`` to a batch: each override (e.g. ``load_mass=array(B)``) is a 1-D array of one
    common length B; every other leaf is repeated.  Returns Params whose leaves have a leading axis B."""
    sizes = {np.shape(v)[0] for v in overrides.values()}
    if len(sizes) != 1:
        raise ValueError(f"batched overrides must share one length, got {sorted(sizes)}")
    (b,) = sizes
    fields = {}
    for name, leaf in base._asdict().items():
        leaf = jnp.asarray(leaf)
        if name in overrides:
            fields[name] = jnp.asarray(overrides[name], leaf.dtype).reshape((b,) + leaf.shape)
        else:
            fields[name] = jnp.broadcast_to(leaf, (b,) + leaf.shape)
    unknown = set(overrides) - set(fields)
    if unknown:
        raise ValueError(f"unknown parameter(s) {sorted(unknown)}")
    return Params(**fields)


class BatchResult(NamedTuple):
    """``metrics``: dict of (B,) arrays; ``status``: (B,) int32; ``log``: Log with leading (B, n_log) or None."""

    metrics: dict
    status: Any
    log: Any


@functools.partial(jax.jit, static_argnames=("controller", "config", "eps", "keep_log", "batch_gains", "band_deg",
                                             "batch_schedule"))
def run_batch(
    params: Params,
    gains,
    mission: Mission,
    init_state: plant.State,
    controller,
    config: SimConfig,
    eps: Episodes,
    keep_log: bool = True,
    batch_gains: bool = False,
    band_deg: float = 0.2,
    load_schedule=None,
    batch_schedule: bool = False,
) -> BatchResult:
    """vmap of :func:`~quadload_jax.rollout.rollout` over a leading batch axis, metrics accumulated online.

    ``params`` and ``init_state`` carry the batch axis on every leaf; ``gains`` too if ``batch_gains``;
    ``load_schedule`` (optional :class:`~quadload_jax.rollout.LoadSchedule`) too if ``batch_schedule``.
    With ``keep_log=False`` memory does not grow with the number of time steps.
    """

    def one(p, g, s0, sched):
        res: RolloutResult = rollout(p, g, mission, s0, controller, config, episodes=eps, keep_log=keep_log,
                                     band_deg=band_deg, load_schedule=sched)
        return res.metrics, res.status, res.log

    axes = (0, 0 if batch_gains else None, 0, 0 if batch_schedule else None)
    metrics, status, log = jax.vmap(one, in_axes=axes)(params, gains, init_state, load_schedule)
    return BatchResult(metrics=metrics, status=status, log=log)


def hover_states(params_b: Params, mission: Mission, swing_angle=0.0) -> plant.State:
    """Batched initial states: hover at the mission's start, load ``swing_angle`` rad off vertical (x-z)."""
    return jax.vmap(lambda p: plant.hover_state(p, mission.start, swing_angle))(params_b)


def sweep_load_masses(
    load_masses,
    controller,
    gains,
    base_params: Params,
    mission: Mission,
    config: SimConfig = SimConfig(),
    estimate_load: bool = False,
    keep_log: bool = True,
    swing_angle: float = 0.0,
    band_deg: float = 0.2,
) -> BatchResult:
    """Run ``controller`` for every load mass in one jitted, vmapped scan.

    ``estimate_load=True`` gives each run's controller the true load mass as its estimate (the
    "load-mass estimate given" setting); otherwise the controller knows only m_q.
    """
    masses = jnp.asarray(load_masses, base_params.load_mass.dtype)
    params_b = batch_params(base_params, load_mass=masses)
    s0 = hover_states(params_b, mission, swing_angle)
    eps = episodes(mission, config.duration)
    if estimate_load:
        g_b = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, masses.shape + jnp.shape(x)), gains)
        g_b = with_load_estimate(g_b, masses)
        return run_batch(params_b, g_b, mission, s0, controller, config, eps, keep_log, True, band_deg)
    return run_batch(params_b, gains, mission, s0, controller, config, eps, keep_log, False, band_deg)


def slice_log(log, i: int):
    """Member ``i`` of a batched Log, as NumPy arrays."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x[i]), log)

