"""``quadload critical-mass``: simulated critical-mass surfaces beside the paper's formula, the Fig. 12
experiment and, optionally, loads dropped in flight, on a plant preset (``--plant``, default the paper's
ideal vehicle, and its overrides); every input validated here, then
:func:`quadload_jax.critical_mass.run_study`."""

from __future__ import annotations

import math
import os
import time

import jax

from ..critical_mass import DROP_TIMES, Criterion, run_study, surface_mission
from ..missions.square import square_mission
from ..missions.spec import MISSION_HELP, parse_mission
from ..missions.library import total_duration
from ..options import MAX_GRID_RUNS, MAX_RUN_TIME
from ..stability.limits import with_stability
from .common import (sensor_delay, vehicle_gains, CLIError, add_realism_args, build_controller, check_liftable, check_load_masses, check_run,
                     finite_float, measurement_noise, names_list, output_dir, plant_model, plant_preset, set_precision,
                     values)
from .limits import DT_HELP, dt_float

DESCRIPTION = ("critical motion mass: simulated surfaces (thrust limit x mission acceleration) beside the "
               "paper's formula, the Fig. 12 experiment and (optionally) loads dropped in flight")

#: Length of the square mission the drops are flown on, s.
SQUARE_DURATION = 75.0


def add_parser(subparsers):
    """Add ``critical-mass`` to ``subparsers``; returns its parser."""
    p = subparsers.add_parser("critical-mass", help=DESCRIPTION, description=DESCRIPTION)
    p.add_argument("--controllers", default="pd,smc,mpc",
                   help="comma-separated: pd,smc,mpc (variants smc-sat, smc-tanh, mpc-plain)")
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("--thrusts", default="12:20:5",
                   help="total thrust limits U1_max, N: a comma list or start:stop:count (12:20:5)")
    p.add_argument("--accels", default="0.032,0.5,1,2,3,4",
                   help="peak mission accelerations, m/s^2 (the 1 m / 15 s edge, or the --mission, scaled), comma "
                        "list or start:stop:count (0.032,0.5,1,2,3,4)")
    p.add_argument("--direction", choices=("x", "down", "up"), default="x",
                   help="the surfaces' edge: x (the paper's, horizontal), down (a descent) or up (a climb); a climb "
                        "or descent is judged in 3-D (x)")
    p.add_argument("--mission", default=None, metavar="SPEC",
                   help="fly this mission instead of the one edge, scaled to each --accels value (its peak "
                        "reference acceleration), judged relative to its extent and against its end point: "
                        + MISSION_HELP + " ('square': the whole square; the hold is the mission's hover=S)")
    p.add_argument("--method", choices=("bisect", "grid"), default="bisect",
                   help="per cell: geometric probe + vectorised bisection (default), or a dense mass grid")
    p.add_argument("--probes", type=int, default=10,
                   help=f"bisect: probe masses per cell (10; cells x probes x controllers at most {MAX_GRID_RUNS:.0e})")
    p.add_argument("--iters", type=int, default=6, help="bisect: halvings after the probe (6)")
    p.add_argument("--mass-points", type=int, default=24,
                   help=f"grid: masses per cell (24; cells x masses x controllers at most {MAX_GRID_RUNS:.0e})")
    p.add_argument("--mass-range", default=None,
                   help="MIN:MAX kg searched (default 0.005 : 1.25 x the hover limit of the largest thrust)")
    p.add_argument("--hold-time", type=finite_float("--hold-time", 0.0, MAX_RUN_TIME, above=True, unit=" s"),
                   default=None, help=f"hover after the 15 s edge, s (10; at most {MAX_RUN_TIME:g} s with the edge; "
                                      "not with --mission, whose hover=S sets it)")
    p.add_argument("--arrive-window", type=finite_float("--arrive-window"), default=2.0,
                   help="arrival no later than this after the reference arrives, s (2)")
    p.add_argument("--e-frac", type=finite_float("--e-frac"), default=0.1,
                   help="horizontal error tolerance as a fraction of the edge (0.1; at least 0.1 m)")
    p.add_argument("--accel-ratio", type=finite_float("--accel-ratio"), default=0.9,
                   help="share of the commanded acceleration the vehicle must reach in every demanding phase (0.9)")
    p.add_argument("--pinned-share", type=finite_float("--pinned-share"), default=0.5,
                   help="largest share of the demanding phases with the collective thrust at its limit (0.5; "
                        "the default criterion)")
    p.add_argument("--no-unlimited", action="store_true", help="skip the no-thrust-limit reference row")
    p.add_argument("--no-fig12", action="store_true", help="skip the Fig. 12 experiment")
    p.add_argument("--no-stability", action="store_true",
                   help="skip the stability column (the hover loop linearised across the mass range: whether a "
                        "cell's limit is a loss of stability)")
    p.add_argument("--fig12-duration", type=finite_float("--fig12-duration", high=MAX_RUN_TIME, unit=" s"),
                   default=75.0, help=f"Fig. 12 run length, s (75; more than 15, at most {MAX_RUN_TIME:g})")
    p.add_argument("--recovery", action="store_true",
                   help="also drop the load in flight (square mission): drop time x mass, recovery table")
    p.add_argument("--drop-times", default=",".join(f"{t:g}" for t in DROP_TIMES),
                   help="recovery: drop times, s (7.5,13.5,16,22,62: cruising and braking along x, "
                        "accelerating and cruising along y, hovering)")
    p.add_argument("--drop-masses", default="0.1,0.3,0.5", help="recovery: carried masses, kg")
    p.add_argument("--drop-kind", choices=("drop", "release"), default="drop",
                   help="recovery: the mass falls to 5 g (drop, the paper's stand-in) or the cable is detached and "
                        "the load falls (release: needs --cable hybrid or elastic)")
    p.add_argument("--dt", type=dt_float, default=1e-3, help=DT_HELP)
    p.add_argument("--switching", choices=("sign", "sat", "tanh"), default=None,
                   help="SMC switching function (default sign, the paper's)")
    p.add_argument("--x64", action="store_true", help="float64 (default float32)")
    add_realism_args(p)
    return p


