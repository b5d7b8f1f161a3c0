"""The runs of a scenario sweep (:mod:`quadload_jax.sweep.scenarios`): what it computes
(:class:`ScenarioSweep`), each member's scenario, and one chunk's batched call and result rows.

Every member is one closed loop of its own scenario (:mod:`quadload_jax.missions.load_handling`): its
mission, its start and, for ``release``, its release time, all batched in one jitted, vmapped
:func:`~quadload_jax.simulation.batch.batched_rollout` per chunk, each run reduced in the same call to its
scenario metrics, tracking error and status.  World frame z up, ground z = 0, SI units.
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model import plant as plant_mod
from ..simulation.batch import batched_rollout
from ..controllers.common import prepared_gains
from ..controllers.registry import controller_family, controller_options, get_controller
from ..controllers.gains_io import dict_to_gains
from ..missions.square import mission_duration
from ..model.cable import DEFAULT_STIFFNESS
from ..model.params import make_params
from ..presets import PlantPreset, environment_of, model_of, params_kwargs, state_latency
from ..simulation.records import Conditions
from ..simulation.rollout import SimConfig, log_every_steps
from ..missions.load_handling import SCENARIO_METRICS, Scenario, scenario_metrics, scenario_setup
from .spec import plant_from_json, plant_to_json

#: The swept parameter of each scenario (its option name and its results column).
SCENARIO_AXIS = {"pickup": ("rate", "climb_rate_m_s"), "setdown": ("rate", "climb_rate_m_s"),
                 "release": ("time", "release_time_s")}

#: results.csv columns of a scenario sweep.
SCENARIO_COLUMNS = (("controller", "member_id", "scenario", "plant", "cable", "load_mass_kg", "cable_length_m",
                     "climb_rate_m_s", "height_m", "release_time_s", "seed") + SCENARIO_METRICS
                    + ("tension_ratio", "e_max_m", "e_max_z_m", "status", "status_text"))


class ScenarioSweep(NamedTuple):
    """What a scenario sweep computes (plain data, stored as JSON).

    Attributes:
      scenario: ``'pickup'``, ``'setdown'`` or ``'release'``.  options: the scenario's other options
        (rate m/s, height m; or time s), the defaults of the swept axis.
      controllers: names.  masses: load masses, kg.  values: the swept scenario parameter (climb rates
        m/s, or release times s).  cable_lengths: m.  seeds: noise/turbulence seeds.
      plant: the :class:`~quadload_jax.presets.PlantPreset` (its cable hybrid or elastic; the ground is
        on).  dt: physics step, s.  log_dt: sample interval of the in-call log the metrics read, s.
      x64: float64.  gains: {controller family: gains fields} from gains files, or None.
    """

    scenario: str
    options: dict
    controllers: tuple
    masses: tuple
    values: tuple
    cable_lengths: tuple
    seeds: tuple
    plant: PlantPreset
    dt: float = 1e-3
    log_dt: float = 0.01
    x64: bool = False
    gains: dict | None = None

    def members(self) -> list:
        """(load mass, swept value, cable length, seed) of every member, in member-id order."""
        return list(itertools.product(self.masses, self.values, self.cable_lengths, self.seeds))

    def to_json(self) -> dict:
        d = self._asdict()
        d["plant"] = plant_to_json(self.plant)
        for k in ("controllers", "masses", "values", "cable_lengths", "seeds"):
            d[k] = list(d[k])
        return d

    @staticmethod
    def from_json(d: dict) -> "ScenarioSweep":
        d = dict(d)
        d["plant"] = plant_from_json(d["plant"])
        for k in ("controllers", "masses", "values", "cable_lengths", "seeds"):
            d[k] = tuple(d[k])
        return ScenarioSweep(**d)


def member_scenario(sweep: ScenarioSweep, value: float) -> Scenario:
    """The member's :class:`~quadload_jax.missions.load_handling.Scenario`: the sweep's options with the swept one set."""
    key, _ = SCENARIO_AXIS[sweep.scenario]
    return Scenario(sweep.scenario, {**sweep.options, key: float(value)})


def run_duration(sweep: ScenarioSweep) -> float:
    """One duration for every member (the longest member's mission; shorter ones hover at the end), s."""
    base = make_params(0.1, dtype=jnp.float64 if sweep.x64 else jnp.float32)
    longest = 0.0
    for v in sweep.values:
        for length in sweep.cable_lengths:
            mis, _, _, _ = scenario_setup(member_scenario(sweep, v), base._replace(cable_length=jnp.asarray(length)))
            longest = max(longest, mission_duration(mis))
    return longest


@functools.partial(jax.jit, static_argnames=("controller", "config", "batch_release"))
def _scenario_batch(params_b, gains, mission_b, s0_b, c0_b, release_b, environment, keys, cable_params, *,
                    controller, config: SimConfig, batch_release: bool):
    """Rollouts of a chunk and their scenario metrics, tracking error and status (all (B,))."""
    conditions = Conditions(environment=environment, key=keys, cable_params=cable_params, release_time=release_b,
                            init_cable=c0_b)
    res = batched_rollout(params_b, gains, mission_b, s0_b, controller, config, conditions,
                          batched=("mission", "key") + (("release_time",) if batch_release else ()))

    def reduce(log, release):
        err = log.ref_pos - log.quad_pos
        return {**scenario_metrics(log, release_time=release), "e_max_m": jnp.max(jnp.sqrt(jnp.sum(err**2, -1))),
                "e_max_z_m": jnp.max(jnp.abs(err[:, 2]))}

    return {**jax.vmap(reduce)(res.log, release_b), "status": res.status}


def _stack(trees):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)


