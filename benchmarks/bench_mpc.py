"""The MPC's QPs: accuracy against iterations on QPs captured in closed loop, and the MPC's cost against PD's,
measured side by side in one run.

Sections:

  qp      QPs captured in closed loop (float32, the controller's own shifted warm starts, the paper's square
          at several load masses): how often a bound binds, the suboptimality (J - J*)/|J*| of the solver
          the MPC uses (exact where no bound binds, K iterations where one does) and of K = 5 ... 120
          iterations alone, warm and cold started, against an exact float64 solver (tests/qp_reference.py,
          an active-set polish of L-BFGS-B; the capture: tests/mpc_capture.py).
  speed   PD, the MPC as before (K iterations for every QP) and the MPC solving unconstrained QPs exactly,
          per simulated second at B = 1024 (load masses 0.005 ... 0.6 kg), one compiled program each,
          sharded over every core as `quadload sweep` does; target: MPC <= 3 x PD.

    python benchmarks/bench_mpc.py                     # both sections (~4 min on 2 cores)
    python benchmarks/bench_mpc.py --only speed --duration 10 --batch 1024
    python benchmarks/bench_mpc.py --only qp --masses 0.005,0.3,0.6 --per-kind 200 --json mpc.json

Run time is the best of ``--repeats`` calls of each compiled program, compile time apart.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
for p in (ROOT, os.path.join(ROOT, "tests")):
    if p not in sys.path:
        sys.path.insert(0, p)

ITERS = (5, 10, 20, 30, 45, 60, 90, 120)


def capture(mass: float, duration: float):
    """(infos, final controller state) of ``duration`` s of the square at ``mass`` (float32, debug_info)."""
    import jax

    from mpc_capture import capture_qps
    from quadload_jax.model import plant
    from quadload_jax.controllers import mpc
    from quadload_jax.missions.square import square_mission
    from quadload_jax.model.params import make_params

    p = make_params(mass)
    ctrl = mpc.make_mpc(debug_info=True)
    n = int(round(duration / (ctrl.control_every * 1e-3)))
    infos, cs = capture_qps(p, mpc.mpc_gains(), square_mission(), plant.hover_state(p), ctrl, n_ctrl=n)
    return jax.device_get(infos), jax.device_get(cs)


def section_qp(args) -> dict:
    import jax

    from qp_reference import solve_box_qp
    from quadload_jax.controllers import qp

    print(f"\n[qp] QPs captured in closed loop ({args.qp_duration:g} s of the square, float32), {args.per_kind} per "
          f"kind and mass against an exact float64 solver", flush=True)
    rng = np.random.default_rng(0)
    iterate = jax.jit(jax.vmap(lambda q, f, lo, hi, u0, k: qp.solve(q, f, lo, hi, u0, k), in_axes=(None,) + (0,) * 4
                               + (None,)), static_argnums=5)
    out = {}
    for mass in args.masses:
        infos, cs = capture(mass, args.qp_duration)
        for kind, qpd in (("trans", cs.trans_qp), ("rot", cs.rot_qp)):
            f, lo, hi = (np.asarray(infos[f"qp_{kind}_{x}"]) for x in ("f", "lo", "hi"))
            u, u0 = np.asarray(infos[f"qp_{kind}_u"]), np.asarray(infos[f"qp_{kind}_u0"])
            rows = np.arange(f.shape[0])
            if kind == "trans":
                rows = np.flatnonzero(np.asarray(infos["qp_trans_updated"]))
            cases = [(i, a) for i in rows for a in range(3)]
            h64 = np.asarray(qpd.hessian, np.float64)
            unc = -np.einsum("aij,naj->nai", np.linalg.inv(h64), f[rows])  # the unconstrained minimisers
            inside = np.all((unc >= lo[rows]) & (unc <= hi[rows]), axis=2)  # (rows, 3)
            free = inside.reshape(-1)
            binding = [c for c, fr in zip(cases, free) if not fr]
            pick = [cases[j] for j in rng.choice(len(cases), min(args.per_kind, len(cases)), replace=False)]
            pick_b = [binding[j] for j in rng.choice(len(binding), min(args.per_kind, len(binding)), replace=False)]
            res = {"qps": len(cases), "binding_fraction": float(1.0 - free.mean())}
            for label, sel in (("all", pick), ("binding", pick_b)):
                if not sel:
                    continue
                ex = [solve_box_qp(h64[a], f[i, a].astype(np.float64), lo[i, a], hi[i, a]) for i, a in sel]
                j_star = np.asarray([e.obj for e in ex])
                keep = np.abs(j_star) > 0

                def rel(us, sel=sel, j_star=j_star, keep=keep):
                    j = np.asarray([qp_reference_objective(h64[a], f[i, a], us[n]) for n, (i, a) in enumerate(sel)])
                    return (j - j_star)[keep] / np.abs(j_star[keep])

                entry = {"n": int(keep.sum()), "used": _quantiles(rel(np.asarray([u[i, a] for i, a in sel])))}
                for start in ("warm", "cold"):
                    sweep = {}
                    for k in ITERS:
                        us = []
                        for a in range(3):
                            idx = [n for n, (_, aa) in enumerate(sel) if aa == a]
                            if not idx:
                                continue
                            q_a = jax.tree_util.tree_map(lambda x: x[a], qpd)
                            ii = np.asarray([sel[n][0] for n in idx])
                            start_u = u0[ii, a] if start == "warm" else np.zeros_like(u0[ii, a])
                            got = np.asarray(iterate(q_a, f[ii, a], lo[ii, a], hi[ii, a], start_u, k))
                            us += list(zip(idx, got))
                        us = [v for _, v in sorted(us, key=lambda t: t[0])]
                        sweep[k] = _quantiles(rel(us))
                    entry[start] = sweep
                res[label] = entry
            out[f"{kind}@{mass:g}"] = res
            _print_qp(kind, mass, res)
    return out


def qp_reference_objective(h, f, u):
    u = np.asarray(u, np.float64)
    return float(0.5 * u @ h @ u + np.asarray(f, np.float64) @ u)


def _quantiles(v):
    if len(v) == 0:
        return None
    v = np.maximum(np.asarray(v), 0.0)
    q = np.quantile(v, [0.5, 0.99, 1.0])
    return {"median": float(q[0]), "p99": float(q[1]), "max": float(q[2])}


def _fmt(q):
    return "-" if q is None else f"{q['median']:.1e} / {q['p99']:.1e} / {q['max']:.1e}"


def _print_qp(kind, mass, res):
    print(f"  {kind:<5} {mass:5.3f} kg: {res['qps']} per-axis QPs, a bound binds in {100 * res['binding_fraction']:.1f} %")
    for label in ("all", "binding"):
        e = res.get(label)
        if e is None:
            continue
        print(f"    {label:<8} (n = {e['n']}): the MPC's solver  median / p99 / max  {_fmt(e['used'])}")
        for start in ("warm", "cold"):
            line = "  ".join(f"K={k}: {_fmt(e[start][k])}" for k in (10, 30, 60, 120))
            print(f"      K iterations, {start}: {line}")


def section_speed(args) -> dict:
    import jax

    from quadload_jax.model import plant
    from quadload_jax.simulation.batch import batch_params, hover_states, run_batch
    from quadload_jax.controllers import mpc
    from quadload_jax.controllers.registry import get_controller
    from quadload_jax.simulation.metrics import episodes as mission_episodes
    from quadload_jax.missions.square import square_mission
    from quadload_jax.model.params import make_params
    from quadload_jax.simulation.rollout import SimConfig

    devices = jax.devices()
    print(f"\n[speed] per simulated second, B = {args.batch}, {args.duration:g} s runs, float32, {len(devices)} "
          f"device(s)", flush=True)
    mission = square_mission(dtype=np.float32)
    config = SimConfig(dt=1e-3, duration=args.duration, log_every=10)
    episodes = mission_episodes(mission, args.duration)
    params_b = batch_params(make_params(0.3, dtype=np.float32), share=True,
                            load_mass=np.linspace(0.005, 0.6, args.batch, dtype=np.float32))
    s0 = hover_states(params_b, mission)
    if len(devices) > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        mesh = Mesh(np.array(devices), ("batch",))
        sh, rep = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
        params_b = params_b._replace(**{k: jax.device_put(v, sh if np.ndim(v) and np.shape(v)[0] == args.batch
                                                          and k == "load_mass" else rep)
                                        for k, v in params_b._asdict().items()})
        s0 = jax.device_put(s0, sh)
    pd_ctrl, pd_gains = get_controller("pd", dtype=np.float32)
    cases = [("pd", pd_ctrl, pd_gains),
             ("mpc, K iterations always", mpc.make_mpc(unconstrained_first=False), mpc.mpc_gains(dtype=np.float32)),
             ("mpc (the default)", mpc.make_mpc(), mpc.mpc_gains(dtype=np.float32))]
    out = {}
    for name, ctrl, gains in cases:
        t0 = time.perf_counter()
        exe = run_batch.lower(params_b, gains, mission, s0, ctrl, config, episodes=episodes, keep_log=False).compile()
        compile_s = time.perf_counter() - t0
        runs = []
        for _ in range(max(1, args.repeats)):
            t0 = time.perf_counter()
            res = exe(params_b, gains, mission, s0)
            jax.block_until_ready(res.metrics)
            runs.append(time.perf_counter() - t0)
        fatal = int(np.sum((np.asarray(res.status) & plant.STATUS_FATAL) != 0))
        out[name] = {"compile_s": compile_s, "run_s": min(runs), "fatal_runs": fatal,
                     "plant_steps_per_s": args.batch * config.n_steps() / min(runs),
                     "e_max_m": np.asarray(res.metrics["e_max_m"]).tolist()}
        print(f"  {name:<26} compile {compile_s:5.1f} s  run {min(runs):7.3f} s  "
              f"{out[name]['plant_steps_per_s']:9.3g} plant steps/s  ({fatal} fatal)", flush=True)
    pd_s = out["pd"]["run_s"]
    old, new = out["mpc, K iterations always"], out["mpc (the default)"]
    e_old, e_new = np.asarray(old["e_max_m"]), np.asarray(new["e_max_m"])
    r_old, r_new = old["run_s"] / pd_s, new["run_s"] / pd_s
    print(f"  MPC / PD: {r_old:.2f}x before, {r_new:.2f}x now ({old['run_s'] / new['run_s']:.2f}x faster); "
          f"target <= 3x: {'met' if r_new <= 3.0 else f'MISSED by {r_new / 3.0:.2f}x'}")
    print(f"  e_max of the two MPCs: largest difference {np.max(np.abs(e_old - e_new)) * 1e3:.3f} mm "
          f"(largest e_max {np.max(e_new) * 1e3:.1f} mm)")
    for v in out.values():
        v.pop("e_max_m")
    out["mpc_over_pd_before"], out["mpc_over_pd"] = r_old, r_new
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", default="qp,speed", help="comma-separated sections: qp, speed")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--duration", type=float, default=4.0, help="speed: simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--masses", default="0.005,0.3,0.5,0.6", help="qp: load masses, kg")
    ap.add_argument("--qp-duration", type=float, default=75.0, help="qp: simulated seconds captured per mass")
    ap.add_argument("--per-kind", type=int, default=150, help="qp: QPs compared per kind, mass and selection")
    ap.add_argument("--cpu-devices", default="auto", help="speed: CPU devices (auto: one per usable core)")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)
    args.masses = [float(m) for m in args.masses.split(",")]
    from quadload_jax.commands.common import set_cpu_devices

    set_cpu_devices(args.cpu_devices)
    results = {}
    sections = [s.strip() for s in args.only.split(",") if s.strip()]
    if "qp" in sections:
        results["qp"] = section_qp(args)
    if "speed" in sections:
        results["speed"] = section_speed(args)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
