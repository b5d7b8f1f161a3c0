"""The optimiser loop: Adam (optax) on theta with global-norm clipping and a cosine learning-rate decay,
keeping the best iterate and stepping back from non-finite evaluations.

Everything is deterministic for a fixed ``seed`` (the seed draws the initial theta when ``init_scale > 0``).
A non-finite value or gradient (a diverging loop) is never applied: theta goes back to the best iterate, the
learning rate is halved and Adam's moments restart (their momentum led there).
"""

from __future__ import annotations

import math
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model import plant as plant_mod
from ..missions.square import Mission, square_mission
from ..missions.library import total_duration
from ..paper import PAPER_MASSES
from ..model.params import Params, make_params
from ..presets import (PlantPreset, environment_of, is_stochastic, measurement_stds, model_of, params_kwargs,
                       state_latency)
from ..simulation.rollout import SimConfig
from .surrogates import Temperatures
from .parametrisation import multipliers
from .problem import GRADIENT_MODES, Problem, TuneSpec, cached_controller, check_spec
from .robust import check_model, member_overrides, tuning_sequences

#: True metrics reported in the progress lines and the history (worst case over the masses).
REPORTED = ("t_smax_s", "e_max_m", "t_settle_rel_s", "t_settle_exit_s", "e_max_z_m", "phi_max_deg", "theta_max_deg",
            "e_rms_m", "swing_rms_deg")

#: Tuning (noise) seeds are ``seed + i`` for mass member i, at most this many: the held-out validation
#: seeds start at ``seed + VALIDATION_SEED_OFFSET`` (:func:`validation_seeds`) and never meet them.
VALIDATION_SEED_OFFSET = 1000


def tuning_seeds(seed: int, n_masses: int) -> list:
    """The noise seeds of the tuning runs: ``seed + i`` for mass member i (ValueError beyond
    :data:`VALIDATION_SEED_OFFSET` members or for a negative seed)."""
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    if n_masses > VALIDATION_SEED_OFFSET:
        raise ValueError(f"at most {VALIDATION_SEED_OFFSET} tuning masses on a noisy plant, got {n_masses}")
    return [int(seed) + i for i in range(n_masses)]


