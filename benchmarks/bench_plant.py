"""What realism costs: wall time per simulated second of the paper's ideal plant and of the realistic preset
(priority mixer, motor lag, drag, motion capture and IMU, hybrid cable and ground), of each feature alone, of the
realistic plant with the rigid cable, and of the hybrid and elastic cables (on the paper plant, a taut
hover-and-square run: the cost of the event machinery), measured side by side in
one run, per controller, at one batch size; prints each plant's ratio to the paper plant.

    python benchmarks/bench_plant.py [--controllers pd,mpc] [--batch 64] [--duration 10] [--repeats 2]

Not a test: numbers only (float32, RK4 at 1 ms, online metrics, no log kept).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from quadload_jax.simulation.batch import batch_params, hover_states, run_batch
from quadload_jax.controllers.registry import controller_options, get_controller
from quadload_jax.simulation.metrics import episodes as mission_episodes
from quadload_jax.missions.square import square_mission
from quadload_jax.model.params import make_params
from quadload_jax.model.plant import STATUS_FATAL
from quadload_jax.presets import environment_of, model_of, params_kwargs, preset
from quadload_jax.simulation.rollout import SimConfig

#: (label, base preset, overrides) measured for every controller, the paper plant first.
PLANTS = (
    ("paper", "paper", {}),
    ("priority mixer only", "paper", {"mixer": "priority"}),
    ("motor lag only", "paper", {"motor_tau": 0.03, "motor_rate_max": 2000.0}),
    ("sensors only", "paper", {"sensors": "mocap-imu", "noise": dict(preset("realistic").noise), "latency": 0.01}),
    ("drag only", "paper", {"vehicle_drag": (0.2, 0.2, 0.05), "load_drag": 2.3e-3}),
    ("realistic", "realistic", {}),
    ("realistic, rigid cable", "realistic", {"cable": "rigid", "ground": False}),
    ("hybrid cable", "paper", {"cable": "hybrid"}),
    ("elastic cable", "paper", {"cable": "elastic"}),
)


def bench(controller: str, plant, batch: int, duration: float, repeats: int) -> dict:
    noise = plant.noise
    ctrl, gains = get_controller(controller, **controller_options(
        controller, physics_dt=1e-3, measurement_noise=(noise["pos_std"], noise["euler_std"])))
    mission = square_mission()
    model = model_of(plant, ctrl.control_every * 1e-3)
    config = SimConfig(dt=1e-3, duration=duration, log_every=10, model=model)
    base = make_params(0.3, **params_kwargs(plant))
    env = environment_of(plant)
    eps = mission_episodes(mission, duration)
    extra = {} if model.is_ideal() else {"environment": env, "batch_key": True}

    def call(masses):
        p = batch_params(base, share=True, load_mass=masses)  # what the sweep builds (docs/performance.md)
        kw = dict(extra)
        if kw:
            kw["key"] = jax.vmap(jax.random.PRNGKey)(np.arange(batch, dtype=np.int32))
        return run_batch(p, gains, mission, hover_states(p, mission), ctrl, config, episodes=eps, keep_log=False,
                         **kw)

    masses = np.linspace(0.005, 0.5, batch).astype(np.float32)
    t0 = time.perf_counter()
    jax.block_until_ready(call(masses))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = jax.block_until_ready(call(masses + np.float32(1e-4)))
        runs.append(time.perf_counter() - t0)
    run = min(runs)
    ok = int(np.sum((np.asarray(res.status) & STATUS_FATAL) == 0))
    return dict(compile_s=first - run, run_s=run, ms_per_sim_s=1e3 * run / duration,
                steps_per_s=batch * config.n_steps() / run, ok=ok)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="pd,mpc")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--plants", default=None, help="comma list of the plant labels to run (default: all)")
    args = ap.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} cores; batch {args.batch}, "
          f"{args.duration:g} s simulated per run, best of {args.repeats}")
    print(f"{'controller':>10} {'plant':>22} {'compile s':>10} {'ms wall / sim s':>16} {'plant steps/s':>14} "
          f"{'ratio to paper':>15} {'runs ok':>8}")
    for name in [c.strip() for c in args.controllers.split(",") if c.strip()]:
        base_run = None
        for label, base, over in PLANTS:
            if args.plants and label != "paper" and label not in args.plants.split(","):
                continue
            plant = preset(base)._replace(name="custom", **over) if over else preset(base)
            r = bench(name, plant, args.batch, args.duration, args.repeats)
            base_run = r["run_s"] if base_run is None else base_run
            print(f"{name:>10} {label:>22} {r['compile_s']:>10.2f} {r['ms_per_sim_s']:>16.2f} "
                  f"{r['steps_per_s']:>14.3e} {r['run_s'] / base_run:>15.2f} {r['ok']:>5d}/{args.batch}", flush=True)


if __name__ == "__main__":
    main()
