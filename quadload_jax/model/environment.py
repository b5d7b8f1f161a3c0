"""The world around the closed loop: sensing noise, wind and external pushes, as one pytree of array
leaves (:class:`Environment`) the rollout takes beside the plant parameters (docs/model.md, 'Disturbances').

Which of these the rollout uses is static (:class:`~quadload_jax.simulation.rollout.PlantModel`); the values here are
array leaves, so a batch of environments (wind speeds, noise scales) is a vmap like a batch of load masses.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import wind as wind_mod
from .dynamics import ExternalScalars, components
from .plant import External
from .sensing import Sensing, perfect


class Push(NamedTuple):
    """A constant external force on vehicle and load while ``start <= t < stop`` (world frame, z up).

    Attributes:
      quad_force: on the vehicle's centre of gravity, N, (3,).  load_force: on the load, N, (3,).
      start, stop: s, () (``stop = inf``: a step that stays).
    """

    quad_force: jnp.ndarray
    load_force: jnp.ndarray
    start: jnp.ndarray
    stop: jnp.ndarray


def make_push(quad_force=(0.0, 0.0, 0.0), load_force=(0.0, 0.0, 0.0), start=0.0, stop=math.inf,
              dtype=None) -> Push:
    """:class:`Push` (ValueError on non-finite forces or ``stop < start``)."""
    qf = np.asarray(quad_force, dtype=float).reshape(3)
    lf = np.asarray(load_force, dtype=float).reshape(3)
    if not (np.all(np.isfinite(qf)) and np.all(np.isfinite(lf))):
        raise ValueError("push forces must be finite")
    if not (math.isfinite(start) and stop >= start):
        raise ValueError(f"push needs a finite start <= stop, got {start}, {stop}")
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return Push(f(qf), f(lf), f(start), f(stop))


def no_push(dtype=None) -> Push:
    """No external force."""
    return make_push(dtype=dtype)


class Environment(NamedTuple):
    """Everything outside the vehicle: ``sensing`` (:class:`~quadload_jax.model.sensing.Sensing`), ``wind``
    (:class:`~quadload_jax.model.wind.Wind`) and ``push`` (:class:`Push`)."""

    sensing: Sensing
    wind: wind_mod.Wind
    push: Push


def make_environment(sensing: Sensing | None = None, wind=None, push: Push | None = None,
                     dtype=None) -> Environment:
    """:class:`Environment`; a part left ``None`` is perfect sensing, calm air, no push."""
    return Environment(
        sensing=perfect(dtype) if sensing is None else sensing,
        wind=wind_mod.calm(dtype) if wind is None else wind,
        push=no_push(dtype) if push is None else push,
    )


def external_scalars(env: Environment, t, gust) -> ExternalScalars:
    """What the air and the experimenter apply at time ``t`` s, on scalars: the wind field at ``t`` plus the
    held turbulence ``gust`` (3 scalars, m/s), and the push while it is on (N)."""
    w = wind_mod.wind_at(env.wind, t)
    on = (t >= env.push.start) & (t < env.push.stop)
    fq = jnp.where(on, env.push.quad_force, 0.0)
    fl = jnp.where(on, env.push.load_force, 0.0)
    return ExternalScalars(tuple(w[j] + gust[j] for j in range(3)), components(fq), components(fl))


def external_at(env: Environment, t, gust_velocity) -> External:
    """The :class:`~quadload_jax.model.plant.External` input at time ``t`` s (:func:`external_scalars` as
    vectors): the wind field at ``t`` plus the turbulence ``gust_velocity`` (3,) m/s (held over the control
    period), and the push if active."""
    e = external_scalars(env, t, components(gust_velocity))
    return External(wind=jnp.stack(e.wind), quad_force=jnp.stack(e.quad_force), load_force=jnp.stack(e.load_force))


def run_environment_and_keys(model, environment, key, dtype):
    """What a rollout of ``model`` (:class:`~quadload_jax.simulation.rollout.PlantModel`) draws from: ``(environment,
    turbulence key, per-instant key)``.  The environment defaults to perfect sensing in calm air where the
    model reads one; the key to ``PRNGKey(0)``, split into the turbulence filter's initial draw and the key the
    control instants fold their step index into."""
    if (model.aero or model.sensing) and environment is None:
        environment = make_environment(dtype=dtype)
    if key is None:
        key = jax.random.PRNGKey(0)
    key_turb0, key_run = jax.random.split(key)
    return environment, key_turb0, key_run
