"""Gradient-free baselines over the tuner's coordinates: best single factor, random search, compass (coordinate)
search and CMA-ES, each judged by the true metric and counted in closed-loop evaluations.

The coordinates are the tuner's (:func:`~quadload_jax.tune.parametrisation.gains_from_theta`: theta in log-gain
units, the gains kept within [base / bound, base * bound]).  One *evaluation* is one candidate's closed loop over
the whole training batch of load masses; :class:`CandidateEvaluator` flies a chunk of candidates in one jitted,
vmapped call (candidates x masses members) and returns each candidate's worst-case 3-D RMS tracking error over
the masses (``inf`` where a run is fatal or non-finite).  A gradient step of the tuner in n directions (forward
mode) costs n + 1 evaluations.

Every search returns a :class:`Trace`: after each chunk, the evaluations so far, the wall time so far (the
first call's compilation excluded and reported apart), the best objective so far and its theta -- so a method
is compared with another at an equal number of evaluations or at an equal wall time.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model.params import Params
from ..model.plant import STATUS_FATAL
from ..simulation.batch import batch_params, batched_rollout, hover_states
from ..simulation.metrics import episodes as mission_episodes
from ..simulation.records import Output, SimConfig
from .parametrisation import gains_from_theta
from .problem import cached_controller


class Trace(NamedTuple):
    """A search's progress, one entry per evaluated chunk: ``evals`` (int, cumulative), ``wall_s`` (s,
    cumulative, compilation excluded), ``best`` (the best worst-case RMS so far, m) and ``theta`` (its
    coordinates, (n,)); ``compile_s``: the first call's compilation, s."""

    evals: list
    wall_s: list
    best: list
    theta: list
    compile_s: float

    def at_evals(self, budget: int):
        """``(theta, best)`` of the last entry within ``budget`` evaluations (the start if none)."""
        i = max([k for k, e in enumerate(self.evals) if e <= budget], default=0)
        return self.theta[i], self.best[i]

    def at_wall(self, seconds: float):
        """``(theta, best, evals)`` of the last entry within ``seconds`` of wall time (the start if none)."""
        i = max([k for k, w in enumerate(self.wall_s) if w <= seconds], default=0)
        return self.theta[i], self.best[i], self.evals[i]


class CandidateEvaluator:
    """Worst-case RMS error over ``masses`` of a batch of candidate thetas, ``chunk`` candidates per call.

    Args:
      controller: registered name (an SMC flies its ``switching`` law, as the tuner does).  base_gains: theta
        = 0.  names: the coordinates (:func:`~quadload_jax.tune.parametrisation.coordinate_names` order or a
        set's).  masses: training load masses, kg.  base_params: the plant (its load mass replaced per
        member).  mission, config: what every run flies (``config.duration`` the whole mission).  bound: the
        tuner's gain bound (``base_gains`` may be replaced between searches: the attribute, the same
        program).  chunk: candidates per call (a shorter chunk is padded with its first candidate;
        the padding is not counted).
    """

    def __init__(self, controller: str, base_gains, names, masses, base_params: Params, mission, config: SimConfig,
                 bound: float, chunk: int, switching: str = "sat"):
        self.names, self.chunk, self.n_masses, self.bound = tuple(names), int(chunk), len(masses), float(bound)
        ctrl = cached_controller(controller, switching)
        dtype = base_params.load_mass.dtype
        masses_b = jnp.asarray(np.tile(np.asarray(masses, float), self.chunk), dtype)
        params_b = batch_params(base_params, share=True, load_mass=masses_b)
        s0 = hover_states(params_b, mission)
        episodes = mission_episodes(mission, config.duration)
        n_m = self.n_masses

        def worst(thetas, base):
            gains = jax.vmap(lambda th: gains_from_theta(controller, base, th, bound, self.names))(thetas)
            gains = jax.tree_util.tree_map(lambda g: jnp.repeat(g, n_m, axis=0), gains)
            res = batched_rollout(params_b, gains, mission, s0, ctrl, config, output=Output(episodes, False),
                                  batched=("gains",))
            rms = jnp.hypot(res.metrics["rms_xy_m"], res.metrics["rms_z_m"]).reshape(-1, n_m)
            bad = ((res.status & STATUS_FATAL) != 0).reshape(-1, n_m) | ~jnp.isfinite(rms)
            return jnp.max(jnp.where(bad, jnp.inf, rms), axis=1)

        self._worst = jax.jit(worst)
        self._dtype = dtype
        self.base_gains = base_gains
        self.evals, self.wall_s, self.compile_s = 0, 0.0, None

    def __call__(self, thetas) -> np.ndarray:
        """Worst-case RMS (m) of each row of ``thetas`` ((c, n), c <= chunk), inf where a run fails."""
        th = np.atleast_2d(np.asarray(thetas, float))
        c = th.shape[0]
        if not 1 <= c <= self.chunk:
            raise ValueError(f"give 1..{self.chunk} candidates per call, got {c}")
        padded = np.concatenate([th, np.repeat(th[:1], self.chunk - c, axis=0)])
        t0 = time.perf_counter()
        out = np.asarray(jax.block_until_ready(self._worst(jnp.asarray(padded, self._dtype), self.base_gains)),
                         float)[:c]
        dt = time.perf_counter() - t0
        if self.compile_s is None:
            self.compile_s = dt  # the first call compiles: reported apart, not counted as search time
        else:
            self.wall_s += dt
        self.evals += c
        return out