def _positive_values(text: str, option: str) -> list:
    """A comma list or start:stop:count of positive finite values (blanks ignored)."""
    return list(values("".join(text.split()), option, positive=True))


def _mass_range(text: str | None):
    """``--mass-range MIN:MAX`` as (MIN, MAX) kg, or None."""
    if text is None:
        return None
    try:
        lo, hi = (float(x) for x in text.split(":"))
    except ValueError:
        raise CLIError(f"--mass-range must be MIN:MAX (kg), got {text!r}") from None
    if not (0 < lo < hi and math.isfinite(hi)):
        raise CLIError(f"--mass-range must satisfy 0 < MIN < MAX, got {text!r}")
    check_load_masses([lo], "--mass-range")
    return lo, hi


def _mission(text: str, settle_time: float, dtype):
    """``--mission``: the :class:`~quadload_jax.critical_mass.SurfaceMission` of a spec (``square``: the whole
    square), its settle hover ``settle_time`` s; CLIError, one line, for a bad spec."""
    try:
        m = parse_mission(text, settle_time=settle_time, dtype=dtype)
        m = square_mission(settle_time=settle_time, dtype=dtype) if m is None else m
        return surface_mission(m, text.strip())
    except ValueError as e:
        raise CLIError(f"--mission: {e}") from None


def _controllers(args, names, noise, x64: bool) -> dict:
    """``{name: (Controller, default gains)}`` of the options, the gains the vehicle's
    (:func:`~quadload_jax.commands.common.vehicle_gains`)."""
    built = {n: build_controller(n, dt=args.dt, switching=args.switching, x64=x64, measurement_noise=noise,
                                 latency=sensor_delay(args)) for n in names}
    return {n: (c, vehicle_gains(args, n, g)) for n, (c, g) in built.items()}


def _stability_column(args, names, noise, plant):
    """The study's ``stability`` callback: each surface's cells judged by its controller's hover loop, linearised
    with float64 copies of the controllers (:func:`quadload_jax.stability.limits.with_stability`)."""
    with jax.enable_x64(True):
        copies = _controllers(args, names, noise, True)

    def annotate(name, surface):
        return with_stability(surface, *copies[name], plant, args.dt)
    return annotate


