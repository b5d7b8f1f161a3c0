"""The tuning problem: a static spec, the robust surrogate objective J(theta) over a set of load masses,
and its value and gradient, jitted once per static setting.

    J(theta) = sum_k w_k R_k( f_k(theta, m_i) / ref_k )  +  rho_tilt mean_i P_tilt  +  rho_sat mean_i P_sat

``f_k`` the surrogate (:mod:`quadload_jax.tune.surrogates`) of objective k on the run with load mass m_i;
(the RMS objectives ``e_rms``, ``swing`` and ``effort`` are smooth already: :mod:`.objectives`);
``ref_k`` its robust aggregate at theta = 0, so J = sum w_k at the base gains (up to the soft-max bias) and
the weights are dimensionless; ``R_k`` the aggregate over the masses, 'mean' or 'worst' (a soft maximum at
relative temperature ``robust_temperature``, bias <= T log n).  The penalties keep the constraints: tilt
within 6 deg and no rotor saturation on the commanded thrusts.

The runs are :func:`quadload_jax.simulation.batch.batched_rollout` (the rollout vmapped over the masses), so the
gradient goes through the whole closed loop: forward mode (``jax.jacfwd``) needs no stored trajectory and,
with a handful of parameters, costs less than reverse mode (``jax.value_and_grad``), whose memory grows
linearly with the horizon (measurements in ``docs/autotuning.md``).  The precision is the dtype of the plant
parameters given.

On a plant with noise or turbulence (``config.model``, an ``environment``) every mass member has its own
fixed random key (``keys``), the same at every step: the objective stays a deterministic function of theta,
differentiated through the noisy closed loop as it is.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import numerics
from ..simulation.batch import batch_params, batched_rollout, hover_states
from ..controllers.registry import REGISTRY, controller_family, controller_options, get_controller
from ..simulation.metrics import Episodes, compute_metrics, episodes as mission_episodes
from ..missions.square import Mission
from ..model.params import Params
from ..simulation.records import Conditions
from ..simulation.rollout import SimConfig
from .surrogates import SurrogateWindows, Temperatures, soft_max, surrogate_metrics, windows_for
from .objectives import smooth_objectives
from .parametrisation import default_params, expand_params, gains_from_theta, overlapping, param_sets, parameter_names

#: objective -> (surrogate key, true metric key, floor of the normalisation in the metric's unit).
OBJECTIVES = {
    "t_smax": ("t_smax", "t_smax_s", 0.05),
    "e_max": ("e_max", "e_max_m", 1e-4),
    "t_settle_rel": ("t_settle_rel", "t_settle_rel_s", 0.05),
    "t_settle_exit": ("t_settle_exit", "t_settle_exit_s", 0.05),
    "e_z": ("e_z_max", "e_max_z_m", 1e-3),
    "e_rms": ("e_rms", "e_rms_m", 1e-4),
    "swing": ("swing_rms", "swing_rms_deg", 0.01),
    "effort": ("effort", "effort", 1e-6),
}


#: Gradient modes of :meth:`Problem.value_and_grad`: forward (``jax.jacfwd``), reverse (``jax.grad``) and
#: checkpoint (reverse mode recomputing each log interval: :attr:`~quadload_jax.simulation.rollout.SimConfig.checkpoint`).
GRADIENT_MODES = ("forward", "reverse", "checkpoint")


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
    #: (position std m, attitude std rad) of the plant's sensors, for an estimator's covariances; () = the
    #: estimator's defaults (the paper's plant)
    measurement_noise: tuple = ()
    #: the state sensor's latency, s, for a controller that predicts over it (0: none, or the mocap-imu sensors)
    latency: float = 0.0

    def tuned(self) -> tuple:
        """The tuned parameter names (theta's entries, in order; set names such as 'full' expanded)."""
        if self.params:
            return expand_params(self.controller, self.params)
        return default_params(self.controller, self.objectives)


def check_spec(spec: TuneSpec) -> None:
    """Refuse an inconsistent :class:`TuneSpec` (ValueError naming the bad field)."""
    all_names = parameter_names(spec.controller)
    names = expand_params(spec.controller, spec.params)
    bad = [n for n in names if n not in all_names]
    if bad:
        raise ValueError(f"unknown {spec.controller} parameter(s) {', '.join(bad)}; choose from "
                         f"{', '.join(all_names + tuple(param_sets(spec.controller)))}")
    if len(set(names)) != len(names):
        raise ValueError(f"parameters repeat: {','.join(names)}")
    clash = overlapping(spec.controller, names)
    if clash:
        raise ValueError(f"parameters {clash[0][0]} and {clash[0][1]} scale the same gain; choose one")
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
    if REGISTRY[spec.controller].switching_option and spec.switching == "sign":
        raise ValueError("SMC is tuned with a differentiable switching ('sat' or 'tanh'): sign(S) has zero gradient")
    for name in ("rho_tilt", "rho_sat", "robust_temperature"):
        v = getattr(spec, name)
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v}")


