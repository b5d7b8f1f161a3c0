"""The rollout's static settings and its result types: :class:`PlantModel` (which parts of the real vehicle
are compiled in), :class:`SimConfig` (step, duration, logging), :class:`Conditions` (what a run meets) and :class:`Output`
(what it returns), :class:`Log` and
:class:`RolloutResult` (re-exported by :mod:`quadload_jax.simulation.rollout`, where they are documented in use)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from ..model import plant

#: The cable models ``PlantModel.cable`` knows (static): the paper's rigid rod, the hybrid taut/slack
#: cable (:func:`quadload_jax.model.cable_events.hybrid_step`), the elastic one (:func:`quadload_jax.model.cable.elastic_step`).
CABLES = ("rigid", "hybrid", "elastic")
#: Cable length after a release, m: long enough never to tauten again within any mission.
DETACHED_LENGTH = 1.0e4

#: Default interval between logged samples, s.
LOG_INTERVAL = 0.01


def log_every_steps(dt: float, control_every: int = 1, log_every: int | None = None,
                    log_interval: float = LOG_INTERVAL) -> int:
    """Physics steps between logged samples: ``log_every`` if given, else the steps nearest
    ``log_interval`` s, rounded down to a multiple of the controller period ``control_every`` (at least one
    period).  The one rule every command uses, so that a run logs alike whichever command started it."""
    n = log_every if log_every is not None else max(1, int(round(log_interval / dt)))
    k = int(control_every)
    return max(k, (int(n) // k) * k)


class PlantModel(NamedTuple):
    """Which parts of the real vehicle the rollout simulates (static: a change recompiles).

    The default is the paper's ideal model.  Each flag compiles a feature in; its magnitudes are array
    leaves elsewhere (batchable, differentiable), and a feature compiled in at zero magnitude gives the
    ideal model's run to rounding (tested).

    Attributes:
      mixer: ``'clip'`` (each rotor clipped on its own, the paper's reproduction) or ``'priority'``
        (attitude first, then yaw, then collective thrust: :func:`quadload_jax.model.rotors.mix_priority`).
      motors: rotor speeds follow their commands through the rate-limited first-order lag of
        ``Params.motor_tau`` / ``Params.motor_rate_max`` (solved exactly within every RK4 stage).
      aero: wind, drag (``Params.vehicle_drag``, ``Params.load_drag``) and external pushes of the
        :class:`~quadload_jax.model.environment.Environment`.
      sensing: controllers act on noisy measurements (``Environment.sensing``) instead of the true state.
      latency: measurement delay of the state sensor, whole control periods (>= 0).
      sensors: None (the state sensor: controllers read the state, noisy where ``sensing``, ``latency``
        periods late) or a :class:`~quadload_jax.model.sensing.SensorSuite`: motion capture and an IMU at
        their own rates and latencies, and the estimator that turns them into the state the controllers read
        (:mod:`quadload_jax.simulation.sensors`; noise drawn where ``sensing``; ``latency`` must be 0).
      cable: ``'rigid'`` (the paper's taut rod; a negative tension is a fatal fault), ``'hybrid'``
        (taut/slack with the switches located inside the step and a tautening jerk) or ``'elastic'`` (a
        unilateral spring-damper); the last two carry a Cartesian load (:class:`~quadload_jax.model.cable.CableState`)
        and record slack as an informational status bit.
      ground: a ground plane z = 0 for the load (contact and Coulomb friction; with a hybrid or elastic
        cable) and the vehicle (it is stopped there and the run gets the fatal bit 'hit the ground').
      turbulence: with ``aero``, the Dryden filters run (a draw at every control instant).  False skips
        them and holds the gust at zero: the same runs where the environment's ``turb_sigma`` is zero (its
        gust is then exactly zero), only cheaper; :func:`quadload_jax.presets.model_of` sets it False for a
        preset whose wind has no turbulence.  Never set it False for an environment with turbulence.
    """

    mixer: str = "clip"
    motors: bool = False
    aero: bool = False
    sensing: bool = False
    latency: int = 0
    sensors: Any = None
    cable: str = "rigid"
    ground: bool = False
    turbulence: bool = True

    def is_ideal(self) -> bool:
        return self == PlantModel()


class SimConfig(NamedTuple):
    """Static simulation settings (hashable; a jit static argument).

    Attributes:
      dt: physics step, s (RK4).  Default 1 ms.
      duration: simulated time, s.  Default 75 s (the square mission).
      log_every: physics steps between logged samples (a multiple of the controller's period).
      model: :class:`PlantModel` (default: the paper's ideal plant).
      checkpoint: recompute each log interval's physics steps in reverse-mode differentiation instead of
        storing them (``jax.checkpoint`` of the log step): the memory of a reverse gradient then grows with
        the log samples, not the physics steps, for about one more forward pass.  Values are unchanged.
    """

    dt: float = 1e-3
    duration: float = 75.0
    log_every: int = 10
    model: PlantModel = PlantModel()
    checkpoint: bool = False

    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))


class Conditions(NamedTuple):
    """What a run meets besides its plant, gains, mission and initial state: a pytree of arrays, each field
    None where absent (batch it, differentiate it).

    Attributes:
      load_schedule: time-varying load mass (:class:`~quadload_jax.missions.schedules.LoadSchedule`); it
        replaces ``params.load_mass`` in the plant only.
      environment: sensing noise, wind and pushes (:class:`~quadload_jax.model.environment.Environment`),
        used as ``config.model`` says (None: perfect sensing, calm air, no push).
      key: ``jax.random`` key (``jax.random.PRNGKey(seed)``) of the run's noise and turbulence draws (None:
        ``PRNGKey(0)``); the draw at a step is the key folded with the physics step index.
      cable_params: restitution, stiffness, damping and ground friction of a hybrid or elastic cable
        (:func:`~quadload_jax.model.cable.make_cable_params`; None: its defaults).
      release_time: s; with a hybrid or elastic cable the cable is detached from this time on (the load
        falls freely; None: never).
      init_cable: the Cartesian load and mode at t = 0 (:class:`~quadload_jax.model.cable.CableState`; None:
        taut, where the initial state's chart puts the load).  A slack start needs the state's cable fields
        synced (:func:`~quadload_jax.model.cable.slack_cable_state`).
      init_rotor_speeds: rotor speeds at t = 0, rad/s (4,), with motor dynamics (None: the speeds that hold
        vehicle and load in hover, within the speed limit).
    """

    load_schedule: Any = None
    environment: Any = None
    key: Any = None
    cable_params: Any = None
    release_time: Any = None
    init_cable: Any = None
    init_rotor_speeds: Any = None


class Output(NamedTuple):
    """What a run returns besides its status and final state (static: hashable, a change recompiles).

    Attributes:
      episodes: :class:`~quadload_jax.simulation.metrics.Episodes` of the mission; when given, the metrics
        are accumulated online in the carry (memory independent of the number of steps).
      keep_log: return the logged series (False: only status, final state and online metrics).
      band_deg: stabilisation band of the online metrics, deg.
    """

    episodes: Any = None
    keep_log: bool = True
    band_deg: float = 0.2


def loop_records(conditions: Conditions | None, output: Output | None, options: dict):
    """``(Conditions, Output)`` from the records given (None: the defaults) with ``options`` -- keyword
    arguments named as their fields -- put in; any other keyword is a TypeError."""
    conditions, output = conditions or Conditions(), output or Output()
    unknown = set(options) - set(Conditions._fields) - set(Output._fields)
    if unknown:
        raise TypeError(f"unexpected keyword argument(s) {sorted(unknown)}")
    return (conditions._replace(**{k: v for k, v in options.items() if k in Conditions._fields}),
            output._replace(**{k: v for k, v in options.items() if k in Output._fields}))


class Log(NamedTuple):
    """Logged series, one row per logged sample (leading axis n_log; batch axes in front of it).

    Attributes:
      t: time, s.  quad_pos, quad_vel: vehicle, world, m and m/s (3,).  euler: (phi, theta, psi) rad.
      body_rates: (p, q, r) rad/s.  cable: (r, s) m.  cable_rate: m/s.  load_pos, load_vel: world, m, m/s.
      load_mass: kg (constant unless a load schedule is given).  cable_tension: N, at the sample (0 while
      slack); the hybrid cable adds the tautening jerks of the log interval that starts at the sample as
      their impulse averaged over the interval, N s / s (so a load carried by a chatter of jerks, each step
      ending slack, logs its mean pull, not 0).  controls: applied
      (U1 N, U2 N, U3 N, U4 N m) as produced by the rotors.  controls_cmd: what the controller commanded.
      rotor_speeds: rad/s (4,): what the rotors turn at (the mixer's output; with motor dynamics the lagging
      actual speed).  ref_pos, ref_vel, ref_acc: reference, world.  desired_euler: commanded
      (phi_d, theta_d, psi_d) rad.  status: bitmask so far.
      measured_pos, measured_euler: what the controller saw at the sample, m and rad (3,): the state sensor's
        noisy, late measurement, or with ``PlantModel.sensors`` the estimator's estimate; None unless
        ``PlantModel.sensing``, a latency or ``sensors`` is on.
      wind: air velocity at the vehicle, world, m/s (3,); None unless ``PlantModel.aero``.
      cable_tension_peak: the largest cable tension within the log interval that starts at the sample
        (every physics step's, N; the hybrid cable's from its RK4 stages, the elastic one's from each
        step's start); None with the rigid cable.
      cable_impulse: the tautening jerks' impulse within that interval, N s (hybrid cable; 0 for the
        elastic one, whose jerk is a finite tension); None with the rigid cable.
    """

    t: jnp.ndarray
    quad_pos: jnp.ndarray
    quad_vel: jnp.ndarray
    euler: jnp.ndarray
    body_rates: jnp.ndarray
    cable: jnp.ndarray
    cable_rate: jnp.ndarray
    load_pos: jnp.ndarray
    load_vel: jnp.ndarray
    load_mass: jnp.ndarray
    cable_tension: jnp.ndarray
    controls: jnp.ndarray
    controls_cmd: jnp.ndarray
    rotor_speeds: jnp.ndarray
    ref_pos: jnp.ndarray
    ref_vel: jnp.ndarray
    ref_acc: jnp.ndarray
    desired_euler: jnp.ndarray
    status: jnp.ndarray
    measured_pos: jnp.ndarray | None = None
    measured_euler: jnp.ndarray | None = None
    wind: jnp.ndarray | None = None
    cable_tension_peak: jnp.ndarray | None = None
    cable_impulse: jnp.ndarray | None = None


class RolloutResult(NamedTuple):
    """``log``: :class:`Log` (None with ``keep_log=False``); ``final_state``:
    :class:`~quadload_jax.model.plant.State`; ``status``: int32 bitmask; ``metrics``: dict of online metrics
    (None unless ``episodes`` was given)."""

    log: Log | None
    final_state: plant.State
    status: jnp.ndarray
    metrics: dict | None = None
