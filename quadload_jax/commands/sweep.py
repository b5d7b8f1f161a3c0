"""``quadload sweep``: the options of a dense sweep, validated into a :class:`~quadload_jax.sweep.SweepSpec`,
then :func:`quadload_jax.sweep.run_sweep` and its report (Tables 3 and 4 for the paper's masses; with
``--seeds`` the seed means and the seeds summary)."""

from __future__ import annotations

import math
import os
import sys

import jax.numpy as jnp
import numpy as np

from ..controllers.registry import takes_switching
from ..paper import PAPER_MASSES
from ..missions.library import reference_samples, scale_mission
from ..model.vehicles import vehicle
from ..presets import is_stochastic
from ..sweep import SweepError, SweepSpec, describe, print_report, run_sweep, write_figures
from ..sweep import ray as sweep_ray
from ..options import GAIN_SCALE_MAX, GAIN_SCALE_MIN, MAX_FILE_BYTES, MAX_GRID_RUNS, MIN_LOAD_MASS, max_cpu_devices
from ..sweep.grid import (SEED, check_gain_fields, check_size, make_grid, parse_gain_scale, parse_nonnegative,
                          seed_values)
from ..sweep.store import RESULTS, SEEDS_SUMMARY
from . import scenario_sweep, sweep_logs
from .limits import whole_int
from .common import (sensor_delay, CLIError, add_plant_args, gains_files, build_controller, check_liftable, check_mission_reach,
                     finite_float, grid_call, load_estimate, measurement_noise, names_list, output_dir, plant_model, plant_preset,
                     plant_setup, set_cpu_devices, set_precision, sim_config, thrust_option, values,
                     vehicle_gains_fields)

HELP = ("batched sweeps over grids of load mass, cable length, thrust, gains, motor lag, wind, noise and seeds "
        "(Tables 3, 4 for the paper's masses)")


def add_parser(subparsers):
    """Add ``sweep`` to ``subparsers``; returns its parser."""
    p = subparsers.add_parser("sweep", help=HELP)
    add_arguments(p)
    return p


