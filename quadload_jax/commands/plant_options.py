"""The plant, mission and run options of the commands: their argparse arguments (:func:`add_plant_args`,
:func:`add_realism_args`) and the validated vehicle, plant preset, static plant model, environment and
measurement noise they give (a bad value raises :class:`~quadload_jax.commands.errors.CLIError`).

``--vehicle`` gives the physical constants, ``--plant`` which effects are on, explicit options override both;
the load mass and cable length a command flies when none is given are the vehicle's (:func:`vehicle_of`, the
one place they are resolved)."""

from __future__ import annotations

import argparse
import math

from ..missions.spec import MISSION_HELP
from ..options import MAX_LATENCY, MAX_RUN_TIME, MAX_STEPS, parse_options
from ..model.sensing import suite_steps
from ..presets import NOISE_KEYS, PRESETS, SENSORS, PlantPreset, environment_of, measurement_stds, model_of, preset, \
    reference_noise
from ..simulation.rollout import CABLES
from ..model.wind_spec import parse_wind
from ..model.vehicles import VEHICLES, Vehicle, vehicle
from .errors import CLIError, nonnegative_number
from .limits import DT_HELP, dt_float, finite_float, seed_int


def add_plant_args(p) -> None:
    """The plant, mission and run options shared by ``simulate`` and ``sweep``."""
    p.add_argument("--cable-length", type=finite_float("--cable-length"), default=None,
                   help="L, m (default: the vehicle's; paper 0.5)")
    p.add_argument("--mission", default=None, metavar="SPEC", help=MISSION_HELP)
    p.add_argument("--dt", type=dt_float, default=1e-3, help=DT_HELP)
    p.add_argument("--duration", type=finite_float("--duration", 0.0, MAX_RUN_TIME, above=True, unit=" s"),
                   default=None, help=f"simulated time, s (default: the mission, 75 s; at most {MAX_RUN_TIME:g} s "
                                      f"and {MAX_STEPS:.0e} physics steps)")
    p.add_argument("--max-thrust", type=finite_float("--max-thrust"), default=None,
                   help="maximum total thrust 4 b w_max^2, N (default (m_q + M_max) g = 15.70 N)")
    p.add_argument("--no-thrust-limit", action="store_true", help="rotors without a speed limit")
    p.add_argument("--edge-length", type=finite_float("--edge-length"), default=1.0,
                   help="square edge, m (1.0: the paper's profile, docs/model.md)")
    p.add_argument("--load-estimate", default="none",
                   help="controller's load-mass knowledge: 'none' (knows only m_q, default), 'true', or kg")
    p.add_argument("--log-every", type=int, default=None, help="physics steps per logged sample")
    p.add_argument("--band-deg", type=finite_float("--band-deg"), default=0.2,
                   help="stabilisation band for t_smax, deg (0.2)")
    p.add_argument("--x64", action="store_true", help="float64 (default float32)")
    p.add_argument("--switching", choices=("sign", "sat", "tanh"), default=None,
                   help="SMC switching function (default sign)")
    add_realism_args(p)


def add_realism_args(p) -> None:
    """The plant preset and its per-option overrides (docs/model.md, 'Plant presets'), the draws' seed and the
    settle hover."""
    g = add_preset_args(p)
    g.add_argument("--seed", type=seed_int, default=0,
                   help="seed of the noise and turbulence draws (0; 0 <= seed < 2^31, and so every seed derived)")
    g.add_argument("--settle-time", type=finite_float("--settle-time", 0.0, MAX_RUN_TIME, unit=" s"), default=0.0,
                   help=f"hover before the mission starts, s, excluded from the metrics (0; at most {MAX_RUN_TIME:g} "
                        "s with the mission)")


