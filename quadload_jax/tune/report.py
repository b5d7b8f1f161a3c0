"""Judging tuned gains with the true metrics on the full mission, and the outputs of a tuning run.

The before/after rows compare the base (Table 2) gains with the tuned ones per load mass and deployment
(SMC with its boundary-layer 'sat' law it was tuned with and with the paper's 'sign'); the summaries take
the worst and mean over the masses the Table 2 gains fly.  Files: ``gains.json`` (the tuned gains and how
they were tuned), ``history.csv`` (one row per iterate), ``before_after.csv``, all written atomically.

On a noisy plant the judgement is over held-out seeds (:func:`~quadload_jax.tune.optimise.validation_seeds`):
every mass flies once per seed, and a row holds the mean over the seeds (``<metric>_table2``,
``<metric>_tuned``), the worst over them (``<metric>_table2_worst``, ``<metric>_tuned_worst``), the status
bits of all of them together, ``n_seeds`` and ``seeds``.
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np

from ..model import plant as plant_mod
import jax
import jax.numpy as jnp

from ..simulation.batch import batch_params, hover_states, run_batch, sweep_load_masses
from ..controllers.registry import REGISTRY
from ..controllers.gains_io import save_gains
from ..io import write_csv
from ..simulation.metrics import METRIC_NAMES, episodes as mission_episodes
from ..missions.square import Mission
from ..missions.library import total_duration
from ..model.params import Params
from ..presets import PlantPreset, environment_of, measurement_stds, model_of, state_latency
from ..simulation.records import Conditions, Output
from ..simulation.rollout import SimConfig
from .optimise import TuneResult
from .parametrisation import multipliers
from .problem import cached_controller
from .robust import member_overrides, validation_sequences

#: Columns of ``before_after.csv`` (besides controller, switching, load_mass_kg).
BEFORE_AFTER_METRICS = ("t_smax_s", "e_max_m", "t_settle_rel_s", "t_settle_exit_s", "e_max_z_m", "phi_max_deg",
                        "theta_max_deg", "swing_max_deg", "e_rms_m", "swing_rms_deg")


def evaluate_gains(controller: str, gains, masses, base_params: Params, mission: Mission,
                   config: SimConfig | None = None, switching: str = "sat", band_deg: float = 0.2,
                   plant: PlantPreset | None = None, seeds=None, randomise: dict | None = None) -> dict:
    """True metrics of ``gains`` per mass on ``config`` (default: the whole mission at 1 ms, 10 ms logs,
    with the model of ``plant``).

    Args:
      plant: the plant preset (None: the paper's ideal vehicle): its model (when ``config`` is not given)
        and its environment; ``base_params`` must carry its parameters.
      seeds: None: one run per mass (key ``PRNGKey(0)``); a list of N ints: one run per mass and seed,
        keys ``PRNGKey(seed)``, all B N runs in one batched call.
      randomise: relative spreads of randomised plant parameters (:mod:`.robust`; needs ``seeds``): run
        (mass k, seed v) flies the held-out draw ``[DRAW_STREAM, v, k]``.

    Returns:
      dict metric -> numpy array (keys ``METRIC_NAMES`` and ``e_rms_m``, the 3-D RMS tracking error) plus
      'status' (int), each (B,) without seeds and (B, N) with them.
    """
    if randomise and seeds is None:
        raise ValueError("a randomised plant is judged over seeds: give seeds")
    ctrl = cached_controller(controller, switching, None if plant is None else measurement_stds(plant),
                             0.0 if plant is None else state_latency(plant))
    if config is None:
        model = SimConfig().model if plant is None else model_of(plant, ctrl.control_every * 1e-3)
        config = SimConfig(duration=total_duration(mission), model=model)
    env = None if plant is None else environment_of(plant, base_params.load_mass.dtype)
    if seeds is None:
        if config.model.is_ideal():  # the paper's path, call for call (no environment to use)
            res = sweep_load_masses(masses, ctrl, gains, base_params, mission, config, keep_log=False,
                                    band_deg=band_deg)
        else:
            params_b = batch_params(base_params, load_mass=jnp.asarray(masses, base_params.load_mass.dtype))
            res = run_batch(params_b, gains, mission, hover_states(params_b, mission), ctrl, config,
                            Conditions(environment=env), Output(mission_episodes(mission, config.duration), False,
                                                                band_deg))
        out = {k: np.asarray(res.metrics[k], dtype=float) for k in METRIC_NAMES}
        out["status"] = np.asarray(res.status, dtype=np.int64)
        return _with_rms(out)
    seeds = [int(x) for x in seeds]
    n_b, n_s = len(masses), len(seeds)
    if n_s < 1:
        raise ValueError("seeds: give at least one")
    over = member_overrides(base_params, randomise, validation_sequences(masses, seeds)) if randomise else {}
    params_b = batch_params(base_params, load_mass=jnp.asarray(np.repeat(np.asarray(masses, float), n_s),
                                                                  base_params.load_mass.dtype), **over)
    keys = jnp.stack([jax.random.PRNGKey(x) for x in seeds * n_b])  # mass-major: (mass i, seed j) at i N + j
    res = run_batch(params_b, gains, mission, hover_states(params_b, mission), ctrl, config,
                    Conditions(environment=env, key=keys), Output(mission_episodes(mission, config.duration), False,
                                                                  band_deg), batched=("key",))
    out = {k: np.asarray(res.metrics[k], dtype=float).reshape(n_b, n_s) for k in METRIC_NAMES}
    out["status"] = np.asarray(res.status, dtype=np.int64).reshape(n_b, n_s)
    return _with_rms(out)


def _with_rms(metrics: dict) -> dict:
    """``metrics`` plus ``e_rms_m``, the 3-D RMS tracking error, m (from ``rms_xy_m`` and ``rms_z_m``)."""
    metrics["e_rms_m"] = np.hypot(metrics["rms_xy_m"], metrics["rms_z_m"])
    return metrics


def _seed_label(seeds) -> str:
    """``'1000-1015'`` for consecutive seeds, else ``'1;5;9'``."""
    seeds = [int(x) for x in seeds]
    if len(seeds) > 1 and seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]}"
    return ";".join(str(x) for x in seeds)


def before_after_rows(controller: str, base_gains, tuned_gains, masses, base_params, mission, config=None,
                      switchings=None, band_deg: float = 0.2, plant: PlantPreset | None = None, seeds=None,
                      randomise: dict | None = None) -> list:
    """Rows (dicts) of true metrics per mass and deployment: ``<metric>_table2``, ``<metric>_tuned``, status.

    ``switchings``: the switching laws to judge a controller that has one (SMC; default ('sat', 'sign'));
    ignored for the others.  ``plant``, ``seeds``: as :func:`evaluate_gains`; with seeds a row holds the
    mean over them (``<metric>_table2``, ``<metric>_tuned``), the worst (``<metric>_table2_worst``,
    ``<metric>_tuned_worst``), the status bits of all runs OR-ed, ``n_seeds`` and ``seeds``.
    ``randomise``: the held-out randomised plants (:func:`evaluate_gains`).
    """
    switchable = REGISTRY[controller].switching_option
    if not switchable:
        switchings = ("-",)
    elif switchings is None:
        switchings = ("sat", "sign")  # the law it was tuned with, and the paper's
    rows = []
    for sw in switchings:
        kw = {"switching": sw} if switchable else {}
        before = evaluate_gains(controller, base_gains, masses, base_params, mission, config, band_deg=band_deg,
                                plant=plant, seeds=seeds, randomise=randomise, **kw)
        after = evaluate_gains(controller, tuned_gains, masses, base_params, mission, config, band_deg=band_deg,
                               plant=plant, seeds=seeds, randomise=randomise, **kw)
        for i, m in enumerate(masses):
            row = {"controller": controller, "switching": sw, "load_mass_kg": float(m)}
            if seeds is None:
                for k in BEFORE_AFTER_METRICS:
                    row[f"{k}_table2"] = float(before[k][i])
                    row[f"{k}_tuned"] = float(after[k][i])
                row["status_table2"] = int(before["status"][i])
                row["status_tuned"] = int(after["status"][i])
            else:
                for k in BEFORE_AFTER_METRICS:
                    row[f"{k}_table2"] = float(np.mean(before[k][i]))
                    row[f"{k}_tuned"] = float(np.mean(after[k][i]))
                for k in BEFORE_AFTER_METRICS:
                    row[f"{k}_table2_worst"] = float(np.max(before[k][i]))
                    row[f"{k}_tuned_worst"] = float(np.max(after[k][i]))
                row["status_table2"] = int(np.bitwise_or.reduce(before["status"][i]))
                row["status_tuned"] = int(np.bitwise_or.reduce(after["status"][i]))
                row["n_seeds"] = len(seeds)
                row["seeds"] = _seed_label(seeds)
            rows.append(row)
    return rows


def flyable(row) -> bool:
    """True where the Table 2 gains fly this mass without rotor saturation or a fatal status (the tuned
    gains are judged on every mass the Table 2 gains can fly, whatever the tuned gains do there)."""
    return not (row["status_table2"] & (plant_mod.STATUS_SATURATED | plant_mod.STATUS_FATAL))


def summarize_rows(rows, only_flyable: bool = True) -> list:
    """Per deployment (switching): worst and mean over the masses of each metric, Table 2 vs tuned, with
    the relative change (tuned / table2 - 1) (rows over held-out seeds: of the per-mass means, and
    ``agg='worst_seed'`` the worst over masses and seeds), over the masses :func:`flyable` by the Table 2 gains
    (``only_flyable``) or over all.  Also counts (``agg='count'``): masses used, runs of the tuned gains
    with a saturated or fatal status among them.  Returns a list of dicts."""
    out = []
    for sw in dict.fromkeys(r["switching"] for r in rows):
        every = [r for r in rows if r["switching"] == sw]
        sel = [r for r in every if flyable(r)] if only_flyable else every
        ctrl = every[0]["controller"]
        if not sel:
            continue
        seeded = f"{BEFORE_AFTER_METRICS[0]}_table2_worst" in sel[0]
        for k in BEFORE_AFTER_METRICS:
            aggs = [("worst", np.max, ""), ("mean", np.mean, "")]
            if seeded:  # the worst mass's worst seed
                aggs.append(("worst_seed", np.max, "_worst"))
            for agg_name, agg, col in aggs:
                b = float(agg([r[f"{k}_table2{col}"] for r in sel]))
                a = float(agg([r[f"{k}_tuned{col}"] for r in sel]))
                out.append({"controller": ctrl, "switching": sw, "metric": k, "agg": agg_name,
                            "table2": b, "tuned": a, "change": (a / b - 1.0) if b != 0 else math.nan})
        bad = plant_mod.STATUS_SATURATED | plant_mod.STATUS_FATAL
        counts = {
            "n_masses": (len(sel), len(sel)),
            "n_saturated_or_fatal": (sum(bool(r["status_table2"] & bad) for r in sel),
                                     sum(bool(r["status_tuned"] & bad) for r in sel)),
            "n_excluded": (len(every) - len(sel), len(every) - len(sel)),
        }
        for name, (b, a) in counts.items():
            out.append({"controller": ctrl, "switching": sw, "metric": name, "agg": "count",
                        "table2": float(b), "tuned": float(a), "change": math.nan})
        excluded = [r["load_mass_kg"] for r in every if r not in sel]
        out.append({"controller": ctrl, "switching": sw, "metric": "excluded_masses_kg", "agg": "list",
                    "table2": ";".join(f"{m:.4g}" for m in excluded), "tuned": "", "change": math.nan})
    return out


def print_before_after(rows, title: str, file=None) -> None:
    """Before/after table (worst and mean over the masses the Table 2 gains fly) of the true metrics
    (lengths in mm, times in s, angles in deg)."""
    file = sys.stdout if file is None else file
    summ = summarize_rows(rows)
    print(f"\n{title}", file=file)
    seeded = bool(rows) and "n_seeds" in rows[0]
    wa = 10 if seeded else 6
    if seeded:
        print(f"  per mass: mean over {rows[0]['n_seeds']} held-out seed(s) ({rows[0]['seeds']}); worst_seed: "
              "the worst mass and seed", file=file)
    for sw in dict.fromkeys(r["switching"] for r in summ):
        part = [s for s in summ if s["switching"] == sw]
        label = f"deployed with switching '{sw}'" if sw != "-" else ""
        cnt = {s["metric"]: s for s in part if s["agg"] in ("count", "list")}
        print(f"  {part[0]['controller']} {label}".rstrip() + f": {int(cnt['n_masses']['table2'])} masses", file=file)
        if cnt["n_excluded"]["table2"]:
            print(f"    excluded (Table 2 gains saturate or fail there): {cnt['excluded_masses_kg']['table2']} kg",
                  file=file)
        print(f"    {'metric':<18s} {'agg':<{wa}s} {'Table 2':>12s} {'tuned':>12s} {'change':>9s}", file=file)
        for s in part:
            if s["agg"] in ("count", "list"):
                continue
            k = s["metric"]
            f = 1e3 if k.endswith("_m") else 1.0
            unit = "mm" if k.endswith("_m") else ("s" if k.endswith("_s") else "deg")
            name = k[:-2] + "_mm" if k.endswith("_m") else k
            print(f"    {name:<18s} {s['agg']:<{wa}s} {s['table2'] * f:>9.3f} {unit:<2s} {s['tuned'] * f:>9.3f} {unit:<2s}"
                  f" {s['change'] * 100:>+8.1f}%", file=file)
        sat = cnt["n_saturated_or_fatal"]
        print(f"    runs saturated or failed among them: Table 2 {int(sat['table2'])}, tuned {int(sat['tuned'])}",
              file=file)


def print_result(res: TuneResult, file=None) -> None:
    """Two lines: run time, best iterate and objective; the gain multipliers (tuned / Table 2)."""
    file = sys.stdout if file is None else file
    print(f"\ntuned {res.controller} in {res.wall_s:.1f} s ({len(res.history) - 1} steps, first step with "
          f"compilation {res.compile_s:.1f} s); best iterate: step {res.best_step}, "
          f"J {res.history[0]['J']:.4f} -> {res.history[res.best_step]['J']:.4f}", file=file)
    print("gain multipliers (tuned / Table 2): " + ", ".join(
        f"{k}={v:.3g}" for k, v in multipliers(res.controller, res.theta, res.spec.bound, res.params).items()),
        file=file)


def result_meta(res: TuneResult, extra: dict | None = None) -> dict:
    """JSON-able description of a tuning run (stored in ``gains.json``'s ``meta``)."""
    best = res.history[res.best_step]
    meta = {
        "tuned_by": "quadload tune",
        "objectives": list(res.spec.objectives),
        "weights": list(res.spec.weights),
        "robust": res.spec.robust,
        "masses_kg": list(res.masses),
        "horizon_s": res.horizon,
        "tuning_switching": res.spec.switching if REGISTRY[res.controller].switching_option else None,
        "bound": res.spec.bound,
        "tuned_parameters": list(res.params),
        "steps": len(res.history) - 1,
        "best_step": res.best_step,
        "objective_best": best["J"],
        "objective_table2": res.history[0]["J"],
        "multipliers": {k[2:]: v for k, v in best.items() if k.startswith("x_")},
        "refs": res.refs,
        "wall_s": res.wall_s,
    }
    if res.plant is not None and res.plant.name != "paper":  # (the paper's runs: today's meta, key for key)
        meta["plant"] = res.plant.name
        meta["plant_preset"] = {k: (None if isinstance(v, float) and math.isinf(v) else v)
                                for k, v in res.plant._asdict().items()}
        meta["tuning_seeds"] = list(res.seeds)
    if res.randomise or res.draws > 1:
        meta["randomise"] = dict(res.randomise)
        meta["draws"] = res.draws
        meta["tuning_seeds"] = list(res.seeds)
    meta.update(extra or {})
    return meta


def write_table(path, rows, columns=None) -> str:
    """A tuning CSV table (``history.csv``, ``before_after.csv``, ...): floats as ``str()`` (shortest
    round trip), CRLF line ends, atomic replace.  Returns the absolute path."""
    return write_csv(path, rows, columns)


def write_run(out_dir, res: TuneResult, rows, meta: dict | None = None) -> str:
    """Write ``gains.json`` (the best gains, :func:`result_meta` plus ``meta``), ``history.csv`` and
    ``before_after.csv`` (``rows``) into ``out_dir`` (created if missing); returns the gains file's path."""
    os.makedirs(out_dir, exist_ok=True)
    path = save_gains(os.path.join(out_dir, "gains.json"), res.controller, res.gains, meta=result_meta(res, meta))
    write_table(os.path.join(out_dir, "history.csv"), res.history)
    write_table(os.path.join(out_dir, "before_after.csv"), rows)
    return path
