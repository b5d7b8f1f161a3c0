"""Sweep benchmarks against their targets, measured side by side in one run, compile time reported apart.

Sections (each prints its ratio against its target, and by how much a missed target is missed):

  loop     batched B = 1024 against a Python loop of B single jitted rollouts (a subset of the loop is timed
           and extrapolated to B; the script says so)                                   target >= 20x
  numpy    batched JAX against benchmarks/numpy_pd.py, a NumPy per-step implementation of the same PD closed
           loop (a Python loop over 1 ms RK4 steps), short horizon; twice: NumPy vectorised over the same B
           members, and NumPy one member at a time (B = 1)                              target >= 200x
  b4096    PD closed-loop plant steps/s (RK4, 1 ms, float32) at B = 4096                 target >= 2e7
  mpc      MPC against PD per simulated second at B = 1024                               target <= 2x
  mpcweights  the MPC with one set of weights against per-member weights (an MPC --gain-scales axis),
           at two durations: the fixed cost of per-member QPs (init) apart from the loop's  (not in the default)
  sizes    time against batch size, B in 1, 16, 256, 4096, 16384
  rss      peak RSS of a 10,000-mass PD sweep (`python -m quadload_jax.sweep`, run in a subprocess,
           resource.getrusage(RUSAGE_CHILDREN).ru_maxrss)                               target <= 2 GB

    python benchmarks/bench_sweep.py                 # the full set (~15 min on 2 cores)
    python benchmarks/bench_sweep.py --quick         # short durations (~3 min)
    python benchmarks/bench_sweep.py --only loop,numpy --duration 5 --json bench.json

Run time is the best of ``--repeats`` calls of the compiled program (``jax.jit(...).lower(...).compile()``);
plant steps = members x physics steps.  Timings on a shared machine are noisy: rerun on a quiet one.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from quadload_jax import plant  # noqa: E402
from quadload_jax.simulation.metrics import episodes as mission_episodes  # noqa: E402
from quadload_jax.missions.square import square_mission  # noqa: E402
from quadload_jax.model.params import Params, make_params  # noqa: E402
from quadload_jax.simulation.rollout import SimConfig, rollout  # noqa: E402
from quadload_jax.simulation.batch import batch_params, broadcast_tree, hover_states, params_axes, run_batch  # noqa: E402
from quadload_jax.controllers.common import prepared_gains  # noqa: E402
from quadload_jax.controllers.registry import get_controller  # noqa: E402

F32 = jnp.float32
RESULTS: dict = {}


def verdict(name: str, value: float, target: float, higher_is_better: bool = True, unit: str = "x") -> str:
    ok = value >= target if higher_is_better else value <= target
    RESULTS.setdefault("targets", {})[name] = {"value": value, "target": target, "met": bool(ok)}
    rel = ">=" if higher_is_better else "<="
    if ok:
        return f"target {rel} {target:g}{unit}: met"
    factor = target / value if higher_is_better else value / target
    return f"target {rel} {target:g}{unit}: MISSED by {factor:.2f}x (measured {value:.3g}{unit})"


def setup(name: str, batch: int, duration: float, member_weights: bool = False):
    ctrl, gains = get_controller(name, dtype=F32)
    if member_weights:  # each member its own MPC output weights (an MPC --gain-scales axis): per-member QPs
        scale = jnp.asarray(np.linspace(0.5, 2.0, batch), F32)
        gains = broadcast_tree(prepared_gains(ctrl, gains), batch)  # the predictor gain solved once, as the sweep
        gains = gains._replace(y_trans=gains.y_trans * scale[:, None])
    mission = square_mission(dtype=F32)
    base = make_params(0.3, dtype=F32)
    config = SimConfig(dt=1e-3, duration=duration, log_every=10)
    episodes = mission_episodes(mission, duration)
    # what the sweep builds: the load mass batched, the other parameters one value for the batch (with every
    # leaf batched, the MPC's init decomposes per-member QP Hessians: section mpcweights)
    params_b = batch_params(base, share=True, load_mass=np.linspace(0.005, 0.5, batch))
    s0 = hover_states(params_b, mission)
    return ctrl, gains, mission, base, config, episodes, params_b, s0


def time_batched(name: str, batch: int, duration: float, repeats: int, member_weights: bool = False) -> dict:
    """Compile once (timed apart), then the best of ``repeats`` runs."""
    ctrl, gains, mission, base, config, episodes, params_b, s0 = setup(name, batch, duration, member_weights)
    devices = jax.devices()
    if len(devices) > 1:  # shard the batch axis as the sweep does
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        mesh = Mesh(np.array(devices), ("batch",))
        sh, rep = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
        params_b = jax.device_put(params_b, Params(*[rep if a is None else sh for a in params_axes(params_b)]))
        s0 = jax.device_put(s0, sh)
    t0 = time.perf_counter()
    if member_weights and len(devices) > 1:
        gains = jax.device_put(gains, sh)
    exe = run_batch.lower(params_b, gains, mission, s0, ctrl, config, episodes=episodes, keep_log=False,
                          batch_gains=member_weights, band_deg=0.2).compile()
    compile_s = time.perf_counter() - t0
    runs = []
    for k in range(max(1, repeats)):
        p = params_b._replace(load_mass=params_b.load_mass + F32(1e-6 * k))
        t0 = time.perf_counter()
        res = exe(p, gains, mission, s0)
        jax.block_until_ready(res)
        runs.append(time.perf_counter() - t0)
    run_s = min(runs)
    steps = batch * config.n_steps()
    ok = int(np.sum((np.asarray(res.status) & plant.STATUS_FATAL) == 0))
    return dict(controller=name, batch=batch, duration_s=duration, compile_s=compile_s, run_s=run_s,
                plant_steps_per_s=steps / run_s, ns_per_member_step=1e9 * run_s / steps,
                sim_s_per_wall_s=batch * duration / run_s, ok=ok)


def time_loop(batch: int, subset: int, duration: float) -> dict:
    """A Python loop of single jitted rollouts (one compiled program for one member), ``subset`` members
    timed and extrapolated to ``batch``."""
    ctrl, gains = get_controller("pd", dtype=F32)
    mission = square_mission(dtype=F32)
    config = SimConfig(dt=1e-3, duration=duration, log_every=10)
    episodes = mission_episodes(mission, duration)

    def one(p, s0):
        r = rollout(p, gains, mission, s0, ctrl, config, episodes=episodes, keep_log=False)
        return r.metrics, r.status

    f = jax.jit(one)
    p1 = make_params(0.3, dtype=F32)
    s1 = plant.hover_state(p1, mission.start)
    t0 = time.perf_counter()
    exe = f.lower(p1, s1).compile()
    compile_s = time.perf_counter() - t0
    masses = np.linspace(0.005, 0.5, batch)
    idx = np.linspace(0, batch - 1, subset).astype(int)
    jax.block_until_ready(exe(p1, s1))  # warm
    t0 = time.perf_counter()
    for i in idx:
        p = p1._replace(load_mass=jnp.asarray(masses[i], F32))
        jax.block_until_ready(exe(p, plant.hover_state(p, mission.start)))
    per = (time.perf_counter() - t0) / len(idx)
    return dict(subset=int(len(idx)), per_member_s=per, loop_s_extrapolated=per * batch, compile_s=compile_s,
                plant_steps_per_s=config.n_steps() / per)


def section_loop(args):
    print(f"\n[loop] batched B = {args.batch} vs a Python loop of {args.batch} single jitted rollouts "
          f"({args.duration:g} s each)", flush=True)
    b = time_batched("pd", args.batch, args.duration, args.repeats)
    lp = time_loop(args.batch, args.loop_subset, args.duration)
    ratio = lp["loop_s_extrapolated"] / b["run_s"]
    RESULTS["loop"] = {"batched": b, "loop": lp, "ratio": ratio}
    print(f"  batched: compile {b['compile_s']:.1f} s, run {b['run_s']:.3f} s "
          f"({b['plant_steps_per_s']:.3g} plant steps/s)")
    print(f"  loop:    compile {lp['compile_s']:.1f} s, {lp['per_member_s'] * 1e3:.2f} ms per rollout, timed on "
          f"{lp['subset']} of {args.batch} members and extrapolated: {lp['loop_s_extrapolated']:.2f} s")
    print(f"  ratio {ratio:.1f}x   {verdict('batched_vs_loop', ratio, 20.0)}")
    return b


def section_numpy(args, batched=None):
    import numpy_pd

    print(f"\n[numpy] JAX batched vs NumPy per-step (benchmarks/numpy_pd.py), B = {args.batch}", flush=True)
    if batched is None:
        batched = time_batched("pd", args.batch, args.duration, args.repeats)
    n_steps = int(round(args.numpy_duration / 1e-3))
    masses = np.linspace(0.005, 0.5, args.batch)
    t0 = time.perf_counter()
    numpy_pd.simulate_pd(masses, duration=args.numpy_duration)
    np_s = time.perf_counter() - t0
    np_rate = args.batch * n_steps / np_s
    t0 = time.perf_counter()
    numpy_pd.simulate_pd(masses[:1], duration=args.numpy_duration)
    np1_rate = n_steps / (time.perf_counter() - t0)
    ratio = batched["plant_steps_per_s"] / np_rate
    check = subprocess.run([sys.executable, os.path.join(HERE, "numpy_pd.py"), "--check"], capture_output=True,
                           text=True, timeout=600)
    RESULTS["numpy"] = {"numpy_steps_per_s": np_rate, "numpy_b1_steps_per_s": np1_rate,
                        "jax_steps_per_s": batched["plant_steps_per_s"], "ratio": ratio,
                        "agreement": check.stdout.strip()}
    print(f"  NumPy float64, {n_steps} steps x {args.batch} members: {np_s:.2f} s ({np_rate:.3g} plant steps/s; "
          f"{np1_rate:.3g} at B = 1)")
    print(f"  JAX float32 at B = {args.batch} ({batched['duration_s']:g} s runs): "
          f"{batched['plant_steps_per_s']:.3g} plant steps/s")
    print(f"  same closed loop: {check.stdout.strip() or check.stderr.strip()[-200:]}")
    ratio1 = batched["plant_steps_per_s"] / np1_rate
    RESULTS["numpy"]["ratio_per_member"] = ratio1
    print(f"  ratio vs NumPy vectorised over the same {args.batch} members: {ratio:.1f}x   "
          f"{verdict('jax_vs_numpy_batched', ratio, 200.0)}")
    print(f"  ratio vs NumPy one member at a time (B = 1):       {ratio1:.0f}x   "
          f"{verdict('jax_vs_numpy_per_member', ratio1, 200.0)}")


def section_b4096(args):
    n_dev = len(jax.devices())
    print(f"\n[b4096] PD plant steps/s at B = 4096 ({args.duration:g} s, float32, {n_dev} device(s))", flush=True)
    r = time_batched("pd", 4096, args.duration, args.repeats)
    RESULTS["b4096"] = r
    print(f"  compile {r['compile_s']:.1f} s, run {r['run_s']:.2f} s: {r['plant_steps_per_s']:.3g} plant steps/s "
          f"({r['ns_per_member_step']:.0f} ns per member-step)")
    best = r["plant_steps_per_s"]
    cores = os.cpu_count() or 1
    if n_dev == 1 and cores > 1 and jax.devices()[0].platform == "cpu":
        # the same, sharded over one CPU device per core (the sweep's --cpu-devices auto), in a subprocess
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(tmp, "b.json")
            p = subprocess.run([sys.executable, os.path.abspath(__file__), "--only", "b4096", "--cpu-devices",
                                str(cores), "--duration", str(args.duration), "--repeats", str(args.repeats),
                                "--json", out], capture_output=True, text=True)
            if p.returncode == 0:
                rs = json.load(open(out))["b4096"]
                RESULTS["b4096_sharded"] = rs
                best = max(best, rs["plant_steps_per_s"])
                print(f"  sharded over {cores} CPU devices (--cpu-devices {cores}): run {rs['run_s']:.2f} s: "
                      f"{rs['plant_steps_per_s']:.3g} plant steps/s")
            else:
                print(f"  sharded run failed: {p.stderr.strip()[-300:]}")
    print(f"  {verdict('pd_steps_per_s_b4096', best, 2e7, unit='')}")


def section_mpc(args):
    print(f"\n[mpc] MPC vs PD per simulated second at B = {args.batch} ({args.mpc_duration:g} s)", flush=True)
    try:
        m = time_batched("mpc", args.batch, args.mpc_duration, args.repeats)
    except (ImportError, ValueError) as e:
        print(f"  skipped: MPC unavailable ({e})")
        return
    p = time_batched("pd", args.batch, args.mpc_duration, args.repeats)
    ratio = m["run_s"] / p["run_s"]
    RESULTS["mpc"] = {"mpc": m, "pd": p, "ratio": ratio}
    print(f"  MPC: compile {m['compile_s']:.1f} s, run {m['run_s']:.2f} s; PD: compile {p['compile_s']:.1f} s, "
          f"run {p['run_s']:.2f} s")
    print(f"  ratio {ratio:.2f}x   {verdict('mpc_vs_pd', ratio, 2.0, higher_is_better=False)}")


def section_mpcweights(args):
    """The MPC with one set of weights for the batch against one per member (what an MPC ``--gain-scales``
    axis gives): per-member weights are per-member QP Hessians, which ``init`` decomposes once per run --
    a cost that does not grow with the duration, so two durations tell it from the loop's."""
    short = max(args.mpc_duration / 4, 0.1)
    print(f"\n[mpcweights] the MPC with shared against per-member weights, B = {args.batch} "
          f"({short:g} s and {args.mpc_duration:g} s)", flush=True)
    rows = {}
    for dur in (short, args.mpc_duration):
        for member in (False, True):
            r = time_batched("mpc", args.batch, dur, args.repeats, member_weights=member)
            rows[(dur, member)] = r
            print(f"  {dur:5.2f} s, {'per-member' if member else 'shared':>10} weights: compile "
                  f"{r['compile_s']:5.1f} s, run {r['run_s']:7.3f} s, {r['ok']}/{args.batch} normal", flush=True)
    fixed = rows[(short, True)]["run_s"] - rows[(short, False)]["run_s"]
    per_s = ((rows[(args.mpc_duration, True)]["run_s"] - rows[(args.mpc_duration, False)]["run_s"]) - fixed) / (
        args.mpc_duration - short)
    print(f"  per-member weights cost {fixed:.2f} s per run once (init's QPs) and {per_s:.3f} s per simulated "
          f"second more in the loop; ratio at {args.mpc_duration:g} s: "
          f"{rows[(args.mpc_duration, True)]['run_s'] / rows[(args.mpc_duration, False)]['run_s']:.1f}x")
    RESULTS["mpcweights"] = [dict(r, member_weights=m) for (_, m), r in rows.items()]


