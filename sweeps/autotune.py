"""Gain autotuning script: tune PD and SMC, judge them on a held-out mass grid with the true metrics.

    python sweeps/autotune.py                       # full: 200 steps on the 11 paper masses, 101-point grid
    QUADLOAD_SMALL=1 python sweeps/autotune.py      # CI-sized: a few steps, 2 masses, short horizon, 11 points
    python sweeps/autotune.py --weights 1,10 --out runs/autotune_emax
    python sweeps/autotune.py --bench               # gradient cost: forward, reverse and checkpointed reverse mode
    python sweeps/autotune.py --bench --bench-path both --bench-modes rollout,value,forward --bench-masses 11 \
        --bench-horizon 10                          # the tuning step on the reference and the fast path

    # do tuned gains survive motor lag and noise? (docs/autotuning.md, 'Realistic preset')
    python sweeps/autotune.py --validate-plant realistic --validate-seeds 16 --out runs/autotune_paper_on_realistic
    python sweeps/autotune.py --plant realistic --validate-seeds 16 --out runs/autotune_realistic

For each controller it runs :func:`quadload_jax.tune.tune` (SMC with the boundary layer 'sat'), writes
``OUT/<controller>/gains.json`` and ``history.csv``, then simulates the whole mission (75 s, 1 ms) for the
Table 2 gains and the tuned gains on a grid of load masses (default 101 points over 0.005-0.6 kg, none of
them a tuning mass except by coincidence) and prints before/after tables of the *true* metrics (worst and
mean over the grid).  SMC is judged as deployed both with 'sat' and with the paper's 'sign'.  All per-mass
numbers go to ``OUT/heldout.csv``; the summary to ``OUT/summary.csv``.

``--plant`` tunes on a plant preset (``paper``, the default, or ``realistic``: motor lag, drag, noise,
latency; mass member i with the fixed noise seed ``--seed + i``); ``--validate-plant`` judges on another
(default: the tuning plant), over ``--validate-seeds`` held-out seeds ``--seed + 1000 ..`` per mass: the
tables then hold the mean over the seeds per mass, and the worst over them (``*_worst`` columns,
``worst_seed`` rows of the summary).  The paper defaults give today's outputs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

# Run against the checkout this script lives in (not whatever copy of the package happens to be installed).
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

SMALL = os.environ.get("QUADLOAD_SMALL", "") not in ("", "0")

DEFAULTS = dict(
    steps=3 if SMALL else 200,
    tune_masses="0.05,0.5" if SMALL else "paper",
    horizon=3.0 if SMALL else 32.5,  # quadload_jax.tune.DEFAULT_TUNING_HORIZON_S: two edges of the square
    grid=11 if SMALL else 101,
    out="runs/autotune_small" if SMALL else "runs/autotune",
)


#: the modes of --bench: the bare rollout, the objective value, and the value with each kind of gradient
BENCH_MODES = ("rollout", "value", "forward", "reverse", "checkpoint")


def _parser():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", default="pd,smc", help="comma list of pd, smc (pd,smc)")
    p.add_argument("--steps", type=int, default=DEFAULTS["steps"], help=f"Adam steps ({DEFAULTS['steps']})")
    p.add_argument("--out", default=DEFAULTS["out"], help=f"output directory ({DEFAULTS['out']})")
    p.add_argument("--objective", default="t_smax,e_max", help="objectives (t_smax,e_max)")
    p.add_argument("--weights", default="1,1", help="weights, one per objective (1,1)")
    p.add_argument("--robust", choices=("mean", "worst"), default="worst", help="robust aggregate (worst)")
    p.add_argument("--tune-masses", default=DEFAULTS["tune_masses"],
                   help=f"tuning masses: 'paper' or a comma list ({DEFAULTS['tune_masses']})")
    p.add_argument("--horizon", type=float, default=DEFAULTS["horizon"],
                   help=f"tuning horizon, s; 0 = whole mission ({DEFAULTS['horizon']})")
    p.add_argument("--grid", type=int, default=DEFAULTS["grid"],
                   help=f"held-out grid points over 0.005-0.6 kg ({DEFAULTS['grid']})")
    p.add_argument("--lr", type=float, default=0.05, help="Adam learning rate (0.05)")
    p.add_argument("--seed", type=int, default=0, help="seed: initial perturbation, tuning noise seed + i (0)")
    p.add_argument("--plant", default="paper", help="tuning plant preset: paper, realistic (paper)")
    p.add_argument("--validate-plant", default=None,
                   help="plant preset of the held-out evaluation (default: the tuning plant)")
    p.add_argument("--validate-seeds", type=int, default=1,
                   help="held-out noise seeds per mass, --seed + 1000 .. (1)")
    p.add_argument("--pd-params", default=None, help="tuned PD parameters (default: tune.default_params)")
    p.add_argument("--smc-params", default=None, help="tuned SMC parameters (default: tune.default_params)")
    p.add_argument("--quiet", action="store_true", help="no per-step progress")
    p.add_argument("--bench", action="store_true",
                   help="measure the gradient cost (value, forward mode, reverse mode) instead of tuning")
    p.add_argument("--bench-horizon", type=float, default=75.0, help="horizon of --bench, s (75)")
    p.add_argument("--bench-masses", type=int, default=1, help="number of masses in --bench (1)")
    p.add_argument("--bench-controller", default="pd", help="controller of --bench (pd)")
    p.add_argument("--bench-params", choices=("default", "all", "full"), default="default",
                   help="tuned parameters in --bench: the tuner's default set, all of them, or 'full' (PD's 12 "
                        "gains, SMC's full set)")
    p.add_argument("--bench-path", choices=("fast", "reference", "both"), default="fast",
                   help=argparse.SUPPRESS)  # accepted for old scripts: there is one closed loop
    p.add_argument("--bench-modes", default=",".join(BENCH_MODES),
                   help=f"comma list of --bench's modes ({','.join(BENCH_MODES)})")
    p.add_argument("--bench-one", default=None, help=argparse.SUPPRESS)
    return p


def _masses(text):
    from quadload_jax.paper import PAPER_MASSES

    if text == "paper":
        return list(PAPER_MASSES)
    return [float(x) for x in text.split(",") if x.strip()]


def bench_one(mode: str, controller: str, horizon: float, n_masses: int, params: str = "default",
              path: str = "fast") -> dict:
    """Time one gradient mode in this process (value, forward, reverse, checkpoint) on one closed-loop
    ``path`` ('fast' or 'reference'): compile, steady, peak RSS."""
    import resource

    import jax
    import jax.numpy as jnp
    import numpy as np

    from quadload_jax.commands.common import set_precision

    set_precision(True)
    from quadload_jax.simulation.batch import batched_rollout
    from quadload_jax.missions.square import square_mission
    from quadload_jax.paper import PAPER_MASSES
    from quadload_jax.model.params import make_params
    from quadload_jax.simulation.rollout import SimConfig
    from quadload_jax.tune import Problem, TuneSpec
    from quadload_jax.tune.parametrisation import coordinate_names

    masses = PAPER_MASSES[-n_masses:]
    sel = coordinate_names(controller) if params == "all" else (("full",) if params == "full" else ())
    prob = Problem(TuneSpec(controller=controller, params=sel), masses, make_params(0.3), square_mission(),
                   SimConfig(duration=horizon))
    refs = np.ones(2)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    if mode == "rollout":  # the bare closed loop (log kept), batched over the masses: the unit of cost
        ctrl = prob.controller
        cfg = prob.config
        sim = jax.jit(lambda g: batched_rollout(prob.params_b, g, prob.mission, prob.s0_b, ctrl, cfg).log.quad_pos)

    def run(theta):
        if mode == "rollout":
            return sim(prob.gains(theta))
        if mode == "value":
            return prob.value(theta, refs)[0]
        return prob.value_and_grad(theta, refs, mode)[1]

    th = jnp.zeros(prob.n_theta)
    t0 = time.perf_counter()
    jax.block_until_ready(run(th))
    first = time.perf_counter() - t0
    walls, cpus = [], []
    for k in range(3):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(run(th + 0.01 * (k + 1)))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"mode": mode, "path": path, "controller": controller, "horizon_s": horizon, "n_masses": len(masses),
            "n_params": prob.n_theta,
            "first_call_s": first, "wall_s": min(walls), "cpu_s": min(cpus), "peak_rss_mb": rss,
            "rss_before_mb": rss0}


def bench(args) -> int:
    """Each mode in its own process (clean peak RSS); prints CPU times as multiples of the bare rollout.

    Modes: 'rollout' (the jitted, vmapped closed loop alone), 'value' (rollout + surrogates + true metrics +
    objective), 'forward' (value and jacfwd gradient), 'reverse' (value_and_grad), 'checkpoint' (reverse mode
    recomputing each log interval, ``SimConfig.checkpoint``).
    """
    rows = []
    paths = ("fast",)  # the one closed loop
    modes = [m.strip() for m in args.bench_modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in BENCH_MODES]
    if bad or not modes:
        print(f"autotune: --bench-modes: unknown mode(s) {', '.join(bad) or '(none given)'}", file=sys.stderr)
        return 2
    for path in paths:  # each (path, mode) in a process of its own: a clean peak RSS and compile
        for mode in modes:
            cmd = [sys.executable, os.path.abspath(__file__), "--bench-one", mode, "--bench-controller",
                   args.bench_controller, "--bench-horizon", str(args.bench_horizon), "--bench-masses",
                   str(args.bench_masses), "--bench-params", args.bench_params, "--bench-path", path]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                print(f"{mode} ({path}): failed (exit {proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}")
                rows.append({"mode": mode, "path": path, "failed": True})
                continue
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    n_params = next((r["n_params"] for r in rows if "n_params" in r), "?")
    print(f"\nGradient cost, {args.bench_controller}, {args.bench_horizon:g} s at 1 ms, {args.bench_masses} mass(es), "
          f"{n_params} parameters, float64 (steady state, best of 3 CPU seconds; compile excluded)")
    print(f"  {'path':<10s} {'mode':<10s} {'wall s':>8s} {'cpu s':>8s} {'x rollout':>9s} {'first call s':>13s} "
          f"{'peak RSS MB':>12s}")
    for r in rows:
        if r.get("failed"):
            print(f"  {r['path']:<10s} {r['mode']:<10s} failed")
            continue
        base = next((b for b in rows if b.get("mode") == "rollout" and b.get("path") == r["path"]
                     and not b.get("failed")), None)
        mult = r["cpu_s"] / base["cpu_s"] if base else float("nan")
        print(f"  {r['path']:<10s} {r['mode']:<10s} {r['wall_s']:8.3f} {r['cpu_s']:8.3f} {mult:9.2f} "
              f"{r['first_call_s']:13.1f} {r['peak_rss_mb']:12.0f}")
    if len(paths) == 2:  # the fast path's gain, mode by mode
        for mode in modes:
            ref, fast = (next((r for r in rows if r.get("mode") == mode and r.get("path") == p
                               and not r.get("failed")), None) for p in paths)
            if ref and fast:
                print(f"  {mode}: reference / fast wall {ref['wall_s'] / fast['wall_s']:.2f}x, first call "
                      f"{ref['first_call_s']:.1f} -> {fast['first_call_s']:.1f} s")
    os.makedirs(args.out, exist_ok=True)
    tag = "" if args.bench_path == "fast" else f"_{args.bench_path}"
    with open(os.path.join(args.out, f"bench_{args.bench_controller}_{args.bench_horizon:g}s_"
                                     f"{args.bench_masses}m_{n_params}p{tag}.json"), "w") as fh:
        json.dump(rows, fh, indent=2)
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.bench_one:
        print(json.dumps(bench_one(args.bench_one, args.bench_controller, args.bench_horizon, args.bench_masses,
                                   args.bench_params, args.bench_path)))
        return 0
    if args.bench:
        return bench(args)

    import numpy as np

    from quadload_jax.commands.common import set_precision

    set_precision(True)  # float64, as quadload tune
    from quadload_jax.controllers.gains_io import save_gains
    from quadload_jax.missions.square import mission_duration, square_mission
    from quadload_jax.model.params import make_params
    from quadload_jax.presets import params_kwargs, preset
    from quadload_jax.tune import (BEFORE_AFTER_METRICS, before_after_rows, multipliers, print_before_after,
                                   result_meta, summarize_rows, tune, validation_seeds, write_table)

    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    for c in controllers:
        if c not in ("pd", "smc"):
            print(f"autotune: unknown controller {c!r} (pd, smc)", file=sys.stderr)
            return 2
    objectives = [o.strip() for o in args.objective.split(",") if o.strip()]
    weights = [float(w) for w in args.weights.split(",") if w.strip()]
    tune_masses = _masses(args.tune_masses)
    grid = list(np.linspace(0.005, 0.6, args.grid)) if args.grid > 1 else [0.3]
    try:
        plant = preset(args.plant)
        vplant = plant if args.validate_plant is None else preset(args.validate_plant)
        if args.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {args.seed}")
        vseeds = validation_seeds(args.seed, args.validate_seeds)
    except ValueError as e:
        print(f"autotune: {e}", file=sys.stderr)
        return 2
    # the paper's path (today's outputs): no environment, one deterministic run per mass
    paper_eval = vplant.name == "paper" and args.validate_seeds == 1
    ev = {} if paper_eval else {"plant": vplant, "seeds": vseeds}
    params = make_params(0.3, **({} if paper_eval else params_kwargs(vplant)))
    mission = square_mission()
    os.makedirs(args.out, exist_ok=True)
    print(f"autotune: {'SMALL (QUADLOAD_SMALL=1) ' if SMALL else ''}steps {args.steps}, tuning masses "
          f"{tune_masses}, horizon {args.horizon:g} s, objectives {objectives} weights {weights} ({args.robust}); "
          f"held-out grid {len(grid)} points {grid[0]:.3f}-{grid[-1]:.3f} kg, full mission "
          f"{mission_duration(mission):g} s")
    if not (paper_eval and plant.name == "paper"):
        print(f"autotune: tuning plant {plant.name}, validation plant {vplant.name} over "
              f"{len(vseeds)} held-out seed(s) {vseeds[0]}..{vseeds[-1]} per mass")

    all_rows, all_summary = [], []
    for c in controllers:
        t0 = time.perf_counter()
        sel = getattr(args, f"{c}_params")
        sel = [n.strip() for n in sel.split(",") if n.strip()] if sel else None
        res = tune(controller=c, masses=tune_masses, objectives=objectives, weights=weights, steps=args.steps,
                   params=sel,
                   robust=args.robust, lr=args.lr, seed=args.seed, horizon=None if args.horizon == 0 else args.horizon,
                   progress=None if args.quiet else (lambda line: print(line, flush=True)),
                   plant=None if plant.name == "paper" else plant)
        t_tune = time.perf_counter() - t0
        d = os.path.join(args.out, c)
        os.makedirs(d, exist_ok=True)
        extra = {"script": "sweeps/autotune.py"}
        if ev:
            extra.update({"validate_plant": vplant.name, "validation_seeds": vseeds})
        save_gains(os.path.join(d, "gains.json"), c, res.gains, meta=result_meta(res, extra))
        write_table(os.path.join(d, "history.csv"), res.history)
        print(f"\n{c}: tuned in {t_tune:.1f} s ({args.steps} steps, compile {res.compile_s:.1f} s); best step "
              f"{res.best_step}; multipliers " + ", ".join(f"{k}={v:.3g}" for k, v in multipliers(c, res.theta, names=res.params).items()))
        t0 = time.perf_counter()
        rows = before_after_rows(c, res.base_gains, res.gains, grid, params, mission, **ev)
        all_rows += rows
        all_summary += summarize_rows(rows)
        on = f" on plant {vplant.name}" if ev else ""
        print_before_after(rows, f"{c}: true metrics{on} on the held-out grid ({len(grid)} masses, "
                                 f"{grid[0]:.3f}-{grid[-1]:.3f} kg), full mission; Table 2 vs tuned "
                                 f"(evaluation {time.perf_counter() - t0:.1f} s)")
        tune_rows = before_after_rows(c, res.base_gains, res.gains, tune_masses, params, mission, **ev)
        write_table(os.path.join(d, "before_after.csv"), tune_rows)
    cols = ["controller", "switching", "load_mass_kg"] + [f"{k}_{t}" for k in BEFORE_AFTER_METRICS
                                                          for t in ("table2", "tuned")] + ["status_table2", "status_tuned"]
    if ev:  # the worst over the held-out seeds beside each mean
        cols += [f"{k}_{t}_worst" for k in BEFORE_AFTER_METRICS for t in ("table2", "tuned")] + ["n_seeds", "seeds"]
    write_table(os.path.join(args.out, "heldout.csv"), all_rows, cols)
    write_table(os.path.join(args.out, "summary.csv"), all_summary)
    print(f"\nwrote {args.out}/heldout.csv, summary.csv and <controller>/gains.json, history.csv, before_after.csv")
    return 0


if __name__ == "__main__":
    sys.exit(main())
