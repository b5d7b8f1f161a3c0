"""Identification through the gradients (docs/flight.md, "The fit").

The loss is the mean, over the training windows of one length (10 s by default), of the mean squared 3-D
distance between the predicted and the measured load marker at the window's scored ticks.  It is minimised
over the parameters named in ``names`` (the attachment offset, the cable length, the load's quadratic and
linear drag, and one time scale per flight) by optax's Adam on ``jax.value_and_grad`` of the batched
rollout: every window of every training flight in one ``vmap``.  The unknowns are scaled
(:data:`SCALES`: a unit step of the optimiser's variable moves each parameter by about its uncertainty).
:func:`least_squares_fit` minimises the same loss with :func:`scipy.optimize.least_squares` (a Jacobian of
central finite differences, no gradients of ours) as a check.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from .evaluate import Batch
from .rollout import FlightParams, batch_prediction
from .windows import Windows

#: What a unit of the optimiser's variable is worth, per parameter (m, m, kg/m, N s/m, 1).
SCALES = {"offset": 0.05, "cable_length": 0.05, "drag_quadratic": 0.02, "drag_linear": 0.05, "wake": 0.3,
          "hover_speed": 0.05, "time_scale": 0.01}
#: Lower bounds of parameters (the optimiser's variable is projected back onto them after every step).
LOWER = {"drag_quadratic": 0.0, "drag_linear": 0.0, "hover_speed": 0.05}
#: The parameters fitted by default (time_scale: one per flight).
FIT_NAMES = ("offset", "cable_length", "drag_quadratic", "drag_linear", "wake", "hover_speed", "time_scale")
STEPS = 150
LEARNING_RATE = 0.2
FIT_LENGTH = 10.0  #: s


class Problem(NamedTuple):
    """A fit's data, as JAX arrays: the :class:`~quadload_jax.flight.evaluate.Batch` of its windows, their
    flights (W,) int, measured load (W, n, 3) and scored ticks (W, n) float (1 or 0)."""

    batch: Batch
    flight: jnp.ndarray
    measured: jnp.ndarray
    weight: jnp.ndarray


def make_problem(windows: Windows, batch: Batch, length: float = FIT_LENGTH, dtype=None):
    """``(problem, n_ticks)``: the windows that fit ``length`` s, scored over their first ``length`` s."""
    li = windows.lengths.index(float(length))
    keep = np.where(windows.fits[:, li])[0]
    n = windows.ticks[li]
    w = windows.subset(keep)
    sub = Batch(batch.grid, batch.start[keep], batch.stop[keep], batch.load0[keep])
    weight = w.scored[:, :n].astype(float)
    return Problem(sub, jnp.asarray(w.flight), jnp.asarray(w.measured[:, :n], dtype), jnp.asarray(weight, dtype)), n


def unpack(theta: dict, start: FlightParams, n_flights: int):
    """``(FlightParams, per-flight time scales (F,))`` of the optimiser's variables ``theta`` (a dict over
    the fitted names; the others kept at ``start``)."""
    values = {}
    for name in FlightParams._fields:
        base = getattr(start, name)
        if name == "time_scale":
            base = jnp.broadcast_to(base, (n_flights,))
        values[name] = base + SCALES[name] * theta[name] if name in theta else base
    scales = values.pop("time_scale")
    return FlightParams(**values, time_scale=jnp.mean(scales)), scales


def initial_theta(names, start: FlightParams, n_flights: int) -> dict:
    """Zeros for every fitted name (``time_scale``: one per flight)."""
    shape = lambda n: (n_flights,) if n == "time_scale" else jnp.shape(getattr(start, n))  # noqa: E731
    return {n: jnp.zeros(shape(n), jnp.asarray(start.cable_length).dtype) for n in names}


def project(theta: dict, start: FlightParams) -> dict:
    """``theta`` with the bounded parameters (:data:`LOWER`) moved back onto their bounds where they crossed."""
    return {n: (jnp.maximum(v, (LOWER[n] - getattr(start, n)) / SCALES[n]) if n in LOWER else v)
            for n, v in theta.items()}


def residuals(theta: dict, rig, start: FlightParams, problem: Problem, n_flights: int, n_ticks: int,
              substeps: int, rate: float):
    """The weighted residuals (W, n, 3) m whose sum of squares is the loss (module docstring)."""
    fp, scales = unpack(theta, start, n_flights)
    b = problem.batch
    pos, _ = batch_prediction(rig, fp, b.grid, b.start, b.stop, scales[problem.flight], b.load0, n_ticks=n_ticks,
                              substeps=substeps, rate=rate)
    per = jnp.sqrt(problem.weight / jnp.maximum(jnp.sum(problem.weight, axis=1, keepdims=True), 1.0)
                   / problem.weight.shape[0])
    return (pos - problem.measured) * per[..., None]


def loss(theta: dict, rig, start: FlightParams, problem: Problem, n_flights: int, n_ticks: int, substeps: int,
         rate: float):
    """The fit's loss, m^2 (module docstring)."""
    return jnp.sum(residuals(theta, rig, start, problem, n_flights, n_ticks, substeps, rate) ** 2)


