"""Gradient-based autotuning (optax) of the PD and SMC cascades' gains and the MPC's weights, robust over a
batch of load masses and, optionally, randomised plants.

What is tuned: log-gains, as the controller registry's ``tunable`` entries list them; by default x and y
(and roll and pitch) tied because the square mission is symmetric in them, ``params=('full',)`` for every
gain on its own (PD's 12)::

    pd : kp_xy, kp_z, kd_xy, kd_z, kp_att, kd_att; full: kp_x..kd_yaw (12)
    smc: k_att, lam_att (roll = pitch), k_xy, lam_xy, k_z, lam_z
    mpc: s_tilt, s_thrust, s_att, s_yaw (QP move weights against Y), w_dist_xy, w_dist_z (the estimator's
         disturbance covariance), y_xy, y_z, y_att, y_yaw (output weights)

By default PD tunes kp_xy, kd_xy, kp_att, kd_att, SMC its surface slopes lam_att, lam_xy and the MPC
s_tilt, s_att, w_dist_xy; the altitude loop's only when an objective measures the altitude ('e_z',
'e_rms'; :func:`default_params` says why).  SMC is tuned with the boundary-layer switching ('sat'): 'sign'
has zero gradient.  The MPC's gradient runs through its unrolled fast-gradient QPs and the predictor gain's
implicit derivative (:func:`quadload_jax.controllers.kalman.disturbance_gains`).

Modules, one concern each:

* :mod:`.parametrisation`: theta <-> gains, ``gain = base * exp(B tanh(theta / B))``, ``B = log(bound)``.
* :mod:`.problem`: :class:`TuneSpec`, the robust surrogate objective and :class:`Problem` (value and
  forward- or reverse-mode gradient through the batched closed loop, jitted).
* :mod:`.optimise`: :func:`tune`, Adam with clipping and a cosine schedule, :class:`TuneResult`.
* :mod:`.objectives`: smooth objectives that are their own metric (RMS tracking error, swing, effort).
* :mod:`.robust`: randomised plants (relative spreads of cable length, inertia, motor lag, drag).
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
from .parametrisation import (coordinate_names, default_params, expand_params, gains_from_multipliers, gains_from_theta, multipliers,
                              param_sets, parameter_names)
from .problem import (GRADIENT_MODES, OBJECTIVES, Problem, TuneSpec, cached_controller, check_spec,
                      objective_from_surrogates)
from .robust import RANDOMISABLE, member_overrides, parse_randomise
from .report import (BEFORE_AFTER_METRICS, before_after_rows, evaluate_gains, flyable, print_before_after,
                     print_result, result_meta, summarize_rows, write_run, write_table)

__all__ = [
    "BEFORE_AFTER_METRICS", "DEFAULT_TUNING_HORIZON_S", "GRADIENT_MODES", "OBJECTIVES", "REPORTED", "Problem",
    "TuneResult",
    "TuneSpec", "before_after_rows", "cached_controller", "check_spec", "default_params", "evaluate_gains",
    "flyable", "format_progress", "gains_from_theta", "multipliers", "objective_from_surrogates",
    "parameter_names", "print_before_after", "print_result", "result_meta", "summarize_rows", "tune",
    "write_run", "write_table", "VALIDATION_SEED_OFFSET", "tuning_seeds", "validation_seeds", "expand_params",
    "param_sets", "gains_from_multipliers", "coordinate_names", "RANDOMISABLE", "member_overrides", "parse_randomise",
]
