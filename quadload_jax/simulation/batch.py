"""Batches of closed loops: the rollout vmapped over a leading batch axis of plant parameters (load masses,
cable lengths, thrust limits) and, optionally, of gains, missions and load schedules.

:func:`batched_rollout` is the one vmap of :func:`~quadload_jax.simulation.rollout.rollout` (unjitted, so a tuner can
differentiate through it inside its own jitted step); :func:`run_batch` is it jitted, the entry point of
sweeps and the critical-mass search.  Static options are keyword-only.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model import plant
from ..controllers.registry import with_load_estimate
from .metrics import Episodes, episodes as mission_episodes
from ..missions.square import Mission
from ..missions.library import start_point, start_yaw
from ..model.params import Params
from .rollout import SimConfig, rollout

#: The name of the batch axis of :func:`batched_rollout`'s vmap (the hybrid cable counts its members' events
#: over it, :func:`quadload_jax.model.integrators.batch_cond`).
BATCH_AXIS = "batch"


#: Params leaves that are (3,) vectors per run (the others are scalars).
_VECTOR_PARAMS = ("inertia", "vehicle_drag")


def params_axes(params: Params) -> Params:
    """The ``vmap`` in_axes of a batch's parameters: 0 for a leaf with a leading batch axis, None for a leaf
    shared by the batch (a run's own shape: () or (3,), as :func:`batch_params` with ``share=True`` leaves
    the leaves it does not override)."""
    return Params(*[0 if jnp.ndim(v) > (1 if f in _VECTOR_PARAMS else 0) else None
                    for f, v in zip(Params._fields, params)])


def batch_params(base: Params, *, share: bool = False, **overrides) -> Params:
    """Broadcast ``base`` to a batch: each override (e.g. ``load_mass=array(B)``) is a 1-D array of one
    common length B; every other leaf is repeated (``share=True``: left as it is, shared by the batch --
    the rollout then computes with one value instead of B copies).  Returns Params whose overridden (and,
    without ``share``, every) leaves have a leading axis B."""
    sizes = {np.shape(v)[0] for v in overrides.values()}
    if len(sizes) != 1:
        raise ValueError(f"batched overrides must share one length, got {sorted(sizes)}")
    (b,) = sizes
    unknown = set(overrides) - set(base._fields)
    if unknown:
        raise ValueError(f"unknown parameter(s) {sorted(unknown)}")
    fields = {}
    for name, leaf in base._asdict().items():
        leaf = jnp.asarray(leaf)
        if name in overrides:
            fields[name] = jnp.asarray(overrides[name], leaf.dtype).reshape((b,) + leaf.shape)
        elif share:
            fields[name] = leaf
        else:
            fields[name] = jnp.broadcast_to(leaf, (b,) + leaf.shape)
    return Params(**fields)


def broadcast_tree(tree, size: int):
    """Every leaf of ``tree`` repeated along a new leading axis of length ``size``."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (size,) + jnp.shape(x)), tree)


def hover_states(params_b: Params, mission: Mission, swing_angle=0.0, *, batch_mission: bool = False) -> plant.State:
    """Batched initial states: hover at the mission's start, heading its initial yaw, load ``swing_angle``
    rad off vertical (x-z).
    ``mission`` is shared, or batched along the leading axis with ``batch_mission``."""
    return jax.vmap(lambda p, m: plant.hover_state(p, start_point(m), swing_angle, yaw=start_yaw(m)),
                    in_axes=(params_axes(params_b), 0 if batch_mission else None))(params_b, mission)


class BatchResult(NamedTuple):
    """Outcome of a batch (leading axis B on every leaf).

    Attributes:
      metrics: dict of (B,) arrays (None without episodes).  status: (B,) int32 bitmask.
      log: :class:`~quadload_jax.simulation.rollout.Log` with leading (B, n_log), or None (``keep_log=False``).
    """

    metrics: Any
    status: Any
    log: Any


