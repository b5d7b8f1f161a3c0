"""Sliding-mode cascade (the paper's Sec. 3.2, Eqs. 11-13, Table 2) with Eq. 12 corrected (docs/model.md,
'Controllers').

Surfaces (Eq. 11), per axis i in Table 2's order (phi, theta, psi, x, y, z), with e = desired - actual:

    S_i = de_i + lam_i e_i.

Position level (world frame, z up): desired accelerations

    a_j = jdd_d + lam_j de_j + k_j sw(S_j),     j = x, y, z   (jdd_d dropped when ``feedforward=False``),

then Eq. 13 once (:func:`~quadload_jax.controllers.common.tilt_command`, U_x, U_y read as desired
accelerations in m/s^2): U1 = m (g + a_z)/(cos phi cos theta), phi_d = asin(-m a_y/U1),
theta_d = asin(m a_x/(U1 cos phi_d)), with m = m_q + ``load_mass_estimate``.

Attitude level, Eq. 12 corrected (+k sw(S), each input with its own surface, the right gyroscopic
product, Euler-angle rates from :func:`~quadload_jax.model.plant.euler_rates`):

    U2 = (I_x/l) (k_phi   sw(S_phi)   - (I_y - I_z)/I_x thetadot psidot + phidd_d   + lam_phi   de_phi)
    U3 = (I_y/l) (k_theta sw(S_theta) - (I_z - I_x)/I_y phidot psidot   + thetadd_d + lam_theta de_theta)
    U4 =  I_z    (k_psi   sw(S_psi)   - (I_x - I_y)/I_z phidot thetadot + psidd_d   + lam_psi   de_psi)

Why these signs: Eq. 5 (and the plant's Euler equations I w' = -w x (I w) + tau, whose x row reads
I_x pdot = (I_y - I_z) q r + l U2, with body rates ~ Euler rates near hover) gives
phidd = (I_y - I_z)/I_x thetadot psidot + (l/I_x) U2.  Then dS_phi/dt = phidd_d - phidd + lam de_phi,
and the law above makes dS_phi/dt = -k_phi sw(S_phi): S dS/dt = -k |S| < 0 in 'sign' mode.  The paper's
-k sign(S) would give +k|S| (repelling surface).  The same holds at the position level:
dS_x/dt = xdd_d - xdd + lam de_x = -k_x sw(S_x) when the vehicle achieves a_x.

Rates of the command.  phidot_d, thetadot_d are the exact time derivative of the Eq. 13 command along
the measured motion (:func:`~quadload_jax.controllers.common.tilt_command_with_rate`, the chain rule written
out; equal to ``jax.jvp`` of the command): ``sign``
contributes zero, ``sat``/``tanh`` contribute dS/dt / Phi inside the layer.  A second derivative by a
second jvp would need the jerk of the vehicle (not measured) and, through the Euler rates, the angular
acceleration the current U2..U4 is about to produce (an algebraic loop), so phidd_d is taken as a
**first-order filtered derivative of the analytic rate**: the controller state carries x_f, a low-pass
copy of the rate with time constant tau = ``rate_filter_tau`` (default 20 ms),

    alpha = 1 - exp(-dt/tau),   phidd_d = alpha (phidot_d - x_f)/dt,   x_f <- x_f + alpha (phidot_d - x_f),

i.e. the exact ZOH discretisation of s/(tau s + 1).  A step of the rate by D gives a spike of at most
D/tau instead of the D/dt of a raw difference (tau = 0 recovers the raw backward difference), and the
lag (tau = 20 ms) is small beside the slowest attitude content it must follow (the pendulum period,
1.2 s, and the position surfaces' 1/lam = 0.44 s).  The yaw reference is constant: psidot_d = psidd_d = 0.

Switching function ``sw`` (a static choice of :func:`make_smc`):
  ``'sign'``: sign(S), the paper's law; evaluated once per 1 ms step (zero-order hold) it chatters.
  ``'sat'``: clip(S/Phi, -1, 1), the boundary-layer law: inside |S| < Phi the surface dynamics become
    linear, dS/dt = -(k/Phi) S, so each loop has the poles -lam and -k/Phi.  It is differentiable
    (almost everywhere) and the practical default for anything differentiated.
  ``'tanh'``: tanh(S/Phi), a smooth variant (same slope k/Phi at S = 0).
Boundary-layer defaults (``smc_gains``), chosen by the pole -k/Phi they give with Table 2's k:
  attitude Phi = 0.02 rad/s -> k/Phi = 20 1/s (the PD's K_d = 20 rate gain; poles -0.5, -20),
  x, y Phi = 0.1 m/s -> k/Phi = 6 1/s (poles -2.25, -6, about the PD's -1.6, -6.4; kept well below the
  attitude pole -20 so the cascade stays separated), z Phi = 0.05 m/s -> k/Phi = 8 1/s (poles -5, -8).
  Inside the layer a constant disturbance d (< k) leaves a steady error Phi d/(k lam).

Robustness is only as large as the switching gain: at hover a load the controller does not know needs
a_z = m_L g / m_q, and with Table 2's k_z = 0.4 m/s^2 (< 0.49 m/s^2 already at m_L = 0.05 kg) only the
un-switched lam_z de_z term can supply the rest: the vehicle settles into a steady sink at
de_z = (m_L g/m_q - k_z)/lam_z (about 0.51 m/s at 0.3 kg).  Give ``load_mass_estimate`` or a k_z above
M_max g / m_q = 5.9 m/s^2 to hold altitude -- but only with 'sat'/'tanh': under 'sign' a large k_z makes
U1 chatter by +-k_z m N every step, which saturates the rotors at both ends and, through Eq. 13's
division by U1, makes the tilt command jump.

Under 'sign' the position law acts on a chain of relative degree three (a_x -> tilt -> xdd) through an
attitude loop with lam = 0.5 1/s, so there is no ideal sliding at the position level: round-off alone
starts a zero-order-hold limit cycle at hover.  'sat' removes it.  (Measured sizes: docs/model.md.)
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..model.dynamics import components
from .common import Controller
from .laws import (SWITCHING_MODES, smc_law, gyroscopic, smc_attitude, switching_function,  # noqa: F401
                   vector_controller)  # (SWITCHING_MODES, switching_function re-exported)

class SMCGains(NamedTuple):
    """SMC gains (Table 2) and the controller's knowledge; all array leaves.

    Index order of the (6,) leaves is Table 2's: (phi, theta, psi, x, y, z).

    Attributes:
      k: switching gains k_i: (0.4, 0.4, 0.4) rad/s^2 for the angles, (0.6, 0.6, 0.4) m/s^2 for x, y, z.
      lam: surface slopes lambda_i, 1/s: (0.5, 0.5, 0.5, 2.25, 2.25, 5).
      boundary_layer: Phi_i, width of sat(S/Phi) / tanh(S/Phi), in the units of S_i (rad/s, m/s):
        (0.02, 0.02, 0.02, 0.1, 0.1, 0.05); unused in 'sign' mode.
      load_mass_estimate: load mass the controller assumes, kg (0: knows only m_q, the default).
      tilt_limit: bound on the commanded roll and pitch, rad (30 deg, as the PD).
      rate_filter_tau: time constant of the filtered derivative that gives phidd_d, thetadd_d, s (0.02).
    """

    k: jnp.ndarray
    lam: jnp.ndarray
    boundary_layer: jnp.ndarray
    load_mass_estimate: jnp.ndarray
    tilt_limit: jnp.ndarray
    rate_filter_tau: jnp.ndarray


def smc_gains(
    k=(0.4, 0.4, 0.4, 0.6, 0.6, 0.4),
    lam=(0.5, 0.5, 0.5, 2.25, 2.25, 5.0),
    boundary_layer=(0.02, 0.02, 0.02, 0.1, 0.1, 0.05),
    load_mass_estimate=0.0,
    tilt_limit=math.radians(30.0),
    rate_filter_tau=0.02,
    dtype=None,
) -> SMCGains:
    """Table 2 SMC gains as a pytree (see :class:`SMCGains` for units and order).

    Raises:
      ValueError: if a (6,) argument has the wrong length, or (for plain Python/NumPy input) if k, lam,
        boundary_layer are not positive, the load-mass estimate is negative or rate_filter_tau < 0.
    """
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    out = SMCGains(f(k), f(lam), f(boundary_layer), f(load_mass_estimate), f(tilt_limit),
                   f(rate_filter_tau))
    for name in ("k", "lam", "boundary_layer"):
        v = getattr(out, name)
        if v.shape[-1:] != (6,):  # leading batch axes are allowed (vmapped sweeps)
            raise ValueError(f"{name} must have 6 entries (phi, theta, psi, x, y, z), got shape {v.shape}")
    _check_concrete(out)
    return out


def _check_concrete(g: SMCGains) -> None:
    """Value checks where the leaves are concrete (skipped under tracing); any leading batch shape."""
    try:
        vals = {name: np.asarray(getattr(g, name)) for name in
                ("k", "lam", "boundary_layer", "load_mass_estimate", "rate_filter_tau")}
    except Exception:  # traced values (inside jit/vmap/grad): nothing to check
        return
    for name in ("k", "lam", "boundary_layer"):
        v = vals[name]
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"{name} must be positive and finite, got {v.tolist()}")
    for name, unit in (("load_mass_estimate", "kg"), ("rate_filter_tau", "s")):
        v = vals[name]
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ValueError(f"{name} must be >= 0 {unit} and finite, got {v.tolist()}")


def gyroscopic_terms(inertia, rates):
    """Eq. 5's coupling in Euler-rate form, rad/s^2, (3,) (:func:`quadload_jax.controllers.laws.gyroscopic`)."""
    return jnp.stack(gyroscopic(inertia, components(rates)))


