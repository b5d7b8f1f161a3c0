"""DiffTune-style benchmark: what gradient tuning buys over gradient-free baselines at equal budgets, for PD's 12
gains, the SMC's 6 and the MPC's weights, robust over a batch of load masses and judged on held-out masses and
held-out plants.

DiffTune (Cheng et al., T-RO 2024) reports a 3.5x lower tracking error after 10 trials over 12 gains on an
aggressive trajectory for one vehicle mass.  Here:

* mission: lemniscate of Gerono, 1 m, 5 s per lap, 2 s phase ramps, one lap and a 2 s hover (peak reference
  acceleration 3.36 m/s^2, printed); the MPC flies a slower one (10 s per lap, 3 s ramps, 0.84 m/s^2): its tilt
  bound is the 6 deg small-angle limit of its linear model; rotors giving 31.4 N in total (thrust-to-weight 2
  with the 0.5 kg load);
* training batch: B load masses evenly over 0.05-0.5 kg (64 for PD and the SMC, 16 for the MPC); objective the
  worst case over the batch of the 3-D RMS tracking error over the whole mission (float64);
* **the start** is the best single factor on Table 2's position-loop gains (PD kp and kd of x, y, z; SMC k and
  lambda of x-y and z; the MPC's move weights s_tilt, s_thrust, s_att), chosen on the training batch from 2 n
  factors log-spaced within x/÷19 (0.95 of the bound) -- itself the first baseline (a PD without integral action sags by m_L g / (m_q
  kp_z) on this mission, so most of Table 2's error is a gain scale, not a gain shape);
* from that start, at equal budgets of closed-loop evaluations (one evaluation: one candidate over the whole
  training batch; a forward-mode gradient step in n directions costs n + 1, and a k-step run k (n + 1) + 1):
  the gradient tuner (Adam, cosine schedule as long as the run: a k-step figure is a k-step run), random
  search (log-uniform within x/÷3 of the start), compass (coordinate) search (+-log 2, halved when no move
  improves) and CMA-ES (the ``cma`` package; sigma 0.5 in log-gain units, population 2 n); every search
  within the tuner's bound (start / 20 .. start * 20); also compared at equal wall time (the gradient's);
* **held out for real**: 16 masses drawn uniformly over 0.05-0.5 kg (seeded, off the training grid), on the
  ideal plant; and the realistic preset (priority mixer, 30 ms rotor lag, drag, motion capture and IMU, hybrid
  cable and ground) with its cable length and inertia randomised by +-20 % (8 masses x 2 draws).  A fatal
  held-out run counts as failed: the fatal share is reported and the worst RMS is then infinite.

    python sweeps/difftune_benchmark.py                         # PD, SMC and MPC (about 30 min here)
    python sweeps/difftune_benchmark.py --controllers pd        # PD only
    QUADLOAD_SMALL=1 python sweeps/difftune_benchmark.py        # CI size: 1 and 2 steps, 4 masses, short mission

Prints per controller the table (method x budget: evaluations, wall time, training worst, held-out worst / mean
/ fatal share, plant draws worst / mean / fatal share), the lines ``reduction after 10 steps: R x`` (the
10-step gradient run against the start, on the held-out masses) and ``gradient vs best baseline at equal
evaluations: Q x`` (> 1: the gradient's held-out worst RMS is Q times lower than the best baseline's); writes
``OUT/benchmark.csv`` (every row), ``OUT/summary.csv`` (the gradient runs), ``OUT/<case>/history_<k>.csv`` and
``OUT/<case>/gains_<method>_<k>.json``.  ``--rejudge OUT`` judges those gain sets again (held-out masses and
realistic draws, with the plant as it is now) into ``OUT/rejudge.csv``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

SMALL = os.environ.get("QUADLOAD_SMALL", "") not in ("", "0")

MISSIONS = {
    "pd": "lemniscate:size=1,period=5,laps=1,ramp=2,hover=2",
    "smc": "lemniscate:size=1,period=5,laps=1,ramp=2,hover=2",
    "mpc": "lemniscate:size=1,period=10,laps=1,ramp=3,hover=2",
}
SMALL_MISSIONS = {"pd": "lemniscate:size=1,period=5,laps=0.25,ramp=1,hover=0.5",
                  "smc": "lemniscate:size=1,period=5,laps=0.25,ramp=1,hover=0.5",
                  "mpc": "lemniscate:size=1,period=10,laps=0.25,ramp=1,hover=0.5"}
#: the tuned coordinates (a set name or names) and the single factor's coordinates
COORDINATES = {
    "pd": (("full",), ("kp_x", "kp_y", "kp_z", "kd_x", "kd_y", "kd_z")),
    "smc": (("full",), ("k_xy", "lam_xy", "k_z", "lam_z")),
    "mpc": (("s_tilt", "s_thrust", "s_att", "w_dist_xy", "w_dist_z"), ("s_tilt", "s_thrust", "s_att")),
}
#: Total rotor thrust, N: a thrust-to-weight ratio of 2 with the heaviest load (2 (m_q + 0.5 kg) g).
MAX_THRUST = 31.4
BASELINES = ("random", "compass", "cma")


def _parser():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", default="pd,smc,mpc", help="comma list of pd, smc (its sat law), mpc")
    p.add_argument("--steps", type=int, default=None, help="one more gradient run of this many steps")
    p.add_argument("--checkpoints", default="1,2" if SMALL else "10,30",
                   help="gradient run lengths, steps, each its own run with its own schedule (10,30)")
    p.add_argument("--mpc-checkpoints", default="1" if SMALL else "10", help="the MPC's run lengths (10)")
    p.add_argument("--batch", type=int, default=4 if SMALL else 64, help="training masses for PD and SMC (64)")
    p.add_argument("--mpc-batch", type=int, default=4 if SMALL else 16, help="training masses for the MPC (16)")
    p.add_argument("--heldout", type=int, default=3 if SMALL else 16, help="held-out masses (16)")
    p.add_argument("--plant-masses", type=int, default=2 if SMALL else 8, help="masses of the plant draws (8)")
    p.add_argument("--plant-draws", type=int, default=1 if SMALL else 2, help="realistic draws per mass (2)")
    p.add_argument("--starts", default="factor",
                   help="comma list: factor (the best single factor, default), table2 (Table 2 itself), half (x 0.5)")
    p.add_argument("--lr", type=float, default=0.2, help="Adam learning rate, log-gain units (0.2)")
    p.add_argument("--bound", type=float, default=20.0, help="gains within start / bound .. start * bound (20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the held-out masses and the searches (0)")
    p.add_argument("--max-thrust", type=float, default=MAX_THRUST,
                   help=f"total rotor thrust, N ({MAX_THRUST}: thrust-to-weight 2 with 0.5 kg)")
    p.add_argument("--out", default="runs/difftune_small" if SMALL else "runs/difftune", help="output directory")
    p.add_argument("--quiet", action="store_true", help="no per-step progress")
    p.add_argument("--rejudge", metavar="DIR", default=None,
                   help="judge the gain sets a finished run saved in DIR again (the plant as it is now; the same "
                        "options as that run) and write DIR/rejudge.csv; no search")
    return p


def _masses(n_train: int, n_held: int, seed: int):
    import numpy as np

    train = np.linspace(0.05, 0.5, n_train)
    held = np.sort(np.random.default_rng([2026, seed]).uniform(0.05, 0.5, n_held))
    return [float(m) for m in train], [float(m) for m in held]


def _peak_accel(mission) -> float:
    from quadload_jax.missions.library import peak_acceleration

    return float(peak_acceleration(mission))


class Case:
    """What one controller's benchmark flies and how a gain set is judged."""

    def __init__(self, controller: str, args):
        import jax.numpy as jnp

        from quadload_jax.controllers.registry import get_controller
        from quadload_jax.missions.library import total_duration
        from quadload_jax.missions.spec import parse_mission
        from quadload_jax.model.params import make_params
        from quadload_jax.presets import params_kwargs, preset
        from quadload_jax.simulation.records import SimConfig
        from quadload_jax.tune.parametrisation import expand_params

        f64 = jnp.float64
        self.controller, self.args = controller, args
        self.mission = parse_mission(SMALL_MISSIONS[controller] if SMALL else MISSIONS[controller], dtype=f64)
        batch = args.mpc_batch if controller == "mpc" else args.batch
        self.train, self.held = _masses(batch, args.heldout, args.seed)
        self.plant_masses = _masses(1, args.plant_masses, args.seed + 1)[1]
        self.params = make_params(self.train[0], max_total_thrust=args.max_thrust, dtype=f64)
        self.realistic = preset("realistic")
        self.params_real = make_params(self.train[0], max_total_thrust=args.max_thrust, dtype=f64,
                                       **params_kwargs(self.realistic))
        _, self.table2 = get_controller(controller, dtype=f64)
        names, factor_names = COORDINATES[controller]
        self.names = expand_params(controller, names)
        self.factor_mask = [n in factor_names for n in self.names]
        self.config = SimConfig(duration=total_duration(self.mission))
        self.checkpoints = sorted({int(c) for c in (args.mpc_checkpoints if controller == "mpc"
                                                     else args.checkpoints).split(",")} | (
            {args.steps} if args.steps else set()))

    def judge(self, gains) -> dict:
        """Held-out worst / mean RMS and fatal share on the held-out masses and on the realistic plant draws."""
        import numpy as np

        from quadload_jax.model.plant import STATUS_FATAL
        from quadload_jax.tune import evaluate_gains

        out = {}
        m = evaluate_gains(self.controller, gains, self.held, self.params, self.mission)
        r = evaluate_gains(self.controller, gains, self.plant_masses, self.params_real, self.mission,
                           plant=self.realistic, seeds=list(range(1000, 1000 + self.args.plant_draws)),
                           randomise={"cable_length": 0.2, "inertia": 0.2})
        for key, res in (("heldout", m), ("plant", r)):
            rms = np.asarray(res["e_rms_m"], float).ravel()
            bad = ((np.asarray(res["status"]).ravel() & STATUS_FATAL) != 0) | ~np.isfinite(rms)
            out[f"{key}_worst_rms_m"] = math.inf if bad.any() else float(np.max(rms))
            out[f"{key}_mean_rms_m"] = float(np.mean(rms[~bad])) if (~bad).any() else math.inf
            out[f"{key}_fatal_share"] = float(np.mean(bad))
        return out


