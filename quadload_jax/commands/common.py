"""What every subcommand shares: the one-line error, the parser, number and list options, the plant options
and their validation, precision, controllers, gains files, the load-mass lift check.

The command line is the boundary: input is validated here and a bad value raises :class:`CLIError`
(printed by :func:`quadload_jax.cli.main` as one line, exit code 2); precision (``--x64``) and the CPU
device count are set here, never by library code.  Nothing outside ``commands/`` and ``cli`` imports this
package.

The plant and mission options are :mod:`.plant_options`'s, :class:`CLIError` and :class:`Parser` are
:mod:`.errors`'s (all re-exported here).
"""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp

from ..controllers.registry import (REGISTRY, controller_family, controller_names, controller_options,
                                    get_controller, scaled_to_vehicle, takes_switching)
from ..controllers.gains_io import gains_to_dict, load_gains
from ..io import OutputError, check_output_dir as _check_output_dir, check_output_file
from ..missions.square import Mission, square_mission
from ..missions.spec import parse_mission
from ..options import (CPU_DEVICES_PER_CORE, MAX_LOG_SAMPLES, MAX_RUN_TIME, MAX_STEPS, MIN_CPU_DEVICE_CAP,
                       MIN_LOAD_MASS, REACH_MARGIN, max_cpu_devices, whole_number)
from ..missions.library import peak_specific_thrust, total_duration
from ..model.params import lift_limit, make_params, max_total_thrust
from ..model.vehicles import max_thrust, vehicle
from ..presets import params_kwargs, state_latency
from ..simulation.rollout import SimConfig, log_every_steps
from ..sweep.grid import GridError, parse_values
from .errors import CLIError, Parser, nonnegative_number  # noqa: F401  (re-exported)
from .limits import finite_float  # noqa: F401  (the commands' too)
from .plant_options import (add_plant_args, add_realism_args, environment, measurement_noise,  # noqa: F401
                            plant_model, plant_name, plant_preset, vehicle_of)  # (re-exported)


