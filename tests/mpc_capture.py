"""QPs of the MPC captured in closed loop (test and benchmark helper): the rollout's zero-order-hold scheme
with the controller's ``info`` kept at every control step."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from quadload_jax.model import plant
from quadload_jax.controllers.common import Observation
from quadload_jax.model.integrators import rk4_step
from quadload_jax.missions.square import reference
from quadload_jax.model.rotors import mix


def capture_qps(params, gains, mission, init_state, controller, n_ctrl, physics_dt=1e-3):
    """Closed loop (same ZOH scheme as rollout.py) returning the controller's info at every control step.

    Needs a controller built with ``debug_info=True``.  Returns ``(infos, ctrl_state_final)`` with infos
    stacked over the ``n_ctrl`` control steps.
    """
    k = controller.control_every
    dt_ctrl = k * physics_dt
    ref_fn = lambda tt: reference(mission, tt)  # noqa: E731

    def physics(carry, _):
        state, speeds = carry
        new, _ = rk4_step(lambda tt, y: plant.vector_field(params, y, speeds), 0.0, state, physics_dt)
        return (new, speeds), None

    def ctrl(carry, _):
        state, cs, prev_vel, i = carry
        t = i * physics_dt
        obs = Observation(state=state, accel=(state.vel - prev_vel) / physics_dt)
        cmd, cs, info = controller.apply(gains, params, cs, obs, ref_fn, t, dt_ctrl)
        speeds, _ = mix(params, cmd)
        (state, _), _ = jax.lax.scan(physics, (state, speeds), None, length=k - 1)
        last_vel = state.vel
        (state, _), _ = physics((state, speeds), None)
        return (state, cs, last_vel, i + k), info

    cs0 = controller.init(gains, params, Observation(init_state, jnp.zeros(3)), ref_fn, 0.0)
    (_, cs, _, _), infos = jax.jit(
        lambda c: jax.lax.scan(ctrl, c, None, length=n_ctrl))((init_state, cs0, init_state.vel, 0))
    return infos, cs
