"""Stability of the sampled closed loop: the loop's own period map linearised about a hover trim.

- :mod:`.linearise` -- the trim (a fixed point of one controller cycle, found by Newton's method, so an unstable
  one too), the cycle's Jacobian by forward-mode differentiation through the loop's steps, its eigenvalues,
  and a sweep of one parameter to where the spectral radius crosses 1 (``quadload stability``).
"""

from .linearise import SWEEPABLE, CycleMap, Stability, critical_value, cycle_map, stability, sweep, trim

__all__ = ["SWEEPABLE", "CycleMap", "Stability", "critical_value", "cycle_map", "stability", "sweep", "trim"]