def cached_controller(name: str, switching: str = "sat", measurement_noise: tuple | None = None,
                      latency: float = 0.0):
    """The controller object for ``name`` (with ``switching`` where the family takes it, and an estimator's
    measurement covariances from ``measurement_noise``, (position std m, attitude std rad), as
    ``simulate`` and ``sweep`` build it for a noisy plant), cached: the same object on every call, so that
    compiled code (it is a jit static argument) is reused across problems and evaluations.  ``latency``: the
    state sensor's, s, for a family that predicts over it (``ControllerEntry.latency_option``)."""
    if measurement_noise is not None and not REGISTRY[controller_family(name)].noise_option:
        measurement_noise = None  # one object per controller that has no estimator
    if not REGISTRY[controller_family(name)].latency_option:
        latency = 0.0
    return _controller(name, switching, None if measurement_noise is None else tuple(measurement_noise),
                       float(latency))


@functools.lru_cache(maxsize=None)
def _controller(name: str, switching: str, measurement_noise: tuple | None, latency: float = 0.0):
    ctrl, _ = get_controller(name, **controller_options(name, switching=switching,
                                                        measurement_noise=measurement_noise, latency=latency))
    return ctrl


class _Static(NamedTuple):
    """Everything static about a problem (hashable: the jit cache key, so equal problems share code)."""

    spec: TuneSpec
    controller: object
    config: SimConfig
    episodes: Episodes
    windows: SurrogateWindows
    start: int = 0  #: first log sample the metrics count (after the mission's settle hover)


class _Data(NamedTuple):
    """The array inputs of a problem besides theta (pytree)."""

    refs: object
    base_gains: object
    params_b: Params
    s0_b: object
    mission: Mission
    environment: object = None
    keys: object = None


def _evaluate(gains, data: _Data, st: _Static):
    """Per-mass surrogates (dict of (B,)), true metrics (dict of (B,)) and status (B,) of ``gains``."""
    spec = st.spec
    res = batched_rollout(data.params_b, gains, data.mission, data.s0_b, st.controller, st.config,
                          Conditions(environment=data.environment, key=data.keys),
                          batched=("key",) if data.keys is not None else ())

    def judge(log, p):
        sur = surrogate_metrics(log, st.windows, p, spec.band_deg, spec.temps)
        sur.update(smooth_objectives(log, p, st.start))
        true = compute_metrics(log, st.episodes, p.cable_length, p.gravity, spec.band_deg)
        true["e_rms_m"] = jnp.sqrt(true["rms_xy_m"] ** 2 + true["rms_z_m"] ** 2)
        true["effort"] = sur["effort"]
        return sur, true

    sur, true = jax.vmap(judge)(res.log, data.params_b)
    return sur, true, res.status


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
    sur, true, status = _evaluate(gains, data, st)
    total, terms = objective_from_surrogates(st.spec, sur, data.refs)
    return total, {"J": total, "terms": terms, "sur": sur, "true": true, "status": status}


