"""Which critical-mass limits are a loss of stability rather than of thrust: a critical-mass surface's
``stability`` column (:func:`with_stability`; the surfaces of :mod:`quadload_jax.critical_mass`).

The hover loop of a controller is linearised (:mod:`quadload_jax.stability`: one controller cycle about its hover
trim, the plant preset's noise-free taut-cable loop) at load masses across the searched range, without a thrust
limit; the *stability mass* is the first mass where its spectral radius crosses 1 (between two masses of the scan,
then refined by bisection), nan where it never does.  A cell's limit -- the lightest mass found to fail, its
``m_cm_sim_upper_kg`` -- is then

* ``unstable``: at or above the stability mass: the loop carrying that load is unstable at hover, whatever the
  thrust (the MPC without rotor lag, near 0.58 kg of unknown load);
* ``stable``: below it, and the load within the cell's hover limit: the mission, not the loop, failed (thrust,
  acceleration, tracking);
* ``n/a``: no failing mass found (censored), a load beyond the cell's hover limit (no trim within the thrust), a
  controller without a linearisation (the paper's ``sign`` SMC), or no trim at that mass (the Table 2 SMC, knowing
  only m_q, sinks with a heavy load).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ..model.params import make_params
from ..presets import PlantPreset, environment_of, model_of, params_kwargs, preset
from ..simulation.records import SimConfig
from .linearise import DISCONTINUOUS_LAWS, linearisable, stability


def _radius(controller, gains, plant: PlantPreset, dt: float, mass: float) -> float:
    """Spectral radius of the hover loop with ``mass`` kg and no thrust limit (nan: no trim)."""
    params = make_params(mass, rotor_speed_max=math.inf, dtype=jnp.float64, **params_kwargs(plant))
    config, env = linearisable(SimConfig(dt=dt, duration=1.0, model=model_of(plant, controller.control_every * dt)),
                               environment_of(plant, jnp.float64))
    try:
        return stability(params, gains, controller, config, environment=env).spectral_radius
    except ValueError:
        return math.nan


def stability_mass(controller, gains, plant: PlantPreset | None, dt: float, m_range, n_scan: int = 8,
                   refine: int = 4) -> float:
    """The lightest load mass (kg) at which the hover loop turns unstable, scanned at ``n_scan`` masses evenly over
    ``m_range`` and refined by ``refine`` bisections of the first crossing; nan where it never crosses (or the law
    has no linearisation).  ``controller``/``gains`` in float64 (built with ``jax.enable_x64``)."""
    if controller.name in DISCONTINUOUS_LAWS:
        return math.nan
    plant = plant or preset("paper")
    with jax.enable_x64(True):
        masses = np.linspace(float(m_range[0]), float(m_range[1]), n_scan)
        radii = [_radius(controller, gains, plant, dt, m) for m in masses]
        cross = [k for k in range(1, n_scan) if radii[k - 1] <= 1.0 < radii[k]]
        if radii[0] > 1.0:
            return float(masses[0])
        if not cross:
            return math.nan
        lo, hi = float(masses[cross[0] - 1]), float(masses[cross[0]])
        for _ in range(refine):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if _radius(controller, gains, plant, dt, mid) <= 1.0 else (lo, mid)
        return hi


def cell_verdicts(m_fail, hover_limit, m_stable: float, discontinuous: bool) -> np.ndarray:
    """``stable`` / ``unstable`` / ``n/a`` per cell (shape of ``m_fail``, the lightest failing masses, kg) with
    ``hover_limit`` (kg, broadcast against it) and the controller's stability mass ``m_stable`` (kg, nan: none)."""
    m_fail = np.asarray(m_fail, float)
    limit = np.broadcast_to(np.asarray(hover_limit, float), m_fail.shape)
    out = np.full(m_fail.shape, "n/a", dtype=object)
    if discontinuous:
        return out
    known = np.isfinite(m_fail) & (m_fail <= limit)
    unstable = known & np.isfinite(m_stable) & (m_fail >= m_stable)
    out[known] = "stable"
    out[unstable] = "unstable"
    return out


def with_stability(surface, controller64, gains64, plant: PlantPreset | None, dt: float):
    """``surface`` (a :class:`~quadload_jax.critical_mass.surface.Surface`) with its ``stability`` fields: the hover
    loop's stability mass over the searched range (``surface.m_range``) and each cell's verdict."""
    m_st = stability_mass(controller64, gains64, plant, dt, surface.m_range)
    off = controller64.name in DISCONTINUOUS_LAWS
    print(f"[{surface.controller}] hover loop unstable from "
          + ("(never in the range)" if math.isnan(m_st) else f"{m_st:.3f} kg") + " of load", flush=True)
    return surface._replace(stability=cell_verdicts(surface.m_cm_upper, surface.hover[:, None], m_st, off),
                            stability_unlimited=cell_verdicts(surface.m_cm_unlimited_upper, math.inf, m_st, off),
                            stability_mass=m_st)