def add_preset_args(p):
    """The plant preset and its per-option overrides (:func:`plant_preset` reads them); returns their group."""
    g = p.add_argument_group("plant preset (default 'paper': the paper's ideal vehicle)")
    g.add_argument("--vehicle", default="paper",
                   help=f"the vehicle's physical constants and default load: {', '.join(VEHICLES)} (paper: Table 1; "
                        "docs/vehicles.md); --plant chooses which effects are on")
    g.add_argument("--plant", default="paper", help=f"plant preset: {', '.join(PRESETS)} (paper)")
    g.add_argument("--mixer", default=None, help="'clip' (per-rotor clipping) or 'priority' (attitude first)")
    g.add_argument("--motor-tau", type=finite_float("--motor-tau", 0.0, unit=" s"), default=None,
                   help="rotor speed time constant, s (0: instant rotors); both ways unless --motor-tau-down")
    g.add_argument("--motor-tau-down", type=finite_float("--motor-tau-down", 0.0, unit=" s"), default=None,
                   help="the time constant while a rotor slows, s (default: the vehicle's with --plant realistic, "
                        "else --motor-tau's)")
    g.add_argument("--motor-rate-max", type=float, default=None,
                   help="rotor speed rate limit, rad/s^2 ('inf': none)")
    g.add_argument("--sensors", choices=SENSORS, default=None,
                   help="'state' (the whole state, white noise per control sample, --latency late) or 'mocap-imu' "
                        "(motion capture and an IMU at their own rates and one estimator; docs/model.md, "
                        "'Sensing'); default the preset's (paper state, realistic mocap-imu)")
    g.add_argument("--noise", default=None,
                   help="measurement noise: a scale of the sensors' reference noise (state: 1 = 1 mm, 1 cm/s, "
                        "0.1 deg, 0.01 rad/s, 0.1 m/s^2 per control sample; mocap-imu: the realistic preset's; "
                        "0 = none), or pos=M,vel=M/S,att=DEG,rate=RAD/S,accel=M/S2 (mocap-imu: per sample of "
                        "the motion capture (pos, att) and the IMU (rate, accel); no vel)")
    g.add_argument("--latency", type=finite_float("--latency", 0.0, MAX_LATENCY, unit=" s"), default=None,
                   help=f"measurement latency, s: the state sensor's (a whole number of the controller's periods) "
                        f"or the motion capture's (whole physics steps); at most {MAX_LATENCY:g} s and shorter "
                        f"than the run")
    g.add_argument("--mocap-rate", type=finite_float("--mocap-rate", 0.0, 1e4, above=True, unit=" Hz"),
                   default=None, help="motion-capture sample rate with --sensors mocap-imu, Hz (120)")
    g.add_argument("--imu-latency", type=finite_float("--imu-latency", 0.0, MAX_LATENCY, unit=" s"), default=None,
                   help="the IMU's latency with --sensors mocap-imu, s (0.001; whole physics steps)")
    g.add_argument("--wind", default=None,
                   help="wind: calm, SPEED (m/s along +x), const:VX,VY,VZ, step:T,VX,VY,VZ, "
                        "gust:T0,DUR,VX,VY,VZ, dryden:W20|light|moderate|severe, joined by '+'")
    g.add_argument("--cable", choices=CABLES, default=None,
                   help="rigid (the paper's taut rod; slack is fatal), hybrid (taut/slack with jerks) or elastic "
                        "(spring-damper); default the preset's (paper rigid, realistic hybrid)")
    g.add_argument("--ground", action=argparse.BooleanOptionalAction, default=None,
                   help="a ground plane z = 0 for load and vehicle (needs a hybrid or elastic cable); default "
                        "the preset's (paper none, realistic on)")
    return g


#: ``--noise att=...`` is in degrees; the others in SI.
_NOISE_ALIASES = {"pos": "pos_std", "vel": "vel_std", "att": "euler_std", "rate": "rate_std", "accel": "accel_std"}


def _noise_option(text: str, p: PlantPreset) -> dict:
    """``--noise``: a scale of the reference noise of ``p``'s sensors, or ``key=value`` standard deviations."""
    reference = reference_noise(p)
    text = text.strip()
    if "=" not in text:
        scale = nonnegative_number(text, f"--noise must be a scale or pos=..,vel=..,att=..,rate=..,accel=.., got {text!r}",
                                   f"--noise scale must be finite and >= 0, got {text!r}")
        return {k: scale * v for k, v in reference.items()}
    try:
        given = parse_options(text, "--noise", _NOISE_ALIASES, noun="key", check=lambda v: v >= 0,
                              requirement="must be >= 0")
    except ValueError as e:
        raise CLIError(str(e)) from None
    if p.sensors == "mocap-imu" and "vel" in given:
        raise CLIError("--noise vel=: the mocap-imu sensors measure no velocity (the estimator computes it)")
    out = {k: 0.0 for k in NOISE_KEYS}
    for key, v in given.items():
        out[_NOISE_ALIASES[key]] = math.radians(v) if key == "att" else v
    return out


def vehicle_of(args) -> Vehicle:
    """The validated ``--vehicle`` (``paper`` without the option); fills the command's ``load_mass`` and
    ``cable_length`` options that were not given (None) with the vehicle's default load and cable."""
    try:
        v = vehicle(getattr(args, "vehicle", None) or "paper")
    except ValueError as e:
        raise CLIError(f"--vehicle: {e}") from None
    for option, value in (("load_mass", v.load_mass), ("cable_length", v.cable_length)):
        if hasattr(args, option) and getattr(args, option) is None:
            setattr(args, option, value)
    return v


