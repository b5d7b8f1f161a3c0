"""Domain randomisation that cannot make an unflyable vehicle: the plant of an episode drawn from
:class:`~quadload_jax.env.tasks.EnvParams`' ranges.

A draw is *flyable* when its hover thrust (m_q + m_L) g is at most :data:`HOVER_MARGIN` (90 %) of the rotors'
maximum total thrust (:func:`quadload_jax.model.params.max_total_thrust`), which also keeps the load below the
lift limit (:func:`quadload_jax.model.params.max_liftable_load`).  :func:`draw_params` draws ``tries`` candidates
(load mass, cable length, thrust scale, motor time constant; each uniform in its range, independent) at once and
keeps the first flyable one -- within jit, a fixed number of tries, no loop -- and where none of them is, takes
the last and clips it into the flyable set: the thrust scale at the top of its range and the load mass down to
the heaviest flyable one (within its range).  So every draw is flyable, and the flyable draws keep their
distribution (the uniform one restricted to the flyable set) except for the rare all-tries-failed draws.
:func:`check_flyable` refuses ranges with no flyable member (``make`` calls it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..model.params import Params, max_liftable_load, max_total_thrust

#: A flyable vehicle hovers on at most this fraction of its maximum total thrust.
HOVER_MARGIN = 0.9
#: The mass kept below the heaviest flyable load when a draw is clipped, kg (float32 rounding).
CLIP_SLACK = 1e-5
#: Candidates per draw (static).
TRIES = 8


def scaled(base: Params, load_mass, cable_length, thrust_scale, motor_tau) -> Params:
    """``base`` with the drawn values: the rotors' maximum thrust times ``thrust_scale`` (their speed limit times
    its square root), the load mass kg, cable length m and motor time constant s replaced."""
    return base._replace(load_mass=load_mass, cable_length=cable_length,
                         rotor_speed_max=base.rotor_speed_max * jnp.sqrt(thrust_scale), motor_tau=motor_tau)


def flyable(params: Params, margin: float = HOVER_MARGIN):
    """Whether ``params`` can hover on ``margin`` of its maximum thrust with its load below the lift limit (bool)."""
    hover = (params.quad_mass + params.load_mass) * params.gravity
    return (hover <= margin * max_total_thrust(params)) & (params.load_mass <= max_liftable_load(params))


def heaviest_flyable_load(base: Params, thrust_scale, margin: float = HOVER_MARGIN):
    """The heaviest flyable load of ``base`` with the thrust scaled by ``thrust_scale``, kg."""
    return margin * thrust_scale * max_total_thrust(base) / base.gravity - base.quad_mass


def draw_params(key, base: Params, ranges, tries: int = TRIES) -> Params:
    """One episode's plant: ``base`` with a flyable draw from ``ranges`` (an
    :class:`~quadload_jax.env.tasks.EnvParams`; its (2,) ``load_mass``, ``cable_length``, ``thrust_scale``,
    ``motor_tau`` (low, high)) keyed by ``key`` (module docstring; pure, jittable, vmappable over keys)."""
    dtype = base.load_mass.dtype
    lo = jnp.stack([ranges.load_mass[0], ranges.cable_length[0], ranges.thrust_scale[0], ranges.motor_tau[0]])
    hi = jnp.stack([ranges.load_mass[1], ranges.cable_length[1], ranges.thrust_scale[1], ranges.motor_tau[1]])
    x = lo.astype(dtype) + jax.random.uniform(key, (tries, 4), dtype) * (hi - lo).astype(dtype)
    ok = jax.vmap(lambda v: flyable(scaled(base, *v)))(x)
    pick = x[jnp.where(jnp.any(ok), jnp.argmax(ok), tries - 1)]
    s_top = ranges.thrust_scale[1].astype(dtype)
    m_clip = jnp.clip(pick[0], lo[0], heaviest_flyable_load(base, s_top) - CLIP_SLACK)
    any_ok = jnp.any(ok)
    return scaled(base, jnp.where(any_ok, pick[0], m_clip), pick[1], jnp.where(any_ok, pick[2], s_top), pick[3])


def check_flyable(base: Params, ranges) -> None:
    """ValueError (one line) unless the ranges hold a flyable member with room for the clip: the lightest
    load with the largest thrust scale (checked in float64 on the host)."""
    m_lo, s_hi = float(ranges.load_mass[0]), float(ranges.thrust_scale[1])
    t_max = 4.0 * float(base.thrust_coeff) * float(base.rotor_speed_max) ** 2 * s_hi
    heaviest = HOVER_MARGIN * t_max / float(base.gravity) - float(base.quad_mass)
    if not m_lo <= heaviest - 2 * CLIP_SLACK:
        raise ValueError(f"no flyable member in the randomisation: the lightest load {m_lo:g} kg needs more than "
                         f"{HOVER_MARGIN:.0%} of the {t_max:.4g} N maximum thrust at the largest thrust scale "
                         f"{s_hi:g} (heaviest flyable load {heaviest:.4g} kg)")
