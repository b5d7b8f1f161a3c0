"""The mission the critical-mass search flies, when a closed loop *meets* it, and the batched evaluation of
(thrust limit, acceleration, load mass) cells.

The mission is the first edge of the paper's square (+x, 2.5 s accelerating, 10 s cruising, 2.5 s braking),
its profile scaled to a peak acceleration a (edge length 31.25 a m, timing unchanged), then a hover.  Every
cell is one member of one jitted, vmapped :func:`~quadload_jax.simulation.batch.batched_rollout` (plant parameters
and missions batched); each run is reduced in the same call to a few scalars and two pass flags
(:class:`~quadload_jax.critical_mass.criterion.Criterion`, :func:`~quadload_jax.critical_mass.criterion.run_summary`,
each cell's thrust limit 4 b w_max^2 beside its log).

The plant is a :class:`~quadload_jax.presets.PlantPreset` (default the paper's ideal one): its static
:class:`~quadload_jax.simulation.rollout.PlantModel` goes into the SimConfig, its parameters into every cell's
:class:`~quadload_jax.model.params.Params`, its :class:`~quadload_jax.model.environment.Environment` is shared by every
cell, and so is the random key ``jax.random.PRNGKey(seed)``: every cell of a search sees the same noise
sequence (common random numbers), so pass/fail differences between cells come from the cells, not the draws.
An optional settle hover (``settle_time`` s at the start, :func:`~quadload_jax.missions.square.square_mission`)
shifts the edge and every window of the criterion with it.

Any mission of the library instead (``quadload critical-mass --mission SPEC``; :class:`SurfaceMission`):
each cell flies its copy scaled (:func:`~quadload_jax.missions.library.scale_mission`, timing unchanged) to the
cell's peak reference acceleration, and the criterion is judged relative to the scaled mission's extent
and against its end point (:func:`~quadload_jax.critical_mass.criterion.run_summary`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..simulation.batch import batch_params, batched_rollout, hover_states
from ..missions.square import SQUARE_DIRECTIONS, Mission, square_mission
from ..missions.library import peak_acceleration, reference_samples, scale_mission, total_duration
from ..model.params import Params, make_params, rotor_speed_for_thrust
from ..presets import PlantPreset, environment_of, model_of, params_kwargs, preset
from ..simulation.records import Conditions
from ..simulation.rollout import PlantModel, SimConfig, log_every_steps
from .criterion import Criterion, run_summary

#: Edge length per unit peak acceleration with the paper's timing: accel_time (accel_time + cruise), s^2.
_EDGE_PER_ACCEL = 2.5 * (2.5 + 10.0)


#: Directions of the one-edge mission: ``'x'`` (+x, the paper's first edge), ``'down'`` (a descent: the
#: reference accelerates downward, then brakes upward) and ``'up'`` (a climb), world frame z up.
DIRECTIONS = {"x": SQUARE_DIRECTIONS[0], "down": (0.0, 0.0, -1.0), "up": (0.0, 0.0, 1.0)}
#: Height the one-edge mission ends at (and starts at, except a descent, which starts its edge higher), m.
BASE_HEIGHT = 1.5


def scaled_mission(accel, hold_time: float = 10.0, dtype=None, settle_time: float = 0.0,
                   direction: str = "x") -> Mission:
    """The Fig. 12 one-edge mission (+x, 2.5 s accel, 10 s cruise, 2.5 s brake, then ``hold_time`` s of
    hover) with its profile scaled to peak acceleration ``accel`` m/s^2: edge length 31.25 a m (1.0 m at
    the paper's 0.032 m/s^2), timing unchanged, so arrival windows are the same in every cell.
    ``settle_time``: s of hover at the start before the edge (0: none).  ``direction``: a key of
    :data:`DIRECTIONS` (a descent starts 31.25 a m above :data:`BASE_HEIGHT` and ends there)."""
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {', '.join(DIRECTIONS)}, got {direction!r}")
    edge = float(accel) * _EDGE_PER_ACCEL
    extra = {} if direction == "x" else {
        "start": (0.0, 0.0, BASE_HEIGHT + (edge if direction == "down" else 0.0))}
    return square_mission(edge_length=edge, accel_time=2.5, cruise_time=10.0, hover_time=hold_time,
                          directions=(DIRECTIONS[direction],), dtype=dtype, settle_time=settle_time, **extra)


class SurfaceMission(NamedTuple):
    """A library mission the surfaces fly scaled (:func:`surface_mission`), with what the search needs of
    it once.

    Attributes:
      mission: the unscaled mission (:mod:`quadload_jax.missions`; the square's
        :class:`~quadload_jax.missions.square.Mission` too), settle hover included.  spec: its spec text (CSV column
        ``mission``).  peak_accel: its peak reference acceleration, m/s^2
        (:func:`~quadload_jax.missions.library.peak_acceleration`): a cell at acceleration a flies it scaled by
        a / peak_accel.  vertical: its altitude reference moves (by more than 1 mm per m of its extent):
        judged in 3-D, as a climb (:func:`run_summary`).  acc: (n, 3) its reference acceleration at n
        instants, m/s^2 (the thrust bound of :func:`~quadload_jax.critical_mass.surface.simulated_surface`).
    """

    mission: object
    spec: str
    peak_accel: float
    vertical: bool
    acc: np.ndarray


def surface_mission(mission, spec: str = "") -> SurfaceMission:
    """:class:`SurfaceMission` of ``mission`` (its reference sampled once).  ValueError for a mission
    whose reference does not accelerate."""
    if isinstance(mission, SurfaceMission):
        return mission
    _, pos, acc = reference_samples(mission)
    peak = peak_acceleration(mission)
    if not (np.isfinite(peak) and peak > 0):
        raise ValueError("the mission's reference does not accelerate: nothing to scale")
    off = pos - pos[0]
    extent = float(np.max(np.linalg.norm(off, axis=1)))
    vertical = bool(np.max(np.abs(off[:, 2])) > 1e-3 * extent)
    return SurfaceMission(mission, str(spec), peak, vertical, acc)


def plant_of(plant: PlantPreset | None) -> PlantPreset:
    """``plant``, or the paper's preset for None."""
    return preset("paper") if plant is None else plant


def plant_inputs(plant: PlantPreset | None, controller, dt: float, dtype=None, seed: int = 0):
    """What a rollout of ``controller`` (period ``controller.control_every * dt`` s) needs of a plant
    preset (None: the paper's): ``(PlantModel, make_params keywords, Environment, key)``, the key
    ``jax.random.PRNGKey(seed)``.  ValueError when the preset's latency is not a whole number of periods."""
    p = plant_of(plant)
    return (model_of(p, controller.control_every * dt), params_kwargs(p), environment_of(p, dtype),
            jax.random.PRNGKey(int(seed)))


@functools.partial(jax.jit, static_argnames=("controller", "config", "crit", "vertical", "library"))
def _evaluate_batch(params_b: Params, gains, mission_b: Mission, environment, key, *, controller,
                    config: SimConfig, crit: Criterion, vertical: bool = False, library: bool = False) -> dict:
    """Hover start, rollout and :func:`run_summary` of every member (params and mission batched; the
    environment and the key shared)."""
    init = hover_states(params_b, mission_b, batch_mission=True)
    res = batched_rollout(params_b, gains, mission_b, init, controller, config,
                          Conditions(environment=environment, key=key), batched=("mission",))
    dt_log = config.dt * config.log_every
    b = res.status.shape[0]
    u1_max = jnp.broadcast_to(4.0 * params_b.thrust_coeff * params_b.rotor_speed_max**2, (b,))
    gravity = jnp.broadcast_to(params_b.gravity, (b,))
    return jax.vmap(lambda log, status, m, u, g: run_summary(log, status, m, dt_log, crit, vertical, library, u, g))(
        res.log, res.status, mission_b, u1_max, gravity)


def cells_params(base: Params, thrusts, masses) -> Params:
    """``base`` batched over (total thrust limit N, load mass kg) pairs of equal length: the rotor speed
    limit sqrt(U1_max / 4b) (``inf`` thrust: no limit) and the load mass set per member."""
    w = rotor_speed_for_thrust(np.asarray(thrusts, float).ravel(), float(base.thrust_coeff))
    return batch_params(base, rotor_speed_max=w, load_mass=np.asarray(masses, float))


def cells_missions(accels, hold_time: float, dtype=None, settle_time: float = 0.0, direction: str = "x",
                   mission: SurfaceMission | None = None):
    """:func:`scaled_mission` for every peak acceleration of ``accels`` (m/s^2), stacked (leading axis); with
    ``mission``, its mission scaled by a / its peak acceleration for every a (``hold_time``, ``settle_time``,
    ``direction`` unused: the mission's own)."""
    accels = np.asarray(accels, float)
    uniq, inverse = np.unique(accels, return_inverse=True)
    if mission is not None:
        scales = jnp.asarray(uniq / mission.peak_accel, jnp.asarray(mission.mission.settle_time).dtype)
        stacked = jax.vmap(lambda k: scale_mission(mission.mission, k))(scales)
    else:
        stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[
            scaled_mission(a, hold_time, dtype, settle_time, direction) for a in uniq])
    return jax.tree_util.tree_map(lambda x: x[inverse.ravel()], stacked)


