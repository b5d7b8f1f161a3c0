"""Scenario sweeps: pickup, set-down and release (:mod:`quadload_jax.scenarios`) over load mass x scenario
parameter (climb rate, or release time) x cable length x seed, batched, chunked and resumable.

Every member is one closed loop of its own scenario: its mission (the vertical profile, or the square),
its start (the load resting on the ground below the vehicle, slack; or hanging taut) and, for ``release``,
its release time, all batched in one jitted, vmapped :func:`~quadload_jax.batch.batched_rollout` per chunk.
Each run is reduced in the same call to :func:`~quadload_jax.scenarios.scenario_metrics` (peak tension,
peak jerk impulse, lift-off, touchdown, peak swing, slack share, load height), the tracking error and the
status; the logged series are not kept.  World frame z up, ground z = 0, SI units.

The folder: ``scenario_spec.json`` (what is computed), ``chunks/<controller>-<k>.csv`` written atomically
as each chunk finishes, and ``results.csv`` (:data:`SCENARIO_COLUMNS`, one row per controller x member) when
all are done.  An interrupted sweep resumes from the chunks on disk (``resume=True``) and loses nothing
that had finished.
"""

from __future__ import annotations

import csv
import functools
import io
import itertools
import json
import math
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import plant as plant_mod
from ..batch import batched_rollout
from ..controllers.common import prepared_gains
from ..controllers.registry import controller_family, controller_options, get_controller
from ..gains_io import dict_to_gains
from ..io import atomic_write, csv_text, read_csv
from ..mission import mission_duration
from ..params import make_params
from ..presets import PlantPreset, environment_of, model_of, params_kwargs
from ..rollout import SimConfig, log_every_steps
from ..scenarios import SCENARIO_METRICS, Scenario, scenario_metrics, scenario_setup
from .spec import plant_from_json, plant_to_json
from .store import SweepError

#: The swept parameter of each scenario (its option name and its results column).
SCENARIO_AXIS = {"pickup": ("rate", "climb_rate_m_s"), "setdown": ("rate", "climb_rate_m_s"),
                 "release": ("time", "release_time_s")}

#: results.csv columns of a scenario sweep.
SCENARIO_COLUMNS = (("controller", "member_id", "scenario", "plant", "cable", "load_mass_kg", "cable_length_m",
                     "climb_rate_m_s", "height_m", "release_time_s", "seed") + SCENARIO_METRICS
                    + ("tension_ratio", "e_max_m", "e_max_z_m", "status", "status_text"))

SPEC_FILE = "scenario_spec.json"
FLOAT_FORMAT = ".9g"  # float32's every digit (float64 sweeps keep 17)
RESULTS = "results.csv"
CHUNKS = "chunks"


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
    """The member's :class:`~quadload_jax.scenarios.Scenario`: the sweep's options with the swept one set."""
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
    res = batched_rollout(params_b, gains, mission_b, s0_b, controller, config, keep_log=True, batch_mission=True,
                          environment=environment, key=keys, batch_key=True, cable_params=cable_params,
                          init_cable=c0_b, release_time=release_b, batch_release=batch_release)

    def reduce(log):
        err = log.ref_pos - log.quad_pos
        return {**scenario_metrics(log), "e_max_m": jnp.max(jnp.sqrt(jnp.sum(err**2, -1))),
                "e_max_z_m": jnp.max(jnp.abs(err[:, 2]))}

    return {**jax.vmap(reduce)(res.log), "status": res.status}


def _stack(trees):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)


def controller_setup(sweep: ScenarioSweep, controller: str):
    """``(Controller, gains, SimConfig)`` of one controller of the sweep.  Build it once per sweep: the
    Controller is a static argument of the jitted call, and a rebuilt one may compile again."""
    dtype = jnp.float64 if sweep.x64 else jnp.float32
    opts = controller_options(controller, physics_dt=sweep.dt,
                              measurement_noise=(sweep.plant.noise["pos_std"], sweep.plant.noise["euler_std"]))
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
    setups, params = [], []
    for mass, value, length, _ in padded:
        p = make_params(mass, cable_length=length, dtype=dtype, **kw)
        params.append(p)
        setups.append(scenario_setup(member_scenario(sweep, value), p, dtype))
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


