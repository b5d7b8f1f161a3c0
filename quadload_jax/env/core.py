"""A functional environment for learning over the project's own closed loop (gymnax's conventions).

``env, env_params = make(name)``; ``obs, state = env.reset(key, env_params)``;
``obs, state, reward, done, info = env.step(key, state, action, env_params)`` -- pure and jitted (``env`` is
static), vmappable over keys, states and actions (``jax.vmap(env.step, in_axes=(0, 0, 0, None))``).  ``step``
resets an episode that ends inside it (a ``jnp.where`` over the state, as gymnax's ``Environment.step``);
``step_env`` / ``reset_env`` are the same without the auto-reset (unjitted).

One step is ``control_dt / dt`` physics steps of the loop (:func:`quadload_jax.simulation.rollout.loop_stepper`,
the steps of :func:`~quadload_jax.simulation.rollout.rollout`): the action is written into the loop's controller
state (:func:`quadload_jax.env.inner.action_controller`, the inner loop, runs every physics step) and held over
the period.  The observation is what the controller sees at the step's end (the plant preset's sensors), with
the reference there (:func:`quadload_jax.env.inner.observation_vector`).  The episode ends (``done``) when the
loop's status has a fatal bit (:data:`TERMINAL_BITS`) or the vehicle is farther than ``max_error`` from the
reference (terminated), or at the mission's end (truncated).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import presets
from ..missions.library import mission_reference, start_point, start_yaw, total_duration
from ..missions.load_handling import PICKUP_HEIGHT
from ..model import plant
from ..model.cable import hanging_cable_state, make_cable_params, slack_cable_state
from ..model.dynamics import from_scalars
from ..model import vehicles
from ..model.params import make_params
from ..simulation.records import Conditions, SimConfig
from ..simulation.rollout import loop_stepper
from .inner import ACTION_MODES, action_controller, obs_size, observation_vector
from .randomise import TRIES, check_flyable, draw_params
from .spaces import Box
from .tasks import TASKS, EnvParams, env_params, inner_gains, task_mission

#: Status bits that end an episode: the loop's fatal ones and the vehicle below z = 0 (the paper's plant
#: has no ground to stop it).
TERMINAL_BITS = plant.STATUS_FATAL | plant.STATUS_BELOW_GROUND


class EnvState(NamedTuple):
    """An episode's state (pytree of arrays).

    Attributes:
      carry: the loop's carry (:func:`~quadload_jax.simulation.rollout.loop_stepper`): the plant state, the held
        action (the controller state), the last velocity, the extras, the status bits, the physics step index.
      params: this episode's plant, :class:`~quadload_jax.model.params.Params`.
      key: the episode's noise key (``jax.random.PRNGKey`` data, (2,) uint32): the sensors' draws at physics
        step n are this key folded with n, as in a rollout given ``Conditions(key=key)``.
      steps: environment steps taken in the episode, int32.
    """

    carry: Any
    params: Any
    key: jnp.ndarray
    steps: jnp.ndarray


class Environment:
    """A task flown by an agent through the closed loop (module docstring).  Static: its attributes; made by
    :func:`make`.

    Attributes:
      name, task, plant: the names.  action: the action mode (:data:`~quadload_jax.env.inner.ACTION_MODES`).
      load_sensor: the observation holds the load's swing.  dt: physics step s.  control_dt: environment step s.
      periods: physics steps per environment step.  max_steps: environment steps of an episode.
      controller: the loop's :class:`~quadload_jax.controllers.common.Controller`.  config: the loop's
      :class:`~quadload_jax.simulation.records.SimConfig` (the mission's duration, a log every control_dt).
      base_params: the nominal plant.  mission, environment (sensing, wind), cable_params: the loop's inputs.
      num_actions: 4.  default_params: the task's :class:`~quadload_jax.env.tasks.EnvParams`.
    """

    def __init__(self, *, task, plant_name, action, load_sensor, dt, control_dt, model, base_params, environment,
                 cable_params, mission, default_params, batch_axis=None, tries=TRIES):
        self.task, self.plant, self.action, self.load_sensor = task, plant_name, action, bool(load_sensor)
        self.name = f"quadload/{task}"
        self.dt, self.control_dt = float(dt), float(control_dt)
        self.periods = int(round(control_dt / dt))
        duration = total_duration(mission)
        self.max_steps = int(round(duration / control_dt))
        self.config = SimConfig(dt=self.dt, duration=self.max_steps * self.control_dt, log_every=self.periods,
                                model=model)
        self.controller = action_controller(action, self.load_sensor)
        self.base_params, self.mission, self.environment, self.cable_params = base_params, mission, environment, \
            cable_params
        self.default_params, self.batch_axis, self.tries = default_params, batch_axis, int(tries)
        self.num_actions = 4
        self.obs_dim = obs_size(self.load_sensor)
        self.start = np.asarray(start_point(mission))
        self.start_yaw = float(start_yaw(mission))
        self.reset = jax.jit(self.reset_env)
        self.step = jax.jit(self.step_auto)

    def __repr__(self) -> str:
        return f"Environment({self.task!r}, plant={self.plant!r}, action={self.action!r})"

    # -- spaces ----------------------------------------------------------------------------------------------
    def action_space(self, params: EnvParams | None = None) -> Box:
        """The normalised action, [-1, 1]^4 float32 (:mod:`quadload_jax.env.inner`)."""
        return Box(-1.0, 1.0, (4,), np.float32)

    def observation_space(self, params: EnvParams | None = None) -> Box:
        """The observation, unbounded float32 (:data:`~quadload_jax.env.inner.OBS_NAMES`)."""
        return Box(-np.inf, np.inf, (self.obs_dim,), np.float32)

    # -- the loop ----------------------------------------------------------------------------------------------
    def stepper(self, plant_params, params: EnvParams, init_state, key, init_cable=None):
        """``(carry0, observe, advance)`` of the loop for one episode's plant (:func:`loop_stepper`)."""
        cond = Conditions(environment=self.environment, key=key, cable_params=self.cable_params,
                          init_cable=init_cable)
        return loop_stepper(plant_params, inner_gains(params), self.mission, init_state, self.controller, self.config,
                            cond, periods=self.periods, batch_axis=self.batch_axis)

    def initial_state(self, key, plant_params, params: EnvParams):
        """``(State, CableState or None)`` at an episode's start: at rest at the mission's start plus a uniform
        offset of up to ``init_offset`` m per axis, the load hanging below (the pickup: resting on the ground
        below the mission's start, the cable slack; the elastic cable: at its static stretch)."""
        dtype = plant_params.load_mass.dtype
        offset = jax.random.uniform(key, (3,), dtype, -1.0, 1.0) * params.init_offset.astype(dtype)
        s0 = plant.hover_state(plant_params, jnp.asarray(self.start, dtype) + offset, yaw=self.start_yaw)
        if self.task == "pickup":
            ground = jnp.asarray([self.start[0], self.start[1], 0.0], dtype)
            return slack_cable_state(s0, ground, jnp.zeros(3, dtype))
        if self.config.model.cable == "elastic":
            return s0, hanging_cable_state(plant_params, s0, self.cable_params.stiffness)
        return s0, None

    def observe(self, observe, carry):
        """The observation (obs_dim,) float32 at the carry's next control instant."""
        t = carry[5] * jnp.asarray(self.dt, carry[0].px.dtype)
        return observation_vector(observe(carry), mission_reference(self.mission, t), self.load_sensor)

    # -- gymnax's interface -------------------------------------------------------------------------------------
    def reset_env(self, key, params: EnvParams):
        """``(obs, EnvState)`` of a new episode keyed by ``key``: its plant drawn
        (:func:`~quadload_jax.env.randomise.draw_params`), its start, its noise key."""
        k_draw, k_init, k_noise = jax.random.split(key, 3)
        plant_params = draw_params(k_draw, self.base_params, params, self.tries)
        s0, c0 = self.initial_state(k_init, plant_params, params)
        carry0, observe, _ = self.stepper(plant_params, params, s0, k_noise, c0)
        state = EnvState(carry0, plant_params, k_noise, jnp.zeros((), jnp.int32))
        return self.observe(observe, carry0), state

    def step_env(self, key, state: EnvState, action, params: EnvParams):
        """``(obs, EnvState, reward, done, info)`` one environment step later, no auto-reset (``key`` unused: the
        noise is the episode's).  ``info``: ``status`` (the loop's bits so far), ``terminated``, ``truncated``,
        ``discount`` (0 where terminated, else 1), ``e_pos`` (m), ``swing`` (rad), ``time`` (s), ``load_mass`` (kg)."""
        c = state.carry
        dtype = c[0].px.dtype
        a = jnp.clip(jnp.asarray(action, dtype).reshape(4), -1.0, 1.0)
        _, observe, advance = self.stepper(state.params, params, from_scalars(c[0]), state.key)
        carry = advance((c[0], a, *c[2:]))
        y, status, i = carry[0], carry[4], carry[5]
        t = i * jnp.asarray(self.dt, dtype)
        ref = mission_reference(self.mission, t)
        e_pos = jnp.sqrt((ref.pos[0] - y.px) ** 2 + (ref.pos[1] - y.py) ** 2 + (ref.pos[2] - y.pz) ** 2)
        swing = self.swing(state.params, carry)
        steps = state.steps + 1
        terminated = ((status & TERMINAL_BITS) != 0) | (e_pos > params.max_error)
        truncated = steps >= self.max_steps
        reward = (params.w_track * jnp.exp(-e_pos / params.track_scale) - params.w_swing * swing
                  - params.w_effort * jnp.mean(a ** 2) - params.term_penalty * terminated)
        info = {"status": status, "terminated": terminated, "truncated": truncated,
                "discount": 1.0 - terminated.astype(jnp.float32), "e_pos": e_pos.astype(jnp.float32),
                "swing": swing.astype(jnp.float32), "time": t.astype(jnp.float32),
                "load_mass": state.params.load_mass.astype(jnp.float32)}
        new = EnvState(carry, state.params, state.key, steps)
        return self.observe(observe, carry), new, reward.astype(jnp.float32), terminated | truncated, info

    def step_auto(self, key, state: EnvState, action, params: EnvParams):
        """:meth:`step_env`, and where the episode ended a new one keyed by ``key`` (gymnax's ``step``, unjitted)."""
        key, key_reset = jax.random.split(key)
        obs_st, state_st, reward, done, info = self.step_env(key, state, action, params)
        obs_re, state_re = self.reset_env(key_reset, params)
        state = jax.tree_util.tree_map(lambda x, y: jnp.where(done, x, y), state_re, state_st)
        return jnp.where(done, obs_re, obs_st), state, reward, done, info

    def swing(self, plant_params, carry):
        """The cable's angle off the downward vertical, rad, from the true state (the Cartesian load of a cable
        that can go slack)."""
        y = carry[0]
        if self.config.model.cable == "rigid":
            load = plant.load_position(plant_params, from_scalars(y))
        else:
            load = carry[3]["cable"].load_pos
        d = load - jnp.stack([y.px, y.py, y.pz])
        return jnp.arctan2(jnp.sqrt(d[0] ** 2 + d[1] ** 2), -d[2])


def _model(task: str, preset_, dt: float, cable):
    """The loop's PlantModel: the preset's, with the cable asked for (the pickup: a hybrid cable unless an
    elastic one is asked for, and the ground)."""
    model = presets.model_of(preset_, dt)
    cable = cable or model.cable
    if task == "pickup":
        cable = "hybrid" if cable == "rigid" else cable
        return model._replace(cable=cable, ground=True)
    if cable == "rigid":
        return model._replace(cable="rigid", ground=False)
    return model._replace(cable=cable)


def make(name: str, *, plant="paper", vehicle: str | None = None, action: str = "attitude",
         load_sensor: bool = True, control_dt: float = 0.01, dt: float = 1e-3, cable: str | None = None,
         batch_axis: str | None = None, dtype=None, **overrides):
    """``(Environment, EnvParams)`` of task ``name`` (:data:`~quadload_jax.env.tasks.TASKS`).

    Args:
      plant: the plant preset: ``'paper'`` or ``'realistic'`` (:func:`quadload_jax.presets.preset`: its mixer,
        motors, drag, sensors and cable, as the commands build them) or a
        :class:`~quadload_jax.presets.PlantPreset` (e.g. one of them with other noise).
      vehicle: a vehicle preset's name (:data:`quadload_jax.model.vehicles.VEHICLES`: ``'paper'``,
        ``'crazyflie'``, ``'x500'``) flown with ``plant`` given by name (None: the preset's own, the paper's
        vehicle for a name); its default load and cable are the nominal plant's and scale the default ranges
        (:func:`~quadload_jax.env.tasks.default_values`).
      action: ``'attitude'``, ``'rates'`` or ``'rotors'`` (:mod:`quadload_jax.env.inner`).
      load_sensor: the observation holds the load's (r, s) and rates, as the sensors give them (with the
        realistic preset's motion capture: a sampled, late, noisy track of the load).
      control_dt: s per environment step (a whole number of physics steps ``dt`` s).
      cable: ``'rigid'``, ``'hybrid'`` or ``'elastic'`` (None: the preset's; the pickup needs one that can go
        slack and has the ground).
      batch_axis: the axis name of an enclosing ``vmap(..., axis_name=...)``, with which the hybrid cable runs
        its event machinery only in steps where a member needs it (same results); None for a plain vmap.
      **overrides: :class:`~quadload_jax.env.tasks.EnvParams` fields (ranges as ``(low, high)``).

    Raises:
      ValueError: an unknown task, plant, action or parameter, a control period that is not a whole number of
        physics steps, a pickup cable range too short for its start, or ranges with no flyable member.
    """
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose from {', '.join(TASKS)}")
    if action not in ACTION_MODES:
        raise ValueError(f"action must be one of {ACTION_MODES}, got {action!r}")
    if cable is not None and cable not in ("rigid", "hybrid", "elastic"):
        raise ValueError(f"cable must be rigid, hybrid or elastic, got {cable!r}")
    periods = round(control_dt / dt)
    if periods < 1 or not math.isclose(periods * dt, control_dt, rel_tol=1e-9):
        raise ValueError(f"control_dt ({control_dt} s) must be a whole number of physics steps of {dt} s")
    if isinstance(plant, presets.PlantPreset):
        if vehicle is not None and vehicle != plant.vehicle:
            raise ValueError(f"vehicle {vehicle!r} differs from the preset's own ({plant.vehicle!r})")
        preset_ = plant
    else:
        preset_ = presets.preset(plant, "paper" if vehicle is None else vehicle)
    model = _model(name, preset_, dt, cable)
    v = vehicles.vehicle(preset_.vehicle)
    base = make_params(v.load_mass, cable_length=v.cable_length, dtype=dtype, **presets.params_kwargs(preset_))
    scales = {"load_scale": v.load_mass / vehicles.vehicle("paper").load_mass,
              "cable_scale": v.cable_length / vehicles.vehicle("paper").cable_length}
    params = env_params(name, base, preset_.motor_tau, dtype, **scales, **overrides)
    check_flyable(base, params)
    mission = task_mission(name, base, dtype)
    if name == "pickup":
        reach = PICKUP_HEIGHT * float(base.cable_length) + math.sqrt(3.0) * float(params.init_offset)
        if float(params.cable_length[0]) < reach:
            raise ValueError(f"pickup: the shortest cable ({float(params.cable_length[0]):g} m) must reach the "
                             f"load on the ground from the start ({reach:.3g} m)")
    cable_params = make_cable_params(dtype=dtype) if model.cable != "rigid" else None
    env = Environment(task=name, plant_name=preset_.name, action=action, load_sensor=load_sensor, dt=dt,
                      control_dt=periods * dt, model=model, base_params=base,
                      environment=presets.environment_of(preset_, dtype), cable_params=cable_params, mission=mission,
                      default_params=params, batch_axis=batch_axis)
    return env, params