def attitude_inputs(params, gains: SMCGains, sw, euler_d, euler_d_rate, euler_d_acc, euler, rates):
    """Corrected Eq. 12 for vectors (:func:`quadload_jax.controllers.laws.smc_attitude`): ``(U2 N, U3 N, U4 N m)
    (3,), S_att (3,) rad/s`` from the attitude errors; ``rates`` are Euler-angle rates (phidot, thetadot,
    psidot)."""
    u, s = smc_attitude(params, gains, sw, components(euler_d - euler), components(euler_d_rate - rates), components(rates),
                        components(euler_d_acc))
    return jnp.stack(u), jnp.stack(s)


@functools.lru_cache(maxsize=None)
def make_smc(switching: str = "sign", feedforward: bool = True) -> Controller:
    """The SMC cascade as a :class:`Controller` (runs every physics step).

    Args:
      switching: 'sign' (the paper's law), 'sat' (boundary layer, the one to differentiate) or 'tanh'.
      feedforward: include the reference acceleration in the position demand (as the PD's option).
        The attitude level always uses phidd_d (it is part of Eq. 12).

    Cached: the same arguments return the identical object (it is a jit static argument).
    The controller state is the low-pass copy x_f (3,) rad/s of the commanded Euler rates (see the module
    docstring); ``info`` holds ``desired_euler`` (3,) rad, ``desired_euler_rate`` (3,) rad/s,
    ``desired_euler_acc`` (3,) rad/s^2 and ``surfaces`` (6,) (phi, theta, psi in rad/s, x, y, z in m/s).
    """
    law = smc_law(switching, feedforward)  # the law, on scalars (controllers.laws)
    # the filter state starts at the command's rate (no spike of phidd_d at t = 0)
    init, apply = vector_controller(law, lambda info: info["desired_euler_rate"])
    name = f"smc({switching})" if feedforward else f"smc({switching},ff=False)"
    return Controller(name=name, init=init, apply=apply, control_every=1, law=law)