def add_arguments(p) -> None:
    """The ``sweep`` options."""
    p.add_argument("--controllers", default="pd,smc,mpc", help="comma-separated: pd,smc,mpc")
    p.add_argument("--masses", default="paper",
                   help=f"load masses, kg: 'paper' (0.005, 0.05, ..., 0.5), a comma list, or start:stop:count (each "
                        f"at least {MIN_LOAD_MASS:g} kg; every grid at most {MAX_GRID_RUNS:.0e} values, and the sweep "
                        f"{MAX_GRID_RUNS:.0e} runs)")
    p.add_argument("--out", required=True, help="output directory (results.csv, manifest.json, chunks/)")
    p.add_argument("--figures", action="store_true", help="also write the Figs. 5-11 analogues (PNG)")
    p.add_argument("--gains", action="append", default=None, metavar="FILE",
                   help="gains file (as written by quadload tune) for the controllers of its family; repeatable "
                        f"(at most {MAX_FILE_BYTES / 1e6:g} MB each)")
    add_plant_args(p)
    g = p.add_argument_group("grids (each a comma list or start:stop:count; the sweep is their Cartesian product)")
    g.add_argument("--cable-lengths", default=None, help="cable lengths L, m (instead of --cable-length)")
    g.add_argument("--max-thrusts", default=None, help="total thrust limits 4 b w_max^2, N ('inf': none)")
    g.add_argument("--rotor-speeds-max", default=None, help="per-rotor speed limits w_max, rad/s ('inf': none)")
    g.add_argument("--gain-scales", action="append", default=None, metavar="[[CTRL.]FIELD=]VALUES",
                   help="scale all gains by each value, or one gains field (kp_att=0.5:2:4, pd.kd_att=1,2); "
                        f"repeatable; each value within {GAIN_SCALE_MIN:g} .. {GAIN_SCALE_MAX:g}")
    g.add_argument("--mission-scales", default=None,
                   help="factors (> 0) of the mission's displacements (square: edge length; orbits: size; "
                        "waypoints: offsets from the start): its velocities and accelerations scale with them, "
                        "its timing stays")
    g.add_argument("--peak-accels", default=None,
                   help="peak reference accelerations, m/s^2 (> 0): each member flies the mission scaled to that "
                        "peak (column peak_accel, beside its mission_scale); not with --mission-scales")
    g.add_argument("--motor-taus", default=None, help="rotor time constants, s (>= 0; instead of --motor-tau)")
    g.add_argument("--wind-speeds", default=None,
                   help="mean wind speeds, m/s (>= 0), along the horizontal direction of --wind (+x in calm air); "
                        "needs a plant with drag (--plant realistic)")
    g.add_argument("--noise-scales", default=None,
                   help="factors (>= 0) of every measurement noise std of the plant; a plant without noise "
                        "(--plant paper) scales the realistic preset's (1 mm, 1 cm/s, 0.1 deg, 0.01 rad/s, 0.1 m/s^2)")
    g.add_argument("--scenario", default=None, metavar="SPEC",
                   help="sweep a scenario instead of the square mission: pickup[:rate=,height=], "
                        "setdown[:rate=,height=] or release[:time=] (needs --cable hybrid or elastic; the ground is "
                        "on); its axes --masses, --climb-rates or --release-times, --cable-lengths, --seeds")
    g.add_argument("--climb-rates", default=None,
                   help="scenario sweep: climb (pickup) or descent (setdown) rates, m/s")
    g.add_argument("--release-times", default=None, help="scenario sweep: release times on the square mission, s")
    g.add_argument("--seeds", default=None, metavar="N",
                   help="N noise and turbulence draws: seeds --seed .. --seed + N - 1 (seeds_summary.csv; N at most "
                        f"{MAX_GRID_RUNS:.0e}, the seeds below 2^31)")
    r = p.add_argument_group("execution")
    r.add_argument("--chunk-size", type=whole_int("--chunk-size", 1, MAX_GRID_RUNS), default=None,
                   help=f"members per batched call (default: sized to the memory available; at most "
                        f"{MAX_GRID_RUNS:.0e})")
    r.add_argument("--memory-limit", type=finite_float("--memory-limit"), default=None,
                   help="GB one batched call may use per device (default: half of what is available)")
    r.add_argument("--resume", action="store_true", help="continue the interrupted sweep in --out")
    r.add_argument("--restart", action="store_true", help="discard an unfinished sweep in --out and start over")
    r.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    r.add_argument("--runner", default="local", help="'local' (all local devices, default) or 'ray'")
    r.add_argument("--ray-address", default=None, help="Ray cluster address (default: start or join a local one)")
    r.add_argument("--max-retries", type=int, default=2, help="retries of a failed chunk (2)")
    r.add_argument("--cpu-devices", default=None, metavar="N|auto",
                   help="on a CPU host, split it into N JAX devices so the sharded batch uses N cores (default and "
                        "auto: one per usable core; results of different counts differ in the last digits; at most "
                        f"4 per core of the machine, at least 8: here {max_cpu_devices()})")
    sweep_logs.add_arguments(p)


