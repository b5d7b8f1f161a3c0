"""Environment steps per second of :mod:`quadload_jax.env`: control periods x environments / wall time, the
compile excluded (as crazyflow reports them), for a batch of B environments stepped by one jitted ``lax.scan``
of ``jax.vmap(env.step, axis_name=...)`` (the auto-resetting step; the environment made with that
``batch_axis``, so that the hybrid cable runs its event machinery only in steps where a member needs it;
``--plain-vmap``: without) with random actions; one environment step is ``control_dt / dt`` physics steps,
printed beside as plant steps per second.

    python benchmarks/bench_env.py [--task hover] [--plant paper] [--action attitude] [--batches 1,64,1024]
                                   [--steps 200] [--repeats 3] [--plain-vmap]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp

import quadload_jax.env as qe

AXIS = "bench"


def bench(env, params, batch: int, steps: int, repeats: int) -> dict:
    """``{"compile_s", "run_s", "env_steps_per_s", "plant_steps_per_s"}`` of ``steps`` steps of ``batch``
    environments (best of ``repeats`` runs after the compile)."""
    axis = {"axis_name": AXIS} if env.batch_axis else {}
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None), **axis)

    @jax.jit
    def run(key, params):
        keys = jax.random.split(key, batch)
        _, states = jax.vmap(env.reset, in_axes=(0, None), **axis)(keys, params)

        def body(c, k):
            s, total = c
            ks = jax.random.split(k, batch)
            actions = jax.vmap(env.action_space(params).sample)(ks)
            _, s, r, _, _ = step(ks, s, actions, params)
            return (s, total + jnp.sum(r)), None

        (_, total), _ = jax.lax.scan(body, (states, jnp.zeros(())), jax.random.split(key, steps))
        return total

    t0 = time.perf_counter()
    run.lower(jax.random.PRNGKey(0), params).compile()
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for r in range(repeats):
        t0 = time.perf_counter()
        run(jax.random.PRNGKey(r + 1), params).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    rate = batch * steps / best
    return {"compile_s": compile_s, "run_s": best, "env_steps_per_s": rate, "plant_steps_per_s": rate * env.periods}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="hover")
    ap.add_argument("--plant", default="paper")
    ap.add_argument("--action", default="attitude")
    ap.add_argument("--batches", default="1,64,1024")
    ap.add_argument("--steps", type=int, default=200, help="environment steps per run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--plain-vmap", action="store_true", help="vmap without an axis name (batch_axis None)")
    args = ap.parse_args()
    env, params = qe.make(args.task, plant=args.plant, action=args.action,
                          batch_axis=None if args.plain_vmap else AXIS)
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} cores; task {args.task}, plant "
          f"{args.plant}, action {args.action}; control_dt {env.control_dt:g} s = {env.periods} physics steps of "
          f"{env.dt:g} s; {args.steps} steps per run, best of {args.repeats}; "
          f"{'plain vmap' if args.plain_vmap else 'named vmap axis'}")
    print(f"{'B':>6} {'compile s':>10} {'run s':>8} {'env steps/s':>14} {'plant steps/s':>15}")
    for b in [int(x) for x in args.batches.split(",")]:
        r = bench(env, params, b, args.steps, args.repeats)
        print(f"{b:>6} {r['compile_s']:>10.2f} {r['run_s']:>8.3f} {r['env_steps_per_s']:>14,.0f} "
              f"{r['plant_steps_per_s']:>15,.0f}")


if __name__ == "__main__":
    main()