def _start(case: Case, evaluator):
    """The best single factor on Table 2's position-loop gains: ``(factor, start gains, its row)``."""
    import numpy as np

    from quadload_jax.tune.baselines import single_factor
    from quadload_jax.tune.parametrisation import gains_from_theta

    factors = np.geomspace(1.0 / (0.95 * case.args.bound), 0.95 * case.args.bound, evaluator.chunk)
    evaluator.base_gains = case.table2
    c, theta, trace = single_factor(evaluator, case.factor_mask, factors)
    start = gains_from_theta(case.controller, case.table2, np.asarray(theta), case.args.bound, case.names)
    row = {"method": "single factor", "steps": "", "basis": "evals", "evals": trace.evals[-1],
           "wall_s": trace.wall_s[-1], "train_worst_rms_m": trace.best[-1], "factor": c}
    return c, start, row


def _gradient_run(case: Case, start, k: int, out_dir: str):
    """One k-step gradient run from ``start``: ``(row, its best gains, history)``."""
    import numpy as np

    from quadload_jax.tune import gains_from_multipliers, tune

    progress = None if case.args.quiet else (lambda line: print("    " + line, flush=True))
    res = tune(controller=case.controller, masses=case.train, objectives=("e_rms",), weights=(1.0,), steps=k,
               robust="worst", lr=case.args.lr, horizon=None, base_params=case.params, mission=case.mission,
               bound=case.args.bound, rho_tilt=0.0, base_gains=start, params=case.names, progress=progress)
    hist = res.history
    best = min(range(len(hist)), key=lambda i: hist[i]["J"] if hist[i]["finite"] else np.inf)
    mult = {key[2:]: v for key, v in hist[best].items() if key.startswith("x_")}
    # the gradient steps' times (row 0 holds the compilation; the last row a value-only evaluation, compiled too)
    per_step = [hist[i + 1]["time_s"] - hist[i]["time_s"] for i in range(len(hist) - 1)]
    per_step = per_step[:-1] or per_step
    n = len(case.names)
    row = {"method": "gradient", "steps": k, "basis": "evals", "evals": k * (n + 1) + 1,
           "wall_s": float(np.median(per_step)) * k, "train_worst_rms_m": hist[best]["e_rms_m_worst"],
           "best_step": best, "compile_s": res.compile_s}
    return row, gains_from_multipliers(case.controller, start, mult), hist