def spec_from_args(args) -> SweepSpec:
    """Validate the ``sweep`` options (CLIError on bad input) and build the :class:`SweepSpec`.  Sets the
    process's precision (``--x64``)."""
    names = names_list(args.controllers, "--controllers")
    masses = values(args.masses, "--masses", paper=PAPER_MASSES, positive=True)
    cable = None
    if args.cable_lengths is not None:
        if args.cable_length is not None:
            raise CLIError("give --cable-length or --cable-lengths, not both")
        cable = values(args.cable_lengths, "--cable-lengths", positive=True)
    thrusts = speeds = None
    if args.max_thrusts is not None or args.rotor_speeds_max is not None:
        if args.max_thrust is not None or args.no_thrust_limit:
            raise CLIError("give --max-thrust/--no-thrust-limit or a thrust grid (--max-thrusts, --rotor-speeds-max), "
                           "not both")
        if args.max_thrusts is not None and args.rotor_speeds_max is not None:
            raise CLIError("give --max-thrusts or --rotor-speeds-max, not both")
        if args.max_thrusts is not None:
            thrusts = values(args.max_thrusts, "--max-thrusts", positive=True, allow_inf=True)
        else:
            speeds = values(args.rotor_speeds_max, "--rotor-speeds-max", positive=True, allow_inf=True)
    gain_axes = [grid_call(parse_gain_scale, t, names) for t in (args.gain_scales or [])]
    plant = plant_preset(args)
    realism = _realism_axes(args, plant)
    grid = grid_call(make_grid, masses, cable, thrusts, speeds, gain_axes, **realism)
    grid_call(check_size, grid, names)
    _check_run_options(args)

    set_precision(args.x64)
    controllers = {n: build_controller(n, dt=args.dt, switching=args.switching, x64=args.x64,
                                       measurement_noise=measurement_noise(args), latency=sensor_delay(args))
                   for n in names}
    for n, (c, _) in controllers.items():
        try:
            plant_model(args, c)  # the latency must be a whole number of every controller's period
        except CLIError as e:
            raise CLIError(f"{e} ({n})") from None
    grid_call(check_gain_fields, grid, {n: g for n, (_, g) in controllers.items()})
    scaled = realism.get("peak_accels") is not None or realism.get("mission_scales") is not None
    _, mission, duration, _ = plant_setup(args, [min(masses)], check_lift=False, check_reach=False)
    estimate = load_estimate(args.load_estimate)
    if estimate not in ("none", "true"):
        raise CLIError("sweep takes --load-estimate none or true")
    # The heaviest load must be liftable at the largest thrust limit of the grid; members that cannot
    # hover at a smaller limit are run and flagged (saturation, altitude loss).
    if thrusts is not None:
        top = max(thrusts)
    elif speeds is not None:
        top = 4.0 * vehicle(plant.vehicle).thrust_coeff * max(speeds) ** 2
    else:
        top = thrust_option(args)
    check_liftable(masses, top, " (the largest of the grid)" if (thrusts or speeds) else "", vehicle_name=plant.vehicle)
    if scaled:  # each scaled copy within reach, not the mission as given
        _check_mission_axis(realism, mission, min(masses), top, plant.vehicle)
    else:  # with the lightest load at the largest limit: the heavier members are run and flagged
        check_mission_reach(mission, min(masses), top, vehicle_name=plant.vehicle)
    log_every = {n: sim_config(args, duration, c).log_every for n, (c, _) in controllers.items()}
    # --switching goes to the family that takes it, under its own name (a variant fixes its law)
    opts = {n: ({"switching": args.switching} if args.switching is not None and takes_switching(n) else {})
            for n in names}
    gains = {**vehicle_gains_fields(args, controllers),  # (the vehicle's defaults; a --gains file replaces them)
             **gains_files(args.gains or [], names, jnp.float64 if args.x64 else jnp.float32)}
    return SweepSpec(
        controllers=tuple(names), controller_options=opts, grid=grid, dt=float(args.dt), duration=float(duration),
        log_every=log_every, cable_length=float(args.cable_length if cable is None else cable[0]),
        rotor_speed_max=math.inf if args.no_thrust_limit else None, max_total_thrust=args.max_thrust,
        edge_length=float(args.edge_length), band_deg=float(args.band_deg), load_estimate=estimate,
        x64=bool(args.x64), gains=gains or None, plant=plant, seed=int(args.seed),
        settle_time=float(args.settle_time),
        mission=None if args.mission is None or args.mission.strip().lower() == "square" else args.mission.strip(),
    )


def _check_run_options(args) -> None:
    """Validate how the sweep runs: ``--memory-limit`` (GB), ``--max-retries``, ``--runner`` and
    ``--ray-address``, ``--resume``/``--restart``, and ``--out``."""
    if args.memory_limit is not None and not args.memory_limit > 0:
        raise CLIError(f"--memory-limit must be > 0 GB, got {args.memory_limit}")
    if args.max_retries < 0:
        raise CLIError(f"--max-retries must be >= 0, got {args.max_retries}")
    if args.runner not in ("local", "ray"):
        raise CLIError(f"--runner must be 'local' or 'ray', got {args.runner!r}")
    if args.ray_address is not None and args.runner != "ray":
        raise CLIError("--ray-address needs --runner ray")
    if args.resume and args.restart:
        raise CLIError("give --resume or --restart, not both")
    if args.runner == "ray" and not sweep_ray.available():
        raise CLIError(f"--runner ray needs the optional package ray ({sweep_ray.INSTALL_HINT})")
    output_dir(args.out)


