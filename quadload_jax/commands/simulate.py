"""``quadload simulate``: one closed loop on the square mission (or a pickup, set-down or release scenario with
a cable that can go slack); metrics printed, log (NPZ) and figure (PNG) written."""

from __future__ import annotations

import json
import math
import os

import jax
import numpy as np

from ..simulation import executables
from ..model import plant
from ..model.cable import make_cable_params
from ..controllers.common import prepared_gains
from ..controllers.registry import with_load_estimate
from ..io import atomic_write
from ..simulation.metrics import METRIC_NAMES, episodes
from ..missions.square import mission_duration
from ..simulation.records import Conditions, Output
from ..simulation.rollout import simulate
from ..viz.animate import MAX_FPS, MAX_SIDE, MIN_SIDE, check_options, parse_size
from ..missions.library import start_point, start_yaw
from ..missions.load_handling import parse_scenario, scenario_metrics, scenario_setup
from ..missions.schedules import SCHEDULE_HELP, initial_mass, make_load_schedule, parse_schedule_points
from ..options import MAX_FILE_BYTES, MAX_RUN_TIME, MIN_LOAD_MASS
from .common import (sensor_delay, CLIError, add_plant_args, build_controller, check_release_times, check_switching, environment,
                     finite_float, gains_file, load_estimate, measurement_noise, output_file, plant_setup,
                     set_precision, sim_config, plant_name, plant_preset, vehicle_gains, vehicle_of)


def add_parser(subparsers):
    """Add ``simulate`` to ``subparsers``; returns its parser."""
    sim = subparsers.add_parser("simulate", help="run one closed loop on the square mission and print its metrics")
    sim.add_argument("--controller", default="pd", help="pd, smc or mpc (variants: smc-sat, smc-tanh, mpc-plain)")
    sim.add_argument("--load-mass", type=finite_float("--load-mass"), default=None,
                     help=f"m_L, kg (default: the vehicle's, paper 0.3; at least {MIN_LOAD_MASS:g})")
    sim.add_argument("--initial-swing", type=finite_float("--initial-swing"), default=0.0,
                     help="initial cable angle off the vertical in the x-z plane, deg")
    sim.add_argument("--out", default=None, help="write the logged series to this .npz")
    sim.add_argument("--plot", default=None, help="write Figs. 5/7/8/10 analogues to this .png")
    sim.add_argument("--animate", default=None, metavar="PATH",
                     help="write a 3-D animation of the flight to this .gif or .mp4 (docs/animations.md)")
    sim.add_argument("--fps", type=finite_float("--fps"), default=None,
                     help=f"the animation's frames per second of flight, real time (20; > 0, at most {MAX_FPS:g})")
    sim.add_argument("--size", default=None, metavar="WxH",
                     help=f"the animation's frame size in pixels (800x600; each {MIN_SIDE}..{MAX_SIDE}, even for .mp4)")
    sim.add_argument("--json", action="store_true", help="print the metrics as JSON")
    sim.add_argument("--gains", default=None,
                     help=f"gains file (JSON, as written by quadload tune; at most {MAX_FILE_BYTES / 1e6:g} MB)")
    sim.add_argument("--load-schedule", default=None, metavar="SPEC", help=SCHEDULE_HELP)
    add_plant_args(sim)
    c = sim.add_argument_group("cable and ground (--cable and --ground: see the plant preset options)")
    c.add_argument("--restitution", type=finite_float("--restitution"), default=None,
                   help="coefficient of restitution of the hybrid cable's jerk, in [0, 1] (0)")
    c.add_argument("--cable-stiffness", type=finite_float("--cable-stiffness"), default=None,
                   help="elastic cable stiffness EA/L, N/m (> 0; 1e4)")
    c.add_argument("--cable-damping", type=finite_float("--cable-damping"), default=None,
                   help="elastic cable damping, N s/m (>= 0; 5)")
    c.add_argument("--ground-friction", type=finite_float("--ground-friction"), default=None,
                   help="Coulomb friction of the load on the ground (>= 0; 0.5)")
    c.add_argument("--scenario", default=None, metavar="SPEC",
                   help="pickup[:rate=M_S,height=M], setdown[:rate=,height=] or release[:time=S] "
                        f"(needs --cable hybrid or elastic; the ground is on; at most {MAX_RUN_TIME:g} s, a release "
                        "inside the run)")
    return sim


