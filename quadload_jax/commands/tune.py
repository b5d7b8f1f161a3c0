"""``quadload tune``: options and their validation; the tuning itself is :func:`quadload_jax.tune.tune`.

Tuning runs in float64 (gradients through tens of thousands of RK4 steps): this command turns it on.
The plant is a preset (``--plant``, default the paper's ideal vehicle, and its overrides); the before/after
table is judged on ``--validate-plant`` (default: the tuning plant) over ``--validate-seeds`` held-out seeds.
"""

from __future__ import annotations

import argparse
import math

from ..controllers.registry import tunable_families
from ..paper import PAPER_MASSES
from ..presets import PRESETS, preset
from ..tune import (DEFAULT_TUNING_HORIZON_S, GRADIENT_MODES, OBJECTIVES, VALIDATION_SEED_OFFSET, before_after_rows,
                    cached_controller, param_sets, parameter_names, print_before_after, print_result, tune,
                    validation_seeds, write_run)
from ..missions.spec import MISSION_HELP
from ..tune.robust import RANDOMISABLE, parse_randomise
from ..options import MAX_GRID_RUNS, MAX_RUN_TIME, SEED_LIMIT
from .common import (CLIError, add_realism_args, check_run, finite_float, names_list, output_dir, plant_model,
                     plant_preset, plant_setup, values)


def add_parser(subparsers):
    """Add the ``tune`` sub-command to ``subparsers`` (an ``argparse`` subparsers object)."""
    p = subparsers.add_parser("tune", help="tune PD or SMC gains or the MPC's weights by gradient descent through "
                                           "the mission")
    p.add_argument("--controller", default="pd", help="pd, smc or mpc (its QP weights and estimator covariance)")
    p.add_argument("--masses", default="paper",
                   help="tuning load masses: 'paper' (0.005, 0.05, ..., 0.5), a comma list, or start:stop:count")
    p.add_argument("--objective", default="t_smax,e_max",
                   help=f"comma list of {', '.join(OBJECTIVES)} (t_smax,e_max)")
    p.add_argument("--weights", default=None, help="comma list, one per objective (default all 1)")
    p.add_argument("--steps", type=int, default=200, help="Adam steps (200)")
    p.add_argument("--out", required=True, help="output directory (gains.json, history.csv, before_after.csv)")
    p.add_argument("--robust", choices=("mean", "worst"), default="worst",
                   help="aggregate over the masses: mean or (soft) worst case (worst)")
    p.add_argument("--init-scale", type=finite_float("--init-scale"), default=0.0,
                   help="std of the initial log-gain perturbation, drawn from --seed (0: start at Table 2)")
    p.add_argument("--lr", type=finite_float("--lr"), default=0.05, help="Adam learning rate, log-gain units (0.05)")
    p.add_argument("--clip", type=finite_float("--clip"), default=1.0, help="gradient global-norm clip (1.0)")
    p.add_argument("--reject-ratio", type=finite_float("--reject-ratio"), default=2.0,
                   help="a step whose objective exceeds this multiple of the best so far is undone: back to the "
                        "best gains, learning rate halved, Adam restarted (2; 0: off)")
    p.add_argument("--bound", type=finite_float("--bound"), default=10.0,
                   help="gains stay within Table 2 / bound .. Table 2 * bound (10)")
    p.add_argument("--horizon", type=finite_float("--horizon", 0.0, MAX_RUN_TIME, unit=" s"),
                   default=DEFAULT_TUNING_HORIZON_S,
                   help=f"tuning horizon, s ({DEFAULT_TUNING_HORIZON_S}: two edges; 0 = whole mission; at most "
                        f"{MAX_RUN_TIME:g})")
    p.add_argument("--params", default=None,
                   help="comma list of the tuned parameters, or 'full' (every gain on its own: PD's 12) (default: "
                        "the tied ones but the altitude loop's unless the objectives include e_z or e_rms); "
                        + "; ".join(f"{c}: " + ",".join(parameter_names(c)) for c in tunable_families()))
    p.add_argument("--gradient", choices=GRADIENT_MODES, default="forward",
                   help="AD mode: forward (jacfwd), reverse, or checkpoint (reverse mode recomputing each log "
                        "interval: memory ~ log samples instead of physics steps) (forward)")
    p.add_argument("--switching", choices=("sat", "tanh"), default="sat", help="SMC switching while tuning (sat)")
    p.add_argument("--rho-tilt", type=finite_float("--rho-tilt"), default=1e3, help="tilt penalty weight")
    p.add_argument("--rho-sat", type=finite_float("--rho-sat"), default=1e4, help="saturation penalty weight")
    p.add_argument("--band-deg", type=finite_float("--band-deg"), default=0.2, help="t_smax band, deg (0.2)")
    p.add_argument("--cable-length", type=finite_float("--cable-length"), default=None,
                   help="L, m (default: the vehicle's; paper 0.5)")
    p.add_argument("--max-thrust", type=finite_float("--max-thrust"), default=None,
                   help="maximum total thrust, N (default (m_q + M_max) g = 15.70 N)")
    p.add_argument("--no-thrust-limit", action="store_true", help="rotors without a speed limit")
    p.add_argument("--edge-length", type=finite_float("--edge-length"), default=1.0, help="square edge, m (1.0)")
    p.add_argument("--quiet", action="store_true", help="no per-step progress lines")
    p.add_argument("--mission", default=None, metavar="SPEC", help=MISSION_HELP)
    add_realism_args(p)  # --plant and its overrides; --seed: also the initial perturbation's
    p.add_argument("--validate-plant", default=None,
                   help=f"plant preset of the before/after table: {', '.join(PRESETS)} (default: the tuning plant)")
    p.add_argument("--validate-seeds", type=int, default=1,
                   help="held-out noise seeds (and plant draws) per mass in the before/after table: --seed + 1000 .. (1)")
    p.add_argument("--randomise", default=None, metavar="NAME=SPREAD,...",
                   help="robust tuning over randomised plants: relative spreads of " + ", ".join(RANDOMISABLE)
                        + " (e.g. cable_length=0.2,inertia=0.1); each member draws its own plant, the "
                          "before/after table new ones")
    p.add_argument("--draws", type=int, default=1,
                   help="plant draws (and noise seeds) per tuning mass: the batch is masses x draws (1)")
    return p