def validation_seeds(seed: int, n: int) -> list:
    """The held-out validation seeds ``seed + 1000 .. seed + 1000 + n - 1`` (ValueError for n < 1)."""
    if n < 1:
        raise ValueError(f"need at least one validation seed, got {n}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return [int(seed) + VALIDATION_SEED_OFFSET + j for j in range(n)]


#: Default tuning horizon, s: the first two edges of the square mission plus 2.5 s (one x and one y edge,
#: i.e. two pitch and two roll episodes; the last two edges mirror them).
DEFAULT_TUNING_HORIZON_S = 32.5


class TuneResult(NamedTuple):
    """Outcome of :func:`tune`.

    Attributes:
      controller: 'pd' or 'smc'.  gains: the best iterate (lowest objective J).  final_gains: the last one.
      base_gains: the starting (Table 2) gains.  theta: best theta (numpy).  best_step: its row in
      ``history``.  history: list of dicts (one per evaluated iterate, see :func:`tune`).  refs: the
      normalisation of each objective (its robust aggregate at the base gains).  spec: the
      :class:`~quadload_jax.tune.problem.TuneSpec`.  masses: tuning masses, kg.  horizon: tuning horizon, s.
      wall_s: total time, s.  compile_s: time of the first (compiling) gradient step, s.  params: the tuned
      parameter names.  plant: the plant preset tuned on (None: the paper's).  seeds: the noise seed of
      each mass member (() on a noise-free, ideal plant without randomisation).  randomise: the relative
      spreads of the randomised plant parameters ({}: none).  draws: plant draws per mass (the batch is
      masses x draws, mass-major).
    """

    controller: str
    gains: object
    final_gains: object
    base_gains: object
    theta: np.ndarray
    best_step: int
    history: list
    refs: dict
    spec: TuneSpec
    masses: tuple
    horizon: float
    wall_s: float
    compile_s: float
    params: tuple = ()
    plant: PlantPreset | None = None
    seeds: tuple = ()
    randomise: dict = {}
    draws: int = 1


def _summary(aux) -> dict:
    """The history's true-metric columns of one evaluation (worst and mean over the masses, status)."""
    true = {k: np.asarray(v, dtype=float) for k, v in aux["true"].items()}
    out = {f"{k}_worst": float(np.max(true[k])) for k in REPORTED}
    out.update({f"{k}_mean": float(np.mean(true[k])) for k in ("t_smax_s", "e_max_m")})
    status = np.asarray(aux["status"])
    out["status_any"] = int(np.bitwise_or.reduce(status))
    out["n_fatal"] = int(np.sum((status & plant_mod.STATUS_FATAL) != 0))
    return out


def format_progress(row: dict, steps: int, objectives) -> str:
    """One progress line: step, objective, its terms and the worst-case true metrics."""
    frac = row["step"] / max(steps, 1)
    bar = "#" * int(round(20 * frac))
    terms = " ".join(f"{o}={row['term_' + o]:.4f}" for o in objectives)
    tilt = max(row["phi_max_deg_worst"], row["theta_max_deg_worst"])
    return (f"[{bar:<20s}] {row['step']:>4d}/{steps} J={row['J']:.5f} ({terms}) | true worst: "
            f"t_smax={row['t_smax_s_worst']:.2f} s e_max={row['e_max_m_worst'] * 1e3:.2f} mm "
            f"e_rms={row['e_rms_m_worst'] * 1e3:.2f} mm tilt={tilt:.2f} deg"
            f"{' status=' + str(row['status_any']) if row['status_any'] else ''}"
            f"{' rejected: back to the best, lr halved' if row.get('rejected') else ''} | {row['time_s']:.1f} s")


def _check_options(steps, lr, clip_norm, init_scale, schedule, lr_final_frac, gradient, reject_ratio) -> None:
    if not (isinstance(steps, int) and steps >= 0):
        raise ValueError(f"steps must be an integer >= 0, got {steps!r}")
    if not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be > 0, got {lr}")
    if not (math.isfinite(clip_norm) and clip_norm > 0):
        raise ValueError(f"clip_norm must be > 0, got {clip_norm}")
    if not (math.isfinite(init_scale) and init_scale >= 0):
        raise ValueError(f"init_scale must be >= 0, got {init_scale}")
    if schedule not in ("cosine", "constant"):
        raise ValueError(f"schedule must be 'cosine' or 'constant', got {schedule!r}")
    if not (math.isfinite(lr_final_frac) and 0 <= lr_final_frac <= 1):
        raise ValueError(f"lr_final_frac must be in [0, 1], got {lr_final_frac}")
    if gradient not in GRADIENT_MODES:
        raise ValueError(f"gradient must be one of {', '.join(GRADIENT_MODES)}, got {gradient!r}")
    if not (reject_ratio == 0 or reject_ratio > 1):
        raise ValueError(f"reject_ratio must be 0 (off) or > 1, got {reject_ratio}")


def tune(
    controller: str = "pd",
    masses=PAPER_MASSES,
    objectives=("t_smax", "e_max"),
    weights=(1.0, 1.0),
    steps: int = 200,
    robust: str = "worst",
    lr: float = 0.05,
    seed: int = 0,
    init_scale: float = 0.0,
    horizon: float | None = DEFAULT_TUNING_HORIZON_S,
    base_params: Params | None = None,
    mission: Mission | None = None,
    dt: float = 1e-3,
    log_every: int = 10,
    switching: str = "sat",
    bound: float = 10.0,
    clip_norm: float = 1.0,
    gradient: str = "forward",
    schedule: str = "cosine",
    lr_final_frac: float = 0.1,
    temps: Temperatures = Temperatures(),
    band_deg: float = 0.2,
    rho_tilt: float = 1e3,
    rho_sat: float = 1e4,
    robust_temperature: float = 0.01,
    base_gains=None,
    params=None,
    progress: Callable[[str], None] | None = print,
    dtype=None,
    plant: PlantPreset | None = None,
    randomise: dict | None = None,
    draws: int = 1,
    reject_ratio: float = 2.0,
) -> TuneResult:
    """Tune ``controller``'s gains by Adam on the robust surrogate objective (:mod:`.problem`).

    Args:
      masses: tuning load masses, kg.  objectives, weights: objective names (:data:`.problem.OBJECTIVES`)
        and their weights (relative to each objective's Table 2 value).  steps: number of Adam updates
        (steps + 1 iterates are evaluated).  robust: 'mean' or 'worst' over the masses.  lr: Adam learning
        rate on theta (log-gain units).  seed, init_scale: theta_0 ~ init_scale * N(0, I) from ``seed``.
      horizon: tuning horizon, s (None: the whole mission).  base_params, mission: default Table 1 and the
        square mission in ``dtype``.
      switching: SMC switching during tuning ('sat' or 'tanh').  bound: gains stay within
        [base / bound, base * bound].  clip_norm: global-norm clip of the gradient on theta.
      gradient: 'forward' (jacfwd), 'reverse' or 'checkpoint' (reverse, recomputing each log interval).
        schedule: 'cosine' (decay from lr to lr_final_frac * lr over the run) or 'constant'.  temps, band_deg: surrogate temperatures and band (deg).
      params: names of the tuned parameters (default :func:`.parametrisation.default_params`).
      rho_tilt, rho_sat: penalty weights.  robust_temperature: soft worst case temperature (relative).
      progress: called with one line per step (None: silent).
      dtype: precision when ``base_params`` is not given (default: JAX's default float dtype); otherwise
        the dtype of ``base_params``.
      plant: the plant preset (:mod:`quadload_jax.presets`; None: the paper's ideal vehicle): its static
        model in the SimConfig, its environment in every run; a given ``base_params`` must carry its
        parameters (``make_params(..., **presets.params_kwargs(plant))``), the default one does.
      randomise: ``{parameter: relative spread}`` (:mod:`.robust`): robust tuning over randomised plants;
        each of the ``draws`` members per mass flies its own draw (member i: seed ``seed + i``).
      draws: plant draws (and noise seeds) per tuning mass (>= 1).
      reject_ratio: a step whose objective exceeds ``reject_ratio`` times the best so far is rejected like a
        non-finite one (back to the best iterate, learning rate halved, Adam's moments reset): momentum that
        carried the gains past a stability edge does not keep pushing (0: off).

    Returns:
      :class:`TuneResult`; ``history`` rows have: step, J, term_<objective>, term_tilt_penalty,
      term_saturation_penalty, <metric>_worst for :data:`REPORTED`, t_smax_s_mean, e_max_m_mean, status_any,
      n_fatal, grad_norm, lr, finite, rejected (1: the step back to the best iterate, see ``reject_ratio``),
      x_<parameter> (gain / base gain), time_s.
    """
    t_start = time.perf_counter()
    _check_options(steps, lr, clip_norm, init_scale, schedule, lr_final_frac, gradient, reject_ratio)
    setup = _setup(controller, masses, objectives, weights, robust, seed, horizon, base_params, mission, dt,
                   log_every, switching, bound, temps, band_deg, rho_tilt, rho_sat, robust_temperature, base_gains,
                   params, dtype, plant, randomise, draws)
    trace = _optimise(setup, controller, steps, lr, seed, init_scale, bound, clip_norm, gradient, schedule,
                      lr_final_frac, reject_ratio, progress, t_start)
    return _result(setup, trace, controller, plant, draws, t_start)


class _Setup(NamedTuple):
    """The tuning problem of one :func:`tune` call: its masses (kg), spec, :class:`Problem` with its
    objective references, the SimConfig of the tuning horizon, the members' noise seeds and the
    randomised parameters' spreads."""

    masses: tuple
    spec: TuneSpec
    prob: Problem
    refs: np.ndarray
    config: SimConfig
    seeds: tuple
    randomise: dict


def _setup(controller, masses, objectives, weights, robust, seed, horizon, base_params, mission, dt, log_every,
           switching, bound, temps, band_deg, rho_tilt, rho_sat, robust_temperature, base_gains, params, dtype,
           plant, randomise, draws) -> _Setup:
    """Validate :func:`tune`'s problem arguments (ValueError) and build its :class:`Problem` over the
    masses x draws members (mass-major), with the references at the base gains (one compilation)."""
    masses = tuple(float(m) for m in masses)
    if not masses or not all(math.isfinite(m) and m > 0 for m in masses):
        raise ValueError(f"masses must be positive and finite, got {masses}")
    if base_params is None:
        base_params = make_params(masses[0], dtype=jnp.zeros(()).dtype if dtype is None else dtype,
                                  **(params_kwargs(plant) if plant is not None else {}))
    if mission is None:
        mission = square_mission(dtype=base_params.load_mass.dtype)
    full = total_duration(mission)
    horizon = full if horizon is None else float(horizon)
    if not (horizon > 0):
        raise ValueError(f"horizon must be > 0 s, got {horizon}")
    spec = TuneSpec(controller=controller, objectives=tuple(objectives),
                    weights=tuple(float(w) for w in weights), robust=robust,
                    robust_temperature=float(robust_temperature), bound=float(bound),
                    rho_tilt=float(rho_tilt), rho_sat=float(rho_sat), band_deg=float(band_deg),
                    temps=temps, switching=switching, params=tuple(params or ()),
                    measurement_noise=() if plant is None else measurement_stds(plant),
                    latency=0.0 if plant is None else state_latency(plant))
    check_spec(spec)
    environment = keys = None
    seeds = ()
    model = SimConfig().model
    if plant is not None:
        model = model_of(plant, cached_controller(controller, switching).control_every * dt)
    randomise = dict(randomise or {})
    check_model(randomise, model)
    if not (isinstance(draws, int) and draws >= 1):
        raise ValueError(f"draws must be an integer >= 1, got {draws!r}")
    if draws > 1 and not randomise and not (plant is not None and is_stochastic(plant)):
        raise ValueError(f"draws={draws} would fly {draws} identical copies of each mass: the plant has no "
                         "measurement noise or turbulence and nothing is randomised (--randomise)")
    members = tuple(m for m in masses for _ in range(draws))  # mass-major
    if randomise or not model.is_ideal() or draws > 1:
        seeds = tuple(tuning_seeds(seed, len(members)))
    if not model.is_ideal():
        environment = environment_of(plant, base_params.load_mass.dtype)
        keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    overrides = member_overrides(base_params, randomise, tuning_sequences(seeds)) if randomise else None
    config = SimConfig(dt=dt, duration=min(horizon, full), log_every=log_every, model=model)
    prob = Problem(spec, members, base_params, mission, config, base_gains, environment, keys, overrides)
    refs = prob.references()  # compiles the value function once; the last iterate reuses it
    return _Setup(masses, spec, prob, refs, config, seeds, randomise)


class _Trace(NamedTuple):
    """What the optimisation loop leaves: the history rows, the best iterate (its step and theta), the
    last theta and the time of the first (compiling) gradient step, s."""

    history: list
    best_step: int
    theta_best: jax.Array
    theta: jax.Array
    compile_s: float


def _initial_theta(prob: Problem, seed: int, init_scale: float):
    """theta_0, (n_theta,) in the problem's dtype: 0, or ``init_scale * N(0, I)`` drawn from ``seed``."""
    n = prob.n_theta
    theta = np.zeros(n)
    if init_scale > 0:
        theta = init_scale * np.asarray(jax.random.normal(jax.random.PRNGKey(seed), (n,), prob.dtype), dtype=float)
    return jnp.asarray(theta, prob.dtype)


def _history_row(step, J, aux, grad_np, finite, rejected, sched, lr_scale, controller, theta, bound, names,
                 t_start):
    """One ``history`` row of :func:`tune` (the columns its docstring lists); the step's learning rate is
    ``sched(step) * lr_scale``."""
    row = {"step": step, "J": J}
    row.update({f"term_{k}": float(v) for k, v in aux["terms"].items()})
    row.update(_summary(aux))
    row["grad_norm"] = float(np.linalg.norm(grad_np)) if finite else math.nan
    row["lr"] = float(sched(step)) * lr_scale
    row["finite"] = int(finite)
    row["rejected"] = int(rejected)
    row.update({f"x_{k}": v for k, v in multipliers(controller, theta, bound, names).items()})
    row["time_s"] = time.perf_counter() - t_start
    return row


def _optimise(setup: _Setup, controller, steps, lr, seed, init_scale, bound, clip_norm, gradient, schedule,
              lr_final_frac, reject_ratio, progress, t_start) -> _Trace:
    """The Adam loop of :func:`tune` on ``setup.prob``: steps + 1 evaluations, the last one value only; a
    non-finite or rejected step goes back to the best iterate with the learning rate halved and a fresh
    Adam state."""
    prob, refs = setup.prob, setup.refs
    theta = _initial_theta(prob, seed, init_scale)
    import optax  # here, not at import: only a tuning run needs it (~0.1 s of every command's start)

    opt = optax.chain(optax.clip_by_global_norm(clip_norm), optax.inject_hyperparams(optax.adam)(learning_rate=lr))
    opt_state = opt.init(theta)
    if schedule == "cosine":  # to lr_final_frac * lr at the last step
        sched = optax.cosine_decay_schedule(lr, max(steps, 1), alpha=lr_final_frac)
    else:
        sched = optax.constant_schedule(lr)
    lr_scale = 1.0  # halved after every non-finite or rejected step

    history = []
    best = (math.inf, 0, theta)
    compile_s = 0.0
    for step in range(steps + 1):
        t0 = time.perf_counter()
        if step < steps:
            J, grad, aux = prob.value_and_grad(theta, refs, gradient)
        else:  # the last iterate: value only
            J, aux = prob.value(theta, refs)
            grad = jnp.zeros_like(theta)
        J = float(J)
        grad_np = np.asarray(grad, dtype=float)
        finite = math.isfinite(J) and bool(np.all(np.isfinite(grad_np)))
        rejected = finite and reject_ratio > 0 and J > reject_ratio * best[0]  # best[0] = inf at step 0
        if step == 0:
            compile_s = time.perf_counter() - t0
        row = _history_row(step, J, aux, grad_np, finite, rejected, sched, lr_scale, controller, theta, bound,
                           prob.names, t_start)
        history.append(row)
        if progress is not None:
            progress(format_progress(row, steps, setup.spec.objectives))
        if finite and J < best[0]:
            best = (J, step, theta)
        if step == steps:
            break
        if not finite or rejected:  # back to the best iterate, with a fresh Adam state (its momentum led here)
            theta = best[2]
            lr_scale *= 0.5
            opt_state = opt.init(theta)
            continue
        opt_state[1].hyperparams["learning_rate"] = jnp.asarray(row["lr"], prob.dtype)
        updates, opt_state = opt.update(grad, opt_state, theta)
        theta = optax.apply_updates(theta, updates)

    return _Trace(history, best[1], best[2], theta, compile_s)


def _result(setup: _Setup, trace: _Trace, controller, plant, draws, t_start) -> TuneResult:
    """The :class:`TuneResult` of the run (``wall_s`` measured from ``t_start``)."""
    prob, spec = setup.prob, setup.spec
    return TuneResult(
        controller=controller,
        gains=prob.gains(trace.theta_best),
        final_gains=prob.gains(trace.theta),
        base_gains=prob.base_gains,
        theta=np.asarray(trace.theta_best, dtype=float),
        best_step=trace.best_step,
        history=trace.history,
        refs={o: float(r) for o, r in zip(spec.objectives, setup.refs)},
        spec=spec,
        masses=setup.masses,
        horizon=setup.config.duration,
        wall_s=time.perf_counter() - t_start,
        compile_s=trace.compile_s,
        params=prob.names,
        plant=plant,
        seeds=setup.seeds,
        randomise=setup.randomise,
        draws=draws,
    )