def grid_call(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` of :mod:`quadload_jax.sweep.grid`, its ``GridError`` as a :class:`CLIError`."""
    try:
        return fn(*args, **kwargs)
    except GridError as e:
        raise CLIError(str(e)) from None


def values(text: str, option: str, **kw) -> tuple:
    """:func:`quadload_jax.sweep.grid.parse_values` with its error as a :class:`CLIError`."""
    return grid_call(parse_values, text, option, **kw)


def names_list(text: str, option: str, *, unique: bool = True) -> list:
    """A comma list of names (empty or, with ``unique``, repeated names refused)."""
    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items:
        raise CLIError(f"{option} is empty")
    if unique and len(set(items)) != len(items):
        raise CLIError(f"{option} names a controller twice: {text!r}" if option == "--controllers"
                       else f"{option} repeats a name: {text}")
    return items


def output_dir(path: str, flag: str = "--out") -> str:
    """:func:`quadload_jax.io.check_output_dir` with its error as a :class:`CLIError`."""
    try:
        return _check_output_dir(path, flag)
    except OutputError as e:
        raise CLIError(str(e)) from None


def output_file(path: str, what: str, suffixes: tuple | None = None) -> str:
    """:func:`quadload_jax.io.check_output_file` with its error as a :class:`CLIError`."""
    try:
        return check_output_file(path, what, suffixes)
    except OutputError as e:
        raise CLIError(str(e)) from None


def set_precision(x64: bool):
    """Turn on float64 for this process when ``x64`` (the command boundary's choice); returns the dtype."""
    if x64:
        jax.config.update("jax_enable_x64", True)
    return jnp.float64 if x64 else jnp.float32


def check_run(duration: float, dt: float, *, latency: float = 0.0, log_every: int | None = None,
              members: int = 1) -> None:
    """Refuse a run beyond the run-length limits (docs/inputs.md): longer than :data:`MAX_RUN_TIME`, more
    than :data:`MAX_STEPS` physics steps of ``dt`` s, a latency not shorter than the run, or, for runs that
    keep their logs (``log_every`` steps per sample, ``members`` runs in one call), more than
    :data:`MAX_LOG_SAMPLES` logged samples together."""
    if not duration <= MAX_RUN_TIME:
        raise CLIError(f"the run lasts {duration:.7g} s, more than the {MAX_RUN_TIME:g} s a run may last")
    steps = duration / dt
    if not steps <= MAX_STEPS:
        raise CLIError(f"the run takes {steps:.6g} physics steps of {dt:g} s, more than the {MAX_STEPS:.0e} a run "
                       "may take: a larger --dt or a shorter run")
    if not latency < duration:
        raise CLIError(f"--latency {latency:g} s is not shorter than the {duration:g} s run")
    if log_every is not None and (steps // log_every) * members > MAX_LOG_SAMPLES:
        raise CLIError(f"the log would hold {int(steps // log_every) * members:.3g} samples, more than the "
                       f"{MAX_LOG_SAMPLES:.0e} a log may hold: a larger --log-every or a shorter run")


def check_load_masses(masses, option: str = "") -> None:
    """Refuse a load mass that is not finite or is below :data:`MIN_LOAD_MASS` (``option``: its source, for
    the message)."""
    for m in masses:
        if not (math.isfinite(m) and m >= MIN_LOAD_MASS):
            raise CLIError(f"{option + ': ' if option else ''}load mass {m:g} kg: a load must be finite and at least "
                           f"{MIN_LOAD_MASS:g} kg")


def check_mission_reach(mission, mass: float, limit: float | None, what: str | None = None, *,
                        vehicle_name: str = "paper") -> None:
    """Refuse ``mission`` (``what``: its name in the message; default the square's or ``--mission``) when
    its peak specific thrust times the vehicle (``vehicle_name``'s mass) and ``mass`` kg asks more than the
    thrust limit ``limit`` N (None: the vehicle's) within :data:`REACH_MARGIN`; a reference that is not finite
    is refused too."""
    if what is None:
        what = (f"the square mission (--edge-length {float(mission.edge_length):g} m)" if isinstance(mission, Mission)
                else "--mission")
    v = vehicle(vehicle_name)
    limit = max_thrust(v) if limit is None else limit
    need = peak_specific_thrust(mission) * (v.quad_mass + mass)
    if not need <= limit * (1.0 + REACH_MARGIN):
        raise CLIError(f"{what} demands {need:.3g} N of thrust at its peak acceleration with {mass:g} kg, more "
                       f"than the rotors' {limit:.3g} N: slow it down or lighten it")


def check_release_times(times, duration: float, option: str) -> None:
    """Refuse a release time (s) outside the ``duration`` s run: it would never release."""
    if not max(times) < duration:
        raise CLIError(f"{option} must lie inside the {duration:g} s run, got {max(times):g} s")


def check_liftable(masses, total_thrust: float | None, where: str = "", *, vehicle_name: str = "paper") -> None:
    """Refuse a load heavier than the total thrust limit (N; None: the vehicle's, ``inf``: none) can hold
    besides the vehicle ``vehicle_name`` (:func:`~quadload_jax.model.params.lift_limit`)."""
    v = vehicle(vehicle_name)
    if total_thrust is None:
        total_thrust = max_thrust(v)
    lift = lift_limit(total_thrust, v.quad_mass)
    heavy = max(masses)
    if heavy > lift * (1 + 1e-12):
        raise CLIError(
            f"load mass {heavy} kg is beyond what the rotors can lift: the maximum total thrust "
            f"{total_thrust:.2f} N{where} holds at most {lift:.3f} kg besides the {v.quad_mass} kg vehicle")


def thrust_option(args) -> float | None:
    """The total thrust limit the options give, N (None: the default; ``inf``: ``--no-thrust-limit``)."""
    if args.no_thrust_limit and args.max_thrust is not None:
        raise CLIError("give --max-thrust or --no-thrust-limit, not both")
    if args.max_thrust is not None and not (args.max_thrust > 0):
        raise CLIError(f"--max-thrust must be > 0 N, got {args.max_thrust}")
    return math.inf if args.no_thrust_limit else args.max_thrust


def plant_setup(args, load_masses, *, check_lift: bool = True, check_reach: bool = True):
    """Validate the plant options (:func:`add_plant_args`) and build ``(params, mission, duration, dtype)``.

    ``load_masses``: every load mass the command will fly (kg); with ``check_lift`` the heaviest must be
    liftable at the thrust limit of the options (a command with a grid of limits checks it itself), with
    ``check_reach`` the mission's (the square's too) peak thrust within the rotors' reach with the heaviest
    (:func:`check_mission_reach`; a sweep checks its lightest at its largest limit, or its scaled copies,
    itself).  Sets float64 on with ``args.x64``.
    """
    dtype = set_precision(args.x64)
    plant = plant_preset(args)  # (first: it fills the vehicle's load and cable where none was given)
    if not (args.cable_length > 0):
        raise CLIError(f"--cable-length must be > 0 m, got {args.cable_length}")
    thrust = thrust_option(args)
    if not (args.edge_length > 0):
        raise CLIError(f"--edge-length must be > 0 m, got {args.edge_length}")
    if not (args.band_deg > 0):
        raise CLIError(f"--band-deg must be > 0 deg, got {args.band_deg}")
    check_load_masses(load_masses)
    try:
        params = make_params(load_masses[0], cable_length=args.cable_length,
                             rotor_speed_max=math.inf if args.no_thrust_limit else None,
                             max_total_thrust=args.max_thrust, dtype=dtype, **params_kwargs(plant))
        settle = getattr(args, "settle_time", 0.0)
        mission = square_mission(edge_length=args.edge_length, settle_time=settle, dtype=dtype)
    except ValueError as e:
        raise CLIError(str(e)) from None
    spec = getattr(args, "mission", None)
    if spec is not None:
        try:
            other = parse_mission(spec, start=tuple(float(v) for v in mission.start), settle_time=settle, dtype=dtype)
        except ValueError as e:
            raise CLIError(f"--mission: {e}") from None
        mission = mission if other is None else other
    if check_lift:
        check_liftable(load_masses, thrust, vehicle_name=plant.vehicle)
    if check_reach:  # within the rotors' reach at its worst instant, the square as every mission
        check_mission_reach(mission, max(load_masses), float(max_total_thrust(params)), vehicle_name=plant.vehicle)
    duration = total_duration(mission) if args.duration is None else args.duration
    return params, mission, duration, dtype


def sim_config(args, duration: float, controller, *, keep_log: bool = False) -> SimConfig:
    """The :class:`~quadload_jax.simulation.rollout.SimConfig` of the options (``--dt``, ``--log-every``), the run
    held to :func:`check_run` (its logged samples too with ``keep_log``)."""
    if args.log_every is not None and args.log_every < 1:
        raise CLIError(f"--log-every must be >= 1, got {args.log_every}")
    log_every = log_every_steps(args.dt, controller.control_every, args.log_every)
    check_run(duration, args.dt, latency=plant_preset(args).latency if hasattr(args, "plant") else 0.0,
              log_every=log_every if keep_log else None)
    n_steps = int(round(duration / args.dt))
    if n_steps < log_every:
        raise CLIError(f"--duration {duration} s is shorter than one log interval ({log_every * args.dt} s)")
    model = plant_model(args, controller) if hasattr(args, "plant") else SimConfig().model
    return SimConfig(dt=args.dt, duration=duration, log_every=log_every, model=model)


def sensor_delay(args) -> float:
    """The state sensor's latency of the command's plant options, s (0 with the ``mocap-imu`` sensors or
    without plant options): what a controller that predicts over its measurement's delay is built for."""
    return state_latency(plant_preset(args)) if hasattr(args, "plant") else 0.0


def build_controller(name: str, *, dt: float, switching: str | None = None, x64: bool = False,
                     measurement_noise: tuple | None = None, latency: float | None = None):
    """``(controller, default_gains)`` of a registered name, with the options the command line sets
    (``measurement_noise``: (position std m, attitude std rad) for an estimator's covariances; ``latency``:
    the state sensor's, s, :func:`sensor_delay`)."""

    if name not in controller_names():
        raise CLIError(f"unknown controller {name!r}; choose from {', '.join(controller_names())}")
    try:
        return get_controller(name, dtype=jnp.float64 if x64 else jnp.float32,
                              **controller_options(name, physics_dt=dt, switching=switching,
                                                   measurement_noise=measurement_noise, latency=latency))
    except ImportError as e:
        raise CLIError(f"controller {name!r} is not available: {e}") from None
    except ValueError as e:  # a design the options do not allow (the MPC's periods against --dt)
        raise CLIError(f"--controller {name}: {e}") from None


def vehicle_gains(args, name: str, gains):
    """Controller ``name``'s default ``gains`` for the options' vehicle
    (:func:`~quadload_jax.controllers.registry.scaled_to_vehicle`; the paper vehicle's: ``gains`` itself)."""
    v = vehicle_of(args)
    return scaled_to_vehicle(name, gains, v.quad_mass, v.inertia, v.arm_length)


def vehicle_gains_fields(args, controllers: dict) -> dict:
    """``{family: gains-file fields}`` of the default gains the options' vehicle changes, for a sweep's spec
    (``controllers``: name -> (controller, default gains); a ``--gains`` file replaces them)."""
    out = {}
    for name, (_, gains) in controllers.items():
        scaled = vehicle_gains(args, name, gains)
        if scaled is not gains and REGISTRY[controller_family(name)].file_fields is not None:
            out[controller_family(name)] = gains_to_dict(controller_family(name), scaled)
    return out


def check_switching(switching: str | None, names) -> None:
    """Refuse ``--switching`` unless a controller of ``names`` takes it: a family with a switching option,
    under its own name (a variant such as ``smc-sat`` fixes its law)."""
    if switching is None:
        return
    if not any(takes_switching(n) for n in names):
        takers = [f for f in REGISTRY if takes_switching(f)]
        raise CLIError(f"--switching applies to the {', '.join(takers)} controller only")


def gains_file(path: str, name: str, dtype):
    """Gains of controller ``name`` from a gains file (its family must match the file's)."""
    try:
        _, gains = load_gains(path, expected_controller=controller_family(name), dtype=dtype)
    except ValueError as e:
        raise CLIError(str(e)) from None
    return gains


def load_estimate(text: str):
    """``--load-estimate``: ``'none'``, ``'true'`` or a mass >= 0 kg (float)."""
    if text in ("none", "true"):
        return text
    return nonnegative_number(text, f"--load-estimate must be 'none', 'true' or a mass in kg, got {text!r}",
                              f"--load-estimate must be a finite mass >= 0 kg, got {text!r}")


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask; ``os.cpu_count()`` where there is none)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def set_cpu_devices(text) -> int | None:
    """Apply ``--cpu-devices N|auto`` (``jax_num_cpu_devices``); must run before JAX executes anything.

    ``None`` (the option not given) is the default, one CPU device per usable core (:func:`usable_cores`),
    so a sharded batch uses every core; it quietly keeps the devices JAX already has when JAX has already
    run in this process (a command called from Python) or ``XLA_FLAGS`` sets the host device count.
    Returns the count set, or None where nothing was set."""
    if text is None:
        n = usable_cores()
        if n < 2 or "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
            return None
        try:
            jax.config.update("jax_num_cpu_devices", n)
        except RuntimeError:  # JAX already started in this process: keep its devices
            return None
        return n
    if text == "auto":
        n = usable_cores()
    else:
        n = whole_number(text, CLIError, f"--cpu-devices must be a count or 'auto', got {text!r}",
                         1, lambda n: f"--cpu-devices must be >= 1, got {n}",
                         max_cpu_devices(), lambda n: f"--cpu-devices {n} is more than the {max_cpu_devices()} this "
                         f"machine may be split into ({CPU_DEVICES_PER_CORE} per core, at least {MIN_CPU_DEVICE_CAP})")
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:
        raise CLIError("--cpu-devices must be set before JAX has run anything in this process") from None
    return n


def gains_files(paths, names, dtype) -> dict:
    """``--gains`` files -> {controller family: gains fields}, each checked as the run's ``dtype`` holds it;
    each family once, and one that is swept."""
    out = {}
    families = {controller_family(n) for n in names}
    for path in paths:
        try:
            fam, g = load_gains(path, dtype=dtype)
        except ValueError as e:
            raise CLIError(str(e)) from None
        if fam in out:
            raise CLIError(f"--gains gives {fam} gains twice")
        if fam not in families:
            raise CLIError(f"--gains {path} holds {fam} gains but no {fam} controller is swept")
        out[fam] = gains_to_dict(fam, g)
    return out