@functools.partial(jax.jit, static_argnames=("n_flights", "n_ticks", "substeps", "rate", "steps", "lr"))
def adam_fit(theta0, rig, start, problem, *, n_flights: int, n_ticks: int, substeps: int, rate: float,
             steps: int, lr: float):
    """``steps`` Adam steps on :func:`loss` (one compiled program; the learning rate ``lr`` decays on a cosine
    to 5 % of it): ``(theta, losses before each step (steps,), the final loss)``."""
    import optax  # (imported where used: every command imports this module)

    opt = optax.adam(optax.cosine_decay_schedule(lr, steps, alpha=0.05))
    value_grad = jax.value_and_grad(loss)

    def step(carry, _):
        theta, state = carry
        value, grad = value_grad(theta, rig, start, problem, n_flights, n_ticks, substeps, rate)
        updates, state = opt.update(grad, state, theta)
        return (project(optax.apply_updates(theta, updates), start), state), value

    (theta, _), losses = jax.lax.scan(step, (theta0, opt.init(theta0)), None, length=steps)
    return theta, losses, loss(theta, rig, start, problem, n_flights, n_ticks, substeps, rate)


class FitResult(NamedTuple):
    """A fit: ``params`` (time_scale: the flights' mean), ``scales`` (F,) per flight, ``loss`` m^2 at
    ``params`` and ``scales``, ``losses`` the optimiser's history, ``seconds`` its wall time."""

    params: FlightParams
    scales: np.ndarray
    loss: float
    losses: np.ndarray
    seconds: float


def fit(rig, start: FlightParams, problem: Problem, n_flights: int, n_ticks: int, substeps: int, rate: float,
        names=FIT_NAMES, steps: int = STEPS, lr: float = LEARNING_RATE) -> FitResult:
    """Fit ``names`` by Adam (:func:`adam_fit`) from ``start``."""
    t0 = time.perf_counter()
    theta0 = initial_theta(names, start, n_flights)
    theta, losses, final = adam_fit(theta0, rig, start, problem, n_flights=n_flights, n_ticks=n_ticks,
                                    substeps=substeps, rate=rate, steps=steps, lr=lr)
    final = float(final)
    fp, scales = unpack(theta, start, n_flights)
    return FitResult(jax.tree_util.tree_map(np.asarray, fp), np.asarray(scales), final, np.asarray(losses),
                     time.perf_counter() - t0)


#: Step of the central differences of :func:`least_squares_fit`, in the optimiser's scaled units.
FD_STEP = 1e-2


def least_squares_fit(rig, start: FlightParams, problem: Problem, n_flights: int, n_ticks: int, substeps: int,
                      rate: float, names=FIT_NAMES, max_nfev: int = 100):
    """The same loss minimised by :func:`scipy.optimize.least_squares` (trust-region reflective, the bounds of
    :data:`LOWER`), its Jacobian by central differences of step :data:`FD_STEP` (the 2P perturbed
    parameter sets evaluated as one batch; no gradients of ours): ``(FitResult, scipy's result)``."""
    from scipy.optimize import least_squares

    theta0 = initial_theta(names, start, n_flights)
    flat0, unravel = ravel_pytree(theta0)

    def flat_residuals(flat):
        return residuals(unravel(flat), rig, start, problem, n_flights, n_ticks, substeps, rate).ravel()

    eye = FD_STEP * jnp.eye(flat0.size, dtype=flat0.dtype)
    fun = jax.jit(flat_residuals)
    jac = jax.jit(lambda x: (jax.vmap(flat_residuals)(x + eye) - jax.vmap(flat_residuals)(x - eye)).T / (2 * FD_STEP))
    lower = {n: jnp.full(jnp.shape(v), (LOWER[n] - getattr(start, n)) / SCALES[n] if n in LOWER else -jnp.inf)
             for n, v in theta0.items()}
    low = np.asarray(ravel_pytree(lower)[0], float)
    x0 = np.maximum(np.asarray(flat0, float), low + 1e-3)  # strictly inside the bounds (trf stalls on one)
    t0 = time.perf_counter()
    res = least_squares(lambda x: np.asarray(fun(jnp.asarray(x, flat0.dtype)), float), x0,
                        jac=lambda x: np.asarray(jac(jnp.asarray(x, flat0.dtype)), float), method="trf",
                        bounds=(low, np.inf), x_scale="jac", max_nfev=max_nfev)
    theta = unravel(jnp.asarray(res.x, flat0.dtype))
    fp, scales = unpack(theta, start, n_flights)
    value = float(np.sum(res.fun**2))
    return FitResult(jax.tree_util.tree_map(np.asarray, fp), np.asarray(scales), value, np.asarray([value]),
                     time.perf_counter() - t0), res