def section_sizes(args):
    print(f"\n[sizes] time against batch size (PD, {args.sizes_duration:g} s, float32)", flush=True)
    print(f"  {'B':>6} {'compile s':>10} {'run s':>8} {'plant steps/s':>14} {'ns/member-step':>15} "
          f"{'sim s/wall s':>13}")
    rows = []
    for b in [int(x) for x in args.batches.split(",")]:
        r = time_batched("pd", b, args.sizes_duration, args.repeats)
        rows.append(r)
        print(f"  {b:>6} {r['compile_s']:>10.1f} {r['run_s']:>8.3f} {r['plant_steps_per_s']:>14.3g} "
              f"{r['ns_per_member_step']:>15.0f} {r['sim_s_per_wall_s']:>13.1f}", flush=True)
    RESULTS["sizes"] = rows


def section_rss(args):
    n = args.rss_members
    print(f"\n[rss] peak RSS of a {n}-mass PD sweep ({args.rss_duration:g} s each), in a subprocess", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "quadload_jax.sweep", "--controllers", "pd", "--masses", f"0.005:0.6:{n}",
               "--duration", str(args.rss_duration), "--out", os.path.join(tmp, "sweep"), "--no-progress"]
        wrapper = ("import resource, subprocess, sys, time; t = time.perf_counter(); "
                   "p = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
                   "print(p.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, "
                   "time.perf_counter() - t); sys.stderr.write(p.stdout[-2000:] + p.stderr[-2000:])")
        p = subprocess.run([sys.executable, "-c", wrapper, *cmd], capture_output=True, text=True)
        rc, rss_kb, wall = p.stdout.split()
        lines = [x for x in p.stderr.splitlines() if x.startswith("[pd]")]
        if rc != "0":
            print(f"  the sweep failed (exit {rc}): {p.stderr.strip()[-500:]}")
            RESULTS["rss"] = {"rc": int(rc)}
            return
    gb = int(rss_kb) * 1024 / 1e9
    RESULTS["rss"] = {"members": n, "duration_s": args.rss_duration, "rc": int(rc), "peak_rss_gb": gb,
                      "wall_s": float(wall)}
    for x in lines:
        print("  " + x)
    print(f"  exit {rc}, wall {float(wall):.1f} s, peak RSS {gb:.3f} GB   "
          f"{verdict('rss_gb_10000', gb, 2.0, False, ' GB')}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short durations everywhere (a smoke run)")
    ap.add_argument("--only", default="loop,numpy,b4096,mpc,sizes,rss", help="sections to run")
    ap.add_argument("--batch", type=int, default=1024, help="B of the loop, numpy and mpc sections")
    ap.add_argument("--duration", type=float, default=10.0, help="simulated s per run (loop, b4096)")
    ap.add_argument("--loop-subset", type=int, default=64, help="members of the Python loop actually timed")
    ap.add_argument("--numpy-duration", type=float, default=0.5, help="simulated s of the NumPy runs")
    ap.add_argument("--mpc-duration", type=float, default=5.0)
    ap.add_argument("--sizes-duration", type=float, default=5.0)
    ap.add_argument("--batches", default="1,16,256,4096,16384")
    ap.add_argument("--rss-members", type=int, default=10_000)
    ap.add_argument("--rss-duration", type=float, default=75.0, help="the memory does not grow with it")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    ap.add_argument("--cpu-devices", type=int, default=None, help="split the CPU into this many JAX devices")
    args = ap.parse_args()
    if args.cpu_devices:
        jax.config.update("jax_num_cpu_devices", args.cpu_devices)
    if args.quick:
        args.duration, args.loop_subset, args.numpy_duration = 2.0, 16, 0.1
        args.mpc_duration, args.sizes_duration, args.rss_duration, args.repeats = 1.0, 1.0, 3.0, 1
    only = set(args.only.split(","))
    dev = jax.devices()[0]
    print(f"jax {jax.__version__} on {dev.platform} ({dev.device_kind}), {len(jax.devices())} device(s), "
          f"{os.cpu_count()} cores, {platform.processor() or platform.machine()}; load average "
          f"{os.getloadavg()[0]:.1f}")
    RESULTS["machine"] = {"jax": jax.__version__, "platform": dev.platform, "cores": os.cpu_count(),
                          "loadavg": os.getloadavg()[0], "args": vars(args)}
    batched = section_loop(args) if "loop" in only else None
    if "numpy" in only:
        section_numpy(args, batched)
    if "b4096" in only:
        section_b4096(args)
    if "mpc" in only:
        section_mpc(args)
    if "mpcweights" in only:
        section_mpcweights(args)
    if "sizes" in only:
        section_sizes(args)
    if "rss" in only:
        section_rss(args)
    if "targets" in RESULTS:
        print("\nTargets:")
        for k, v in RESULTS["targets"].items():
            print(f"  {k:<24s} {v['value']:>10.3g}  (target {v['target']:g})  {'met' if v['met'] else 'MISSED'}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(RESULTS, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
