"""Adaptive sliding-mode cascade: the boundary-layer SMC of :mod:`quadload_jax.controllers.smc` with an
integral sliding surface on the position axes and an online estimate of the total mass, so that a load the
controller is not told of neither sinks the vehicle nor leaves an altitude offset.

What it knows: the vehicle (m_q, inertia, arm length l, gravity, the rotors' thrust limit 4 b w_max^2); never
the load.  Its load knowledge is ``load_mass_estimate`` (default 0), the estimate's starting point.

Position level, per world axis j = x, y, z (z up), with e = desired - actual, de its rate and I_j the
integral of e_j (clipped: |I_j| <= ``integral_limit``, the anti-windup):

    S_j = de_j + lam_j e_j + lam_i,j I_j,
    a_j = jdd_d + lam_j de_j + lam_i,j e_j + k_j sw(S_j),

so that when the vehicle achieves a_j, dS_j/dt = jdd_d - jdd + lam_j de_j + lam_i,j e_j = -k_j sw(S_j).
Inside the boundary layer (|S| < Phi, K = k/Phi) the error obeys e''' + (K + lam) e'' + K lam e' + K lam_i e
= 0 (a PID in all but name, stable for lam_i < (K + lam) lam); on the surface S = 0 the error decays as
s^2 + lam s + lam_i.  A constant acceleration deficit d leaves S = Phi d/k, which now sits in lam_i I, not
in e: no steady offset.

Thrust with the estimated total mass m_hat (Eq. 13, :func:`~quadload_jax.controllers.laws.tilt_at_observation`):
U1 = m_hat (g + a_z)/(cos phi cos theta); phi_d, theta_d do not depend on the mass (it cancels in
m a/U1).  The estimate follows the Lyapunov-based law for the vertical channel M z'' = U1 cos phi cos theta - M g:
with V = M S_z^2/2 + (M - m_hat)^2/(2 gamma),

    dm_hat/dt = gamma dz(S_z) (g + a_z),       dz(S) = S - clip(S, -delta, delta)   (dead zone delta),

gives dV/dt = -M k_z S_z sw(S_z) without the dead zone (with it, plus a term of at most
|M - m_hat| (g + a_z) delta).  m_hat is projected onto [m_q, 4 b w_max^2/g] (the heaviest total the rotors can
hold) and does not grow while the commanded U1 is at or above the rotors' limit 4 b w_max^2: the deficit is then
the rotors', not the estimate's (without this the estimate runs to its bound during the take-up of a heavy
load, the rotors stay saturated longer and, on the paper's clipping mixer, the tilt error grows: 0.5 kg, paper
square, e_max 5.6 mm instead of 1.0 mm).  A dead zone delta > 0 keeps measurement noise in S_z from moving the
estimate (inside it the integral removes what is left: at most M K_z delta/g of mass error, 5 g at
delta = 5 mm/s) but leaves a continuum of equilibria (any m_hat with |S_z| <= delta), so the hover trim of
``quadload stability`` is not unique and Newton's method may not find it.  Discretised
per control step dt (explicit Euler): I <- clip(I + dt e), m_hat <- proj(m_hat + dt gamma dz(S_z) (g + a_z));
the step's command uses the values before the update.

Attitude level: the corrected Eq. 12 (:func:`~quadload_jax.controllers.laws.smc_attitude`, the same as the
SMC's) with the commanded Euler accelerations from the filtered derivative of the command's closed-form rate
(time constant ``rate_filter_tau``, exact ZOH, as :mod:`quadload_jax.controllers.smc`).  The command's rate
includes the integral's: dS_j/dt = de_rate_j + lam_j e_rate_j + lam_i,j e_j (0 while I_j is held at its
limit).

Controller state, (7,): the filter state x_f (3, rad/s; starts at the command's rate), the integrals
(I_x, I_y, I_z) m s (start at 0) and m_hat kg (starts at m_q + ``load_mass_estimate``).

Defaults (:func:`smc_adaptive_gains`), chosen on the realistic preset (motor lag 30 ms, 10 ms late motion
capture, estimator) and the paper preset, by the poles each loop gets inside its boundary layer:

* attitude: lam = 4 1/s, k = 10 rad/s^2, Phi = 0.5 rad/s (K = 20 1/s: the PD's equivalent K_p = 80,
  K_d = 24); yaw lam = 2, k = 3, Phi = 0.2 (K = 15).  Table 2's lam = 0.5 1/s and k = 0.4 rad/s^2 make the
  attitude loop slow and its switching term too weak to reject anything outside the 0.02 rad/s layer.
* x, y: lam = 2.25 1/s, k = 1.2 m/s^2, Phi = 0.2 m/s (K = 6 1/s: K_p = 13.5, K_d = 8.25, about the PD's);
  lam_i = 1.25 1/s^2 (surface poles -1, -1.25), |I| <= 0.1 m s (K lam_i I at most 0.75 m/s^2, 4.4 deg of
  tilt).  On the realistic square lam_i = 0, 0.5, 1.2 gave e_max 3.8, 2.8, 2.4 mm at 0.05 kg.
* z: lam = 5 1/s, k = 4 m/s^2, Phi = 0.5 m/s (K = 8 1/s); lam_i = 4 1/s^2 (surface poles -1, -4),
  |I| <= 0.15 m s (K lam_i I up to 4.8 m/s^2: any liftable load).
* gamma = 0.3 kg s^2/m^2: the estimate's time constant is about M K_z/(gamma g^2) ~ 0.35 s at M = 1.3 kg
  (inside the layer), so the take-up sink at t = 0 is short.  delta = 0: the estimate's own loop is stable
  and the projection bounds it, so noise leaves a jitter, not a drift (realistic preset, last 10 s of the
  square: m_hat within 1 g of m_q + m_L, standard deviation 0.5 g, at 0.05-0.5 kg).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..model.params import max_total_thrust
from .common import Controller
from .laws import (ScalarController, ScalarObservation, smc_inner_loop, switching_function, switching_slope,
                   tracking_errors, vector_controller)


class AdaptiveSMCGains(NamedTuple):
    """Adaptive SMC gains and the controller's knowledge; all array leaves.

    The (6,) leaves are in Table 2's order (phi, theta, psi, x, y, z), the (3,) ones (x, y, z).

    Attributes:
      k: switching gains: (10, 10, 3) rad/s^2 for the angles, (1.2, 1.2, 4) m/s^2 for x, y, z.
      lam: surface slopes lambda, 1/s: (4, 4, 2, 2.25, 2.25, 5).
      boundary_layer: Phi, width of sat(S/Phi) / tanh(S/Phi), rad/s and m/s: (0.5, 0.5, 0.2, 0.2, 0.2, 0.5).
      lam_i: integral gains of the position surfaces, 1/s^2: (1.25, 1.25, 4).
      integral_limit: bound on |integral of e|, m s: (0.1, 0.1, 0.15) (anti-windup).
      adapt_gain: gamma of the mass estimate, kg s^2/m^2 (0.3; 0: no adaptation).
      adapt_dead_zone: delta, m/s: |S_z| below it does not adapt (0: none; see the module docstring).
      load_mass_estimate: load the controller assumes at t = 0, kg (0): m_hat starts at m_q + it.
      tilt_limit: bound on the commanded roll and pitch, rad (30 deg).
      rate_filter_tau: time constant of the filtered derivative of the command's rate, s (0.02).
    """

    k: jnp.ndarray
    lam: jnp.ndarray
    boundary_layer: jnp.ndarray
    lam_i: jnp.ndarray
    integral_limit: jnp.ndarray
    adapt_gain: jnp.ndarray
    adapt_dead_zone: jnp.ndarray
    load_mass_estimate: jnp.ndarray
    tilt_limit: jnp.ndarray
    rate_filter_tau: jnp.ndarray


#: Fields and their trailing shapes, for the checks of :func:`smc_adaptive_gains`.
_SHAPES = {"k": (6,), "lam": (6,), "boundary_layer": (6,), "lam_i": (3,), "integral_limit": (3,)}
_POSITIVE = ("k", "lam", "boundary_layer", "integral_limit")
_NONNEG = (("lam_i", ""), ("adapt_gain", "kg s^2/m^2"), ("adapt_dead_zone", "m/s"), ("load_mass_estimate", "kg"),
           ("rate_filter_tau", "s"))


def smc_adaptive_gains(
    k=(10.0, 10.0, 3.0, 1.2, 1.2, 4.0),
    lam=(4.0, 4.0, 2.0, 2.25, 2.25, 5.0),
    boundary_layer=(0.5, 0.5, 0.2, 0.2, 0.2, 0.5),
    lam_i=(1.25, 1.25, 4.0),
    integral_limit=(0.1, 0.1, 0.15),
    adapt_gain=0.3,
    adapt_dead_zone=0.0,
    load_mass_estimate=0.0,
    tilt_limit=math.radians(30.0),
    rate_filter_tau=0.02,
    dtype=None,
) -> AdaptiveSMCGains:
    """The documented defaults as a pytree (see :class:`AdaptiveSMCGains` and the module docstring).

    Raises:
      ValueError: a leaf of the wrong trailing length, or (for concrete values) k, lam, boundary_layer,
        integral_limit not positive, or lam_i, adapt_gain, adapt_dead_zone, load_mass_estimate,
        rate_filter_tau negative.
    """
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    out = AdaptiveSMCGains(f(k), f(lam), f(boundary_layer), f(lam_i), f(integral_limit), f(adapt_gain),
                           f(adapt_dead_zone), f(load_mass_estimate), f(tilt_limit), f(rate_filter_tau))
    for name, shape in _SHAPES.items():
        v = getattr(out, name)
        if v.shape[-1:] != shape:  # leading batch axes are allowed (vmapped sweeps)
            raise ValueError(f"{name} must have {shape[0]} entries, got shape {v.shape}")
    _check_concrete(out)
    return out


def _check_concrete(g: AdaptiveSMCGains) -> None:
    """Value checks where the leaves are concrete (skipped under tracing)."""
    try:
        vals = {name: np.asarray(getattr(g, name)) for name in g._fields}
    except Exception:  # traced values (inside jit/vmap/grad): nothing to check
        return
    for name in _POSITIVE:
        v = vals[name]
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"{name} must be positive and finite, got {v.tolist()}")
    for name, unit in _NONNEG:
        v = vals[name]
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ValueError(f"{name} must be >= 0 {unit} and finite, got {v.tolist()}".replace("  ", " "))


def initial_mass(gains: AdaptiveSMCGains, params):
    """m_hat at t = 0: m_q + ``load_mass_estimate``, kg."""
    return params.quad_mass + gains.load_mass_estimate


def mass_bounds(params):
    """The projection set of m_hat: (m_q, 4 b w_max^2 / g) kg (inf without a rotor limit)."""
    return params.quad_mass, max_total_thrust(params) / params.gravity


def dead_zone(s, width):
    """``s - clip(s, -width, width)``: 0 inside |s| <= width, continuous, slope 1 outside."""
    return s - jnp.clip(s, -width, width)


def _split_state(gains, params, ctrl_state):
    """``(x_f, integrals, m_hat)`` of the scalar state; a 3-tuple is the vector interface's first evaluation
    (:func:`~quadload_jax.controllers.laws.vector_controller`'s ``init``): integrals 0, m_hat its start."""
    if len(ctrl_state) == 3:  # static: the tuple's length
        zero = jnp.zeros_like(ctrl_state[0])
        return tuple(ctrl_state), (zero, zero, zero), initial_mass(gains, params) + zero
    return tuple(ctrl_state[:3]), tuple(ctrl_state[3:6]), ctrl_state[6]


def position_demand(gains, obs: ScalarObservation, ref, dref, integrals, sw, dsw, feedforward=True):
    """The integral-surface position law: ``(a, da, S, e)``, 3-tuples each: the desired world accelerations
    (m/s^2), their rates along the motion (m/s^3), the surfaces S_j (m/s) and the position errors e_j (m)."""
    k, lam, width, lam_i, lim = gains.k, gains.lam, gains.boundary_layer, gains.lam_i, gains.integral_limit
    e, de, e_rate, de_rate = tracking_errors(obs, ref, dref)
    a, da, s_pos = [], [], []
    for i in range(3):
        j = i + 3  # Table 2's order: (phi, theta, psi, x, y, z)
        held = (jnp.abs(integrals[i]) >= lim[i]) & (integrals[i] * e[i] > 0)  # at the limit, pushed outward
        s = de[i] + lam[j] * e[i] + lam_i[i] * integrals[i]
        ds = de_rate[i] + lam[j] * e_rate[i] + lam_i[i] * jnp.where(held, 0.0, e[i])
        s_pos.append(s)
        ff, dff = (ref.acc[i], dref.acc[i]) if feedforward else (0.0, 0.0)
        a.append(ff + lam[j] * de[i] + lam_i[i] * e[i] + k[j] * sw(s, width[j]))
        da.append(dff + lam[j] * de_rate[i] + lam_i[i] * e_rate[i] + k[j] * dsw(s, width[j]) * ds)
    return tuple(a), tuple(da), tuple(s_pos), e


def adapted(gains, params, integrals, m_hat, e, s_z, a_z, u1, dt):
    """One control step of the integrals and the mass estimate: ``(integrals', m_hat')`` (see the module
    docstring: explicit Euler, clipped integrals, projected estimate, no growth while the commanded thrust
    ``u1`` (N) is at or above the rotors' limit)."""
    lim = gains.integral_limit
    new_i = tuple(jnp.clip(integrals[i] + dt * e[i], -lim[i], lim[i]) for i in range(3))
    lo, hi = mass_bounds(params)
    rate = gains.adapt_gain * dead_zone(s_z, gains.adapt_dead_zone) * (params.gravity + a_z)
    rate = jnp.where((rate > 0) & (u1 >= hi * params.gravity), 0.0, rate)
    return new_i, jnp.clip(m_hat + dt * rate, lo, hi)


def smc_adaptive_law(switching: str = "sat", feedforward: bool = True) -> ScalarController:
    """The adaptive SMC cascade of :func:`make_smc_adaptive` on scalars; its state is
    ``(x_f (3), I (3), m_hat)`` (see the module docstring)."""
    sw, dsw = switching_function(switching), switching_slope(switching)

    def init(gains, params, ctrl_state):
        return tuple(ctrl_state[i] for i in range(7))

    def apply(gains, params, ctrl_state, obs: ScalarObservation, ref, dref, dt):
        x_f, integrals, m_hat = _split_state(gains, params, ctrl_state)
        a, da, s_pos, e = position_demand(gains, obs, ref, dref, integrals, sw, dsw, feedforward)
        u, s_att, new_xf, info = smc_inner_loop(obs, a, da, m_hat, x_f, params, gains, sw, ref, dref, dt)
        new_i, new_m = adapted(gains, params, integrals, m_hat, e, s_pos[2], a[2], u[0], dt)
        info = dict(info, surfaces=(*s_att, *s_pos), integral=integrals, mass_estimate=m_hat)
        return u, (*new_xf, *new_i, new_m), info

    return ScalarController(init, apply)


def initial_state(info):
    """The state at t = 0 from the law's ``info`` there: x_f at the command's rate, the integrals and m_hat
    as the step used them (0 and m_q + ``load_mass_estimate``)."""
    return (*info["desired_euler_rate"], *info["integral"], info["mass_estimate"])


@functools.lru_cache(maxsize=None)
def make_smc_adaptive(switching: str = "sat", feedforward: bool = True) -> Controller:
    """The adaptive SMC cascade as a :class:`Controller` (runs every physics step).

    Args:
      switching: 'sat' (the default: boundary layer), 'tanh', or 'sign' (chatters; not for linearisation).
      feedforward: include the reference acceleration in the position demand.

    Cached: the same arguments return the identical object (a jit static argument).  The controller state is
    (7,): x_f (3) rad/s, the position-error integrals (3) m s, m_hat kg; ``info`` holds ``desired_euler``,
    ``desired_euler_rate``, ``desired_euler_acc`` (3,), ``surfaces`` (6,), ``integral`` (3,) and
    ``mass_estimate`` () (the values this step used).
    """
    law = smc_adaptive_law(switching, feedforward)
    init, apply = vector_controller(law, initial_state)
    name = f"smc-adaptive({switching})" if feedforward else f"smc-adaptive({switching},ff=False)"
    return Controller(name=name, init=init, apply=apply, control_every=1, law=law)