def _cable_setup(args, dtype):
    """``(cable, ground, CableParams or None, Scenario or None)`` of the cable options, validated."""
    preset_ = plant_preset(args)
    cable = preset_.cable
    scenario = None
    if args.scenario is not None:
        try:
            scenario = parse_scenario(args.scenario)
        except ValueError as e:
            raise CLIError(f"--scenario: {e}") from None
        if cable == "rigid":
            raise CLIError("--scenario needs a cable that can go slack: --cable hybrid or --cable elastic")
        if args.load_schedule is not None or args.initial_swing or args.mission is not None:
            raise CLIError("--scenario sets the mission and the start: no --mission, --load-schedule or "
                           "--initial-swing")
    given = {k: v for k, v in (("restitution", args.restitution), ("stiffness", args.cable_stiffness),
                               ("damping", args.cable_damping), ("friction", args.ground_friction)) if v is not None}
    if cable == "rigid":
        if given:
            raise CLIError("--restitution, --cable-stiffness, --cable-damping and --ground-friction need --cable "
                           "hybrid or elastic")
        return "rigid", False, None, None
    try:
        cable_params = make_cable_params(**given, dtype=dtype)
    except ValueError as e:
        name = str(e).split()[0]
        flag = {"restitution": "--restitution", "stiffness": "--cable-stiffness", "damping": "--cable-damping",
                "friction": "--ground-friction"}[name]
        raise CLIError(f"{flag}: {e}") from None
    if scenario is not None and args.ground is False:
        raise CLIError("--scenario needs the ground: drop --no-ground")
    return cable, bool(preset_.ground or scenario is not None), cable_params, scenario


def _schedule_points(args, estimate):
    """``(times, masses)`` of ``--load-schedule`` (None without one) and every load mass (kg) the run flies;
    with a schedule, ``args.load_mass`` becomes its mass at t = 0."""
    if args.load_schedule is None:
        return None, [args.load_mass]
    try:
        schedule_pts = parse_schedule_points(args.load_schedule)
    except ValueError as e:
        raise CLIError(str(e)) from None
    if estimate == "true":
        raise CLIError("--load-estimate true is ambiguous with --load-schedule (the controller is not told "
                       "of the changes): give 'none' or a mass in kg")
    args.load_mass = initial_mass(args.load_schedule)
    return schedule_pts, [args.load_mass] + list(schedule_pts[1])


def _print_metrics(args, metrics: dict, status: int, config, cable: str, scenario: bool, realistic: bool) -> None:
    """Print the run's metrics and status: one JSON object with ``--json``, else a heading and a line each."""
    if args.json:
        extra = {"plant": plant_name(args), "seed": args.seed} if realistic else {}
        extra.update({"vehicle": args.vehicle} if args.vehicle != "paper" else {})
        if cable != "rigid":
            extra.update({"cable": cable, "scenario": args.scenario})
        print(json.dumps({"controller": args.controller, "load_mass_kg": args.load_mass, **extra,
                          "load_schedule": args.load_schedule, "status": status,
                          "status_text": plant.describe_status(status), **metrics}))
        return
    load = (f"load schedule {args.load_schedule!r}" if args.load_schedule is not None
            else f"load mass {args.load_mass} kg")
    print(f"controller {args.controller}, {load}, {config.duration} s at dt = "
          f"{config.dt} s, load estimate {args.load_estimate}"
          + (f", plant {plant_name(args)}, seed {args.seed}" if realistic else "")
          + (f", cable {cable}" + (f", scenario {args.scenario}" if scenario else "") if cable != "rigid" else ""))
    for k, v in metrics.items():
        print(f"  {k:<16s} {v:.6g}")
    print(f"  status           {status} ({plant.describe_status(status)})")


def _write_log(out: str, args, log, metrics: dict, status: int, config, cable: str, scenario: bool,
               arm_length: float) -> None:
    """Write the logged series, the final status, the run's settings (the vehicle's arm length, m, for the
    viewer) and its metrics (JSON) to the NPZ ``out`` (atomically)."""
    data = {k: v for k, v in log._asdict().items() if v is not None}
    data["final_status"] = np.int32(status)
    data["load_mass_kg"] = np.float64(args.load_mass)  # initial; the series is data["load_mass"]
    if args.load_schedule is not None:
        data["load_schedule"] = np.array(args.load_schedule)
    data["cable_length"] = np.float64(args.cable_length)
    data["arm_length"] = np.float64(arm_length)
    data["dt"] = np.float64(config.dt)
    data["controller"] = np.array(args.controller)
    data["cable_model"] = np.array(cable)
    if scenario:
        data["scenario"] = np.array(args.scenario)
    data["metrics_json"] = np.array(json.dumps(metrics))
    atomic_write(out, lambda fh: np.savez(fh, **data))


def _animation_options(args):
    """``(path, fps, (width, height))`` of ``--animate``, ``--fps`` and ``--size`` (validated), or None
    without ``--animate``."""
    if args.animate is None:
        if args.fps is not None or args.size is not None:
            raise CLIError("--fps and --size need --animate PATH")
        return None
    path = output_file(args.animate, "animation", (".gif", ".mp4"))
    try:
        size = parse_size(args.size) if args.size is not None else (800, 600)
        _, fps, size = check_options(path, 20.0 if args.fps is None else args.fps, size)
    except ValueError as e:
        msg = str(e)
        flag = "--fps" if msg.startswith("fps") else "--size" if msg.startswith(("size", "an .mp4")) else "--animate"
        raise CLIError(f"{flag}: {msg}") from None
    return path, fps, size


