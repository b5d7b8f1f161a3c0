"""DiffTune-style benchmark: gradient tuning of PD's 12 gains (and the MPC's weights) on an aggressive
figure-8, robust over a batch of load masses, judged with the true metric on held-out masses.

DiffTune (Cheng et al., T-RO 2024) reports a 3.5x reduction of the tracking error in 10 trials over a
12-dimensional gain space on an aggressive trajectory for one vehicle mass.  Here:

* mission: lemniscate of Gerono, 1 m, 5 s per lap, 2 s phase ramps, one lap and a 2 s hover (peak reference
  acceleration 3.36 m/s^2, printed); the MPC flies a slower one (10 s per lap, 3 s ramps, 0.84 m/s^2): its
  tilt bound is the 6 deg small-angle limit of its linear model, g tan 6 deg = 1.03 m/s^2;
* PD: all 12 gains (position and attitude, P and D per axis, ``params=('full',)``), from the paper's Table 2
  gains and from Table 2 x 0.5; the MPC: its QP move weights and the estimator's disturbance covariance
  (``s_tilt, s_thrust, s_att, w_dist_xy, w_dist_z``) from its defaults;
* training batch: B load masses evenly over 0.05-0.5 kg (B = 64 for PD), one gradient through the whole
  batched closed loop per step (float64, forward mode), rotors giving 31.4 N in total (thrust-to-weight 2
  with the 0.5 kg load: the paper's 15.70 N only just holds it in hover), objective the soft worst case over the batch of the
  3-D RMS tracking error (no tilt penalty: the figure-8 needs ~19 deg; the rotor-saturation penalty stays);
* judged on held-out masses (16 between the training ones) with the true metric ``e_rms_m`` over the whole
  mission: ``reduction after k steps`` = worst-case RMS error of the start / that of the best iterate among
  the first k steps (best by the training objective: no peeking at the held-out set).

    python sweeps/difftune_benchmark.py                       # PD and MPC, 100 steps (about 45 min here)
    python sweeps/difftune_benchmark.py --controllers pd      # PD only
    QUADLOAD_SMALL=1 python sweeps/difftune_benchmark.py      # CI size: 2 steps, 4 masses, a short mission

Prints per case the lines ``reduction after 10 steps: R x`` and ``reduction after 100 steps: R x``, the
wall time per step and the tuned gains; writes ``OUT/<case>/history.csv``, ``OUT/<case>/gains.json`` and
``OUT/summary.csv`` (one row per case and checkpoint).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

SMALL = os.environ.get("QUADLOAD_SMALL", "") not in ("", "0")

MISSIONS = {
    "pd": "lemniscate:size=1,period=5,laps=1,ramp=2,hover=2",
    "mpc": "lemniscate:size=1,period=10,laps=1,ramp=3,hover=2",
}
SMALL_MISSIONS = {"pd": "lemniscate:size=1,period=5,laps=0.25,ramp=1,hover=0.5",
                  "mpc": "lemniscate:size=1,period=10,laps=0.25,ramp=1,hover=0.5"}
#: Total rotor thrust, N: a thrust-to-weight ratio of 2 with the heaviest load (2 (m_q + 0.5 kg) g); the
#: paper's 15.70 N is exactly the hover thrust with 0.5 kg, which leaves nothing to fly a figure-8 with.
MAX_THRUST = 31.4


def _parser():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", default="pd,mpc", help="comma list of pd, mpc (pd,mpc)")
    p.add_argument("--steps", type=int, default=2 if SMALL else 100, help="Adam steps (100)")
    p.add_argument("--checkpoints", default="1,2" if SMALL else "10,100",
                   help="steps at which the held-out reduction is reported (10,100)")
    p.add_argument("--batch", type=int, default=4 if SMALL else 64, help="training masses for PD (64)")
    p.add_argument("--mpc-batch", type=int, default=4 if SMALL else 16, help="training masses for the MPC (16)")
    p.add_argument("--heldout", type=int, default=3 if SMALL else 16, help="held-out masses (16)")
    p.add_argument("--lr", type=float, default=0.2, help="Adam learning rate, log-gain units (0.2)")
    p.add_argument("--bound", type=float, default=20.0, help="gains within start / bound .. start * bound (20)")
    p.add_argument("--starts", default="table2,half", help="PD starts: table2 and/or half (Table 2 x 0.5)")
    p.add_argument("--max-thrust", type=float, default=MAX_THRUST,
                   help=f"total rotor thrust, N ({MAX_THRUST}: thrust-to-weight 2 with 0.5 kg)")
    p.add_argument("--out", default="runs/difftune_small" if SMALL else "runs/difftune", help="output directory")
    p.add_argument("--quiet", action="store_true", help="no per-step progress")
    return p


def _masses(n_train: int, n_held: int):
    import numpy as np

    train = np.linspace(0.05, 0.5, n_train)
    edges = np.linspace(0.05, 0.5, n_held + 1)
    held = 0.5 * (edges[:-1] + edges[1:])  # midpoints: inside the range, between the training masses
    if n_train > 1:
        gap = np.min(np.abs(held[:, None] - train[None, :]))
        if gap < 1e-6:
            held = held + 0.25 * (train[1] - train[0])
    return [float(m) for m in train], [float(m) for m in held]


def _peak_accel(mission) -> float:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from quadload_jax.missions.library import mission_reference, total_duration

    t = jnp.linspace(0.0, total_duration(mission), 20001)
    acc = jax.vmap(lambda s: mission_reference(mission, s).acc)(t)
    return float(np.max(np.linalg.norm(np.asarray(acc), axis=1)))


def run_case(controller: str, start: str, args, out_dir: str) -> list:
    """Tune one case, judge its checkpoints on the held-out masses; returns the summary rows."""
    import jax.numpy as jnp
    import numpy as np

    from quadload_jax.controllers.registry import get_controller
    from quadload_jax.controllers.gains_io import save_gains
    from quadload_jax.missions.spec import parse_mission
    from quadload_jax.model.params import make_params
    from quadload_jax.model.plant import STATUS_FATAL
    from quadload_jax.tune import evaluate_gains, gains_from_multipliers, tune, write_table

    f64 = jnp.float64
    mission = parse_mission(SMALL_MISSIONS[controller] if SMALL else MISSIONS[controller], dtype=f64)
    batch = args.batch if controller == "pd" else args.mpc_batch
    train, held = _masses(batch, args.heldout)
    params = make_params(train[0], max_total_thrust=args.max_thrust, dtype=f64)
    _, table2 = get_controller(controller, dtype=f64)
    base = table2
    if start == "half":
        base = table2._replace(kp_pos=0.5 * table2.kp_pos, kd_pos=0.5 * table2.kd_pos,
                               kp_att=0.5 * table2.kp_att, kd_att=0.5 * table2.kd_att)
    names = ("full",) if controller == "pd" else ("s_tilt", "s_thrust", "s_att", "w_dist_xy", "w_dist_z")
    label = f"{controller}_{start}"
    print(f"\n== {label}: {len(train)} training masses {train[0]:.3f}-{train[-1]:.3f} kg, {len(held)} held-out, "
          f"peak reference acceleration {_peak_accel(mission):.2f} m/s^2", flush=True)
    progress = None if args.quiet else (lambda line: print("  " + line, flush=True))
    res = tune(controller=controller, masses=train, objectives=("e_rms",), weights=(1.0,), steps=args.steps,
               robust="worst", lr=args.lr, horizon=None, base_params=params, mission=mission, bound=args.bound,
               rho_tilt=0.0, base_gains=base, params=names, progress=progress)
    hist = res.history
    per_step = [hist[i + 1]["time_s"] - hist[i]["time_s"] for i in range(1, len(hist) - 1)]
    wall_step = float(np.median(per_step)) if per_step else float("nan")

    def heldout_worst(gains) -> tuple:
        m = evaluate_gains(controller, gains, held, params, mission)
        bad = int(np.sum((m["status"] & STATUS_FATAL) != 0))
        return float(np.max(m["e_rms_m"])), float(np.mean(m["e_rms_m"])), bad

    e0, e0_mean, _ = heldout_worst(base)
    e_t2 = e0 if start == "table2" else heldout_worst(table2)[0]
    rows = []
    for k in [int(c) for c in args.checkpoints.split(",")]:
        k = min(k, args.steps)
        best = min(range(k + 1), key=lambda i: hist[i]["J"] if hist[i]["finite"] else np.inf)
        mult = {key[2:]: v for key, v in hist[best].items() if key.startswith("x_")}
        gains = gains_from_multipliers(controller, base, mult)
        ek, ek_mean, bad = heldout_worst(gains)
        red = e0 / ek
        print(f"reduction after {k} steps: {red:.2f}x   (held-out worst RMS {e0 * 1e3:.2f} -> {ek * 1e3:.2f} mm, "
              f"mean {e0_mean * 1e3:.2f} -> {ek_mean * 1e3:.2f} mm; vs Table 2 {e_t2 / ek:.2f}x; best iterate "
              f"{best}; failed runs {bad})", flush=True)
        rows.append({"case": label, "controller": controller, "start": start, "steps": k, "best_step": best,
                     "heldout_worst_rms_start_m": e0, "heldout_worst_rms_m": ek, "reduction": red,
                     "reduction_vs_table2": e_t2 / ek, "heldout_mean_rms_start_m": e0_mean,
                     "heldout_mean_rms_m": ek_mean, "failed_runs": bad, "batch": len(train),
                     "wall_per_step_s": wall_step, "compile_s": res.compile_s,
                     "training_worst_rms_start_m": hist[0]["e_rms_m_worst"],
                     "training_worst_rms_m": hist[best]["e_rms_m_worst"]})
        if k == args.steps:
            os.makedirs(os.path.join(out_dir, label), exist_ok=True)
            save_gains(os.path.join(out_dir, label, "gains.json"), controller, gains,
                       meta={"tuned_by": "sweeps/difftune_benchmark.py", "start": start, "steps": k,
                             "masses_kg": train, "multipliers": mult})
    os.makedirs(os.path.join(out_dir, label), exist_ok=True)
    write_table(os.path.join(out_dir, label, "history.csv"), hist)
    print(f"wall time per step at B = {len(train)}: {wall_step:.2f} s (first step with compilation "
          f"{res.compile_s:.1f} s); training worst RMS {hist[0]['e_rms_m_worst'] * 1e3:.2f} -> "
          f"{hist[res.best_step]['e_rms_m_worst'] * 1e3:.2f} mm", flush=True)
    print("tuned / start: " + ", ".join(f"{k[2:]}={v:.3g}" for k, v in hist[res.best_step].items()
                                          if k.startswith("x_")), flush=True)
    return rows


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from quadload_jax.tune import write_table

    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    bad = [c for c in controllers if c not in MISSIONS]
    if bad or args.steps < 1 or args.batch < 1 or args.heldout < 1:
        print(f"difftune_benchmark: bad arguments (controllers {bad}, steps {args.steps}, batch {args.batch})",
              file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    rows = []
    for c in controllers:
        starts = [s.strip() for s in args.starts.split(",")] if c == "pd" else ["default"]
        for s in starts:
            rows += run_case(c, s, args, args.out)
    os.makedirs(args.out, exist_ok=True)
    write_table(os.path.join(args.out, "summary.csv"), rows)
    print(f"\nwrote {os.path.join(args.out, 'summary.csv')} ({len(rows)} rows) in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
