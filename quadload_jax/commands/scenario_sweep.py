"""``quadload sweep --scenario SPEC``: a sweep of the pickup, set-down or release scenario over load mass x
climb rate (or release time) x cable length (x seeds), validated here, then
:func:`quadload_jax.sweep.scenarios.run_scenario_sweep`; prints a summary per controller."""

from __future__ import annotations

import math
import os

import numpy as np

from ..options import MAX_GRID_RUNS
from ..paper import PAPER_MASSES
from ..model.plant import STATUS_FATAL
from ..simulation.rollout import log_every_steps
from ..missions.load_handling import parse_scenario, profile_duration
from ..sweep.grid import seed_values
from ..sweep.scenarios import RESULTS, SCENARIO_AXIS, ScenarioSweep, run_scenario_sweep
from ..sweep.store import SweepError
from .common import (sensor_delay, vehicle_gains_fields, CLIError, build_controller, check_liftable, check_load_masses, check_release_times, check_run,
                     gains_files, grid_call, measurement_noise, names_list, output_dir, plant_model, plant_preset,
                     set_precision, values)

#: The release scenario flies the paper's square: a run of this many seconds.
RELEASE_RUN = 75.0
#: Members of one batched call when --chunk-size is not given.
CHUNK_SIZE = 256
#: Sample interval of the log every member keeps, s.
LOG_DT = ScenarioSweep._field_defaults["log_dt"]

#: sweep options a scenario sweep does not take (option, its argparse default).
_NOT_WITH_SCENARIO = (("--max-thrusts", "max_thrusts", None), ("--rotor-speeds-max", "rotor_speeds_max", None),
                      ("--gain-scales", "gain_scales", None), ("--motor-taus", "motor_taus", None),
                      ("--wind-speeds", "wind_speeds", None), ("--noise-scales", "noise_scales", None),
                      ("--figures", "figures", False), ("--max-thrust", "max_thrust", None),
                      ("--no-thrust-limit", "no_thrust_limit", False), ("--load-schedule", "load_schedule", None),
                      ("--duration", "duration", None), ("--edge-length", "edge_length", 1.0),
                      ("--settle-time", "settle_time", 0.0), ("--mission", "mission", None),
                      ("--mission-scales", "mission_scales", None), ("--peak-accels", "peak_accels", None))