def _motor_lag(args, p: PlantPreset, over: dict) -> None:
    """``--motor-tau`` (both ways), ``--motor-tau-down`` and a ``--motor-taus`` axis (both ways) into ``over``
    (``motor_tau_down`` only where it changes the preset's)."""
    down = p.motor_tau_down
    if getattr(args, "motor_tau", None) is not None:
        over["motor_tau"] = args.motor_tau
        down = None
    if getattr(args, "motor_taus", None) is not None:
        down = None
    if getattr(args, "motor_tau_down", None) is not None:
        down = args.motor_tau_down
    if down != p.motor_tau_down:
        over["motor_tau_down"] = down


def plant_preset(args) -> PlantPreset:
    """The validated :class:`~quadload_jax.presets.PlantPreset` of ``--plant`` flying ``--vehicle``, and its
    overrides (:func:`vehicle_of` resolves the vehicle's defaults first)."""
    v = vehicle_of(args)
    try:
        p = preset(args.plant, v.name)
    except ValueError as e:
        raise CLIError(str(e)) from None
    over = {}
    if getattr(args, "sensors", None) is not None and args.sensors != p.sensors:
        # a change of sensor model takes that model's reference noise at the preset's noise scale
        scale = 0.0 if not any(v > 0 for v in p.noise.values()) else 1.0
        over["sensors"] = args.sensors
        over["noise"] = {k: scale * v for k, v in reference_noise(p._replace(sensors=args.sensors)).items()}
    for opt, field in (("mocap_rate", "mocap_hz"), ("imu_latency", "imu_latency")):
        if getattr(args, opt, None) is not None:
            if over.get("sensors", p.sensors) != "mocap-imu":
                raise CLIError(f"--{opt.replace('_', '-')} needs --sensors mocap-imu")
            over[field] = float(getattr(args, opt))
    if getattr(args, "mixer", None) is not None:
        if args.mixer not in ("clip", "priority"):
            raise CLIError(f"--mixer must be 'clip' or 'priority', got {args.mixer!r}")
        over["mixer"] = args.mixer
    _motor_lag(args, p, over)
    if getattr(args, "motor_rate_max", None) is not None:
        if math.isnan(args.motor_rate_max) or args.motor_rate_max <= 0:
            raise CLIError(f"--motor-rate-max must be > 0 rad/s^2 (or inf), got {args.motor_rate_max}")
        over["motor_rate_max"] = args.motor_rate_max
    if getattr(args, "noise", None) is not None:
        over["noise"] = _noise_option(args.noise, p._replace(sensors=over.get("sensors", p.sensors)))
    if getattr(args, "latency", None) is not None:
        over["latency"] = args.latency
    if getattr(args, "wind", None) is not None:
        try:
            parse_wind(args.wind)
        except ValueError as e:
            raise CLIError(f"--wind: {e}") from None
        over["wind"] = args.wind
    if getattr(args, "cable", None) is not None:
        over["cable"] = args.cable
    if getattr(args, "ground", None) is not None:
        over["ground"] = bool(args.ground)
        if args.ground and over.get("cable", p.cable) == "rigid":
            raise CLIError("--ground needs a cable that can go slack: --cable hybrid or --cable elastic")
    elif over.get("cable") == "rigid":
        over["ground"] = False  # a preset's ground goes with its slack cable
    if over:
        p = p._replace(name=p.name if not over else f"{p.name}+overrides", **over)
    return p


def plant_name(args) -> str:
    """The preset's name, with ``+overrides`` when options changed it."""
    return plant_preset(args).name


def plant_model(args, controller, **force):
    """The static :class:`~quadload_jax.simulation.rollout.PlantModel` of the options for ``controller`` (its period
    fixes the latency's whole number of periods)."""
    p = plant_preset(args)
    try:
        model = model_of(p, controller.control_every * args.dt, **force)
    except ValueError as e:
        raise CLIError(f"--latency: {e}") from None
    if model.sensors is not None:
        try:
            suite_steps(model.sensors, args.dt)
        except ValueError as e:
            raise CLIError(f"--sensors mocap-imu at --dt {args.dt:g}: {e}") from None
    return model


def environment(args, dtype):
    """The :class:`~quadload_jax.model.environment.Environment` of the options."""
    try:
        return environment_of(plant_preset(args), dtype)
    except ValueError as e:
        raise CLIError(str(e)) from None


def measurement_noise(args) -> tuple:
    """(position std m, attitude std rad) of the options (for the MPC's estimator covariances)."""
    return measurement_stds(plant_preset(args))
