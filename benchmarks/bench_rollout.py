"""Closed-loop throughput: plant steps per second (RK4, 1 ms, float32) at several batch sizes.

Compile time and run time are reported apart; run time is the best of ``--repeats`` calls.  Prints a table
and, with ``--json``, writes it to a file.  Not a test: numbers only.

    python benchmarks/bench_rollout.py [--controller pd] [--batches 1,11,1024] [--duration 10]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np

from quadload_jax.simulation.batch import sweep_load_masses
from quadload_jax.controllers.registry import get_controller
from quadload_jax.missions.square import square_mission
from quadload_jax.model.params import make_params
from quadload_jax.model.plant import STATUS_FATAL
from quadload_jax.simulation.rollout import SimConfig


def bench(controller_name: str, batch: int, duration: float, repeats: int, keep_log: bool) -> dict:
    ctrl, gains = get_controller(controller_name)
    mission = square_mission()
    base = make_params(0.3)
    config = SimConfig(dt=1e-3, duration=duration, log_every=10)
    masses = np.linspace(0.005, 0.5, batch)
    t0 = time.perf_counter()
    res = sweep_load_masses(masses, ctrl, gains, base, mission, config, keep_log=keep_log)
    jax.block_until_ready(res)
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = sweep_load_masses(masses + 1e-4, ctrl, gains, base, mission, config, keep_log=keep_log)
        jax.block_until_ready(res)
        runs.append(time.perf_counter() - t0)
    run = min(runs)
    steps = batch * config.n_steps()
    return dict(controller=controller_name, batch=batch, duration_s=duration, compile_s=first - run, run_s=run,
                plant_steps_per_s=steps / run, sim_s_per_wall_s=batch * duration / run,
                ok=int(np.sum((np.asarray(res.status) & STATUS_FATAL) == 0)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="pd")
    ap.add_argument("--batches", default="1,11,1024")
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--keep-log", action="store_true", help="also return the logged series")
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    args = ap.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} cores, {platform.processor() or platform.machine()}")
    print(f"{'controller':>10} {'batch':>6} {'compile s':>10} {'run s':>8} {'plant steps/s':>14} {'sim s / wall s':>15}")
    rows = []
    for b in [int(x) for x in args.batches.split(",")]:
        r = bench(args.controller, b, args.duration, args.repeats, args.keep_log)
        rows.append(r)
        print(f"{r['controller']:>10} {b:>6} {r['compile_s']:>10.2f} {r['run_s']:>8.3f} "
              f"{r['plant_steps_per_s']:>14.3e} {r['sim_s_per_wall_s']:>15.1f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()