def scenario_from_args(args) -> ScenarioSweep:
    """Validate the options of a scenario sweep (CLIError, one line) and build the :class:`ScenarioSweep`."""
    try:
        scenario = parse_scenario(args.scenario)
    except ValueError as e:
        raise CLIError(f"--scenario: {e}") from None
    for flag, attr, default in _NOT_WITH_SCENARIO:
        if getattr(args, attr, default) != default:
            raise CLIError(f"{flag} does not apply to a scenario sweep (--scenario)")
    if args.runner != "local":
        raise CLIError("a scenario sweep runs locally (--runner local)")
    if args.load_estimate != "none":
        raise CLIError("a scenario sweep takes --load-estimate none (the controllers know m_q only)")
    plant = plant_preset(args)
    if plant.cable == "rigid":
        raise CLIError("--scenario needs a cable that can go slack: --cable hybrid or --cable elastic "
                       "(or --plant realistic)")
    if args.ground is False:
        raise CLIError("--scenario needs the ground: drop --no-ground")
    plant = plant._replace(ground=True)
    names = names_list(args.controllers, "--controllers")
    masses = values(args.masses, "--masses", paper=PAPER_MASSES, positive=True)
    check_load_masses(masses, "--masses")
    key, _ = SCENARIO_AXIS[scenario.name]
    rates = values(args.climb_rates, "--climb-rates", positive=True) if args.climb_rates else None
    times = values(args.release_times, "--release-times", positive=True) if args.release_times else None
    if scenario.name == "release":
        if rates is not None:
            raise CLIError("--climb-rates applies to pickup and setdown; a release sweeps --release-times")
        swept = times or (scenario.options["time"],)
        check_release_times(swept, RELEASE_RUN, "--release-times" if times else "--scenario release:time")
        duration = RELEASE_RUN
    else:
        if times is not None:
            raise CLIError("--release-times applies to the release scenario; pickup and setdown sweep --climb-rates")
        swept = rates or (scenario.options["rate"],)
        for r in swept:  # the profile's acceleration phase must fit in the height
            try:
                parse_scenario(f"{scenario.name}:rate={r:.17g},height={scenario.options['height']:.17g}")
            except ValueError as e:
                raise CLIError(f"--climb-rates: {e}") from None
        duration = profile_duration(scenario.options["height"], min(swept))
    lengths = (values(args.cable_lengths, "--cable-lengths", positive=True) if args.cable_lengths is not None
               else (float(args.cable_length),))
    if not all(math.isfinite(v) and v > 0 for v in lengths):
        raise CLIError("cable lengths must be positive and finite (m)")
    seeds = tuple(int(s) for s in grid_call(seed_values, args.seeds, args.seed)) if args.seeds else (int(args.seed),)
    runs = len(names) * len(masses) * len(swept) * len(lengths) * len(seeds)
    if runs > MAX_GRID_RUNS:
        raise CLIError(f"the sweep is {runs:.3g} runs, more than the {MAX_GRID_RUNS:.3g} a sweep may hold: split it")
    check_liftable(masses, None, vehicle_name=plant.vehicle)
    # every member of a call keeps its log (the scenario metrics read it)
    check_run(duration, args.dt, latency=plant.latency, log_every=log_every_steps(args.dt, 1, log_interval=LOG_DT),
              members=min(args.chunk_size or CHUNK_SIZE, runs))
    if args.resume and args.restart:
        raise CLIError("give --resume or --restart, not both")
    output_dir(args.out)
    set_precision(args.x64)
    built = {n: build_controller(n, dt=args.dt, switching=args.switching, x64=args.x64,
                                 measurement_noise=measurement_noise(args), latency=sensor_delay(args)) for n in names}
    for ctrl, _ in built.values():
        plant_model(args, ctrl)  # the latency: a whole number of every controller's periods
    gains = {**vehicle_gains_fields(args, built),  # (the vehicle's defaults; a --gains file replaces them)
             **gains_files(args.gains or [], names, np.float64 if args.x64 else np.float32)} or None
    options = {k: v for k, v in scenario.options.items() if k != key}
    return ScenarioSweep(scenario.name, options, tuple(names), tuple(float(m) for m in masses),
                         tuple(float(v) for v in swept), tuple(float(v) for v in lengths), seeds, plant,
                         dt=float(args.dt), x64=bool(args.x64), gains=gains)


def run(args) -> int:
    """Validate, run (or resume) the scenario sweep, print a summary per controller and value."""
    sweep = scenario_from_args(args)
    out = os.path.abspath(args.out)
    n = len(sweep.members())
    _, column = SCENARIO_AXIS[sweep.scenario]
    print(f"scenario sweep: {sweep.scenario} ({', '.join(f'{k}={v:g}' for k, v in sweep.options.items())}), "
          f"{len(sweep.controllers)} controller(s) x {len(sweep.masses)} masses x {len(sweep.values)} "
          f"{column} x {len(sweep.cable_lengths)} cable lengths x {len(sweep.seeds)} seeds = "
          f"{n * len(sweep.controllers)} runs; plant {sweep.plant.name}, {sweep.plant.cable} cable", flush=True)
    try:
        rows = run_scenario_sweep(sweep, out, chunk_size=args.chunk_size or CHUNK_SIZE, resume=args.resume,
                                  restart=args.restart, progress=not args.no_progress)
    except SweepError as e:
        raise CLIError(str(e)) from None
    print(f"\n{'controller':<10} {column:>16} {'runs':>5} {'fatal':>5} {'peak T/(m g)':>13} {'impulse N s':>12} "
          f"{'lift-off s' if sweep.scenario == 'pickup' else 'touchdown s':>12} {'swing deg':>10}")
    event = "lift_off_s" if sweep.scenario == "pickup" else "touchdown_s"
    for c in sweep.controllers:
        for v in sweep.values:
            sel = [r for r in rows if r["controller"] == c and r[column] == v]
            ok = [r for r in sel if not int(r["status"]) & STATUS_FATAL]
            fatal = len(sel) - len(ok)

            def rng(key, rows_=ok):
                x = np.array([r[key] for r in rows_], float)
                x = x[np.isfinite(x)]
                return f"{x.min():.3g}-{x.max():.3g}" if x.size else "-"

            print(f"{c:<10} {v:>16g} {len(sel):>5} {fatal:>5} {rng('tension_ratio'):>13} "
                  f"{rng('peak_impulse_ns'):>12} {rng(event):>12} {rng('peak_swing_deg'):>10}")
    print(f"\nwrote {os.path.join(out, RESULTS)} ({len(rows)} rows)")
    return 0