class _Recorder:
    """Best-so-far bookkeeping of one search over an evaluator."""

    def __init__(self, evaluate: CandidateEvaluator, theta0, f0: float):
        self.ev = evaluate
        self.e0, self.w0 = evaluate.evals, evaluate.wall_s
        self.best, self.theta = float(f0), np.asarray(theta0, float)
        self.rows = ([0], [0.0], [self.best], [self.theta.copy()])

    def run(self, thetas) -> np.ndarray:
        f = self.ev(thetas)
        k = int(np.argmin(f))
        if f[k] < self.best:
            self.best, self.theta = float(f[k]), np.asarray(thetas[k], float).copy()
        for col, v in zip(self.rows, (self.ev.evals - self.e0, self.ev.wall_s - self.w0, self.best,
                                      self.theta.copy())):
            col.append(v)
        return f

    def spent(self) -> int:
        return self.ev.evals - self.e0

    def trace(self) -> Trace:
        return Trace(*[list(c) for c in self.rows], compile_s=float(self.ev.compile_s or 0.0))


def single_factor(evaluate: CandidateEvaluator, mask, factors) -> tuple:
    """Best single factor on the coordinates where ``mask`` is True (the others at theta = 0): every factor of
    ``factors`` evaluated, ``(best factor, its theta, Trace)``.  The theta of factor c is log c on the masked
    coordinates (the bounded map keeps c within the bound)."""
    mask = np.asarray(mask, float)
    n = mask.size
    thetas = np.array([theta_of_factor(c, evaluate.bound) * mask for c in factors])
    rec = _Recorder(evaluate, np.zeros(n), np.inf)
    best_f, best_i = np.inf, 0
    for i in range(0, len(thetas), evaluate.chunk):
        f = rec.run(thetas[i:i + evaluate.chunk])
        j = int(np.argmin(f))
        if f[j] < best_f:
            best_f, best_i = f[j], i + j
    return float(factors[best_i]), thetas[best_i], rec.trace()


def theta_of_factor(factor: float, bound: float) -> float:
    """The theta whose bounded multiplier ``exp(B tanh(theta / B))``, ``B = log bound``, is ``factor`` (kept just
    inside the bound)."""
    b = math.log(bound)
    return b * math.atanh(max(-0.999999, min(0.999999, math.log(factor) / b)))


def random_search(evaluate: CandidateEvaluator, theta0, f0: float, budget: int, radius: float, seed: int) -> Trace:
    """Candidates theta0 + U(-log radius, log radius) per coordinate (log-uniform multipliers within x/÷ radius of
    the start), ``budget`` of them in chunks; the start's value ``f0`` is the best to beat."""
    rng = np.random.default_rng(seed)
    rec = _Recorder(evaluate, theta0, f0)
    r = math.log(radius)
    while rec.spent() < budget:
        c = min(evaluate.chunk, budget - rec.spent())
        rec.run(np.asarray(theta0)[None, :] + rng.uniform(-r, r, (c, len(theta0))))
    return rec.trace()


def compass_search(evaluate: CandidateEvaluator, theta0, f0: float, budget: int, step: float = math.log(2.0),
                   shrink: float = 0.5, min_step: float = 1e-3) -> Trace:
    """Coordinate (compass) search: from the best point, every coordinate moved by +-``step`` (2 n candidates,
    one chunk); the best improving move is taken, else the step shrinks by ``shrink``; until ``budget``
    evaluations or the step falls below ``min_step``."""
    rec = _Recorder(evaluate, theta0, f0)
    n = len(theta0)
    moves = np.concatenate([np.eye(n), -np.eye(n)])
    while rec.spent() + 2 * n <= budget and step >= min_step:
        before = rec.best
        rec.run(rec.theta[None, :] + step * moves)
        if not rec.best < before:
            step *= shrink
    return rec.trace()


def cma_search(evaluate: CandidateEvaluator, theta0, f0: float, budget: int, sigma0: float, seed: int,
               popsize: int | None = None) -> Trace:
    """CMA-ES (the ``cma`` package, Hansen's reference implementation) from ``theta0`` with step ``sigma0``
    (log-gain units), ``popsize`` candidates per generation (default the chunk), every generation one chunk,
    until ``budget`` evaluations.  A failed candidate (inf) gets a large finite value (CMA needs numbers)."""
    import cma  # optional: ``pip install cma`` (in the dev extra)

    pop = int(popsize or evaluate.chunk)
    es = cma.CMAEvolutionStrategy(np.asarray(theta0, float), float(sigma0),
                                  {"popsize": pop, "seed": int(seed) + 1, "verbose": -9})
    rec = _Recorder(evaluate, theta0, f0)
    while rec.spent() + pop <= budget:
        xs = es.ask()
        f = rec.run(np.asarray(xs))
        finite = f[np.isfinite(f)]
        cap = 10.0 * (float(np.max(finite)) if finite.size else 1.0)
        es.tell(xs, [float(v) if np.isfinite(v) else cap for v in f])
    return rec.trace()