def run(args) -> int:
    """Validate the options, build the controllers, run the study into ``--out`` (created) and print where
    the files went."""
    names = names_list(args.controllers, "--controllers")
    thrusts = _positive_values(args.thrusts, "--thrusts")
    accels = _positive_values(args.accels, "--accels")
    if args.mission is not None and args.hold_time is not None:
        raise CLIError("--hold-time applies to the one-edge mission; with --mission give its hover=S")
    if args.mission is not None and args.direction != "x":
        raise CLIError("--direction applies to the one-edge mission, not to --mission")
    hold_time = 10.0 if args.hold_time is None else args.hold_time
    if not (args.arrive_window >= 0):
        raise CLIError(f"--arrive-window must be >= 0 s, got {args.arrive_window}")
    if not (args.e_frac > 0):
        raise CLIError(f"--e-frac must be > 0, got {args.e_frac}")
    if not (args.accel_ratio > 0):
        raise CLIError(f"--accel-ratio must be > 0, got {args.accel_ratio}")
    if not (0 <= args.pinned_share <= 1):
        raise CLIError(f"--pinned-share must lie in [0, 1], got {args.pinned_share}")
    if args.probes < 2 or args.iters < 0 or args.mass_points < 2:
        raise CLIError("need --probes >= 2, --iters >= 0 and --mass-points >= 2")
    per_cell, option = (args.probes, "--probes") if args.method == "bisect" else (args.mass_points, "--mass-points")
    rows = len(thrusts) + (0 if args.no_unlimited else 1)
    if len(names) * rows * len(accels) * per_cell > MAX_GRID_RUNS:
        raise CLIError(f"the study is {len(names) * rows * len(accels) * per_cell:.3g} runs ({len(names)} controller(s) "
                       f"x {rows} thrust rows x {len(accels)} accelerations x {option} {per_cell}), more than the "
                       f"{MAX_GRID_RUNS:.0e} a study may hold")
    m_range = _mass_range(args.mass_range)
    if not args.no_fig12 and not (args.fig12_duration > 15.0):
        raise CLIError(f"--fig12-duration must exceed the 15 s edge, got {args.fig12_duration}")
    drop_times = drop_masses = None
    if args.recovery:
        drop_times = _positive_values(args.drop_times, "--drop-times")
        drop_masses = _positive_values(args.drop_masses, "--drop-masses")
        check_load_masses(drop_masses, "--drop-masses")
        if max(drop_times) >= SQUARE_DURATION:
            raise CLIError(f"--drop-times must lie inside the {SQUARE_DURATION:g} s square mission")
    out = output_dir(args.out)
    dtype = set_precision(args.x64)
    plant = plant_preset(args)
    mission = None if args.mission is None else _mission(args.mission, args.settle_time, dtype)
    check_run(args.settle_time + 15.0 + hold_time if mission is None else total_duration(mission.mission), args.dt,
              latency=plant.latency)  # the surfaces' runs
    if not args.no_fig12:  # Fig. 12's, with its 20 ms log
        check_run(args.settle_time + args.fig12_duration, args.dt, latency=plant.latency,
                  log_every=max(1, round(0.02 / args.dt)))
    if args.recovery:
        check_run(args.settle_time + SQUARE_DURATION, args.dt, latency=plant.latency)
    if args.recovery and args.drop_kind == "release" and plant.cable == "rigid":
        raise CLIError("--drop-kind release needs a cable that can go slack: --cable hybrid or --cable elastic")
    noise = measurement_noise(args)
    controllers = _controllers(args, names, noise, args.x64)
    stability = None if args.no_stability else _stability_column(args, names, noise, plant)
    for ctrl, _ in controllers.values():
        plant_model(args, ctrl)  # the latency: a whole number of every controller's periods
    if drop_masses is not None:
        try:
            check_liftable(drop_masses, None, " of the default rotors", vehicle_name=plant.vehicle)
        except CLIError as e:
            raise CLIError(f"--drop-masses: {e}") from None

    os.makedirs(out, exist_ok=True)
    if plant.name != "paper":
        print(f"plant {plant.name}: mixer {plant.mixer}, motor tau {plant.motor_tau:g} s, rate limit "
              f"{plant.motor_rate_max:g} rad/s^2, sensors {plant.sensors}, latency {plant.latency:g} s, wind "
              f"{plant.wind}, seed {args.seed}",
              flush=True)
    t0 = time.perf_counter()
    written = run_study(controllers, out, thrusts, accels, method=args.method, m_range=m_range,
                        n_mass=args.mass_points, iters=args.iters, n_probe=args.probes, hold_time=hold_time,
                        crit=Criterion(e_frac=args.e_frac, arrive_window=args.arrive_window,
                                       accel_ratio_min=args.accel_ratio, pinned_share_max=args.pinned_share),
                        unlimited=not args.no_unlimited, fig12=not args.no_fig12,
                        fig12_duration=args.fig12_duration, drop_times=drop_times, drop_masses=drop_masses,
                        dt=args.dt, dtype=dtype, plant=plant, seed=args.seed, settle_time=args.settle_time,
                        direction=args.direction, drop_kind=args.drop_kind, mission=mission, stability=stability)
    print(f"\n{time.perf_counter() - t0:.1f} s; wrote " + ", ".join(sorted({os.path.basename(w) for w in written}))
          + f" in {out}")
    return 0
