"""Plant presets: the paper's ideal vehicle and a realistic 1 kg quadrotor (docs/model.md, 'Plant presets').

A preset is plain data (:class:`PlantPreset`): the mixer, the motor constants, the drag coefficients, the
sensor noise, the latency and the wind.  :func:`build` turns it into what the rollout takes: the static
:class:`~quadload_jax.simulation.rollout.PlantModel`, the extra :func:`~quadload_jax.model.params.make_params` keywords and
the :class:`~quadload_jax.model.environment.Environment` (array leaves).

``paper`` is every idealisation of the paper: per-rotor clipping, rotors that change speed instantly,
perfect and immediate state feedback, still air, no drag.  ``realistic`` (values and their sources in
docs/model.md):

* attitude-priority mixer;
* motor time constant 30 ms (20-50 ms is typical of the brushless motors and 8-10 inch propellers of a
  1 kg vehicle) and a speed-rate limit of 2000 rad/s^2 (a full 0 -> w_max spin-up in ~0.18 s);
* linear rotor drag 0.2, 0.2, 0.05 N s/m along body x, y, z (the order of 4 k_d w_hover with the per-rotor
  drag coefficient k_d ~ 1e-4 N/(m/s)/(rad/s) used by open quadrotor simulators) and quadratic load drag
  0.5 rho C_d A = 2.3e-3 kg/m (a 10 cm sphere, C_d = 0.47, rho = 1.225 kg/m^3);
* the sensors of a vehicle flown in a motion-capture room, each at its own rate whatever the controller's
  period (:class:`~quadload_jax.model.sensing.SensorSuite`): motion capture at 120 Hz (position 0.5 mm,
  attitude 0.1 deg per sample, 10 ms late: capture, processing and radio link) and an IMU at 1 kHz (gyro
  1e-4 rad/s/sqrt(Hz), accelerometer 2e-3 m/s^2/sqrt(Hz), 1 ms late), turned into the state every controller
  reads by one estimator (:mod:`quadload_jax.model.estimator`);
* calm air (give ``wind`` for a study with wind);
* a cable that can go slack (``cable='hybrid'``: taut/slack with tautening jerks,
  :mod:`quadload_jax.model.cable_events`) and a ground at z = 0 (a vehicle that reaches it has crashed: fatal).

The paper's preset keeps the rigid cable (a slack run is flagged fatal, as in the paper's model) and no ground.

A preset flies a vehicle (:mod:`quadload_jax.model.vehicles`, ``PlantPreset.vehicle``; default ``paper``, Table 1):
the vehicle gives the rigid body and the rotors, and, where the preset switches them on (``realistic``), its own
motor lag, rate limit and drag -- the ``paper`` vehicle's are the realistic values above (:func:`preset`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .model.environment import Environment, make_environment
from .simulation.rollout import PlantModel
from .model.sensing import ACCEL_DENSITY, GYRO_DENSITY, MOCAP_EULER_STD, MOCAP_POS_STD, imu_std, make_sensing, \
    sensor_suite
from .model.wind import Wind, calm
from .model.wind_spec import parse_wind
from .model import vehicles as vehicle_data

PRESETS = ("paper", "realistic")

#: The sensor models (``PlantPreset.sensors``): the state sensor, or motion capture and an IMU at their own rates.
SENSORS = ("state", "mocap-imu")

#: Keys of a preset's ``noise`` mapping (standard deviations; SI, angles in rad).
NOISE_KEYS = ("pos_std", "vel_std", "euler_std", "rate_std", "accel_std")


class PlantPreset(NamedTuple):
    """A plant preset (plain Python data).

    Attributes:
      name: ``'paper'``, ``'realistic'`` or ``'custom'`` after overrides.
      mixer: ``'clip'`` or ``'priority'``.
      motor_tau: s.  motor_rate_max: rad/s^2 (inf: none).
      vehicle_drag: (3,) N s/m body frame.  load_drag: kg/m.
      noise: dict of :data:`NOISE_KEYS` -> standard deviation (0 everywhere: perfect sensing); with the
        ``'mocap-imu'`` sensors per sample of the sensor that measures it (``vel_std`` 0: nothing measures it).
      latency: measurement delay, s: the state sensor's (a whole number of every controller's period) or the
        motion capture's.
      sensors: ``'state'`` (the state sensor: the whole state, white noise per control sample, ``latency``
        late) or ``'mocap-imu'`` (motion capture at ``mocap_hz`` and an IMU at ``imu_hz``, ``imu_latency`` s
        late, and the estimator; docs/model.md, 'Sensing').
      wind: wind spec (:func:`quadload_jax.model.wind_spec.parse_wind`), ``'calm'`` for none.
      cable: ``'rigid'``, ``'hybrid'`` or ``'elastic'`` (:data:`quadload_jax.simulation.rollout.CABLES`).
      ground: a ground plane z = 0 for the load and the vehicle (needs a hybrid or elastic cable).
      motor_tau_down: the rotors' time constant while slowing, s (None: ``motor_tau`` both ways).
      vehicle: the :data:`~quadload_jax.model.vehicles.VEHICLES` name whose body and rotors it flies.
    """

    name: str
    mixer: str
    motor_tau: float
    motor_rate_max: float
    vehicle_drag: tuple
    load_drag: float
    noise: dict
    latency: float
    wind: str
    cable: str = "rigid"
    ground: bool = False
    sensors: str = "state"
    mocap_hz: float = 120.0
    imu_hz: float = 1000.0
    imu_latency: float = 0.001
    motor_tau_down: float | None = None
    vehicle: str = "paper"


_ZERO_NOISE = {k: 0.0 for k in NOISE_KEYS}
_PAPER = PlantPreset("paper", "clip", 0.0, math.inf, (0.0, 0.0, 0.0), 0.0, dict(_ZERO_NOISE), 0.0, "calm")
_REALISTIC = PlantPreset(
    "realistic", "priority", 0.03, 2000.0, (0.2, 0.2, 0.05), 2.3e-3,
    {"pos_std": MOCAP_POS_STD, "vel_std": 0.0, "euler_std": MOCAP_EULER_STD, "rate_std": imu_std(GYRO_DENSITY, 1000.0),
     "accel_std": imu_std(ACCEL_DENSITY, 1000.0)},
    0.01, "calm", "hybrid", True, "mocap-imu", 120.0, 1000.0, 0.001)

#: The state sensor's noise of scale 1 (``--noise 1`` on a preset with the state sensor): 1 mm, 1 cm/s,
#: 0.1 deg, 0.01 rad/s, 0.1 m/s^2, one standard deviation per control sample.
STATE_NOISE = {"pos_std": 1e-3, "vel_std": 1e-2, "euler_std": math.radians(0.1), "rate_std": 1e-2, "accel_std": 0.1}


def reference_noise(p: "PlantPreset") -> dict:
    """The noise of scale 1 for ``p``'s sensor model: :data:`STATE_NOISE` for the state sensor, the realistic
    preset's motion capture and IMU for ``'mocap-imu'``."""
    return dict(STATE_NOISE) if p.sensors == "state" else dict(_REALISTIC.noise)