def _realism_axes(args, plant) -> dict:
    """The realistic plant's grid axes (:func:`quadload_jax.sweep.grid.make_grid` keywords), validated."""
    out = {}
    if args.motor_taus is not None:
        if args.motor_tau is not None:
            raise CLIError("give --motor-tau or --motor-taus, not both")
        out["motor_taus"] = grid_call(parse_nonnegative, args.motor_taus, "--motor-taus")
    if args.wind_speeds is not None:
        out["wind_speeds"] = grid_call(parse_nonnegative, args.wind_speeds, "--wind-speeds")
        if not (any(v > 0 for v in plant.vehicle_drag) or plant.load_drag > 0):
            raise CLIError(f"--wind-speeds: the {plant.name} plant has no drag, so wind moves nothing "
                           "(use --plant realistic)")
    if args.noise_scales is not None:
        out["noise_scales"] = grid_call(parse_nonnegative, args.noise_scales, "--noise-scales")
    if args.mission_scales is not None and args.peak_accels is not None:
        raise CLIError("give --mission-scales or --peak-accels, not both")
    if args.mission_scales is not None:
        out["mission_scales"] = values(args.mission_scales, "--mission-scales", positive=True)
    if args.peak_accels is not None:
        out["peak_accels"] = values(args.peak_accels, "--peak-accels", positive=True)
    if args.seeds is not None:
        out["seeds"] = grid_call(seed_values, args.seeds, args.seed)
        noisy = is_stochastic(plant) or any(v > 0 for v in out.get("noise_scales", ()))
        if not noisy:
            print(f"quadload: --seeds on the {plant.name} plant without noise or turbulence: every seed gives "
                  "the same run", file=sys.stderr)
    return out


def _check_mission_axis(realism: dict, mission, mass: float, thrust, vehicle_name: str = "paper") -> None:
    """Refuse (CLIError, one line) a ``--peak-accels`` or ``--mission-scales`` value beyond the rotors'
    reach: the mission scaled by k (a ``--mission-scales`` factor, or a / its peak for a peak acceleration
    a) asks max_t |k a_ref(t) + g e_z| (m_q + m) of thrust, here with the lightest load ``mass`` (kg) at the
    largest thrust limit ``thrust`` (N; None: the default), as the unscaled mission's own check does."""
    unit = reference_samples(mission)[2]
    peak = float(np.max(np.linalg.norm(unit, axis=1)))
    if realism.get("peak_accels") is not None:
        option, values = "--peak-accels", realism["peak_accels"]
        if not peak > 0:
            raise CLIError("--peak-accels: the mission's reference does not accelerate")
        factors = [a / peak for a in values]
    else:
        option, values = "--mission-scales", realism["mission_scales"]
        factors = list(values)
    for v, k in zip(values, factors):
        check_mission_reach(scale_mission(mission, k), mass, thrust, f"{option} {v:g}: the mission then",
                            vehicle_name=vehicle_name)


def run(args) -> int:
    """Validate, run (or resume) the chunked sweep, merge, print the tables or a summary, write figures."""
    set_cpu_devices(args.cpu_devices)
    sweep_logs.check(args)
    if args.scenario is not None:
        return scenario_sweep.run(args)
    for flag, given in (("--climb-rates", args.climb_rates), ("--release-times", args.release_times)):
        if given is not None:
            raise CLIError(f"{flag} needs --scenario")
    spec = spec_from_args(args)
    out = os.path.abspath(args.out)
    print(describe(spec), flush=True)
    try:
        rows = run_sweep(spec, out, resume=args.resume, restart=args.restart, chunk_size=args.chunk_size,
                         memory_limit=None if args.memory_limit is None else args.memory_limit * 1e9,
                         runner=args.runner, ray_address=args.ray_address, max_retries=args.max_retries,
                         progress=not args.no_progress, save_logs=args.save_logs, log_interval=args.log_interval)
    except SweepError as e:
        raise CLIError(str(e)) from None
    print_report(rows, spec)
    if args.figures:
        paths = write_figures(spec, out)
        print(f"\nfigures: {', '.join(os.path.basename(p) for p in paths)}")
    print(f"\nwrote {os.path.join(out, RESULTS)} ({len(rows)} rows)")
    if spec.grid.axis(SEED) is not None:
        print(f"wrote {os.path.join(out, SEEDS_SUMMARY)}")
    if args.animate is not None:
        sweep_logs.animate(args, out)
    return 0
