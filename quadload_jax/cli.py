"""Command-line interface: ``quadload simulate`` (one closed loop) and ``quadload sweep`` (the comparison).

Every bad input is refused at the boundary with one line on stderr and exit code 2; nothing is written
unless the run succeeds (outputs go to a temporary file that is renamed into place).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile

from .schedules import SCHEDULE_HELP

#: Largest accepted physics step, s.  PD is stable up to ~0.1 s (saturates at 0.12 s), but the metrics
#: move by ~5 % at 10 ms against 1 ms and the 'sign' SMC chatters in proportion to dt: 20 ms is the bound.
DT_MAX = 0.02


class CLIError(Exception):
    """A user error: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage + error by default)
        raise CLIError(message)


def _finite_float(name):
    def conv(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{name} must be finite, got {text!r}")
        return v

    return conv


def _check_writable(path: str, what: str, suffixes: tuple | None = None) -> str:
    path = os.path.abspath(path)
    if os.path.isdir(path):
        raise CLIError(f"{what} {path} is a directory")
    parent = os.path.dirname(path)
    if not os.path.isdir(parent):
        raise CLIError(f"cannot write {what} {path}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise CLIError(f"cannot write {what} {path}: directory {parent} is not writable")
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise CLIError(f"cannot write {what} {path}: file is not writable")
    if suffixes and not path.lower().endswith(suffixes):
        raise CLIError(f"{what} {path} must end with one of {', '.join(suffixes)}")
    return path


def check_output_dir(path: str, flag: str = "--out") -> str:
    """Absolute path of an output directory that exists and is writable or can be created (else CLIError)."""
    out = os.path.abspath(path)
    if os.path.exists(out) and not os.path.isdir(out):
        raise CLIError(f"{flag} {out} exists and is not a directory")
    parent = os.path.dirname(out)
    if not os.path.isdir(parent) or not os.access(parent, os.W_OK):
        raise CLIError(f"cannot create output directory {out}")
    if os.path.isdir(out) and not os.access(out, os.W_OK):
        raise CLIError(f"output directory {out} is not writable")
    return out


def _atomic_write(path: str, write_fn) -> None:
    """Call ``write_fn(file_object)`` on a temporary file beside ``path``, then rename it into place."""
    parent = os.path.dirname(path)
    fd, tmp = tempfile.mkstemp(dir=parent, prefix=".tmp-", suffix=os.path.splitext(path)[1])
    try:
        with os.fdopen(fd, "wb") as fh:
            write_fn(fh)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _add_plant_args(p):
    p.add_argument("--cable-length", type=_finite_float("--cable-length"), default=0.5, help="L, m (0.5)")
    p.add_argument("--dt", type=_finite_float("--dt"), default=1e-3, help=f"physics step, s (1e-3; <= {DT_MAX})")
    p.add_argument("--duration", type=_finite_float("--duration"), default=None,
                   help="simulated time, s (default: the mission, 75 s)")
    p.add_argument("--max-thrust", type=_finite_float("--max-thrust"), default=None,
                   help="maximum total thrust 4 b w_max^2, N (default (m_q + M_max) g = 15.70 N)")
    p.add_argument("--no-thrust-limit", action="store_true", help="rotors without a speed limit")
    p.add_argument("--edge-length", type=_finite_float("--edge-length"), default=1.0,
                   help="square edge, m (1.0: the paper's profile, NOTES.md)")
    p.add_argument("--load-estimate", default="none",
                   help="controller's load-mass knowledge: 'none' (knows only m_q, default), 'true', or kg")
    p.add_argument("--log-every", type=int, default=None, help="physics steps per logged sample")
    p.add_argument("--band-deg", type=_finite_float("--band-deg"), default=0.2,
                   help="stabilisation band for t_smax, deg (0.2)")
    p.add_argument("--x64", action="store_true", help="float64 (default float32)")
    p.add_argument("--switching", choices=("sign", "sat", "tanh"), default=None,
                   help="SMC switching function (default sign)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="quadload", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)

    sim = sub.add_parser("simulate", help="run one closed loop on the square mission and print its metrics")
    sim.add_argument("--controller", default="pd", help="pd, smc or mpc (variants: smc-sat, smc-tanh, mpc-plain)")
    sim.add_argument("--load-mass", type=_finite_float("--load-mass"), default=0.3, help="m_L, kg (0.3)")
    sim.add_argument("--initial-swing", type=_finite_float("--initial-swing"), default=0.0,
                     help="initial cable angle off the vertical in the x-z plane, deg")
    sim.add_argument("--out", default=None, help="write the logged series to this .npz")
    sim.add_argument("--plot", default=None, help="write Figs. 5/7/8/10 analogues to this .png")
    sim.add_argument("--json", action="store_true", help="print the metrics as JSON")
    sim.add_argument("--gains", default=None, help="gains file (JSON, as written by quadload tune)")
    sim.add_argument("--load-schedule", default=None, metavar="SPEC", help=SCHEDULE_HELP)
    _add_plant_args(sim)

    sw = sub.add_parser("sweep", help="batched sweeps over grids of load mass, cable length, thrust, gains "
                                      "(Tables 3, 4 for the paper's masses)")
    from .bigsweep import add_sweep_arguments

    add_sweep_arguments(sw)

    from .critical_mass import add_critical_mass_parser

    add_critical_mass_parser(sub)
    try:
        from .tune import add_tune_parser
    except ImportError:  # pragma: no cover - tuner not installed
        pass
    else:
        add_tune_parser(sub)
    return parser


def _common_setup(args, load_masses):
    """Validate the plant options and build (params, mission, config, dtype)."""
    if args.x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from .mission import mission_duration, square_mission
    from .params import GRAVITY, TABLE1, make_params

    dtype = jnp.float64 if args.x64 else jnp.float32
    if not (args.dt > 0):
        raise CLIError(f"--dt must be > 0 s, got {args.dt}")
    if args.dt > DT_MAX:
        raise CLIError(f"--dt {args.dt} s is too coarse: the bound for a stable, accurate loop is {DT_MAX} s")
    if not (args.cable_length > 0):
        raise CLIError(f"--cable-length must be > 0 m, got {args.cable_length}")
    if args.no_thrust_limit and args.max_thrust is not None:
        raise CLIError("give --max-thrust or --no-thrust-limit, not both")
    if args.max_thrust is not None and not (args.max_thrust > 0):
        raise CLIError(f"--max-thrust must be > 0 N, got {args.max_thrust}")
    if not (args.edge_length > 0):
        raise CLIError(f"--edge-length must be > 0 m, got {args.edge_length}")
    if not (args.band_deg > 0):
        raise CLIError(f"--band-deg must be > 0 deg, got {args.band_deg}")
    for m in load_masses:
        if not (math.isfinite(m) and m > 0):
            raise CLIError(f"load mass must be a positive finite number of kg, got {m}")
    try:
        params = make_params(
            load_masses[0],
            cable_length=args.cable_length,
            rotor_speed_max=math.inf if args.no_thrust_limit else None,
            max_total_thrust=args.max_thrust,
            dtype=dtype,
        )
        mission = square_mission(edge_length=args.edge_length, dtype=dtype)
    except ValueError as e:
        raise CLIError(str(e)) from None
    # in float64 from the inputs (a float32 round trip would refuse exactly M_max = 0.6 kg)
    if args.no_thrust_limit:
        thrust = math.inf
    elif args.max_thrust is not None:
        thrust = args.max_thrust
    else:
        thrust = (TABLE1["quad_mass"] + TABLE1["max_payload"]) * GRAVITY
    lift = thrust / GRAVITY - TABLE1["quad_mass"]
    heavy = max(load_masses)
    if heavy > lift * (1 + 1e-12):
        raise CLIError(
            f"load mass {heavy} kg is beyond what the rotors can lift: the maximum total thrust "
            f"{thrust:.2f} N holds at most {lift:.3f} kg besides the {TABLE1['quad_mass']} kg vehicle"
        )
    duration = mission_duration(mission) if args.duration is None else args.duration
    if not (duration > 0):
        raise CLIError(f"--duration must be > 0 s, got {duration}")
    return params, mission, duration, dtype


def _config(args, duration, controller):
    from .rollout import SimConfig

    k = controller.control_every
    if args.log_every is not None:
        if args.log_every < 1:
            raise CLIError(f"--log-every must be >= 1, got {args.log_every}")
        log_every = args.log_every
    else:
        log_every = max(1, int(round(0.01 / args.dt)))  # 10 ms samples
    log_every = max(k, (log_every // k) * k)
    n_steps = int(round(duration / args.dt))
    if n_steps < log_every:
        raise CLIError(f"--duration {duration} s is shorter than one log interval ({log_every * args.dt} s)")
    return SimConfig(dt=args.dt, duration=duration, log_every=log_every)


def _controller(args, name):
    from .sweep import controller_family, controller_names, get_controller

    if name not in controller_names():
        raise CLIError(f"unknown controller {name!r}; choose from {', '.join(controller_names())}")
    opts = {}
    if args.switching is not None and name == "smc":
        opts["switching"] = args.switching
    if controller_family(name) == "mpc":
        opts["physics_dt"] = args.dt  # the MPC's sample times are multiples of the physics step
    import jax.numpy as jnp

    dtype = jnp.float64 if args.x64 else jnp.float32
    try:
        return get_controller(name, dtype=dtype, **opts)
    except ImportError as e:
        raise CLIError(f"controller {name!r} is not available: {e}") from None


def _load_gains_file(args, name, default_gains):
    """Gains from ``args.gains`` for controller ``name`` (its family must match the file's)."""
    from .gains_io import load_gains
    from .sweep import controller_family

    try:
        _, gains = load_gains(args.gains, expected_controller=controller_family(name),
                              dtype=default_gains.load_mass_estimate.dtype)
    except ValueError as e:
        raise CLIError(str(e)) from None
    return gains


def _load_estimate(args):
    text = args.load_estimate
    if text in ("none", "true"):
        return text
    try:
        v = float(text)
    except ValueError:
        raise CLIError(f"--load-estimate must be 'none', 'true' or a mass in kg, got {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise CLIError(f"--load-estimate must be a finite mass >= 0 kg, got {text!r}")
    return v


def cmd_simulate(args) -> int:
    if not (abs(args.initial_swing) < 90.0):
        raise CLIError(f"--initial-swing must be within (-90, 90) deg (load below the vehicle), got {args.initial_swing}")
    out = _check_writable(args.out, "output", (".npz",)) if args.out else None
    plot = _check_writable(args.plot, "plot", (".png", ".pdf", ".svg")) if args.plot else None
    estimate = _load_estimate(args)
    if args.switching is not None and args.controller != "smc":
        raise CLIError("--switching applies to the smc controller only")
    controller, gains = _controller(args, args.controller)
    if args.gains:
        gains = _load_gains_file(args, args.controller, gains)
    schedule_pts = None
    masses = [args.load_mass]
    if args.load_schedule is not None:
        from .schedules import initial_mass, parse_schedule_points

        try:
            schedule_pts = parse_schedule_points(args.load_schedule)
        except ValueError as e:
            raise CLIError(str(e)) from None
        if estimate == "true":
            raise CLIError("--load-estimate true is ambiguous with --load-schedule (the controller is not told "
                           "of the changes): give 'none' or a mass in kg")
        args.load_mass = initial_mass(args.load_schedule)
        masses = [args.load_mass] + list(schedule_pts[1])
    params, mission, duration, dtype = _common_setup(args, masses)
    config = _config(args, duration, controller)
    schedule = None
    if schedule_pts is not None:
        from .rollout import make_load_schedule

        schedule = make_load_schedule(*schedule_pts, dtype=dtype)

    import jax
    import numpy as np

    from . import plant
    from .metrics import episodes
    from .rollout import simulate
    from .sweep import with_load_estimate

    if estimate == "true":
        gains = with_load_estimate(gains, args.load_mass)
    elif estimate != "none":
        gains = with_load_estimate(gains, estimate)
    state0 = plant.hover_state(params, mission.start, math.radians(args.initial_swing))
    eps = episodes(mission, config.duration)
    res = simulate(params, gains, mission, state0, controller, config, episodes=eps, band_deg=args.band_deg,
                   load_schedule=schedule)
    metrics = res.metrics
    from .metrics import METRIC_NAMES

    metrics = {k: float(metrics[k]) for k in METRIC_NAMES}
    status = int(res.status)
    log = jax.tree_util.tree_map(np.asarray, res.log)

    if args.json:
        print(json.dumps({"controller": args.controller, "load_mass_kg": args.load_mass,
                          "load_schedule": args.load_schedule, "status": status,
                          "status_text": plant.describe_status(status), **metrics}))
    else:
        load = (f"load schedule {args.load_schedule!r}" if schedule is not None
                else f"load mass {args.load_mass} kg")
        print(f"controller {args.controller}, {load}, {config.duration} s at dt = "
              f"{config.dt} s, load estimate {args.load_estimate}")
        for k, v in metrics.items():
            print(f"  {k:<16s} {v:.6g}")
        print(f"  status           {status} ({plant.describe_status(status)})")
    if out:
        data = dict(log._asdict())
        data["final_status"] = np.int32(status)
        data["load_mass_kg"] = np.float64(args.load_mass)  # initial; the series is data["load_mass"]
        if schedule is not None:
            data["load_schedule"] = np.array(args.load_schedule)
        data["cable_length"] = np.float64(args.cable_length)
        data["dt"] = np.float64(config.dt)
        data["controller"] = np.array(args.controller)
        data["metrics_json"] = np.array(json.dumps(metrics))
        _atomic_write(out, lambda fh: np.savez(fh, **data))
    if plot:
        from .plots import plot_runs

        _atomic_write(plot, lambda fh: plot_runs({args.controller: log}, fh,
                                                 f"{args.controller}, m_L = {args.load_mass} kg",
                                                 fmt=os.path.splitext(plot)[1][1:]))
    return 0


def main(argv=None, parser=None) -> int:
    """Entry point of ``quadload``; ``parser`` lets a module reuse the error handling with its own parser."""
    parser = parser or build_parser()
    try:
        args = parser.parse_args(argv)
        if getattr(args, "command", "sweep") is None:
            parser.print_help()
            return 2
        if getattr(args, "command", "sweep") == "simulate":
            return cmd_simulate(args)
        if getattr(args, "command", "sweep") == "tune":
            from .tune import cmd_tune

            return cmd_tune(args)
        if getattr(args, "command", "sweep") == "critical-mass":
            from .critical_mass import cmd_critical_mass

            return cmd_critical_mass(args)
        from .bigsweep import cmd_sweep

        return cmd_sweep(args)
    except CLIError as e:
        print(f"quadload: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("quadload: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    from quadload_jax.cli import main as _main  # one CLIError class for the modules that raise it

    sys.exit(_main())