def _names(text: str, option: str, known, unknown_message) -> list:
    """A comma list whose every name is in ``known`` and none repeats (``unknown_message(bad)``: the error
    for the unknown ones)."""
    items = names_list(text, option, unique=False)
    bad = [n for n in items if n not in known]
    if bad:
        raise CLIError(unknown_message(bad))
    if len(set(items)) != len(items):
        raise CLIError(f"{option} repeats a name: {text}")
    return items


def _weights(text, n: int) -> list:
    if text is None:
        weights = [1.0] * n
    else:
        try:
            weights = [float(w) for w in names_list(text, "--weights", unique=False)]
        except ValueError:
            raise CLIError(f"--weights must be numbers, got {text!r}") from None
    if len(weights) != n:
        raise CLIError(f"--weights has {len(weights)} value(s) for {n} objective(s)")
    if not all(math.isfinite(w) and w >= 0 for w in weights) or not any(w > 0 for w in weights):
        raise CLIError(f"--weights must be finite, >= 0 and not all 0, got {text}")
    return weights


def _check_numbers(args) -> None:
    if args.steps < 0:
        raise CLIError(f"--steps must be >= 0, got {args.steps}")
    if not args.lr > 0:
        raise CLIError(f"--lr must be > 0, got {args.lr}")
    if not args.clip > 0:
        raise CLIError(f"--clip must be > 0, got {args.clip}")
    if not args.bound > 1:
        raise CLIError(f"--bound must be > 1, got {args.bound}")
    if args.init_scale < 0:
        raise CLIError(f"--init-scale must be >= 0, got {args.init_scale}")
    if args.rho_tilt < 0 or args.rho_sat < 0:
        raise CLIError("--rho-tilt and --rho-sat must be >= 0")
    if not (args.reject_ratio == 0 or args.reject_ratio > 1):
        raise CLIError(f"--reject-ratio must be 0 (off) or > 1, got {args.reject_ratio}")


def _is_paper(p) -> bool:
    return p.name == "paper"


def _plants(args):
    """``(tuning preset, validation preset, validation overrides of the plant options or None)``."""
    plant = plant_preset(args)
    if args.validate_seeds < 1:
        raise CLIError(f"--validate-seeds must be >= 1, got {args.validate_seeds}")
    if args.validate_plant is None:
        return plant, plant, None
    try:
        vplant = preset(args.validate_plant, plant.vehicle)
    except ValueError as e:
        raise CLIError(f"--validate-plant: {e}") from None
    # the named preset as it is: none of the tuning plant's overrides
    vargs = {"plant": args.validate_plant, "mixer": None, "motor_tau": None, "motor_tau_down": None,
             "motor_rate_max": None, "noise": None, "latency": None, "wind": None}
    return plant, vplant, vargs


