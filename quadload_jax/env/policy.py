"""A policy as a controller of the loop: what an agent learned, flown by :func:`~quadload_jax.simulation.rollout.rollout`,
the batches and the sweeps (e.g. :func:`quadload_jax.simulation.batch.sweep_load_masses`), with the same metrics
as the PD, SMC or MPC.

The controller runs every physics step: at the start of each of the environment's control periods (every
``env.periods`` physics steps, from t = 0) it computes the observation the environment would give
(:func:`~quadload_jax.env.inner.observation_vector` of what the sensors give at that instant) and asks the policy
for an action, which it then holds while the environment's inner loop (:func:`~quadload_jax.env.inner.action_inputs`)
turns it into inputs -- the environment's step, inside the loop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..controllers.common import Controller
from ..controllers.laws import ScalarController, scalar_observation
from .inner import action_inputs, observation_vector
from .tasks import inner_gains


def held_controller(env, env_params, choose, name: str = "policy") -> Controller:
    """A :class:`~quadload_jax.controllers.common.Controller` whose gains are ``choose``'s parameters and which
    holds ``choose(gains, obs, k) -> action (4,)`` over the environment's ``k``-th control period (``obs``: the
    observation at its start, (obs_dim,) float32; ``k``: int32).  Its state is ``(held action (4,), physics
    step count int32)``; the scaling and inner-loop gains are ``env_params``' (concrete values, closed over)."""
    inner, mode, load_sensor, every = inner_gains(env_params), env.action, env.load_sensor, env.periods

    def law_apply(gains, params, ctrl_state, obs, ref, dref, dt):
        action, count = ctrl_state

        def fresh():
            chosen = choose(gains, observation_vector(obs, ref, load_sensor), count // every)
            return jnp.clip(jnp.asarray(chosen, action.dtype).reshape(4), -1.0, 1.0)

        action = jax.lax.cond(count % every == 0, fresh, lambda: action)
        u, euler_d = action_inputs(mode, inner, params, action, obs)
        return u, (action, count + 1), {"desired_euler": euler_d}

    def init(gains, params, obs, reference_fn, t):
        return jnp.zeros(4, obs.state.vel.dtype), jnp.zeros((), jnp.int32)

    def apply(gains, params, ctrl_state, obs, reference_fn, t, dt):  # the vector interface (the rollout uses the law)
        tt = jnp.asarray(t, obs.state.vel.dtype)
        ref, dref = jax.jvp(reference_fn, (tt,), (jnp.ones_like(tt),))
        u, new_state, info = law_apply(gains, params, ctrl_state, scalar_observation(obs), ref, dref, dt)
        return jnp.stack(list(u)), new_state, {"desired_euler": jnp.stack(info["desired_euler"])}

    law = ScalarController(init=lambda gains, params, ctrl_state: ctrl_state, apply=law_apply)
    return Controller(name=name, init=init, apply=apply, control_every=1, law=law, load_sensor=load_sensor)


def policy_controller(env, env_params, policy_apply, name: str = "policy") -> Controller:
    """The deterministic policy ``policy_apply(policy_params, obs (obs_dim,)) -> action (4,)`` as a controller of
    the loop (gains: ``policy_params``), e.g.
    ``sweep_load_masses(PAPER_MASSES, policy_controller(env, p, apply), policy_params, env.base_params,
    env.mission, env.config._replace(duration=75.0))``.  The environment's action mode, load sensor, control
    period and ``env_params``' scaling and inner loop; nothing of the environment's randomisation or reward."""
    return held_controller(env, env_params, lambda gains, obs, k: policy_apply(gains, obs), name)