def preset(name: str, vehicle: str = "paper") -> PlantPreset:
    """The preset called ``name`` flying ``vehicle`` (ValueError for an unknown name of either).

    The ``paper`` vehicle's presets are the module's, field for field.  Another vehicle's ``realistic`` preset
    takes that vehicle's motor time constants (up and down), rate limit, body drag and load drag; its
    ``paper`` preset keeps the idealisations (instant rotors, no drag).  The name becomes ``preset/vehicle``."""
    if name not in PRESETS:
        raise ValueError(f"unknown plant preset {name!r}; choose from {', '.join(PRESETS)}")
    v = vehicle_data.vehicle(vehicle)
    p = _PAPER if name == "paper" else _REALISTIC
    if v.name == "paper":
        return p
    if name == "realistic":
        fx = vehicle_data.effect_kwargs(v)
        p = p._replace(motor_tau=fx["motor_tau"], motor_tau_down=fx["motor_tau_down"],
                       motor_rate_max=fx["motor_rate_max"], vehicle_drag=tuple(fx["vehicle_drag"]),
                       load_drag=fx["load_drag"])
    return p._replace(name=f"{name}/{v.name}", vehicle=v.name)


def latency_periods(latency: float, control_period: float) -> int:
    """The latency in whole control periods (ValueError if it is not a whole number of them)."""
    if not (math.isfinite(latency) and latency >= 0):
        raise ValueError(f"latency must be a finite number of seconds >= 0, got {latency}")
    n = round(latency / control_period)
    if abs(n * control_period - latency) > 1e-9 * max(latency, control_period, 1e-3):
        raise ValueError(f"latency {latency:g} s is not a whole number of the controller's {control_period:g} s "
                         "periods")
    return int(n)