def run(args) -> int:
    """Validate, run one jitted rollout, print the metrics, write the NPZ, the figure and the animation."""
    if not (abs(args.initial_swing) < 90.0):
        raise CLIError(f"--initial-swing must be within (-90, 90) deg (load below the vehicle), got {args.initial_swing}")
    set_precision(args.x64)  # before anything builds arrays (the controller's gains)
    vehicle_of(args)  # --vehicle, and its load and cable where none is given
    out = output_file(args.out, "output", (".npz",)) if args.out else None
    plot = output_file(args.plot, "plot", (".png", ".pdf", ".svg")) if args.plot else None
    animation = _animation_options(args)
    estimate = load_estimate(args.load_estimate)
    check_switching(args.switching, [args.controller])
    controller, gains = build_controller(args.controller, dt=args.dt, switching=args.switching, x64=args.x64,
                                         measurement_noise=measurement_noise(args), latency=sensor_delay(args))
    gains = vehicle_gains(args, args.controller, gains)
    if args.gains:
        gains = gains_file(args.gains, args.controller, gains.load_mass_estimate.dtype)
    schedule_pts, masses = _schedule_points(args, estimate)
    params, mission, duration, dtype = plant_setup(args, masses)
    cable, ground, cable_params, scenario = _cable_setup(args, dtype)
    state0 = plant.hover_state(params, start_point(mission), math.radians(args.initial_swing), yaw=start_yaw(mission))
    init_cable = release = None
    if scenario is not None:
        stiffness = cable_params.stiffness if cable == "elastic" else None  # (elastic: start at the static stretch)
        mission, state0, init_cable, release = scenario_setup(scenario, params, dtype, stiffness)
        if args.duration is None and scenario.name != "release":
            duration = mission_duration(mission)
        if release is not None:
            check_release_times([release], duration, "--scenario release:time")
    config = sim_config(args, duration, controller, keep_log=True)
    config = config._replace(model=config.model._replace(cable=cable, ground=ground))

    schedule = make_load_schedule(*schedule_pts, dtype=dtype) if schedule_pts is not None else None
    if estimate == "true":
        gains = with_load_estimate(gains, args.load_mass)
    elif estimate != "none":
        gains = with_load_estimate(gains, estimate)
    realistic = not config.model.is_ideal()
    gains = prepared_gains(controller, gains)
    keep_log = bool(out or plot or animation) or scenario is not None  # the series only where something reads them
    output = Output(episodes(mission, config.duration), keep_log, args.band_deg)
    static = {"controller": controller, "config": config, "output": output}
    inputs = {"conditions": Conditions(load_schedule=schedule,
                                       environment=environment(args, dtype) if realistic else None,
                                       key=jax.random.PRNGKey(args.seed) if realistic else None,
                                       cable_params=cable_params, release_time=release, init_cable=init_cable)}
    # the controller is what build_controller makes of these (a later run loads the compiled program)
    program = ("simulate", args.controller, args.dt, args.switching, bool(args.x64), measurement_noise(args),
               config, output)
    res = executables.call(simulate, repr(program), (params, gains, mission, state0), inputs, static)
    metrics = {k: float(res.metrics[k]) for k in METRIC_NAMES}
    status = int(res.status)
    log = jax.tree_util.tree_map(np.asarray, res.log) if keep_log else None
    if scenario is not None:
        metrics.update({k: float(v) for k, v in scenario_metrics(log, release_time=release).items()})

    _print_metrics(args, metrics, status, config, cable, scenario is not None, realistic)
    if out:
        _write_log(out, args, log, metrics, status, config, cable, scenario is not None, float(params.arm_length))
    if plot:
        from ..plots import plot_runs, plot_scenario  # matplotlib, only when a figure is asked for

        title = f"{args.controller}, m_L = {args.load_mass} kg"
        title += f", {args.scenario}, {cable} cable" if scenario else ""
        draw = plot_scenario if scenario is not None else plot_runs
        atomic_write(plot, lambda fh: draw({args.controller: log}, fh, title, fmt=os.path.splitext(plot)[1][1:]))
    if animation:
        from ..viz.animate import animate_run

        data = {**log._asdict(), "cable_model": np.array(cable)}
        animate_run(data, animation[0], fps=animation[1], size=animation[2], arm_length=float(params.arm_length),
                    title=f"{args.controller}, m_L = {args.load_mass} kg" + (f", {args.scenario}" if scenario else ""))
    return 0
