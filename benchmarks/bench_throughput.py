"""Throughput of the sweep's closed loop: plant steps per second against batch size, on one CPU device and
sharded over one device per core (the sweep's default), measured side by side in one run.

Each case runs the program ``quadload sweep`` runs (a :class:`~quadload_jax.sweep.ChunkRunner` chunk: RK4 at
1 ms, float32, online metrics, the paper's square mission) in a fresh process per device count (JAX's CPU
device count is fixed when it starts).  Run time is the best of ``--repeats`` calls of the compiled
program on inputs built beforehand, compile time apart; plant steps = members x physics steps.

    python benchmarks/bench_throughput.py                       # PD over B = 1 .. 65536, targets, PNG
    python benchmarks/bench_throughput.py --quick               # B up to 4096, shorter runs
    python benchmarks/bench_throughput.py --batches 1,64,4096 --controllers pd,smc --out runs/tp

Prints the table, the headline cases against the targets (PD at B = 4096 over 10 s on every core >= 3e7
plant steps/s; the realistic preset >= 1.5e7, and beside it the realistic preset with a rigid cable, which
the fast path covers; SMC >= 0.75 x PD; MPC <= 3 x PD per simulated second at
B = 1024), and writes ``OUT/throughput.csv``, ``OUT/throughput.json`` and ``OUT/throughput.png``.  Runs
unchanged on a GPU host (device count 1 there: the GPU).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

#: plant names of the cases beyond the presets: the realistic preset with a rigid cable (the fast path's)
PLANT_ARGS = {"realistic-rigid": ["--plant", "realistic", "--cable", "rigid", "--no-ground"]}

TARGETS = {"pd_b4096": 3e7, "realistic_b4096": 1.5e7, "smc_over_pd": 0.75, "mpc_over_pd": 3.0}


def _measure(controller: str, batch: int, duration: float, plant: str, repeats: int) -> dict:
    """One case in this process: compile, then the best of ``repeats`` runs of one chunk of ``batch``."""
    import jax
    import numpy as np

    from quadload_jax.cli import build_parser
    from quadload_jax.commands import sweep as sweep_command
    from quadload_jax.model.plant import STATUS_FATAL
    from quadload_jax.sweep import ChunkRunner

    import tempfile

    with tempfile.TemporaryDirectory() as tmp:  # the spec's --out is checked, never written here
        argv = ["sweep", "--controllers", controller, "--masses", f"0.005:0.6:{batch}", "--duration",
                str(duration), "--out", os.path.join(tmp, "out")] + PLANT_ARGS.get(plant, ["--plant", plant])
        spec = sweep_command.spec_from_args(build_parser().parse_args(argv))
    runner = ChunkRunner(spec, controller, batch_shape=batch)
    compile_s = runner.compile(shrink=False)
    # the compiled program on inputs built (and placed) beforehand: the closed loop alone
    params_b, gains, mission, s0, vals = runner.inputs(0, batch)
    extra = runner.realism_inputs(vals)
    jax.block_until_ready((params_b, gains, mission, s0, extra))
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = runner.executable(params_b, gains, mission, s0, **extra)
        jax.block_until_ready(res.metrics)
        runs.append(time.perf_counter() - t0)
    status = np.asarray(res.status)
    run_s = min(runs)
    steps = batch * runner.config.n_steps()
    return {"controller": controller, "plant": plant, "batch": batch, "duration_s": duration,
            "devices": runner.n_dev, "platform": runner.devices[0].platform, "compile_s": compile_s,
            "run_s": run_s, "plant_steps_per_s": steps / run_s, "ns_per_member_step": 1e9 * run_s / steps,
            "fatal_runs": int(np.sum((np.asarray(status) & STATUS_FATAL) != 0))}


def _worker(args) -> int:
    from quadload_jax.commands.common import set_cpu_devices

    set_cpu_devices(str(args.devices))
    for case in json.loads(args.worker):
        r = _measure(*case, repeats=args.repeats)
        print("RESULT " + json.dumps(r), flush=True)
    return 0


def _run_cases(devices: int, cases: list, repeats: int) -> list:
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", json.dumps(cases), "--devices", str(devices),
           "--repeats", str(repeats)]
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    out = []
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) as proc:
        for line in proc.stdout:
            if line.startswith("RESULT "):
                r = json.loads(line[7:])
                out.append(r)
                print(f"  {r['devices']} dev  {r['controller']:<4} {r['plant']:<9} B={r['batch']:<6d} "
                      f"{r['duration_s']:>4g} s  compile {r['compile_s']:5.1f} s  run {r['run_s']:7.3f} s  "
                      f"{r['plant_steps_per_s']:9.3g} steps/s", flush=True)
        err = proc.stderr.read()
    if proc.returncode != 0:
        print(f"  worker on {devices} device(s) failed: {err.strip()[-400:]}")
    return out


def _verdict(name: str, value: float, higher_is_better: bool = True) -> str:
    target = TARGETS[name]
    ok = value >= target if higher_is_better else value <= target
    rel = ">=" if higher_is_better else "<="
    if ok:
        return f"target {rel} {target:g}: met"
    factor = target / value if higher_is_better else value / target
    return f"target {rel} {target:g}: missed by {factor:.2f}x"


def _plot(rows: list, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    keys = sorted({(r["controller"], r["plant"], r["devices"]) for r in rows if r.get("table")})
    for c, p, d in keys:
        pts = sorted((r["batch"], r["plant_steps_per_s"]) for r in rows
                     if r.get("table") and (r["controller"], r["plant"], r["devices"]) == (c, p, d))
        ax.plot([b for b, _ in pts], [v for _, v in pts], "o-", label=f"{c}, {p}, {d} device(s)")
    ax.axhline(TARGETS["pd_b4096"], color="k", ls=":", lw=1, label="target 3e7 (PD, B = 4096, both cores)")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("batch size B (members per call)")
    ax.set_ylabel("plant steps per second")
    ax.set_title("Closed-loop throughput (RK4 1 ms, float32, online metrics)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="pd", help="controllers of the batch-size table (pd)")
    ap.add_argument("--batches", default=None, help="batch sizes of the table (1,4,16,...,65536)")
    ap.add_argument("--duration", type=float, default=None, help="simulated s per run in the table (1)")
    ap.add_argument("--repeats", type=int, default=2, help="timed calls per case, best kept (2)")
    ap.add_argument("--quick", action="store_true", help="B up to 4096, 0.5 s table runs, 2 s headline runs")
    ap.add_argument("--no-headline", action="store_true", help="only the table")
    ap.add_argument("--out", default="runs/throughput", help="output directory (runs/throughput)")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--devices", type=int, default=1, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        return _worker(args)

    from quadload_jax.commands.common import usable_cores

    cores = usable_cores()
    top = 4096 if args.quick else 65536
    batches = ([int(b) for b in args.batches.split(",")] if args.batches
               else [4**k for k in range(0, 9) if 4**k <= top])
    duration = args.duration if args.duration is not None else (0.5 if args.quick else 1.0)
    head = 2.0 if args.quick else 10.0
    counts = [1] + ([cores] if cores > 1 else [])
    print(f"{platform.processor() or platform.machine()}, {cores} usable core(s); device counts {counts}")
    table = [(c, b, duration, "paper") for c in args.controllers.split(",") for b in batches]
    short = min(head, 2.0)  # the MPC pair: per simulated second, 2 s runs are enough (and bound the wait)
    headline = [] if args.no_headline else [("pd", 4096, head, "paper"), ("pd", 4096, head, "realistic"),
                                            ("pd", 4096, head, "realistic-rigid"), ("smc", 4096, head, "paper"), ("pd", 1024, short, "paper"),
                                            ("mpc", 1024, short, "paper")]
    rows = []
    for d in counts:
        print(f"\n[{d} device(s)]", flush=True)
        got = _run_cases(d, [list(x) for x in table], args.repeats)
        rows += [dict(r, table=True) for r in got]
        if d == counts[-1] and headline:
            rows += [dict(r, table=False) for r in _run_cases(d, [list(x) for x in headline], args.repeats)]

    print(f"\nPlant steps/s against batch size ({duration:g} s runs, paper preset):")
    head_cols = "".join(f" {f'{d} dev':>10s}" for d in counts)
    for c in args.controllers.split(","):
        print(f"  {c:<4} {'B':>6s}{head_cols}" + ("   ratio" if len(counts) > 1 else ""))
        for b in batches:
            vals = [next((r["plant_steps_per_s"] for r in rows if r.get("table") and r["controller"] == c
                          and r["batch"] == b and r["devices"] == d), float("nan")) for d in counts]
            ratio = f"  {vals[-1] / vals[0]:6.2f}x" if len(counts) > 1 else ""
            print(f"       {b:>6d}" + "".join(f" {v:10.3g}" for v in vals) + ratio)

    if headline:
        def find(c, b, p):
            return next((r for r in rows if not r["table"] and (r["controller"], r["batch"], r["plant"]) == (c, b, p)),
                        None)

        pd4, real, smc, pd1, mpc = (find("pd", 4096, "paper"), find("pd", 4096, "realistic"),
                                    find("smc", 4096, "paper"), find("pd", 1024, "paper"), find("mpc", 1024, "paper"))
        rigid = find("pd", 4096, "realistic-rigid")
        d = counts[-1]
        print(f"\nHeadline ({head:g} s runs, the MPC pair {short:g} s; {d} device(s)):")
        if pd4:
            print(f"  PD, B = 4096: {pd4['plant_steps_per_s']:.3g} plant steps/s, compile {pd4['compile_s']:.1f} s   "
                  f"{_verdict('pd_b4096', pd4['plant_steps_per_s'])}")
        if real:
            print(f"  PD, realistic preset, B = 4096: {real['plant_steps_per_s']:.3g}   "
                  f"{_verdict('realistic_b4096', real['plant_steps_per_s'])}")
        if rigid:
            print(f"  PD, realistic preset with a rigid cable and no ground (the fast path), B = 4096: "
                  f"{rigid['plant_steps_per_s']:.3g}")
        if smc and pd4:
            r = smc["plant_steps_per_s"] / pd4["plant_steps_per_s"]
            print(f"  SMC / PD at B = 4096: {r:.2f}   {_verdict('smc_over_pd', r)}")
        if mpc and pd1:
            r = mpc["run_s"] / pd1["run_s"]
            print(f"  MPC / PD per simulated second at B = 1024: {r:.2f}x (MPC compile {mpc['compile_s']:.1f} s)   "
                  f"{_verdict('mpc_over_pd', r, higher_is_better=False)}")

    os.makedirs(args.out, exist_ok=True)
    cols = ["controller", "plant", "batch", "duration_s", "devices", "platform", "compile_s", "run_s",
            "plant_steps_per_s", "ns_per_member_step", "fatal_runs", "table"]
    with open(os.path.join(args.out, "throughput.csv"), "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    with open(os.path.join(args.out, "throughput.json"), "w") as fh:
        json.dump({"cores": cores, "rows": rows, "targets": TARGETS}, fh, indent=2)
    _plot(rows, os.path.join(args.out, "throughput.png"))
    print(f"\nwrote {args.out}/throughput.csv, throughput.json, throughput.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
