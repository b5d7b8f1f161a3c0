"""Gradient-based gain autotuning of the PD and SMC cascades (optax), robust over a set of load masses.

What is tuned.  Up to six log-gains per controller, x and y (and roll and pitch) tied, because the square
mission is symmetric in them; yaw, the load-mass estimate, the tilt limit, the SMC boundary layers and
its rate filter are kept (:data:`PARAMETERS`)::

    pd : kp_xy, kp_z, kd_xy, kd_z, kp_att (roll = pitch), kd_att (roll = pitch)
    smc: k_att, lam_att (roll = pitch), k_xy, lam_xy, k_z, lam_z

By default PD tunes kp_xy, kd_xy, kp_att, kd_att and SMC its surface slopes lam_att, lam_xy: the altitude
pair only when 'e_z' is an objective, the SMC switching gains k only on request (:func:`default_params`
says why, with the measurements); ``params`` selects any subset.

Parametrisation.  ``gain = base * exp(B tanh(theta / B))`` with ``B = log(bound)`` (default bound 10):
every gain stays positive and within [base / bound, base * bound] of Table 2, theta = 0 is Table 2, and
the map is smooth.  Adam on theta with global-norm clipping (``optax.chain(clip_by_global_norm, adam)``).

Objective (see :mod:`quadload_jax.surrogates` for the surrogates, ``docs/autotuning.md`` for the choices):

    J(theta) = sum_k w_k R_k( f_k(theta, m_i) / ref_k )  +  rho_tilt mean_i P_tilt  +  rho_sat mean_i P_sat

``f_k`` the surrogate of objective k ('t_smax', 'e_max', 't_settle_rel', 't_settle_exit', 'e_z') on the
run with load mass m_i; ``ref_k`` its robust aggregate with the Table 2 gains (so J = sum w_k at Table 2,
up to the soft-max bias, and the weights are dimensionless); ``R_k`` the robust aggregate over the masses:
'mean' or 'worst' (a soft maximum at relative temperature ``robust_temperature``, bias <= T log n).
The penalties keep the constraints: tilt within 6 deg and no rotor saturation on the commanded thrusts.

Gradients.  Forward mode (``jax.jacfwd``, default) or reverse mode (``jax.value_and_grad``) through the
whole closed loop (the one rollout, 1 ms RK4 steps, vmapped over the masses).  Forward mode needs no
stored trajectory (its memory hardly grows with the horizon) and, with these few parameters, costs less
than reverse mode here; reverse mode stores the scan's residuals (memory grows linearly with the horizon: rollout.py has no
checkpoint inside its scans, and a checkpoint around the loss does not reach them).  Measurements in
``docs/autotuning.md``.  SMC is tuned with the boundary-layer switching ('sat'): 'sign' has zero gradient.

Tuning horizon.  By default the first two edges of the square plus 2.5 s (32.5 s: one x edge and one y
edge, i.e. two pitch and two roll episodes; the last two edges mirror them), which keeps a 200-step run
over 11 masses within the 15-minute budget on a 2-core CPU; ``horizon=None`` tunes on the full mission.
Before/after tables are always on the full mission with the true metrics.

Reproducibility: everything is deterministic for a fixed ``seed`` (the seed draws the initial theta when
``init_scale > 0``).  Non-finite values or gradients (a diverging loop) are never applied: theta goes back
to the best iterate and the learning rate is halved.
"""

from __future__ import annotations

import argparse
import csv
import functools
import math
import os
import sys
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import plant
from .metrics import METRIC_NAMES, compute_metrics, episodes
from .mission import Mission, mission_duration, square_mission
from .params import Params, make_params
from .rollout import SimConfig, rollout
from .surrogates import Temperatures, soft_max, surrogate_metrics, windows_for
from .sweep import PAPER_MASSES, batch_params, get_controller, hover_states, sweep_load_masses

#: controller -> ((parameter name, gains field, indices into the field), ...): what theta moves.
PARAMETERS = {
    "pd": (
        ("kp_xy", "kp_pos", (0, 1)),
        ("kp_z", "kp_pos", (2,)),
        ("kd_xy", "kd_pos", (0, 1)),
        ("kd_z", "kd_pos", (2,)),
        ("kp_att", "kp_att", (0, 1)),
        ("kd_att", "kd_att", (0, 1)),
    ),
    "smc": (
        ("k_att", "k", (0, 1)),
        ("lam_att", "lam", (0, 1)),
        ("k_xy", "k", (3, 4)),
        ("lam_xy", "lam", (3, 4)),
        ("k_z", "k", (5,)),
        ("lam_z", "lam", (5,)),
    ),
}

#: objective -> (surrogate key, true metric key, floor of the normalisation in the metric's unit).
OBJECTIVES = {
    "t_smax": ("t_smax", "t_smax_s", 0.05),
    "e_max": ("e_max", "e_max_m", 1e-4),
    "t_settle_rel": ("t_settle_rel", "t_settle_rel_s", 0.05),
    "t_settle_exit": ("t_settle_exit", "t_settle_exit_s", 0.05),
    "e_z": ("e_z_max", "e_max_z_m", 1e-3),
}

#: True metrics reported in the progress lines and the history (worst case over the masses).
REPORTED = ("t_smax_s", "e_max_m", "t_settle_rel_s", "t_settle_exit_s", "e_max_z_m", "phi_max_deg", "theta_max_deg")