_value_jit = jax.jit(_loss, static_argnames=("st",))
_fwd_jit = jax.jit(numerics.jacfwd(_loss, has_aux=True), static_argnames=("st",))  # marks kept: numerics.jacfwd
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
    nothing.  The dtype of every array is that of ``base_params``.

    Args:
      spec: :class:`TuneSpec`.
      masses: load masses, kg.
      base_params: plant parameters (the load mass is overridden per run).
      mission: the reference mission.
      config: :class:`~quadload_jax.simulation.rollout.SimConfig` of the tuning horizon (its ``model`` the plant's).
      base_gains: starting gains (default: Table 2 for ``spec.controller``), theta = 0.
      environment: :class:`~quadload_jax.model.environment.Environment` shared by the runs (None: perfect
        sensing, calm air).
      keys: (B, 2) ``jax.random`` keys, one per mass (None: every run ``PRNGKey(0)``).
      overrides: per-member plant parameters ``{name: (B, ...) array}`` (a randomised plant,
        :func:`quadload_jax.tune.robust.member_overrides`; None: every member flies ``base_params``).
    """

    def __init__(self, spec: TuneSpec, masses, base_params: Params, mission: Mission, config: SimConfig,
                 base_gains=None, environment=None, keys=None, overrides=None):
        check_spec(spec)
        self.spec = spec
        self.dtype = base_params.load_mass.dtype
        self.controller = cached_controller(spec.controller, spec.switching, spec.measurement_noise or None,
                                            spec.latency)
        _, table2 = get_controller(spec.controller, dtype=self.dtype)
        self.base_gains = table2 if base_gains is None else base_gains
        self.masses = tuple(float(m) for m in masses)
        self.mission = mission
        self.config = config
        self.environment = environment
        if keys is not None and np.shape(keys)[0] != len(self.masses):
            raise ValueError(f"{np.shape(keys)[0]} keys for {len(self.masses)} masses")
        self.keys = keys
        overrides = dict(overrides or {})
        for name, v in overrides.items():
            if np.shape(v)[0] != len(self.masses):
                raise ValueError(f"override {name}: {np.shape(v)[0]} rows for {len(self.masses)} members")
        self.params_b = batch_params(base_params, load_mass=jnp.asarray(self.masses, self.dtype), **overrides)
        self.s0_b = hover_states(self.params_b, mission)
        episodes = mission_episodes(mission, config.duration)
        n_log = config.n_steps() // config.log_every
        windows = windows_for(mission, n_log, config.dt, config.log_every, config.duration)
        start = int(math.ceil(episodes.start / (config.dt * config.log_every) - 1e-9)) if episodes.start > 0 else 0
        self.static = _Static(spec, self.controller, config, episodes, windows, start)
        self.names = spec.tuned()
        self.n_theta = len(self.names)

    def _data(self, refs):
        return _strong(_Data(jnp.asarray(refs, self.dtype), self.base_gains, self.params_b, self.s0_b,
                             self.mission, self.environment, self.keys), self.dtype)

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
        """``(J, grad (n_theta,), aux)`` by forward (``jax.jacfwd``) or reverse mode (``jax.grad``);
        ``'checkpoint'``: reverse mode recomputing each log interval (:attr:`SimConfig.checkpoint`)."""
        theta = jnp.asarray(theta, self.dtype)
        if mode == "forward":
            grad, aux = _fwd_jit(theta, self._data(refs), st=self.static)
        elif mode in ("reverse", "checkpoint"):
            st = self.static
            if mode == "checkpoint":
                st = st._replace(config=st.config._replace(checkpoint=True))
            (_, aux), grad = _rev_jit(theta, self._data(refs), st=st)
        else:
            raise ValueError(f"gradient mode must be 'forward', 'reverse' or 'checkpoint', got {mode!r}")
        return aux["J"], grad, aux
