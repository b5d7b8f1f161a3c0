"""Missions: what the vehicle is asked to fly, as references of time that trace under jit.

- :mod:`.square` -- the paper's square of Sec. 4.1 (:class:`Mission`, the rest-to-rest edge profile, its
  reference, duration, peak acceleration and quasi-static tilt and swing);
- :mod:`.library` -- the other missions (orbits: circle and lemniscate; minimum-snap polynomial paths;
  sampled paths) and what every mission answers (:func:`mission_reference`, start, duration, peak specific
  thrust, scaling);
- :mod:`.polynomial` -- the piecewise polynomial paths and their minimum-snap fit through waypoints;
- :mod:`.heading` -- the yaw-follows-heading reference;
- :mod:`.spec` -- the ``--mission`` spec strings and waypoint files.

The library's and the polynomial paths' names are re-exported here (``from quadload_jax.missions import orbit``).
"""

from .library import (Orbit, Sampled, mission_reference, motion_end, orbit, orbit_phase, orbit_reference,
                      peak_acceleration, peak_specific_thrust, phase_times, reference_samples, sampled_reference,
                      scale_mission, start_point, start_yaw, total_duration)
from .polynomial import (Polynomial, allocate_times, min_snap, polynomial_mission, polynomial_reference,
                         snap_optimal)

__all__ = ["Orbit", "Polynomial", "Sampled", "allocate_times", "min_snap", "mission_reference", "motion_end", "orbit",
           "orbit_phase", "orbit_reference", "peak_acceleration", "peak_specific_thrust", "phase_times",
           "polynomial_mission", "polynomial_reference", "reference_samples", "sampled_reference", "scale_mission",
           "snap_optimal", "start_point", "start_yaw", "total_duration"]