def state_latency(p: PlantPreset) -> float:
    """How late the state a controller reads is, s: the state sensor's latency; 0 with the ``'mocap-imu'``
    sensors, whose estimator carries the motion capture's late samples to the present."""
    return float(p.latency) if p.sensors == "state" else 0.0


def is_calm(wind_spec: str) -> bool:
    return wind_spec.strip() == "calm"


def measurement_stds(p: PlantPreset) -> tuple:
    """``(position std m, attitude std rad)`` of the preset's sensors: an estimator's measurement covariances
    (:func:`quadload_jax.controllers.registry.controller_options`; a zero keeps the estimator's default)."""
    return float(p.noise["pos_std"]), float(p.noise["euler_std"])


def is_stochastic(p: PlantPreset) -> bool:
    """Whether runs of preset ``p`` depend on their seed: measurement noise or Dryden turbulence."""
    if any(v > 0 for v in p.noise.values()):
        return True
    return not is_calm(p.wind) and bool(np.any(np.asarray(parse_wind(p.wind).turb_sigma) > 0))


def model_of(p: PlantPreset, control_period: float, *, motors=None, aero=None, sensing=None) -> PlantModel:
    """The static :class:`PlantModel` of a preset for a controller of period ``control_period`` s.  A
    feature is compiled in when the preset uses it; ``motors``/``aero``/``sensing`` force it (a sweep whose
    axes reach it, e.g. ``--motor-taus 0,0.03``).  The Dryden filters run only when the preset's wind has
    turbulence (``PlantModel.turbulence``)."""
    uses_motors = p.motor_tau > 0 or (p.motor_tau_down or 0.0) > 0 or math.isfinite(p.motor_rate_max)
    uses_aero = any(v > 0 for v in p.vehicle_drag) or p.load_drag > 0 or not is_calm(p.wind)
    uses_sensing = any(v > 0 for v in p.noise.values())
    if p.sensors not in SENSORS:
        raise ValueError(f"sensors must be one of {', '.join(SENSORS)}, got {p.sensors!r}")
    suite = None
    if p.sensors == "mocap-imu":
        suite = sensor_suite(p.mocap_hz, p.latency, p.imu_hz, p.imu_latency, pos_std=p.noise["pos_std"],
                             euler_std=p.noise["euler_std"], rate_std=p.noise["rate_std"],
                             accel_std=p.noise["accel_std"])
    turbulent = not is_calm(p.wind) and bool(np.any(np.asarray(parse_wind(p.wind).turb_sigma) > 0))
    aero_on = bool(uses_aero if aero is None else aero or uses_aero)
    return PlantModel(
        mixer=p.mixer,
        motors=bool(uses_motors if motors is None else motors or uses_motors),
        aero=aero_on,
        sensing=bool(uses_sensing if sensing is None else sensing or uses_sensing),
        latency=latency_periods(p.latency, control_period) if suite is None else 0,
        sensors=suite,
        cable=p.cable,
        ground=bool(p.ground),
        # (a sweep's wind-speed axis scales the mean wind only: the preset's spec decides the turbulence)
        turbulence=turbulent or not aero_on,
    )


def params_kwargs(p: PlantPreset) -> dict:
    """The :func:`~quadload_jax.model.params.make_params` keywords of a preset: its vehicle's body and rotors
    (:func:`~quadload_jax.model.vehicles.body_kwargs`; the paper vehicle's are make_params' defaults) and the
    preset's motor and drag constants."""
    return dict(**vehicle_data.body_kwargs(vehicle_data.vehicle(p.vehicle)), motor_tau=p.motor_tau,
                motor_tau_down=p.motor_tau_down, motor_rate_max=p.motor_rate_max, vehicle_drag=p.vehicle_drag,
                load_drag=p.load_drag)


def environment_of(p: PlantPreset, dtype=None, *, wind: Wind | None = None) -> Environment:
    """The :class:`~quadload_jax.model.environment.Environment` (array leaves) of a preset.  A ``wind`` given here
    replaces the preset's; one with turbulence needs a model with ``PlantModel.turbulence`` on (:func:`model_of`
    decides it from the preset's own wind: ``model_of(p._replace(wind=...))``)."""
    w = wind if wind is not None else (calm(dtype) if is_calm(p.wind) else parse_wind(p.wind, dtype=dtype))
    return make_environment(sensing=make_sensing(dtype=dtype, **p.noise), wind=w, dtype=dtype)


def build(p: PlantPreset, control_period: float, dtype=None):
    """``(PlantModel, make_params keywords, Environment)`` of a preset."""
    return model_of(p, control_period), params_kwargs(p), environment_of(p, dtype)
