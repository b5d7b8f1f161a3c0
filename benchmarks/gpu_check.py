"""One short accelerator check of the rollout: the closed loop on the default JAX device against the same loop
on the host's CPU, then the sweep's throughput there.  Runs on any host (on a CPU-only one it compares the CPU
with itself); meant for a GPU host, where nothing else in the project needs one:

    python benchmarks/gpu_check.py --out runs/gpu          # ~2-4 min on a GPU, compile included

1. Agreement (float32, PD): the paper's plant, 256 load masses x 10 s, and the realistic preset (hybrid cable,
   ground, noise, latency), 64 masses x 2 s: statuses on the two devices equal and final states within 1e-5 of
   the state's norm on normal runs (no fault, no actuator limit); the saturating runs' figures are reported
   beside.
2. Throughput: ``python benchmarks/bench_throughput.py --quick --out OUT/throughput`` (one device).

Writes ``OUT/gpu_check.json`` (device, the agreement figures) beside the throughput files.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def _agreement(plant_name: str, n: int, duration: float) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from quadload_jax import presets
    from quadload_jax.model import plant
    from quadload_jax.simulation.batch import batch_params, hover_states, run_batch
    from quadload_jax.controllers.registry import get_controller
    from quadload_jax.model.environment import make_environment
    from quadload_jax.missions.square import square_mission
    from quadload_jax.model.params import make_params
    from quadload_jax.simulation.rollout import SimConfig
    from quadload_jax.model.sensing import make_sensing

    f32 = jnp.float32
    pre = presets.preset(plant_name)
    ctrl, gains = get_controller("pd", dtype=f32)
    pb = batch_params(make_params(dtype=f32, **presets.params_kwargs(pre)),
                      load_mass=jnp.linspace(0.005, 0.6, n, dtype=f32), share=True)
    mission = square_mission(dtype=f32)
    s0 = hover_states(pb, mission)
    env = make_environment(sensing=make_sensing(dtype=f32, **pre.noise), dtype=f32)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(n))
    out = {}
    cfg = SimConfig(duration=duration, model=presets.model_of(pre, 1e-3))
    for on_device, dev in ((True, jax.devices()[0]), (False, jax.devices("cpu")[0])):
        args = jax.device_put((pb, gains, mission, s0, env, keys), dev)
        t0 = time.perf_counter()
        res = run_batch(args[0], args[1], args[2], args[3], ctrl, cfg, environment=args[4], key=args[5],
                        batch_key=True)
        jax.block_until_ready(res.status)
        final = np.concatenate([np.asarray(leaf[:, -1]).reshape(n, -1) for leaf in res.log[1:7]], axis=1)
        out[on_device] = (np.asarray(res.status), final.astype(np.float64), time.perf_counter() - t0)
    status = out[False][0]
    # normal runs: no fault and no actuator limit (a saturating run may differ by the float32-vs-float64 change)
    limits = plant.STATUS_FATAL | plant.STATUS_SATURATED | plant.STATUS_THRUST_GIVEN_UP | plant.STATUS_TORQUE_GIVEN_UP
    ok = (status & limits) == 0
    sat = ~ok & ((status & plant.STATUS_FATAL) == 0)  # limited, not failed (a diverged run's state is frozen)
    rel = np.linalg.norm(out[True][1] - out[False][1], axis=1) / np.linalg.norm(out[False][1], axis=1)
    return {"plant": plant_name, "members": n, "duration_s": duration,
            "statuses_equal": bool(np.array_equal(out[True][0][ok], status[ok])), "normal_runs": int(ok.sum()),
            "max_rel_final_state": float(rel[ok].max()) if ok.any() else None,
            "saturating_runs": int(sat.sum()),
            "saturating_statuses_equal": int(np.sum(out[True][0][sat] == status[sat])),
            "max_rel_final_state_saturating": float(rel[sat].max()) if sat.any() else None,
            "wall_device_s": out[True][2], "wall_cpu_s": out[False][2]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/gpu", help="output directory (runs/gpu)")
    ap.add_argument("--no-throughput", action="store_true", help="only the agreement check")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    import jax

    dev = jax.devices()[0]
    report = {"device": str(dev), "platform": dev.platform, "jax": jax.__version__, "agreement": []}
    print(f"device: {dev} ({dev.platform}), jax {jax.__version__}", flush=True)
    for case in (("paper", 256, 10.0), ("realistic", 64, 2.0)):
        r = _agreement(*case)
        report["agreement"].append(r)
        sat = (f"; {r['saturating_runs']} saturating runs: {r['saturating_statuses_equal']} statuses equal, "
               f"max difference {r['max_rel_final_state_saturating']:.2e}" if r["saturating_runs"] else "")
        print(f"  {r['plant']:<9} {r['members']} x {r['duration_s']:g} s: {r['normal_runs']} normal runs, statuses "
              f"equal {r['statuses_equal']}, max relative final-state difference {r['max_rel_final_state']:.2e} "
              f"(target 1e-5){sat}; wall device {r['wall_device_s']:.1f} s, CPU {r['wall_cpu_s']:.1f} s",
              flush=True)
    with open(os.path.join(args.out, "gpu_check.json"), "w") as fh:
        json.dump(report, fh, indent=2)
    ok = all(r["statuses_equal"] and (r["max_rel_final_state"] or 0.0) <= 1e-5 for r in report["agreement"])
    if not args.no_throughput:
        bench = os.path.join(os.path.dirname(os.path.abspath(__file__)), "bench_throughput.py")
        subprocess.run([sys.executable, bench, "--quick", "--out", os.path.join(args.out, "throughput")], check=True)
    print("agreement: " + ("ok" if ok else "FAILED"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