def controller_setup(sweep: ScenarioSweep, controller: str):
    """``(Controller, gains, SimConfig)`` of one controller of the sweep.  Build it once per sweep: the
    Controller is a static argument of the jitted call, and a rebuilt one may compile again."""
    dtype = jnp.float64 if sweep.x64 else jnp.float32
    opts = controller_options(controller, physics_dt=sweep.dt,
                              measurement_noise=(sweep.plant.noise["pos_std"], sweep.plant.noise["euler_std"]),
                              latency=state_latency(sweep.plant))
    ctrl, gains = get_controller(controller, dtype=dtype, **opts)
    fields = (sweep.gains or {}).get(controller_family(controller))
    if fields:
        gains = dict_to_gains(controller_family(controller), fields, dtype=dtype)
    gains = prepared_gains(ctrl, gains)
    model = model_of(sweep.plant, ctrl.control_every * sweep.dt)._replace(ground=True)
    config = SimConfig(dt=sweep.dt, duration=run_duration(sweep),
                       log_every=log_every_steps(sweep.dt, ctrl.control_every, log_interval=sweep.log_dt), model=model)
    return ctrl, gains, config


def run_chunk(sweep: ScenarioSweep, controller: str, members, first_id: int, batch_shape: int,
              setup=None) -> list:
    """The result rows (dicts of :data:`SCENARIO_COLUMNS`) of ``members`` (from :meth:`ScenarioSweep.members`),
    padded to ``batch_shape`` by repeating the last member (one compiled shape for every chunk).  ``setup``:
    :func:`controller_setup` of ``controller`` (None: built here)."""
    dtype = jnp.float64 if sweep.x64 else jnp.float32
    ctrl, gains, config = setup if setup is not None else controller_setup(sweep, controller)
    padded = list(members) + [members[-1]] * (batch_shape - len(members))
    kw = params_kwargs(sweep.plant)
    stiffness = DEFAULT_STIFFNESS if sweep.plant.cable == "elastic" else None  # (the run's cable_params: None)
    setups, params = [], []
    for mass, value, length, _ in padded:
        p = make_params(mass, cable_length=length, dtype=dtype, **kw)
        params.append(p)
        setups.append(scenario_setup(member_scenario(sweep, value), p, dtype, stiffness))
    release = sweep.scenario == "release"
    release_b = jnp.asarray([s[3] for s in setups], dtype) if release else None
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray([m[3] for m in padded], jnp.int32))
    out = _scenario_batch(_stack(params), gains, _stack([s[0] for s in setups]), _stack([s[1] for s in setups]),
                          _stack([s[2] for s in setups]), release_b, environment_of(sweep.plant, dtype), keys, None,
                          controller=ctrl, config=config, batch_release=release)
    out = {k: np.asarray(v) for k, v in out.items()}
    g = float(params[0].gravity)
    rows = []
    for i, (mass, value, length, seed) in enumerate(members):
        status = int(out["status"][i])
        row = {"controller": controller, "member_id": first_id + i, "scenario": sweep.scenario,
               "plant": sweep.plant.name, "cable": sweep.plant.cable, "load_mass_kg": float(mass),
               "cable_length_m": float(length), "climb_rate_m_s": math.nan, "height_m": math.nan,
               "release_time_s": math.nan, "seed": int(seed)}
        if sweep.scenario == "release":
            row["release_time_s"] = float(value)
        else:
            row["climb_rate_m_s"] = float(value)
            row["height_m"] = float(sweep.options["height"])
        row.update({k: float(out[k][i]) for k in SCENARIO_METRICS + ("e_max_m", "e_max_z_m")})
        row["tension_ratio"] = row["peak_tension_n"] / (float(mass) * g)
        row["status"] = status
        row["status_text"] = plant_mod.describe_status(status)
        rows.append(row)
    return rows