#: Default tuning horizon, s: the first two edges of the square mission plus 2.5 s.
DEFAULT_HORIZON = 32.5


class TuneSpec(NamedTuple):
    """Static description of a tuning problem (hashable)."""

    controller: str = "pd"
    objectives: tuple = ("t_smax", "e_max")
    weights: tuple = (1.0, 1.0)
    robust: str = "worst"
    robust_temperature: float = 0.01
    bound: float = 10.0
    rho_tilt: float = 1e3
    rho_sat: float = 1e4
    band_deg: float = 0.2
    temps: Temperatures = Temperatures()
    switching: str = "sat"
    params: tuple = ()  #: tuned parameter names; () = default_params(controller, objectives)

    def tuned(self) -> tuple:
        """The tuned parameter names (theta's entries, in order)."""
        return tuple(self.params) if self.params else default_params(self.controller, self.objectives)


class TuneResult(NamedTuple):
    """Outcome of :func:`tune`.

    Attributes:
      controller: 'pd' or 'smc'.  gains: the best iterate (lowest objective J).  final_gains: the last one.
      base_gains: the starting (Table 2) gains.  theta: best theta (numpy).  best_step: its row in
      ``history``.  history: list of dicts (one per evaluated iterate, see :func:`tune`).  refs: the
      normalisation of each objective (its robust aggregate at the base gains).  spec: the
      :class:`TuneSpec`.  masses: tuning masses, kg.  horizon: tuning horizon, s.  wall_s: total time.
      compile_s: time of the first (compiling) gradient step.  params: the tuned parameter names.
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


def parameter_names(controller: str) -> tuple:
    """Names of all tunable parameters of ``controller`` (:data:`PARAMETERS`)."""
    if controller not in PARAMETERS:
        raise ValueError(f"tuning supports the controllers {', '.join(PARAMETERS)}, not {controller!r}")
    return tuple(p[0] for p in PARAMETERS[controller])


#: Altitude-loop parameters: tuned by default only when 'e_z' is an objective (see :func:`default_params`).
ALTITUDE_PARAMS = {"pd": ("kp_z", "kd_z"), "smc": ("k_z", "lam_z")}


#: SMC switching gains: not tuned by default (see :func:`default_params`).
SWITCHING_GAINS = ("k_att", "k_xy", "k_z")


def default_params(controller: str, objectives) -> tuple:
    """The parameters tuned by default.

    * The altitude loop's (kp_z, kd_z / k_z, lam_z) only when 'e_z' is an objective.  The horizontal
      objectives hardly depend on them (gradient ~1/20 of the others'), but Adam's per-coordinate
      normalisation moves weakly determined coordinates as fast as the others and they drift: with PD tuned
      on t_smax and e_max, kp_z and kd_z went to half their Table 2 values, e_max_z doubled and the larger
      altitude overshoot at the start left too little thrust headroom: the tuned gains saturated the rotors
      from 0.53 kg on (Table 2 gains: from 0.556 kg).
    * For SMC only the surface slopes lam (k kept at Table 2).  The gradient comes from the boundary-layer
      law 'sat', where k acts only through the linear gain k/Phi inside the layer; the deployed 'sign' law
      chatters with an amplitude proportional to k.  Tuned with k (k_att x5.5, k_xy x3.6) the 'sat' loop
      improved but the 'sign' loop got worse on every count (tilt 1.1 -> 5.2 deg, e_max +86 %); the slopes
      transfer to 'sign' (docs/autotuning.md).  ``params`` selects k explicitly.
    """
    names = parameter_names(controller)
    if "e_z" not in tuple(objectives):
        names = tuple(n for n in names if n not in ALTITUDE_PARAMS[controller])
    if controller == "smc":
        names = tuple(n for n in names if n not in SWITCHING_GAINS)
    return names


def gains_from_theta(controller: str, base_gains, theta, bound: float = 10.0, names=None):
    """Gains with the tuned entries ``base * exp(B tanh(theta / B))``, ``B = log(bound)`` (differentiable).

    ``names``: the parameters theta holds, in order (default: all of :data:`PARAMETERS` ``[controller]``).
    """
    table = {p[0]: p for p in PARAMETERS[controller]}
    names = parameter_names(controller) if names is None else tuple(names)
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ValueError(f"unknown {controller} parameter(s) {', '.join(unknown)}; choose from {', '.join(table)}")
    if jnp.shape(theta) != (len(names),):
        raise ValueError(f"theta must have shape ({len(names)},) for parameters {names}, got {jnp.shape(theta)}")
    spec = [table[n] for n in names]
    b = math.log(bound)
    scale = b * jnp.tanh(theta / b)
    fields = base_gains._asdict()
    logm = {}
    for j, (_, field, idx) in enumerate(spec):
        cur = logm.get(field, jnp.zeros(jnp.shape(fields[field]), theta.dtype))
        logm[field] = cur.at[jnp.asarray(idx)].add(scale[j])
    for field, lm in logm.items():
        fields[field] = fields[field] * jnp.exp(lm).astype(fields[field].dtype)
    return type(base_gains)(**fields)


def multipliers(controller: str, theta, bound: float = 10.0, names=None) -> dict:
    """Parameter name -> gain / base gain (floats) for ``theta`` (``names`` as in :func:`gains_from_theta`)."""
    b = math.log(bound)
    th = np.asarray(theta, dtype=float)
    names = parameter_names(controller) if names is None else tuple(names)
    return {n: float(np.exp(b * np.tanh(th[j] / b))) for j, n in enumerate(names)}


def _check_spec(spec: TuneSpec) -> None:
    all_names = parameter_names(spec.controller)
    bad = [n for n in spec.params if n not in all_names]
    if bad:
        raise ValueError(f"unknown {spec.controller} parameter(s) {', '.join(bad)}; choose from {', '.join(all_names)}")
    if len(set(spec.params)) != len(spec.params):
        raise ValueError(f"parameters repeat: {','.join(spec.params)}")
    if not spec.objectives:
        raise ValueError("give at least one objective")
    for o in spec.objectives:
        if o not in OBJECTIVES:
            raise ValueError(f"unknown objective {o!r}; choose from {', '.join(OBJECTIVES)}")
    if len(set(spec.objectives)) != len(spec.objectives):
        raise ValueError(f"objectives repeat: {','.join(spec.objectives)}")
    if len(spec.weights) != len(spec.objectives):
        raise ValueError(f"{len(spec.objectives)} objective(s) but {len(spec.weights)} weight(s)")
    for w in spec.weights:
        if not (math.isfinite(w) and w >= 0):
            raise ValueError(f"weights must be finite and >= 0, got {w}")
    if not any(w > 0 for w in spec.weights):
        raise ValueError("at least one weight must be > 0")
    if spec.robust not in ("mean", "worst"):
        raise ValueError(f"robust must be 'mean' or 'worst', got {spec.robust!r}")
    if not (spec.bound > 1 and math.isfinite(spec.bound)):
        raise ValueError(f"bound must be a finite factor > 1, got {spec.bound}")
    if spec.controller == "smc" and spec.switching == "sign":
        raise ValueError("SMC is tuned with a differentiable switching ('sat' or 'tanh'): sign(S) has zero gradient")
    for name in ("rho_tilt", "rho_sat", "robust_temperature"):
        v = getattr(spec, name)
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v}")


class _Static(NamedTuple):
    """Everything static about a problem (hashable: the jit cache key, so equal problems share code)."""

    spec: TuneSpec
    controller: object
    config: SimConfig
    eps: object
    windows: object


class _Data(NamedTuple):
    """The array inputs of a problem besides theta (pytree)."""

    refs: object
    base_gains: object
    params_b: Params
    s0_b: object
    mission: Mission


@functools.lru_cache(maxsize=None)
def cached_controller(name: str, switching: str = "sat"):
    """The controller object for ``name`` (SMC with ``switching``), cached: the same object on every call,
    so that compiled code (it is a jit static argument) is reused across problems and evaluations."""
    opts = {"switching": switching} if name == "smc" else {}
    ctrl, _ = get_controller(name, **opts)
    return ctrl


def _evaluate_impl(gains, data: _Data, st: _Static):
    """Per-mass surrogates (dict of (B,)), true metrics (dict of (B,)) and status (B,)."""
    spec = st.spec

    def one(p, s0):
        res = rollout(p, gains, data.mission, s0, st.controller, st.config)
        sur = surrogate_metrics(res.log, st.windows, p, spec.band_deg, spec.temps)
        true = compute_metrics(res.log, st.eps, p.cable_length, p.gravity, spec.band_deg)
        return sur, true, res.status

    return jax.vmap(one)(data.params_b, data.s0_b)


def _aggregate(spec: TuneSpec, values, ref):
    v = values / ref
    if spec.robust == "mean":
        return jnp.mean(v)
    return soft_max(v, spec.robust_temperature)


def objective_from_surrogates(spec: TuneSpec, sur: dict, refs):
    """``(J, terms)`` from per-mass surrogates ``sur`` (dict of (B,)) and the normalisations ``refs`` (k,)."""
    terms = {}
    total = 0.0
    for j, (name, w) in enumerate(zip(spec.objectives, spec.weights)):
        agg = _aggregate(spec, sur[OBJECTIVES[name][0]], refs[j])
        terms[name] = agg
        total = total + w * agg
    p_tilt = jnp.mean(sur["tilt_penalty"])
    p_sat = jnp.mean(sur["saturation_penalty"])
    terms["tilt_penalty"] = p_tilt
    terms["saturation_penalty"] = p_sat
    total = total + spec.rho_tilt * p_tilt + spec.rho_sat * p_sat
    return total, terms


def _loss(theta, data: _Data, st: _Static):
    gains = gains_from_theta(st.spec.controller, data.base_gains, theta, st.spec.bound, st.spec.tuned())
    sur, true, status = _evaluate_impl(gains, data, st)
    total, terms = objective_from_surrogates(st.spec, sur, data.refs)
    return total, {"J": total, "terms": terms, "sur": sur, "true": true, "status": status}


_value_jit = jax.jit(_loss, static_argnames=("st",))
_fwd_jit = jax.jit(jax.jacfwd(_loss, has_aux=True), static_argnames=("st",))
_rev_jit = jax.jit(jax.value_and_grad(_loss, has_aux=True), static_argnames=("st",))


def _strong(tree, dtype):
    """Floating leaves as strongly typed ``dtype`` arrays: weakly typed leaves (``jnp.asarray(0.3)``) would
    give another abstract signature, hence another compilation, for the same problem."""

    def conv(x):
        x = jnp.asarray(x)
        if jnp.issubdtype(x.dtype, jnp.floating):
            return jax.lax.convert_element_type(x, dtype)  # weak_type=False
        return x

    return jax.tree_util.tree_map(conv, tree)


class Problem:
    """One tuning problem: per-mass evaluation, objective J(theta), value and gradient (jitted).

    Compiled code lives in module-level jits keyed by the static part (spec, controller, horizon, windows),
    so a second Problem with equal settings (other masses of the same count, other base gains) compiles
    nothing.

    Args:
      spec: :class:`TuneSpec`.
      masses: load masses, kg.
      base_params: plant parameters (the load mass is overridden per run).
      mission: the reference mission.
      config: :class:`~quadload_jax.rollout.SimConfig` of the tuning horizon.
      base_gains: starting gains (default: Table 2 for ``spec.controller``), theta = 0.
    """

    def __init__(self, spec: TuneSpec, masses, base_params: Params, mission: Mission, config: SimConfig,
                 base_gains=None):
        _check_spec(spec)
        self.spec = spec
        self.dtype = base_params.load_mass.dtype
        self.controller = cached_controller(spec.controller, spec.switching)
        _, table2 = get_controller(spec.controller, dtype=self.dtype)
        self.base_gains = table2 if base_gains is None else base_gains
        self.masses = tuple(float(m) for m in masses)
        self.mission = mission
        self.config = config
        self.params_b = batch_params(base_params, load_mass=jnp.asarray(self.masses, self.dtype))
        self.s0_b = hover_states(self.params_b, mission)
        eps = episodes(mission, config.duration)
        n_log = config.n_steps() // config.log_every
        windows = windows_for(mission, n_log, config.dt, config.log_every, config.duration)
        self.static = _Static(spec, self.controller, config, eps, windows)
        self.names = spec.tuned()
        self.n_theta = len(self.names)

    def _data(self, refs):
        return _strong(_Data(jnp.asarray(refs, self.dtype), self.base_gains, self.params_b, self.s0_b,
                             self.mission), self.dtype)

    def gains(self, theta):
        """Gains at ``theta``."""
        return gains_from_theta(self.spec.controller, self.base_gains, jnp.asarray(theta, self.dtype),
                                self.spec.bound, self.names)

    def references(self, aux=None) -> np.ndarray:
        """Normalisation of each objective: its (hard) robust aggregate at theta = 0, floored.

        ``aux``: the aux output of :meth:`value` at theta = 0, if at hand (saves a rollout).
        """
        if aux is None:
            _, aux = self.value(jnp.zeros(self.n_theta, self.dtype), np.ones(len(self.spec.objectives)))
        sur = aux["sur"]
        refs = []
        for name in self.spec.objectives:
            v = np.asarray(sur[OBJECTIVES[name][0]], dtype=float)
            agg = float(np.mean(v)) if self.spec.robust == "mean" else float(np.max(v))
            refs.append(max(agg, OBJECTIVES[name][2]))
        return np.asarray(refs)

    def value(self, theta, refs):
        """``(J, aux)`` without a gradient; aux has 'J', 'terms', 'sur', 'true' (per mass) and 'status'."""
        return _value_jit(jnp.asarray(theta, self.dtype), self._data(refs), st=self.static)

    def value_and_grad(self, theta, refs, mode: str = "forward"):
        """``(J, grad (n_theta,), aux)`` by forward (``jax.jacfwd``) or reverse mode (``jax.grad``)."""
        theta = jnp.asarray(theta, self.dtype)
        if mode == "forward":
            grad, aux = _fwd_jit(theta, self._data(refs), st=self.static)
        elif mode == "reverse":
            (_, aux), grad = _rev_jit(theta, self._data(refs), st=self.static)
        else:
            raise ValueError(f"gradient mode must be 'forward' or 'reverse', got {mode!r}")
        return aux["J"], grad, aux


def _summary(aux) -> dict:
    true = {k: np.asarray(v, dtype=float) for k, v in aux["true"].items()}
    out = {f"{k}_worst": float(np.max(true[k])) for k in REPORTED}
    out.update({f"{k}_mean": float(np.mean(true[k])) for k in ("t_smax_s", "e_max_m")})
    status = np.asarray(aux["status"])
    out["status_any"] = int(np.bitwise_or.reduce(status))
    out["n_fatal"] = int(np.sum((status & plant.STATUS_FATAL) != 0))
    return out


def format_progress(row: dict, steps: int, objectives) -> str:
    """One progress line: step, objective, its terms and the worst-case true metrics."""
    frac = row["step"] / max(steps, 1)
    bar = "#" * int(round(20 * frac))
    terms = " ".join(f"{o}={row['term_' + o]:.4f}" for o in objectives)
    return (f"[{bar:<20s}] {row['step']:>4d}/{steps} J={row['J']:.5f} ({terms}) | true worst: "
            f"t_smax={row['t_smax_s_worst']:.2f} s e_max={row['e_max_m_worst'] * 1e3:.2f} mm "
            f"t_rel={row['t_settle_rel_s_worst']:.2f} s tilt={max(row['phi_max_deg_worst'], row['theta_max_deg_worst']):.2f} deg"
            f"{' status=' + str(row['status_any']) if row['status_any'] else ''} | {row['time_s']:.1f} s")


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
    horizon: float | None = DEFAULT_HORIZON,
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
) -> TuneResult:
    """Tune ``controller``'s gains by Adam on the robust surrogate objective (module docstring).

    Args:
      masses: tuning load masses, kg.  objectives, weights: objective names (:data:`OBJECTIVES`) and their
        weights (relative to each objective's Table 2 value).  steps: number of Adam updates (steps + 1
        iterates are evaluated).  robust: 'mean' or 'worst' over the masses.  lr: Adam learning rate on
        theta (log-gain units).  seed, init_scale: theta_0 ~ init_scale * N(0, I) from ``seed``.
      horizon: tuning horizon, s (None: the whole mission).  base_params, mission: defaults Table 1 and the
        square mission in the current default float dtype (float64 when x64 is enabled).
      switching: SMC switching during tuning ('sat' or 'tanh').  bound: gains stay within
        [base / bound, base * bound].  clip_norm: global-norm clip of the gradient on theta.
      gradient: 'forward' (jacfwd) or 'reverse'.  schedule: 'cosine' (decay from lr to lr_final_frac * lr
        over the run) or 'constant'.  temps, band_deg: surrogate temperatures and band.
      params: names of the tuned parameters (default :func:`default_params`: PD kp_xy, kd_xy, kp_att,
        kd_att; SMC lam_att, lam_xy; plus the altitude pair when 'e_z' is an objective).
      rho_tilt, rho_sat: penalty weights.  robust_temperature: soft worst case temperature (relative).
      progress: called with one line per step (None: silent).

    Returns:
      :class:`TuneResult`; ``history`` rows have: step, J, term_<objective>, term_tilt_penalty,
      term_saturation_penalty, <metric>_worst for :data:`REPORTED`, t_smax_s_mean, e_max_m_mean, status_any,
      n_fatal, grad_norm, lr, finite, time_s, and one column per parameter (gain / base gain).
    """
    t_start = time.perf_counter()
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
    if gradient not in ("forward", "reverse"):
        raise ValueError(f"gradient must be 'forward' or 'reverse', got {gradient!r}")
    masses = tuple(float(m) for m in masses)
    if not masses or not all(math.isfinite(m) and m > 0 for m in masses):
        raise ValueError(f"masses must be positive and finite, got {masses}")
    dtype = jnp.zeros(()).dtype
    if base_params is None:
        base_params = make_params(masses[0], dtype=dtype)
    if mission is None:
        mission = square_mission(dtype=base_params.load_mass.dtype)
    full = mission_duration(mission)
    horizon = full if horizon is None else float(horizon)
    if not (horizon > 0):
        raise ValueError(f"horizon must be > 0 s, got {horizon}")
    config = SimConfig(dt=dt, duration=min(horizon, full), log_every=log_every)
    spec = TuneSpec(controller=controller, objectives=tuple(objectives),
                    weights=tuple(float(w) for w in weights), robust=robust,
                    robust_temperature=float(robust_temperature), bound=float(bound),
                    rho_tilt=float(rho_tilt), rho_sat=float(rho_sat), band_deg=float(band_deg),
                    temps=temps, switching=switching, params=tuple(params or ()))
    prob = Problem(spec, masses, base_params, mission, config, base_gains)
    refs = prob.references()  # compiles the value function once; the last iterate reuses it

    n = prob.n_theta
    theta = np.zeros(n)
    if init_scale > 0:
        theta = init_scale * np.asarray(jax.random.normal(jax.random.PRNGKey(seed), (n,)), dtype=float)
    theta = jnp.asarray(theta, prob.dtype)
    opt = optax.chain(optax.clip_by_global_norm(clip_norm), optax.inject_hyperparams(optax.adam)(learning_rate=lr))
    opt_state = opt.init(theta)
    if schedule == "cosine":  # to lr_final_frac * lr at the last step
        sched = optax.cosine_decay_schedule(lr, max(steps, 1), alpha=lr_final_frac)
    else:
        sched = optax.constant_schedule(lr)
    lr_scale = 1.0  # halved after every non-finite step
    names = prob.names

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
        if step == 0:
            compile_s = time.perf_counter() - t0
        row = {"step": step, "J": J}
        row.update({f"term_{k}": float(v) for k, v in aux["terms"].items()})
        row.update(_summary(aux))
        row["grad_norm"] = float(np.linalg.norm(grad_np)) if finite else math.nan
        cur_lr = float(sched(step)) * lr_scale
        row["lr"] = cur_lr
        row["finite"] = int(finite)
        row.update({f"x_{k}": v for k, v in multipliers(controller, theta, bound, names).items()})
        row["time_s"] = time.perf_counter() - t_start
        history.append(row)
        if progress is not None:
            progress(format_progress(row, steps, spec.objectives))
        if finite and J < best[0]:
            best = (J, step, theta)
        if step == steps:
            break
        if not finite:
            theta = best[2]
            lr_scale *= 0.5
            continue
        opt_state[1].hyperparams["learning_rate"] = jnp.asarray(cur_lr, prob.dtype)
        updates, opt_state = opt.update(grad, opt_state, theta)
        theta = optax.apply_updates(theta, updates)

    _, best_step, theta_best = best
    return TuneResult(
        controller=controller,
        gains=prob.gains(theta_best),
        final_gains=prob.gains(theta),
        base_gains=prob.base_gains,
        theta=np.asarray(theta_best, dtype=float),
        best_step=best_step,
        history=history,
        refs={o: float(r) for o, r in zip(spec.objectives, refs)},
        spec=spec,
        masses=masses,
        horizon=config.duration,
        wall_s=time.perf_counter() - t_start,
        compile_s=compile_s,
        params=names,
    )


# ------------------------------------------------------------------------------------------------------
# Evaluation with the true metrics
# ------------------------------------------------------------------------------------------------------


def evaluate_gains(controller: str, gains, masses, base_params: Params, mission: Mission,
                   config: SimConfig | None = None, switching: str = "sat", band_deg: float = 0.2) -> dict:
    """True metrics of ``gains`` per mass on ``config`` (default: the whole mission at 1 ms, 10 ms logs).

    Returns:
      dict metric -> (B,) numpy array (keys ``METRIC_NAMES``) plus 'status' (B,) int.
    """
    if config is None:
        config = SimConfig(duration=mission_duration(mission))
    ctrl = cached_controller(controller, switching)
    res = sweep_load_masses(masses, ctrl, gains, base_params, mission, config, keep_log=False, band_deg=band_deg)
    out = {k: np.asarray(res.metrics[k], dtype=float) for k in METRIC_NAMES}
    out["status"] = np.asarray(res.status, dtype=np.int64)
    return out


#: Columns of ``before_after.csv`` (besides controller, switching, load_mass_kg).
BEFORE_AFTER_METRICS = ("t_smax_s", "e_max_m", "t_settle_rel_s", "t_settle_exit_s", "e_max_z_m", "phi_max_deg",
                        "theta_max_deg", "swing_max_deg")


def before_after_rows(controller: str, base_gains, tuned_gains, masses, base_params, mission, config=None,
                      switchings=None, band_deg: float = 0.2) -> list:
    """Rows (dicts) of true metrics per mass and deployment: ``<metric>_table2``, ``<metric>_tuned``, status.

    ``switchings``: SMC deployments to judge (default ('sat', 'sign')); ignored for PD.
    """
    if switchings is None:
        switchings = ("sat", "sign") if controller == "smc" else ("-",)
    if controller != "smc":
        switchings = ("-",)
    rows = []
    for sw in switchings:
        kw = {"switching": sw} if controller == "smc" else {}
        before = evaluate_gains(controller, base_gains, masses, base_params, mission, config, band_deg=band_deg, **kw)
        after = evaluate_gains(controller, tuned_gains, masses, base_params, mission, config, band_deg=band_deg, **kw)
        for i, m in enumerate(masses):
            row = {"controller": controller, "switching": sw, "load_mass_kg": float(m)}
            for k in BEFORE_AFTER_METRICS:
                row[f"{k}_table2"] = float(before[k][i])
                row[f"{k}_tuned"] = float(after[k][i])
            row["status_table2"] = int(before["status"][i])
            row["status_tuned"] = int(after["status"][i])
            rows.append(row)
    return rows


def flyable(row) -> bool:
    """True where the Table 2 gains fly this mass without rotor saturation or a fatal status (the tuned
    gains are judged on every mass the Table 2 gains can fly, whatever the tuned gains do there)."""
    return not (row["status_table2"] & (plant.STATUS_SATURATED | plant.STATUS_FATAL))


def summarize_rows(rows, only_flyable: bool = True) -> list:
    """Per deployment (switching): worst and mean over the masses of each metric, Table 2 vs tuned, with
    the relative change (tuned / table2 - 1), over the masses :func:`flyable` by the Table 2 gains
    (``only_flyable``) or over all.  Also counts (``agg='count'``): masses used, runs of the tuned gains
    with a saturated or fatal status among them.  Returns a list of dicts."""
    out = []
    for sw in dict.fromkeys(r["switching"] for r in rows):
        every = [r for r in rows if r["switching"] == sw]
        sel = [r for r in every if flyable(r)] if only_flyable else every
        ctrl = every[0]["controller"]
        if not sel:
            continue
        for k in BEFORE_AFTER_METRICS:
            for agg_name, agg in (("worst", np.max), ("mean", np.mean)):
                b = float(agg([r[f"{k}_table2"] for r in sel]))
                a = float(agg([r[f"{k}_tuned"] for r in sel]))
                out.append({"controller": ctrl, "switching": sw, "metric": k, "agg": agg_name,
                            "table2": b, "tuned": a, "change": (a / b - 1.0) if b != 0 else math.nan})
        bad = plant.STATUS_SATURATED | plant.STATUS_FATAL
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


def print_summary(rows, title: str, file=sys.stdout) -> None:
    """Before/after table (worst and mean over the masses the Table 2 gains fly) of the true metrics."""
    summ = summarize_rows(rows)
    print(f"\n{title}", file=file)
    for sw in dict.fromkeys(r["switching"] for r in summ):
        part = [s for s in summ if s["switching"] == sw]
        label = f"deployed with switching '{sw}'" if sw != "-" else ""
        cnt = {s["metric"]: s for s in part if s["agg"] in ("count", "list")}
        print(f"  {part[0]['controller']} {label}".rstrip() + f": {int(cnt['n_masses']['table2'])} masses", file=file)
        if cnt["n_excluded"]["table2"]:
            print(f"    excluded (Table 2 gains saturate or fail there): {cnt['excluded_masses_kg']['table2']} kg",
                  file=file)
        print(f"    {'metric':<18s} {'agg':<6s} {'Table 2':>12s} {'tuned':>12s} {'change':>9s}", file=file)
        for s in part:
            if s["agg"] in ("count", "list"):
                continue
            k = s["metric"]
            f = 1e3 if k.endswith("_m") else 1.0
            unit = "mm" if k.endswith("_m") else ("s" if k.endswith("_s") else "deg")
            name = k[:-2] + "_mm" if k.endswith("_m") else k
            print(f"    {name:<18s} {s['agg']:<6s} {s['table2'] * f:>9.3f} {unit:<2s} {s['tuned'] * f:>9.3f} {unit:<2s}"
                  f" {s['change'] * 100:>+8.1f}%", file=file)
        sat = cnt["n_saturated_or_fatal"]
        print(f"    runs saturated or failed among them: Table 2 {int(sat['table2'])}, tuned {int(sat['tuned'])}",
              file=file)


def write_csv(path, rows, columns=None) -> None:
    """Write dict rows to ``path`` (atomic replace)."""
    if not rows:
        return
    columns = list(columns or rows[0].keys())
    path = os.path.abspath(path)
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in columns})
    os.replace(tmp, path)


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
        "tuning_switching": res.spec.switching if res.controller == "smc" else None,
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
    meta.update(extra or {})
    return meta


# ------------------------------------------------------------------------------------------------------
# CLI: quadload tune
# ------------------------------------------------------------------------------------------------------


def add_tune_parser(subparsers):
    """Add the ``tune`` sub-command to ``subparsers`` (an ``argparse`` subparsers object)."""
    from ._legacy_cli import _finite_float

    p = subparsers.add_parser("tune", help="tune PD or SMC gains by gradient descent through the mission")
    p.add_argument("--controller", default="pd", help="pd or smc")
    p.add_argument("--masses", default="paper",
                   help="tuning load masses: 'paper' (0.005, 0.05, ..., 0.5), a comma list, or start:stop:count")
    p.add_argument("--objective", default="t_smax,e_max",
                   help=f"comma list of {', '.join(OBJECTIVES)} (t_smax,e_max)")
    p.add_argument("--weights", default=None, help="comma list, one per objective (default all 1)")
    p.add_argument("--steps", type=int, default=200, help="Adam steps (200)")
    p.add_argument("--out", required=True, help="output directory (gains.json, history.csv, before_after.csv)")
    p.add_argument("--robust", choices=("mean", "worst"), default="worst",
                   help="aggregate over the masses: mean or (soft) worst case (worst)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the initial perturbation (0)")
    p.add_argument("--init-scale", type=_finite_float("--init-scale"), default=0.0,
                   help="std of the initial log-gain perturbation (0: start at Table 2)")
    p.add_argument("--lr", type=_finite_float("--lr"), default=0.05, help="Adam learning rate, log-gain units (0.05)")
    p.add_argument("--clip", type=_finite_float("--clip"), default=1.0, help="gradient global-norm clip (1.0)")
    p.add_argument("--bound", type=_finite_float("--bound"), default=10.0,
                   help="gains stay within Table 2 / bound .. Table 2 * bound (10)")
    p.add_argument("--horizon", type=_finite_float("--horizon"), default=DEFAULT_HORIZON,
                   help=f"tuning horizon, s ({DEFAULT_HORIZON}: two edges; 0 = whole mission)")
    p.add_argument("--params", default=None,
                   help="comma list of the tuned parameters (default: all but the altitude loop's unless the "
                        "objectives include e_z); pd: " + ",".join(parameter_names("pd")) + "; smc: "
                        + ",".join(parameter_names("smc")))
    p.add_argument("--gradient", choices=("forward", "reverse"), default="forward", help="AD mode (forward)")
    p.add_argument("--switching", choices=("sat", "tanh"), default="sat", help="SMC switching while tuning (sat)")
    p.add_argument("--rho-tilt", type=_finite_float("--rho-tilt"), default=1e3, help="tilt penalty weight")
    p.add_argument("--rho-sat", type=_finite_float("--rho-sat"), default=1e4, help="saturation penalty weight")
    p.add_argument("--band-deg", type=_finite_float("--band-deg"), default=0.2, help="t_smax band, deg (0.2)")
    p.add_argument("--cable-length", type=_finite_float("--cable-length"), default=0.5, help="L, m (0.5)")
    p.add_argument("--max-thrust", type=_finite_float("--max-thrust"), default=None,
                   help="maximum total thrust, N (default (m_q + M_max) g = 15.70 N)")
    p.add_argument("--no-thrust-limit", action="store_true", help="rotors without a speed limit")
    p.add_argument("--edge-length", type=_finite_float("--edge-length"), default=1.0, help="square edge, m (1.0)")
    p.add_argument("--quiet", action="store_true", help="no per-step progress lines")
    return p


def parse_masses(text: str) -> list:
    """``'paper'`` (the 11 paper masses), a comma list, or ``start:stop:count`` -> list of kg (CLIError if bad)."""
    from ._legacy_cli import CLIError
    from .grid import GridError, parse_values

    try:
        return list(parse_values(text, "--masses", paper=PAPER_MASSES))
    except GridError as e:
        raise CLIError(str(e)) from None


def _check_out_dir(path: str) -> str:
    from ._legacy_cli import check_output_dir

    return check_output_dir(path, "--out")


def _split(text: str, what: str) -> list:
    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items:
        from ._legacy_cli import CLIError

        raise CLIError(f"{what} is empty")
    return items


def cmd_tune(args) -> int:
    """Run ``quadload tune`` (``args`` from :func:`add_tune_parser`); bad input raises ``cli.CLIError``."""
    from ._legacy_cli import CLIError, _common_setup
    from .gains_io import save_gains

    if args.controller not in PARAMETERS:
        raise CLIError(f"--controller must be one of {', '.join(PARAMETERS)} for tuning, got {args.controller!r}")
    objectives = _split(args.objective, "--objective")
    for o in objectives:
        if o not in OBJECTIVES:
            raise CLIError(f"unknown objective {o!r} in --objective; choose from {', '.join(OBJECTIVES)}")
    if len(set(objectives)) != len(objectives):
        raise CLIError(f"--objective repeats a name: {args.objective}")
    if args.weights is None:
        weights = [1.0] * len(objectives)
    else:
        try:
            weights = [float(w) for w in _split(args.weights, "--weights")]
        except ValueError:
            raise CLIError(f"--weights must be numbers, got {args.weights!r}") from None
    if len(weights) != len(objectives):
        raise CLIError(f"--weights has {len(weights)} value(s) for {len(objectives)} objective(s)")
    if not all(math.isfinite(w) and w >= 0 for w in weights) or not any(w > 0 for w in weights):
        raise CLIError(f"--weights must be finite, >= 0 and not all 0, got {args.weights}")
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
    if args.horizon < 0:
        raise CLIError(f"--horizon must be >= 0 s, got {args.horizon}")
    if args.rho_tilt < 0 or args.rho_sat < 0:
        raise CLIError("--rho-tilt and --rho-sat must be >= 0")
    params_sel = None
    if args.params is not None:
        params_sel = _split(args.params, "--params")
        known = parameter_names(args.controller)
        bad = [n for n in params_sel if n not in known]
        if bad:
            raise CLIError(f"unknown {args.controller} parameter(s) {', '.join(bad)} in --params; choose from "
                           f"{', '.join(known)}")
        if len(set(params_sel)) != len(params_sel):
            raise CLIError(f"--params repeats a name: {args.params}")
    masses = parse_masses(args.masses)
    out = _check_out_dir(args.out)

    # The plant checks of the other commands (always float64: gradients through 75 000 steps).
    setup_args = argparse.Namespace(x64=True, dt=1e-3, cable_length=args.cable_length,
                                    no_thrust_limit=args.no_thrust_limit, max_thrust=args.max_thrust,
                                    edge_length=args.edge_length, band_deg=args.band_deg, duration=None)
    params, mission, duration, dtype = _common_setup(setup_args, masses)
    horizon = None if args.horizon == 0 else min(args.horizon, duration)
    if horizon is not None and horizon < 0.01:
        raise CLIError(f"--horizon {args.horizon} s is shorter than one log interval")

    progress = None if args.quiet else (lambda line: print(line, flush=True))
    try:
        res = tune(controller=args.controller, masses=masses, objectives=objectives, weights=weights,
                   steps=args.steps, robust=args.robust, lr=args.lr, seed=args.seed, init_scale=args.init_scale,
                   horizon=horizon, base_params=params, mission=mission, switching=args.switching,
                   bound=args.bound, clip_norm=args.clip, gradient=args.gradient, band_deg=args.band_deg,
                   rho_tilt=args.rho_tilt, rho_sat=args.rho_sat, params=params_sel, progress=progress)
    except ValueError as e:
        raise CLIError(str(e)) from None

    os.makedirs(out, exist_ok=True)
    rows = before_after_rows(args.controller, res.base_gains, res.gains, masses, params, mission,
                             band_deg=args.band_deg)
    save_gains(os.path.join(out, "gains.json"), args.controller, res.gains,
               meta=result_meta(res, {"seed": args.seed, "lr": args.lr, "gradient": args.gradient}))
    write_csv(os.path.join(out, "history.csv"), res.history)
    write_csv(os.path.join(out, "before_after.csv"), rows)
    print(f"\ntuned {args.controller} in {res.wall_s:.1f} s ({len(res.history) - 1} steps, first step with "
          f"compilation {res.compile_s:.1f} s); best iterate: step {res.best_step}, "
          f"J {res.history[0]['J']:.4f} -> {res.history[res.best_step]['J']:.4f}")
    print("gain multipliers (tuned / Table 2): " + ", ".join(
        f"{k}={v:.3g}" for k, v in multipliers(args.controller, res.theta, args.bound, res.params).items()))
    print_summary(rows, f"True metrics on the full mission ({duration:g} s) over the tuning masses, "
                        f"Table 2 vs tuned")
    print(f"\nwrote {os.path.join(out, 'gains.json')}, history.csv, before_after.csv")
    return 0


def _standalone_main(argv=None) -> int:
    """``python -m quadload_jax.tune ...`` (the same as ``quadload tune ...`` once the CLI wires it)."""
    from ._legacy_cli import CLIError, _Parser

    parser = _Parser(prog="quadload")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)
    add_tune_parser(sub)
    try:
        args = parser.parse_args(["tune"] + list(sys.argv[1:] if argv is None else argv))
        return cmd_tune(args)
    except CLIError as e:
        print(f"quadload: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(_standalone_main())