_TEXT = ("controller", "scenario", "plant", "cable", "status_text")
_INT = ("member_id", "seed", "status")


def _typed(row: dict) -> dict:
    """A chunk file's row (strings) as the values :func:`run_chunk` made."""
    return {k: v if k in _TEXT else int(v) if k in _INT else float(v) for k, v in row.items()}


def chunk_file(out_dir: str, controller: str, k: int) -> str:
    return os.path.join(out_dir, CHUNKS, f"{controller}-{k:05d}.csv")


def run_scenario_sweep(sweep: ScenarioSweep, out_dir: str, *, chunk_size: int = 256, resume: bool = False,
                       restart: bool = False, progress: bool = True) -> list:
    """Run (or resume) ``sweep`` into ``out_dir``: one batched call per chunk of at most ``chunk_size``
    members and controller, each chunk's rows written as it finishes; returns every row (and writes
    ``results.csv``).

    Raises:
      SweepError: ``out_dir`` holds another sweep (or an unfinished one without ``resume``/``restart``).
    """
    if chunk_size < 1:
        raise SweepError(f"chunk size must be >= 1, got {chunk_size}")
    os.makedirs(os.path.join(out_dir, CHUNKS), exist_ok=True)
    spec_path = os.path.join(out_dir, SPEC_FILE)
    spec_json = json.dumps(sweep.to_json(), sort_keys=True)
    if os.path.exists(spec_path) and not restart:
        with open(spec_path) as fh:
            old = json.dumps(json.load(fh), sort_keys=True)
        if old != spec_json:
            raise SweepError(f"{out_dir} holds another scenario sweep: give another --out, or --restart")
        if not resume:
            raise SweepError(f"{out_dir} holds this sweep already: --resume to continue it, --restart to redo it")
    if restart:
        for name in os.listdir(os.path.join(out_dir, CHUNKS)):
            os.remove(os.path.join(out_dir, CHUNKS, name))
    atomic_write(spec_path, spec_json + "\n")
    fmt = ".17g" if sweep.x64 else FLOAT_FORMAT
    members = sweep.members()
    plan = [(c, k, members[s:s + chunk_size], s) for c in sweep.controllers
            for k, s in enumerate(range(0, len(members), chunk_size))]
    batch_shape = min(chunk_size, len(members))
    rows = []
    setups = {}
    t0 = time.perf_counter()
    for n, (controller, k, chunk, first) in enumerate(plan):
        path = chunk_file(out_dir, controller, k)
        if os.path.exists(path):
            rows.extend(_typed(r) for r in read_csv(path))
            continue
        t1 = time.perf_counter()
        if controller not in setups:
            setups[controller] = controller_setup(sweep, controller)
        text = csv_text(run_chunk(sweep, controller, chunk, first, batch_shape, setups[controller]),
                        SCENARIO_COLUMNS, float_format=fmt)
        atomic_write(path, text)
        chunk_rows = [_typed(r) for r in csv.DictReader(io.StringIO(text))]  # as a resumed sweep reads them
        rows.extend(chunk_rows)
        if progress:
            fatal = sum(1 for r in chunk_rows if int(r["status"]) & plant_mod.STATUS_FATAL)
            print(f"[{controller}] chunk {n + 1}/{len(plan)}: {len(chunk)} runs in {time.perf_counter() - t1:.1f} s"
                  f" ({fatal} fatal; {time.perf_counter() - t0:.0f} s so far)", flush=True)
    atomic_write(os.path.join(out_dir, RESULTS), csv_text(rows, SCENARIO_COLUMNS, float_format=fmt))
    return rows