def _baselines(case: Case, evaluator, budget: int):
    """Random, compass and CMA-ES traces from theta = 0 (the start) within ``budget`` evaluations."""
    import numpy as np

    from quadload_jax.tune import baselines as bl

    n = len(case.names)
    zero = np.zeros(n)
    f0 = float(evaluator(zero[None, :])[0])
    traces = {"random": bl.random_search(evaluator, zero, f0, budget, radius=3.0, seed=case.args.seed),
              "compass": bl.compass_search(evaluator, zero, f0, budget),
              "cma": bl.cma_search(evaluator, zero, f0, budget, sigma0=0.5, seed=case.args.seed)}
    return traces, f0


def _named_start(table2, name: str):
    """Table 2 (``table2``) or Table 2 x 0.5 on every gain (``half``)."""
    if name == "table2":
        return table2
    return type(table2)(**{k: 0.5 * v for k, v in table2._asdict().items()})


def run_case(controller: str, args, out_dir: str, start_name: str = "factor") -> tuple:
    """Every method of one controller from one start; returns ``(benchmark rows, summary rows)``."""
    import numpy as np

    from quadload_jax.controllers.gains_io import save_gains
    from quadload_jax.tune import write_table
    from quadload_jax.tune.baselines import CandidateEvaluator
    from quadload_jax.tune.parametrisation import gains_from_theta

    case = Case(controller, args)
    n = len(case.names)
    print(f"\n== {controller}: {n} coordinates, {len(case.train)} training masses {case.train[0]:.3f}-"
          f"{case.train[-1]:.3f} kg, held out: {len(case.held)} masses U(0.05, 0.5) and {len(case.plant_masses)} x "
          f"{args.plant_draws} realistic plant draws; peak reference acceleration {_peak_accel(case.mission):.2f} "
          "m/s^2", flush=True)
    evaluator = CandidateEvaluator(controller, case.table2, case.names, case.train, case.params, case.mission,
                                   case.config, args.bound, chunk=2 * n)
    factor, factor_gains, factor_row = _start(case, evaluator)
    label = controller if start_name == "factor" else f"{controller}_{start_name}"
    case_dir = os.path.join(out_dir, label)
    os.makedirs(case_dir, exist_ok=True)
    evaluator.base_gains = case.table2
    rows = [dict(factor_row, **case.judge(case.table2), method="table 2", evals=0, wall_s=0.0, factor=1.0,
                 train_worst_rms_m=float(evaluator(np.zeros((1, n)))[0])),
            dict(factor_row, **case.judge(factor_gains))]
    start = factor_gains
    if start_name != "factor":  # the factor stays a baseline row; the searches start from the named gains
        start = _named_start(case.table2, start_name)
        evaluator.base_gains = start
        rows.append(dict(factor_row, **case.judge(start), method=f"start {start_name}", evals=0, wall_s=0.0, factor=1.0 if start_name == "table2" else 0.5,
                         train_worst_rms_m=float(evaluator(np.zeros((1, n)))[0])))
    start_row = rows[-1]
    factor_names = [m for m, on in zip(case.names, case.factor_mask) if on]
    print(f"  best single factor: Table 2 x {factor:.3g} on {', '.join(factor_names)} ({factor_row['evals']} "
          f"evaluations); the searches start from {'it' if start_name == 'factor' else start_name}", flush=True)
    budgets = {k: k * (n + 1) + 1 for k in case.checkpoints}  # a k-step gradient run's evaluations
    evaluator.base_gains = start
    traces, _ = _baselines(case, evaluator, max(budgets.values()))
    summary = []
    for k in case.checkpoints:
        grow, ggains, hist = _gradient_run(case, start, k, out_dir)
        write_table(os.path.join(case_dir, f"history_{k}.csv"), hist)
        save_gains(os.path.join(case_dir, f"gains_gradient_{k}.json"), controller, ggains,
                   meta={"tuned_by": "sweeps/difftune_benchmark.py", "steps": k, "masses_kg": case.train})
        rows.append(dict(grow, **case.judge(ggains)))
        summary.append(_summary_row(controller, k, rows[0], start_row, rows[-1], len(case.train)))
        for method, tr in traces.items():
            for basis in ("evals", "wall"):
                i = _trace_index(tr, basis, budgets[k], grow["wall_s"])
                gains = gains_from_theta(controller, start, np.asarray(tr.theta[i]), args.bound, case.names)
                rows.append(dict(method=method, steps=k, basis=basis, evals=tr.evals[i], wall_s=tr.wall_s[i],
                                 train_worst_rms_m=tr.best[i], **case.judge(gains)))
                if basis == "evals":
                    save_gains(os.path.join(case_dir, f"gains_{method}_{k}.json"), controller, gains,
                               meta={"tuned_by": f"sweeps/difftune_benchmark.py ({method})",
                                     "evaluations": tr.evals[i]})
    for r in rows:
        r["controller"], r["start"] = controller, start_name
    for r in summary:
        r["case"], r["start"] = label, start_name if start_name != "factor" else r["start"]
    _print_table(label, rows, case.checkpoints)
    for k in case.checkpoints:
        g = next(r for r in rows if r["method"] == "gradient" and r["steps"] == k)
        print(f"wall time per step at B = {len(case.train)}: {g['wall_s'] / k:.2f} s ({label}, {k}-step run; first "
              f"step with compilation {g['compile_s']:.1f} s)")
    return rows, summary


