"""Stability of the sampled closed loop: the loop's own period map linearised about a hover trim.

- :mod:`.linearise` -- the trim (a fixed point of one controller cycle, found by Newton's method, so an unstable
  one too), the cycle's Jacobian by forward-mode differentiation through the loop's steps, its eigenvalues,
  and a sweep of one parameter to where the spectral radius crosses 1 (``quadload stability``); the noise-free,
  taut-cable loop a linearisation takes from a rollout's (``linearisable``).
- :mod:`.limits` -- the load mass from which a controller's hover loop is unstable, and from it the ``stability``
  column of a critical-mass surface (``quadload critical-mass``).
"""

from .linearise import (DISCONTINUOUS_LAWS, SWEEPABLE, CycleMap, Stability, critical_value, cycle_map, linearisable,
                        stability, sweep, trim)

__all__ = ["DISCONTINUOUS_LAWS", "SWEEPABLE", "CycleMap", "Stability", "critical_value", "cycle_map", "linearisable",
           "stability", "sweep", "trim"]
