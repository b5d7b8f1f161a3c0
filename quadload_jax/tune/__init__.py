"""Gradient-based gain autotuning of the PD and SMC cascades (optax), robust over a set of load masses.

What is tuned: a few log-gains per controller, x and y (and roll and pitch) tied because the square
mission is symmetric in them, as the controller registry's ``tunable`` entries list them; yaw, the
load-mass estimate, the tilt limit, the SMC boundary layers and its rate filter are kept::

    pd : kp_xy, kp_z, kd_xy, kd_z, kp_att (roll = pitch), kd_att (roll = pitch)
    smc: k_att, lam_att (roll = pitch), k_xy, lam_xy, k_z, lam_z

By default PD tunes kp_xy, kd_xy, kp_att, kd_att and SMC its surface slopes lam_att, lam_xy; the altitude
pair only when 'e_z' is an objective (:func:`default_params` says why).  SMC is tuned with the
boundary-layer switching ('sat'): 'sign' has zero gradient.

Modules, one concern each:

* :mod:`.parametrisation`: theta <-> gains, ``gain = base * exp(B tanh(theta / B))``, ``B = log(bound)``.
* :mod:`.problem`: :class:`TuneSpec`, the robust surrogate objective and :class:`Problem` (value and
  forward- or reverse-mode gradient through the batched closed loop, jitted).
* :mod:`.optimise`: :func:`tune`, Adam with clipping and a cosine schedule, :class:`TuneResult`.
* :mod:`.report`: the true metrics of Table 2 vs tuned gains on the full mission, summaries, output files.

Tuning horizon: by default the first two edges of the square plus 2.5 s (:data:`DEFAULT_TUNING_HORIZON_S`);
the before/after tables are always on the full mission with the true metrics.  On a plant preset with noise
(``plant=``, :mod:`quadload_jax.presets`) mass member i is tuned with the fixed key ``PRNGKey(seed + i)``
and judged over held-out seeds ``seed + 1000 ..`` (:func:`validation_seeds`).  The precision is the dtype
of the inputs (``quadload tune`` runs in float64: gradients through tens of thousands of RK4 steps).
Design choices and measurements: ``docs/autotuning.md``.
"""

from .optimise import (DEFAULT_TUNING_HORIZON_S, REPORTED, VALIDATION_SEED_OFFSET, TuneResult, format_progress, tune,
                       tuning_seeds, validation_seeds)
from .parametrisation import default_params, gains_from_theta, multipliers, parameter_names
from .problem import OBJECTIVES, Problem, TuneSpec, cached_controller, check_spec, objective_from_surrogates
from .report import (BEFORE_AFTER_METRICS, before_after_rows, evaluate_gains, flyable, print_before_after,
                     print_result, result_meta, summarize_rows, write_run, write_table)

__all__ = [
    "BEFORE_AFTER_METRICS", "DEFAULT_TUNING_HORIZON_S", "OBJECTIVES", "REPORTED", "Problem", "TuneResult",
    "TuneSpec", "before_after_rows", "cached_controller", "check_spec", "default_params", "evaluate_gains",
    "flyable", "format_progress", "gains_from_theta", "multipliers", "objective_from_surrogates",
    "parameter_names", "print_before_after", "print_result", "result_meta", "summarize_rows", "tune",
    "write_run", "write_table", "VALIDATION_SEED_OFFSET", "tuning_seeds", "validation_seeds",
]