def _trace_index(tr, basis: str, budget: int, wall: float) -> int:
    """The last entry of a baseline's trace within ``budget`` evaluations or ``wall`` s of search time."""
    within = [i for i in range(len(tr.evals)) if (tr.evals[i] <= budget if basis == "evals" else tr.wall_s[i] <= wall)]
    return max(within, default=0)


def _summary_row(controller: str, k: int, t2: dict, start: dict, grad: dict, batch: int) -> dict:
    """The gradient run's summary row (the columns of ``summary.csv``), judged against the start."""
    return {"case": controller, "controller": controller, "start": f"table2 x {start['factor']:.4g}", "steps": k,
            "best_step": grad["best_step"], "heldout_worst_rms_start_m": start["heldout_worst_rms_m"],
            "heldout_worst_rms_m": grad["heldout_worst_rms_m"],
            "reduction": _ratio(start["heldout_worst_rms_m"], grad["heldout_worst_rms_m"]),
            "reduction_vs_table2": _ratio(t2["heldout_worst_rms_m"], grad["heldout_worst_rms_m"]),
            "heldout_mean_rms_start_m": start["heldout_mean_rms_m"], "heldout_mean_rms_m": grad["heldout_mean_rms_m"],
            "failed_runs": grad["heldout_fatal_share"], "batch": batch, "wall_per_step_s": grad["wall_s"] / k,
            "compile_s": grad["compile_s"], "training_worst_rms_start_m": start["train_worst_rms_m"],
            "training_worst_rms_m": grad["train_worst_rms_m"], "evaluations": grad["evals"]}


