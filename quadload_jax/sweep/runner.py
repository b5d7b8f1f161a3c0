"""Running a sweep's chunks: one compiled, jitted, vmapped call per chunk, sized to the memory and sharded
over the local devices (the local runner that writes each chunk as it finishes: :mod:`.local`).

Members run in chunks of a fixed *batch shape* C: the metrics are accumulated online in the scan's carry,
so memory does not grow with the number of time steps.  C is sized to the memory available (an estimate
from the carry's size picks the first candidate, then the compiled program's own memory analysis is
checked; :mod:`.sizing`) or set by the caller.  The last chunk is padded to C by repeating its last
member, so every chunk runs the *same* program: a member's result does not depend on which chunk it falls
in, or on whether the sweep was interrupted.  The batch axis is sharded over the devices
(``jax.sharding.NamedSharding`` on a 1-D mesh ``batch``; C is a multiple of the device count); the
partitioned program needs no communication.

Precision is the spec's: every array is built in :meth:`SweepSpec.dtype`; a float64 spec needs JAX's x64
mode, which the caller (the command line, or a Ray worker's environment) turns on.

The plant is the spec's preset (:mod:`quadload_jax.presets`): its parameters (``params_kwargs``), its
static :class:`~quadload_jax.simulation.rollout.PlantModel` for the controller's period (a feature compiled in when a
grid axis reaches it: a motor time constant, wind speed or noise scale > 0) and its
:class:`~quadload_jax.model.environment.Environment`, batched over the members only when a wind-speed or
noise-scale axis varies it.  A model other than the ideal one gets a ``jax.random.PRNGKey(seed)`` per
member (the member's ``seed``, or the spec's); the ideal model runs exactly the program it always did.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..simulation import executables
from ..model import plant
from ..simulation.batch import batch_params, broadcast_tree, hover_states, params_axes, run_batch
from ..simulation.records import Output
from ..controllers.common import Observation, prepared_gains
from ..controllers.registry import controller_family, controller_options, get_controller
from ..controllers.gains_io import dict_to_gains
from ..simulation.metrics import episodes as mission_episodes, online_init
from ..missions.square import square_mission
from ..missions.spec import parse_mission
from ..missions.library import mission_reference, peak_acceleration, scale_mission, start_point, start_yaw
from ..paper import result_fields
from ..model.params import Params, make_params, max_total_thrust, rotor_speed_for_thrust
from ..model.sensing import suite_steps
from ..presets import environment_of, model_of, params_kwargs, state_latency
from ..simulation.rollout import SimConfig
from ..model.sensing import scale_noise
from ..model.wind import with_mean_speed
from .grid import (CABLE_LENGTH, GAIN_SCALE, LOAD_MASS, MAX_THRUST, MOTOR_TAU, NOISE_SCALE, PEAK_ACCEL,
                   PLANT_COLUMNS, MISSION_SCALE, REALISM_COLUMNS, ROTOR_SPEED_MAX, SEED, WIND_SPEED, gain_multipliers)
from .spec import PLANT, SweepSpec, plant_to_json
from .store import SweepError
from .logs import chunk_log
from .sizing import (DEFAULT_CAP_ACCEL, DEFAULT_CAP_PER_DEVICE, DEFAULT_MEMORY_FRACTION, LANES,  # noqa: F401
                     auto_batch_shape, available_memory_per_device, local_devices, log_bytes, round_up,
                     size_text)  # (the sizes of a call, re-exported)

# Compiled programs of this process, keyed by everything that defines them (controller name and options,
# config, episodes, batch shape, dtype, devices): a resumed sweep or a second runner does not recompile.
_COMPILED: dict = {}
_COMPILED_MAX = 8


# --------------------------------------------------------------------------------------------------------
# One controller's chunks.


class ChunkResult(NamedTuple):
    """Rows of one chunk and the number of members with a fatal status.  Grid and plant cells are the
    nominal values as Python reprs (strings); the metric cells are floats, written in the spec's
    :meth:`~quadload_jax.sweep.spec.SweepSpec.metric_format`.  ``log``: the chunk's log file (NPZ bytes,
    :func:`quadload_jax.sweep.logs.chunk_log`) when the runner saves logs, else None."""

    controller: str
    index: int
    rows: list
    n_fatal: int
    log: bytes | None = None


class ChunkRunner:
    """Runs chunks of one controller's grid: builds the batched inputs, compiles ``run_batch`` once for the
    fixed batch shape (sharded over ``devices``), and makes the rows.

    Args:
      spec: the sweep.
      controller: a name in ``spec.controllers``.
      batch_shape: members per call (rounded up to a multiple of the device count; None: sized to the memory).
      devices: the devices to shard over (default: all local devices).
      memory_budget: bytes one device may use for a call (default: half of what is available).
      keep_log: keep the logged series (for figures of single members; batch shape 1).  save_every: save
      every this many logged samples of each member (the chunk's log file, :mod:`.logs`; keeps the log).
      fit: reduce a given ``batch_shape`` to what the sweep needs (a new sweep's ``--chunk-size``).

    Raises:
      SweepError: a float64 spec while JAX runs in float32 (its arrays would silently be float32), or a
        latency that is not a whole number of the controller's periods.
    """

    def __init__(self, spec: SweepSpec, controller: str, batch_shape: int | None = None, *, devices=None,
                 memory_budget: float | None = None, keep_log: bool = False, save_every: int | None = None,
                 fit: bool = False):
        if spec.x64 and not jax.config.jax_enable_x64:
            raise SweepError("this sweep runs in float64 (x64) but JAX runs in float32: enable x64 first "
                             "(jax_enable_x64, or JAX_ENABLE_X64=1 in the environment)")
        self.spec = spec
        self.name = controller
        self.dtype = spec.dtype()
        self.devices = list(devices) if devices is not None else local_devices()
        self.n_dev = len(self.devices)
        axes = spec.grid.axes_for(controller)
        names = {a.name for a in axes}
        self.preset = preset = spec.preset()
        noise = spec.noise_base() if NOISE_SCALE in names else dict(preset.noise)
        # The MPC's sample times are multiples of the physics step: it is built for the spec's dt; its
        # estimator's measurement covariances are set from the noise of a noise scale of 1.
        self.options = {**controller_options(controller, physics_dt=spec.dt, latency=state_latency(preset),
                                             measurement_noise=(noise["pos_std"], noise["euler_std"])),
                        **spec.controller_options.get(controller, {})}
        self.ctrl, self.gains = get_controller(controller, dtype=self.dtype, **self.options)
        fields = (spec.gains or {}).get(controller_family(controller))
        if fields:
            self.gains = dict_to_gains(controller_family(controller), fields, dtype=self.dtype)
        self.mission = square_mission(edge_length=spec.edge_length, settle_time=spec.settle_time, dtype=self.dtype)
        if spec.mission is not None:
            try:
                other = parse_mission(spec.mission, start=tuple(float(v) for v in self.mission.start),
                                      settle_time=spec.settle_time, dtype=self.dtype)
            except ValueError as e:
                raise SweepError(f"mission: {e}") from None
            self.mission = self.mission if other is None else other
        self.base = make_params(0.3, cable_length=spec.cable_length, rotor_speed_max=spec.rotor_speed_max,
                                max_total_thrust=spec.max_total_thrust, dtype=self.dtype, **params_kwargs(preset))

        def reaches(name):  # a feature is compiled in when an axis reaches it
            a = spec.grid.axis(name) if name in names else None
            return True if a is not None and any(v > 0 for v in a.values) else None

        try:
            model = model_of(preset, self.ctrl.control_every * spec.dt, motors=reaches(MOTOR_TAU),
                             aero=reaches(WIND_SPEED), sensing=reaches(NOISE_SCALE))
            if model.sensors is not None:
                suite_steps(model.sensors, spec.dt)
        except ValueError as e:
            raise SweepError(f"{controller}: {e}") from None
        self.config = SimConfig(dt=spec.dt, duration=spec.duration, log_every=int(spec.log_every[controller]),
                                model=model)
        self.ideal = model.is_ideal()
        self.environment = environment_of(preset._replace(noise=noise), self.dtype)
        self.batch_environment = bool(names & {WIND_SPEED, NOISE_SCALE}) and not self.ideal
        self.episodes = mission_episodes(self.mission, self.config.duration)
        self.keep_log, self.save_every = keep_log or save_every is not None, save_every
        self.batch_gains = spec.load_estimate == "true" or any(
            a.name == GAIN_SCALE or a.field is not None for a in axes)
        self.batch_mission = bool(names & {MISSION_SCALE, PEAK_ACCEL})
        # a peak_accel axis: the member's scale is a / the mission's peak reference acceleration (m/s^2)
        self.peak_accel = peak_acceleration(self.mission) if PEAK_ACCEL in names else None
        self.n_members = spec.grid.size(controller)
        self.memory_budget = (memory_budget if memory_budget is not None
                              else DEFAULT_MEMORY_FRACTION * available_memory_per_device(self.devices))
        if batch_shape is None:  # (the estimate traces the controller's init: only when it can matter)
            batch_shape = auto_batch_shape(self.n_members, self.estimate_member_bytes, self.memory_budget,
                                           self.n_dev, self.devices[0].platform)
        self.batch_shape = round_up(batch_shape, self.n_dev)
        if fit:  # a given batch shape beyond what the sweep needs would only pad (and allocate) more
            need = self.n_dev * round_up(-(-max(self.n_members, 1) // self.n_dev), LANES)
            self.batch_shape = min(self.batch_shape, need)
        self.executable, self.compile_s = None, 0.0
        self.loaded = False  # the program came from the on-disk store (executables.py)
        self._stored = None  # (parts, args, kwargs) of the stored program loaded, else None
        self.memory_bytes = None
        if self.n_dev > 1:
            from jax.sharding import Mesh, NamedSharding, PartitionSpec

            self.mesh = Mesh(np.array(self.devices), ("batch",))
            self._batched = NamedSharding(self.mesh, PartitionSpec("batch"))
            self._replicated = NamedSharding(self.mesh, PartitionSpec())
        else:
            self.mesh = None

    # -- sizes -----------------------------------------------------------------------------------------
    def estimate_member_bytes(self) -> float:
        """Rough bytes per member of one call, before compiling: 2 x the scan carry (plant state,
        controller state, online metrics) + 1 KiB of inputs, outputs and temporaries.  An upper bound of
        the compiled programs' own analysis (PD 1.3 KiB vs 0.6, SMC 1.3 vs 0.7, MPC 62 vs 53 KiB).  A kept
        log adds its samples (:func:`~quadload_jax.sweep.sizing.log_bytes`)."""

        def carry():
            s0 = plant.hover_state(self.base, start_point(self.mission), yaw=start_yaw(self.mission))
            obs = Observation(s0, jnp.zeros(3, self.dtype))
            cs = self.ctrl.init(self.gains, self.base, obs, lambda t: mission_reference(self.mission, t),
                                jnp.zeros((), self.dtype))
            return s0, cs, online_init(self.episodes, self.dtype)

        leaves = jax.tree_util.tree_leaves(jax.eval_shape(carry))
        nbytes = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in leaves)
        n_log = self.config.n_steps() // self.config.log_every
        return 2.0 * nbytes + 1024.0 + (log_bytes(n_log, self.dtype) if self.keep_log else 0.0)

    # -- inputs ----------------------------------------------------------------------------------------
    def member_values(self, start: int, stop: int) -> dict:
        """Grid values of members [start, stop) plus their plant values (float64, unpadded)."""
        m = self.spec.grid.members(self.name, start, stop)
        n = stop - start
        b = float(self.base.thrust_coeff)
        if CABLE_LENGTH not in m:
            m[CABLE_LENGTH] = np.full(n, float(self.base.cable_length))
        if SEED in m:
            m[SEED] = m[SEED].astype(np.int64)
        if PEAK_ACCEL in m:
            m[MISSION_SCALE] = m[PEAK_ACCEL] / self.peak_accel
        if MAX_THRUST in m:
            m[ROTOR_SPEED_MAX] = rotor_speed_for_thrust(m[MAX_THRUST], b)
        elif ROTOR_SPEED_MAX in m:
            m[MAX_THRUST] = 4.0 * b * m[ROTOR_SPEED_MAX] ** 2
        else:
            m[ROTOR_SPEED_MAX] = np.full(n, float(self.base.rotor_speed_max))
            m[MAX_THRUST] = np.full(n, float(max_total_thrust(self.base)))
        return m

    def inputs(self, start: int, stop: int):
        """``(params_b, gains, mission, init_state_b, values)`` for members [start, stop), padded to the batch
        shape by repeating the last member (placed on the mesh when there are several devices)."""
        n = stop - start
        if not (0 < n <= self.batch_shape):
            raise ValueError(f"a chunk holds 1..{self.batch_shape} members, got {n}")
        vals = self.member_values(start, stop)
        pad = self.batch_shape - n

        def padded(x):
            return np.concatenate([x, np.repeat(x[-1:], pad)]) if pad else x

        masses = padded(vals[LOAD_MASS])
        # batched: the load mass and the plant values an axis varies; the others shared by the batch
        varied, base, over = set(self.spec.grid.varied(self.name)), self.base, {"load_mass": masses}
        for col, field, axes in ((CABLE_LENGTH, "cable_length", {CABLE_LENGTH}),
                                 (ROTOR_SPEED_MAX, "rotor_speed_max", {MAX_THRUST, ROTOR_SPEED_MAX}),
                                 (MOTOR_TAU, "motor_tau", {MOTOR_TAU})):
            if col in vals and axes & varied:
                over[field] = padded(vals[col])
            elif col in vals:
                base = base._replace(**{field: jnp.asarray(vals[col][0], getattr(base, field).dtype)})
        params_b = batch_params(base, share=True, **over)
        mission = self.mission
        if self.batch_mission:  # one scaled copy of the mission per member
            scales = jnp.asarray(padded(vals[MISSION_SCALE]), self.dtype)
            mission = jax.vmap(lambda k: scale_mission(self.mission, k))(scales)
        s0 = hover_states(params_b, mission, batch_mission=self.batch_mission)
        gains = self.gains
        if self.batch_gains:
            c = self.batch_shape
            gains = broadcast_tree(gains, c)
            fields = {}
            for f, k in gain_multipliers(self.spec.grid, self.name, self.gains, vals).items():
                leaf = getattr(gains, f)
                fields[f] = leaf * jnp.asarray(padded(k), leaf.dtype).reshape((c,) + (1,) * (leaf.ndim - 1))
            if self.spec.load_estimate == "true":
                fields["load_mass_estimate"] = jnp.asarray(masses, gains.load_mass_estimate.dtype)
            gains = gains._replace(**fields)
        gains = prepared_gains(self.ctrl, gains)  # (the MPC's predictor gain: no host callback in the program)
        if self.mesh is not None:
            params_b = jax.device_put(params_b, Params(*[self._replicated if a is None else self._batched
                                                         for a in params_axes(params_b)]))
            s0 = jax.device_put(s0, self._batched)
            gains = jax.device_put(gains, self._batched if self.batch_gains else self._replicated)
            mission = jax.device_put(mission, self._batched if self.batch_mission else self._replicated)
        return params_b, gains, mission, s0, vals

    def realism_inputs(self, vals: dict) -> dict:
        """The rollout's ``environment`` and ``key`` keywords for the members of ``vals``
        (:meth:`member_values`), padded to the batch shape as :meth:`inputs` pads: a ``PRNGKey(seed)`` per
        member, the environment per member when an axis varies it.  Empty for the ideal model."""
        if self.ideal:
            return {}
        c = self.batch_shape
        n = vals["member_id"].shape[0]

        def padded(x):
            x = np.asarray(x)
            return np.concatenate([x, np.repeat(x[-1:], c - n)]) if c > n else x

        seeds = padded(vals[SEED]) if SEED in vals else np.full(c, int(self.spec.seed), np.int64)
        keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, jnp.int32))
        env = self.environment
        if self.batch_environment:
            if WIND_SPEED in vals:
                speeds = jnp.asarray(padded(vals[WIND_SPEED]), self.dtype)
                wind = jax.vmap(lambda v: with_mean_speed(env.wind, v))(speeds)
            else:
                wind = broadcast_tree(env.wind, c)
            if NOISE_SCALE in vals:
                scales = jnp.asarray(padded(vals[NOISE_SCALE]), self.dtype)
                sensing = jax.vmap(lambda k: scale_noise(env.sensing, k))(scales)
            else:
                sensing = broadcast_tree(env.sensing, c)
            env = env._replace(sensing=sensing, wind=wind, push=broadcast_tree(env.push, c))
        if self.mesh is not None:
            keys = jax.device_put(keys, self._batched)
            env = jax.device_put(env, self._batched if self.batch_environment else self._replicated)
        return {"environment": env, "key": keys}

    # -- compile and run -------------------------------------------------------------------------------
    def _static(self) -> dict:
        """``run_batch``'s static options for this runner."""
        flags = {"gains": self.batch_gains, "mission": self.batch_mission,
                 "environment": self.batch_environment and not self.ideal, "key": not self.ideal}
        return {"controller": self.ctrl, "config": self.config,
                "output": Output(self.episodes, self.keep_log, self.spec.band_deg),
                "batched": tuple(name for name, on in flags.items() if on)}

    def compile(self, *, shrink: bool = True, store: bool = True) -> float:
        """Compile for the batch shape; with ``shrink``, halve it while the compiled program's memory
        analysis exceeds the budget (per device); ``store``: through the on-disk store of programs
        (:mod:`quadload_jax.simulation.executables`).  Returns the compile time, s."""
        t0 = time.perf_counter()
        while True:
            key = self._cache_key()
            if key in _COMPILED:
                exe, mem = _COMPILED[key]
                self.memory_bytes = mem
                break
            n = min(self.batch_shape, max(self.n_members, 1))
            args = self.inputs(0, n)
            extra = self.realism_inputs(args[4])
            exe, mem, self.loaded = executables.compiled_program(repr(key), run_batch, args[:4], extra,
                                                                 self._static(), self.devices, store=store)
            self._stored = (repr(key), args[:4], extra) if self.loaded else None
            self.memory_bytes = mem
            if (shrink and mem is not None and mem > self.memory_budget
                    and self.batch_shape // 2 >= self.n_dev * LANES):
                self.batch_shape = round_up(self.batch_shape // 2, self.n_dev)
                continue
            if len(_COMPILED) >= _COMPILED_MAX:
                _COMPILED.pop(next(iter(_COMPILED)))
            _COMPILED[key] = (exe, mem)
            break
        self.executable = exe
        self.compile_s = time.perf_counter() - t0
        return self.compile_s

    def _cache_key(self):
        opts = tuple(sorted(self.options.items()))
        # the ideal model's key is what it always was; another's adds the environment's structure
        plant_key = () if self.ideal else (self.batch_environment, repr(sorted(plant_to_json(self.preset).items())))
        return (self.name, opts, self.config, self.episodes, self.keep_log, self.batch_gains, self.spec.band_deg,
                self.batch_shape, bool(self.spec.x64), bool(jax.config.jax_enable_x64),
                tuple(d.id for d in self.devices), self.devices[0].platform) + plant_key + self._mission_key()

    def _mission_key(self):
        """The mission's kind and leaf shapes, and whether it is batched (the square's key adds nothing)."""
        if self.spec.mission is None and not self.batch_mission:
            return ()
        leaves, tree = jax.tree_util.tree_flatten(self.mission)
        return (str(tree), tuple(np.shape(x) for x in leaves), self.batch_mission)

    def run(self, start: int, stop: int):
        """``(metrics, status, values, log)`` of members [start, stop): metric name -> (n,) NumPy, (n,) int
        statuses, the grid and plant values, and the batched log (None without ``keep_log``)."""
        if self.executable is None:
            self.compile()
        params_b, gains, mission, s0, vals = self.inputs(start, stop)
        extra = self.realism_inputs(vals)
        try:
            res = jax.block_until_ready(self.executable(params_b, gains, mission, s0, **extra))
        except Exception:  # noqa: BLE001 - a stored program that cannot run: dropped, compiled afresh
            if self._stored is None:
                raise
            executables.drop_program(self._stored[0], self._stored[1:], self.devices)
            _COMPILED.pop(self._cache_key(), None)
            self.compile(shrink=False, store=False)
            res = self.executable(params_b, gains, mission, s0, **extra)
        n = stop - start
        metrics = {k: np.asarray(v)[:n] for k, v in res.metrics.items()}
        status = np.asarray(res.status)[:n].astype(np.int64)
        return metrics, status, vals, res.log

    def rows(self, start: int, stop: int, index: int = 0) -> ChunkResult:
        """Run members [start, stop) and make their results.csv rows."""
        metrics, status, vals, log = self.run(start, stop)
        grid_cols = PLANT_COLUMNS + tuple(c for c in vals if c in REALISM_COLUMNS or c in (MISSION_SCALE, PEAK_ACCEL)
                                          or c.startswith(GAIN_SCALE))
        fields = result_fields(metrics, status, load_estimate=self.spec.load_estimate)
        plant_name = {PLANT: self.preset.name} if self.preset.name != "paper" else {}
        rows = []
        for i, f in enumerate(fields):
            row = {"controller": self.name, "member_id": int(vals["member_id"][i]), **plant_name}
            row.update({c: repr(float(vals[c][i])) for c in grid_cols})
            if SEED in vals:
                row[SEED] = int(vals[SEED][i])
            row.update(f)
            rows.append(row)
        n_fatal = int(np.sum((status & plant.STATUS_FATAL) != 0))
        saved = chunk_log(self, log, vals, stop - start) if self.save_every else None
        return ChunkResult(self.name, index, rows, n_fatal, saved)