def run(args) -> int:
    """Run ``quadload tune`` (``args`` from :func:`add_parser`); bad input raises :class:`CLIError`."""
    families = tunable_families()
    if args.controller not in families:
        raise CLIError(f"--controller must be one of {', '.join(families)} for tuning, got {args.controller!r}")
    objectives = _names(args.objective, "--objective", OBJECTIVES, lambda bad: (
        f"unknown objective {bad[0]!r} in --objective; choose from {', '.join(OBJECTIVES)}"))
    weights = _weights(args.weights, len(objectives))
    _check_numbers(args)
    params_sel = None
    if args.params is not None:
        known = parameter_names(args.controller) + tuple(param_sets(args.controller))
        params_sel = _names(args.params, "--params", known, lambda bad: (
            f"unknown {args.controller} parameter(s) {', '.join(bad)} in --params; choose from {', '.join(known)}"))
    masses = list(values(args.masses, "--masses", paper=PAPER_MASSES))
    try:
        randomise = parse_randomise(args.randomise)
    except ValueError as e:
        raise CLIError(str(e)) from None
    if args.draws < 1:
        raise CLIError(f"--draws must be >= 1, got {args.draws}")
    out = output_dir(args.out, "--out")
    plant, vplant, vargs = _plants(args)
    if len(masses) * args.draws > 1000:
        raise CLIError(f"at most 1000 tuning members, masses x draws (their noise seeds must stay below the "
                       f"validation seeds), got {len(masses) * args.draws}")
    if len(masses) * args.validate_seeds > MAX_GRID_RUNS:
        raise CLIError(f"the before/after table is {len(masses) * args.validate_seeds:.3g} runs, masses x "
                       f"--validate-seeds, more than the {MAX_GRID_RUNS:.3g} a study may hold")
    last = args.seed + VALIDATION_SEED_OFFSET + args.validate_seeds - 1
    if last >= SEED_LIMIT:
        raise CLIError(f"--seed {args.seed}: the held-out seeds (--seed + {VALIDATION_SEED_OFFSET} ..) reach {last}, "
                       "past 2^31 - 1")

    # float64 (plant_setup turns it on): the gradients run through the whole closed loop
    setup = {**vars(args), "x64": True, "dt": 1e-3, "duration": None}
    params, mission, duration, _ = plant_setup(argparse.Namespace(**setup), masses)
    check_run(duration, setup["dt"], latency=plant.latency)
    vparams = params if vargs is None else plant_setup(argparse.Namespace(**{**setup, **vargs}), masses)[0]
    ctrl = cached_controller(args.controller, args.switching)
    plant_model(argparse.Namespace(**setup), ctrl)  # the latency: a whole number of the controller's periods
    if vargs is not None:
        plant_model(argparse.Namespace(**{**setup, **vargs}), ctrl)
    horizon = None if args.horizon == 0 else min(args.horizon, duration)
    if horizon is not None and horizon < 0.01:
        raise CLIError(f"--horizon {args.horizon} s is shorter than one log interval")

    progress = None if args.quiet else (lambda line: print(line, flush=True))
    try:
        res = tune(controller=args.controller, masses=masses, objectives=objectives, weights=weights,
                   steps=args.steps, robust=args.robust, lr=args.lr, seed=args.seed, init_scale=args.init_scale,
                   horizon=horizon, base_params=params, mission=mission, switching=args.switching,
                   bound=args.bound, clip_norm=args.clip, reject_ratio=args.reject_ratio, gradient=args.gradient,
                   band_deg=args.band_deg,
                   rho_tilt=args.rho_tilt, rho_sat=args.rho_sat, params=params_sel, progress=progress,
                   plant=None if _is_paper(plant) else plant, randomise=randomise, draws=args.draws)
    except ValueError as e:
        raise CLIError(str(e)) from None

    ideal = _is_paper(vplant) and args.validate_seeds == 1 and not randomise
    seeds = None if ideal else validation_seeds(args.seed, args.validate_seeds)
    rows = before_after_rows(args.controller, res.base_gains, res.gains, masses, vparams, mission,
                             band_deg=args.band_deg, plant=None if _is_paper(vplant) and ideal else vplant,
                             seeds=seeds, randomise=randomise)
    extra = {"seed": args.seed, "lr": args.lr, "gradient": args.gradient}
    if not (ideal and _is_paper(plant)):
        extra.update({"validate_plant": vplant.name, "validation_seeds": seeds})
    path = write_run(out, res, rows, extra)
    print_result(res)
    where = "" if ideal and _is_paper(plant) else f" on plant {vplant.name}"
    where += f", held-out draws of {', '.join(f'{k} +-{v:g}' for k, v in randomise.items())}" if randomise else ""
    print_before_after(rows, f"True metrics on the full mission ({duration:g} s){where} over the tuning masses, "
                             f"Table 2 vs tuned")
    print(f"\nwrote {path}, history.csv, before_after.csv")
    return 0
