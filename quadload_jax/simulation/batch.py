"""Batches of closed loops: the rollout vmapped over a leading batch axis of plant parameters (load masses,
cable lengths, thrust limits) and, optionally, of gains, missions and load schedules.

:func:`batched_rollout` is the one vmap of :func:`~quadload_jax.simulation.rollout.rollout` (unjitted, so a tuner can
differentiate through it inside its own jitted step); :func:`run_batch` is it jitted, the entry point of
sweeps and the critical-mass search.  The run's conditions and outputs are the records of
:mod:`quadload_jax.simulation.records`; ``batched`` (a tuple, static) names the inputs with a batch axis.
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
from .records import Conditions, Output, loop_records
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


#: The inputs besides ``params`` and ``init_state`` that :func:`batched_rollout` can batch (``batched``): its
#: arguments, and the fields of :class:`~quadload_jax.simulation.records.Conditions` that take a batch axis.
BATCHABLE = ("gains", "mission", "load_schedule", "environment", "key", "release_time")
#: The single flags that name them one by one (``batch_gains=True`` is ``batched=("gains",)``).
BATCH_FLAGS = {"batch_gains": "gains", "batch_mission": "mission", "batch_schedule": "load_schedule",
               "batch_environment": "environment", "batch_key": "key", "batch_release": "release_time"}


def batched_rollout(params: Params, gains, mission: Mission, init_state: plant.State, controller, config: SimConfig,
                    conditions: Conditions | None = None, output: Output | None = None, *, batched=(),
                    **options) -> BatchResult:
    """vmap of :func:`~quadload_jax.simulation.rollout.rollout` over a leading batch axis (pure, unjitted).

    ``init_state`` carries the batch axis on every leaf, ``params`` on every leaf or on some (the others
    shared: :func:`params_axes`); ``batched`` names the other inputs that carry it (of :data:`BATCHABLE`:
    ``gains``, ``mission`` and the :class:`~quadload_jax.simulation.records.Conditions` fields
    ``load_schedule``, ``environment``, ``key`` ((B, 2) keys) and ``release_time`` ((B,) s, ``inf``: never
    released)); the rest are shared.  With a hybrid or elastic cable (``config.model.cable``)
    ``conditions.init_cable`` (a :class:`~quadload_jax.model.cable.CableState`, or None: taut) carries the
    batch axis like ``init_state``; ``cable_params`` and ``init_rotor_speeds`` are shared.  With
    ``output.episodes`` the metrics are accumulated online; with ``keep_log=False`` memory does not grow
    with the number of time steps.  ``**options``: any field of ``Conditions`` or ``Output`` by its name, or a
    flag of :data:`BATCH_FLAGS` (True adds its input to ``batched``).
    """
    batched = set(batched) | {BATCH_FLAGS[f] for f in BATCH_FLAGS if options.pop(f, False)}
    if batched - set(BATCHABLE):
        raise ValueError(f"batched names inputs of {BATCHABLE}, got {sorted(batched - set(BATCHABLE))}")
    cond, out = loop_records(conditions, output, options)

    def one(p, g, m, s0, c):
        res = rollout(p, g, m, s0, controller, config, c, out, batch_axis=BATCH_AXIS)
        return BatchResult(res.metrics, res.status, res.log)

    ax = lambda name: 0 if name in batched else None  # noqa: E731
    cond_axes = Conditions(*(ax(f) for f in Conditions._fields))._replace(cable_params=None, init_cable=0,
                                                                         init_rotor_speeds=None)
    axes = (params_axes(params), ax("gains"), ax("mission"), 0, cond_axes)
    return jax.vmap(one, in_axes=axes, axis_name=BATCH_AXIS)(params, gains, mission, init_state, cond)


#: :func:`batched_rollout` jitted (``controller``, ``config``, ``output``, ``batched`` and the option flags static).
run_batch = jax.jit(batched_rollout, static_argnames=(
    "controller", "config", "output", "batched", "episodes", "keep_log", "band_deg", *BATCH_FLAGS))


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
    output = Output(mission_episodes(mission, config.duration), keep_log, band_deg)
    return run_batch(params_b, gains, mission, s0, controller, config, output=output,
                     batched=("gains",) if estimate_load else ())


def slice_log(log, i: int):
    """Member ``i`` of a batched Log, as NumPy arrays."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x[i]), log)