def batched_rollout(
    params: Params,
    gains,
    mission: Mission,
    init_state: plant.State,
    controller,
    config: SimConfig,
    *,
    episodes: Episodes | None = None,
    keep_log: bool = True,
    band_deg: float = 0.2,
    load_schedule=None,
    batch_gains: bool = False,
    batch_mission: bool = False,
    batch_schedule: bool = False,
    environment=None,
    key=None,
    batch_environment: bool = False,
    batch_key: bool = False,
    cable_params=None,
    init_cable=None,
    release_time=None,
    batch_release: bool = False,
) -> BatchResult:
    """vmap of :func:`~quadload_jax.simulation.rollout.rollout` over a leading batch axis (pure, unjitted).

    ``init_state`` carries the batch axis on every leaf, ``params`` on every leaf or on some (the others
    shared: :func:`params_axes`); ``gains``, ``mission``,
    ``load_schedule``, ``environment`` (:class:`~quadload_jax.model.environment.Environment`) and ``key`` (random
    keys, (B, 2) batched) too when ``batch_gains``, ``batch_mission``, ``batch_schedule``,
    ``batch_environment``, ``batch_key`` (else they are shared).  With a hybrid or elastic cable
    (``config.model.cable``) ``init_cable`` (a :class:`~quadload_jax.model.cable.CableState`, or None: taut)
    carries the batch axis like ``init_state``; ``cable_params`` is shared, ``release_time`` (s) too unless
    ``batch_release`` (then a (B,) array: one release time per member; ``inf``: never released).
    With ``episodes`` the metrics are accumulated online; with ``keep_log=False`` memory does not grow with
    the number of time steps.
    """

    def one(p, g, m, s0, sched, env, k, c0, rel):
        res = rollout(p, g, m, s0, controller, config, episodes=episodes, keep_log=keep_log, band_deg=band_deg,
                      load_schedule=sched, environment=env, key=k, cable_params=cable_params, init_cable=c0,
                      release_time=rel, batch_axis=BATCH_AXIS)
        return BatchResult(res.metrics, res.status, res.log)

    ax = lambda flag: 0 if flag else None  # noqa: E731
    axes = (params_axes(params), ax(batch_gains), ax(batch_mission), 0, ax(batch_schedule), ax(batch_environment),
            ax(batch_key), 0,
            ax(batch_release))
    return jax.vmap(one, in_axes=axes, axis_name=BATCH_AXIS)(params, gains, mission, init_state, load_schedule,
                                                             environment, key, init_cable, release_time)


#: :func:`batched_rollout` jitted (``controller``, ``config`` and the keyword options static).
run_batch = jax.jit(batched_rollout, static_argnames=(
    "controller", "config", "episodes", "keep_log", "band_deg", "batch_gains", "batch_mission", "batch_schedule",
    "batch_environment", "batch_key", "batch_release"))


def sweep_load_masses(
    load_masses,
    controller,
    gains,
    base_params: Params,
    mission: Mission,
    config: SimConfig = SimConfig(),
    *,
    estimate_load: bool = False,
    keep_log: bool = True,
    swing_angle: float = 0.0,
    band_deg: float = 0.2,
) -> BatchResult:
    """Run ``controller`` for every load mass in one jitted, vmapped scan, metrics included.

    ``estimate_load=True`` gives each run's controller the true load mass as its estimate (the
    "load-mass estimate given" setting); otherwise the controller knows what ``gains`` says (only m_q by
    default).  The other parameters are one value for the batch (``batch_params(share=True)``).
    """
    masses = jnp.asarray(load_masses, base_params.load_mass.dtype)
    # only the load mass batched, as the sweep builds them: with every leaf batched the MPC's init would
    # decompose per-member QP Hessians (docs/performance.md, "The MPC")
    params_b = batch_params(base_params, share=True, load_mass=masses)
    s0 = hover_states(params_b, mission, swing_angle)
    if estimate_load:
        gains = with_load_estimate(broadcast_tree(gains, masses.shape[0]), masses)
    return run_batch(params_b, gains, mission, s0, controller, config, episodes=mission_episodes(mission, config.duration), keep_log=keep_log,
                     band_deg=band_deg, batch_gains=estimate_load)


def slice_log(log, i: int):
    """Member ``i`` of a batched Log, as NumPy arrays."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x[i]), log)