def surface_config(hold_time: float, controller, dt: float = 1e-3, log_dt: float = 0.05,
                   model: PlantModel = PlantModel(), settle_time: float = 0.0) -> SimConfig:
    """SimConfig for the one-edge mission: ``settle_time`` + 15 s edge + ``hold_time``, logged about every
    ``log_dt`` s, the plant ``model`` (default the paper's ideal one)."""
    return SimConfig(dt=dt, duration=15.0 + float(hold_time) + float(settle_time),
                     log_every=log_every_steps(dt, controller.control_every, log_interval=log_dt), model=model)


def mission_config(mission, controller, dt: float = 1e-3, log_dt: float = 0.05,
                   model: PlantModel = PlantModel()) -> SimConfig:
    """SimConfig for a library mission (its :func:`~quadload_jax.missions.library.total_duration`, hovers
    included), logged about every ``log_dt`` s, the plant ``model``."""
    return SimConfig(dt=dt, duration=total_duration(mission),
                     log_every=log_every_steps(dt, controller.control_every, log_interval=log_dt), model=model)


def evaluate_cells(controller, gains, thrusts, accels, masses, *, base_params: Params | None = None,
                   hold_time: float = 10.0, config: SimConfig | None = None, crit: Criterion = Criterion(),
                   dtype=None, plant: PlantPreset | None = None, seed: int = 0, settle_time: float = 0.0,
                   direction: str = "x", mission=None) -> dict:
    """Run the one-edge mission for every (thrust N, accel m/s^2, load mass kg) triple (1-D arrays of
    one length B) in one jitted, vmapped call; returns the dict of (B,) NumPy arrays of
    :func:`~quadload_jax.critical_mass.criterion.run_summary` (``pass`` for the default criterion: the
    motion flown with the thrust off its limit and the altitude held; ``pass_xy`` the path only; beside them
    ``accel_ratio``, ``pinned_share``, ``offset_z_m``, ``e_net_m``), each cell judged against its own
    thrust limit U1_max (4 b w_max^2, N).

    ``plant``: the preset (None: the paper's); its parameters go into the default ``base_params`` and its
    model into the default ``config`` (a given ``config`` keeps its own model).  ``seed``: of the shared
    key.  ``settle_time``: hover before the edge, s (the default ``config`` lasts that much longer).
    ``direction``: of the edge (:data:`DIRECTIONS`; a climb or descent is judged in 3-D, :func:`run_summary`).
    ``mission``: fly this library mission (or :class:`SurfaceMission`) scaled to each cell's acceleration
    instead of the one edge (``hold_time``, ``settle_time`` and ``direction`` unused; the default ``config``
    lasts the mission)."""
    dtype = dtype or jnp.result_type(float)
    model, kw, env, key = plant_inputs(plant, controller, 1e-3 if config is None else config.dt, dtype, seed)
    base = base_params if base_params is not None else make_params(0.1, dtype=dtype, **kw)
    sm = None if mission is None else surface_mission(mission)
    if sm is None:
        cfg = config or surface_config(hold_time, controller, model=model, settle_time=settle_time)
    else:
        cfg = config or mission_config(sm.mission, controller, model=model)
    thrusts, accels, masses = (np.asarray(x, float).ravel() for x in (thrusts, accels, masses))
    if not (thrusts.shape == accels.shape == masses.shape):
        raise ValueError("thrusts, accels and masses must have one common length")
    if np.any(masses <= 0) or np.any(thrusts <= 0) or np.any(accels <= 0):
        raise ValueError("thrusts, accelerations and masses must be positive")
    out = _evaluate_batch(cells_params(base, thrusts, masses), gains,
                          cells_missions(accels, hold_time, dtype, settle_time, direction, sm), env, key,
                          controller=controller, config=cfg, crit=crit,
                          vertical=direction != "x" if sm is None else sm.vertical, library=sm is not None)
    return {k: np.asarray(v) for k, v in out.items()}