def _ratio(a: float, b: float) -> float:
    if math.isinf(a) and math.isinf(b):
        return math.nan
    return math.inf if b == 0 or math.isinf(a) else a / b


def _print_table(controller: str, rows: list, checkpoints) -> None:
    mm = lambda v: "inf" if math.isinf(v) else f"{v * 1e3:.2f}"  # noqa: E731
    print(f"\n  {controller}: method | budget | basis | evaluations | wall s | training worst mm | held-out worst / "
          "mean mm, fatal | plant draws worst / mean mm, fatal")
    for r in rows:
        print(f"  {r['method']:>13s} | {str(r['steps']):>6s} | {r['basis']:>5s} | {r['evals']:>5d} | "
              f"{r['wall_s']:7.1f} | {mm(r['train_worst_rms_m']):>8s} | {mm(r['heldout_worst_rms_m']):>8s} / "
              f"{mm(r['heldout_mean_rms_m']):>7s}, {r['heldout_fatal_share']:.2f} | {mm(r['plant_worst_rms_m']):>8s} / "
              f"{mm(r['plant_mean_rms_m']):>7s}, {r['plant_fatal_share']:.2f}")
    start = next(r for r in rows if r["method"] == "single factor" or r["method"].startswith("start "))
    start = [r for r in rows if r["method"].startswith("start ")] or [start]
    start = start[0]["heldout_worst_rms_m"]
    for k in checkpoints:
        grad = next(r for r in rows if r["method"] == "gradient" and r["steps"] == k)
        for basis in ("evals", "wall"):
            base = [r for r in rows if r["method"] in BASELINES and r["steps"] == k and r["basis"] == basis]
            best = min(base, key=lambda r: r["heldout_worst_rms_m"])
            label = "evaluations" if basis == "evals" else "wall time"
            if basis == "evals":
                print(f"reduction after {k} steps: {_ratio(start, grad['heldout_worst_rms_m']):.2f}x   ({controller}, "
                      f"held-out worst RMS {mm(start)} -> {mm(grad['heldout_worst_rms_m'])} mm)")
            print(f"gradient vs best baseline at equal {label}: {_ratio(best['heldout_worst_rms_m'], grad['heldout_worst_rms_m']):.2f}x"
                  f"   ({controller}, {k} steps, {grad['evals']} evaluations, {grad['wall_s']:.1f} s; best baseline "
                  f"{best['method']}: {mm(best['heldout_worst_rms_m'])} mm in {best['evals']} evaluations)")


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from quadload_jax.tune import write_table

    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    bad = [c for c in controllers if c not in MISSIONS]
    if bad or args.batch < 1 or args.heldout < 1 or (args.steps is not None and args.steps < 1):
        print(f"difftune_benchmark: bad arguments (controllers {bad}, steps {args.steps}, batch {args.batch})",
              file=sys.stderr)
        return 2
    if args.rejudge is not None:
        return rejudge(args)
    try:
        import cma  # noqa: F401
    except ImportError:
        print("difftune_benchmark: CMA-ES needs the cma package (pip install cma)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    rows, summary = [], []
    starts = [s.strip() for s in args.starts.split(",") if s.strip()]
    if not starts or any(s not in ("factor", "table2", "half") for s in starts):
        print(f"difftune_benchmark: --starts takes factor, table2, half; got {args.starts!r}", file=sys.stderr)
        return 2
    for c in controllers:
        for start in starts:
            r, s = run_case(c, args, args.out, start)
            rows += r
            summary += s
    os.makedirs(args.out, exist_ok=True)
    write_table(os.path.join(args.out, "benchmark.csv"), rows)
    write_table(os.path.join(args.out, "summary.csv"), summary)
    print(f"\nwrote {os.path.join(args.out, 'benchmark.csv')} ({len(rows)} rows) in {time.perf_counter() - t0:.0f} s")
    return 0


def rejudge(args) -> int:
    """Every gain set of the run in ``args.rejudge`` judged again: Table 2, the single factor (from its row of
    ``benchmark.csv``) and each saved ``gains_<method>_<k>.json``; writes ``rejudge.csv``."""
    import csv
    import glob

    import jax.numpy as jnp
    import numpy as np

    from quadload_jax.controllers.gains_io import load_gains
    from quadload_jax.tune import write_table
    from quadload_jax.tune.baselines import theta_of_factor
    from quadload_jax.tune.parametrisation import gains_from_theta

    run = args.rejudge
    try:
        with open(os.path.join(run, "benchmark.csv")) as fh:
            factors = {r["controller"]: float(r["factor"]) for r in csv.DictReader(fh) if r["method"] == "single factor"}
    except (OSError, KeyError, ValueError) as e:
        print(f"difftune_benchmark: --rejudge {run}: no readable benchmark.csv ({e})", file=sys.stderr)
        return 2
    rows = []
    for c in [c.strip() for c in args.controllers.split(",") if c.strip()]:
        case = Case(c, args)
        sets = [("table 2", "", case.table2)]
        if c in factors:
            theta = np.array([theta_of_factor(factors[c], args.bound) if on else 0.0 for on in case.factor_mask])
            sets.append((f"single factor (x{factors[c]:.3g})", "",
                         gains_from_theta(c, case.table2, theta, args.bound, case.names)))
        for case_dir in [os.path.join(run, c)] + sorted(glob.glob(os.path.join(run, f"{c}_*"))):
            start = os.path.basename(case_dir)[len(c):]  # "" or "_table2", "_half": the run's start
            for path in sorted(glob.glob(os.path.join(case_dir, "gains_*_*.json"))):
                method, k = os.path.basename(path)[len("gains_"):-len(".json")].rsplit("_", 1)
                sets.append((method + start, k, load_gains(path, expected_controller=c, dtype=jnp.float64)[1]))
        for method, k, gains in sets:
            row = {"controller": c, "method": method, "steps": k, **case.judge(gains)}
            rows.append(row)
            print(f"{c:4s} {method:22s} {k:>3s}  held-out worst / mean {1e3 * row['heldout_worst_rms_m']:.2f} / "
                  f"{1e3 * row['heldout_mean_rms_m']:.2f} mm ({row['heldout_fatal_share']:.2f});  realistic draws "
                  f"{1e3 * row['plant_worst_rms_m']:.2f} / {1e3 * row['plant_mean_rms_m']:.2f} mm "
                  f"({row['plant_fatal_share']:.2f})", flush=True)
    write_table(os.path.join(run, "rejudge.csv"), rows)
    print(f"wrote {os.path.join(run, 'rejudge.csv')} ({len(rows)} rows)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
