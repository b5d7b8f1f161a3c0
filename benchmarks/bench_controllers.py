"""Controller cost: wall time per simulated second of PD, SMC and MPC closed loops, measured side by side in
one run, at batch 1 and 11; prints the SMC/PD and MPC/PD ratios (the paper: MPC took 4-5x PD and SMC).

    python benchmarks/bench_controllers.py [--controllers pd,smc,mpc] [--batches 1,11] [--duration 20]
"""

from __future__ import annotations

import argparse
import os

import jax

from bench_rollout import bench


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="pd,smc,mpc")
    ap.add_argument("--batches", default="1,11")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    names = args.controllers.split(",")
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} cores; "
          f"{args.duration:g} s simulated per run, best of {args.repeats}")
    print(f"{'batch':>6} {'controller':>10} {'compile s':>10} {'ms wall / sim s':>16} {'ratio to pd':>12}")
    for b in [int(x) for x in args.batches.split(",")]:
        rows = {n: bench(n, b, args.duration, args.repeats, False) for n in names}
        base = rows[names[0]]["run_s"]
        for n, r in rows.items():
            per = 1e3 * r["run_s"] / args.duration
            print(f"{b:>6} {n:>10} {r['compile_s']:>10.2f} {per:>16.2f} {r['run_s'] / base:>12.2f}")


if __name__ == "__main__":
    main()
