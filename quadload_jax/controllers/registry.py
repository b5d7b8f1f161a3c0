"""The controllers, each described once: how to build it, its gains, which gains a file holds, which a
scalar gain scaling multiplies, which the tuner moves.

Everything that needs to know about controllers (the command line, batches, sweeps, gains files, the
tuner) reads :data:`REGISTRY`; adding a controller means adding its module here in ``controllers/`` and
one :class:`ControllerEntry` below.

Names: a *family* (``pd``, ``smc``, ``mpc``) is one controller design with one gains type; a *variant*
(``smc-sat``, ``smc-tanh``, ``mpc-plain``) is the same family built with other factory options, so that one
sweep can compare them.  Gains files and tuning are per family.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp

from ..model.params import TABLE1
from . import mpc, pd, smc
from . import mpc_actuated
from . import smc_adaptive
from . import pid_antiswing

#: Gains fields no scaling or tuning ever touches: the controller's knowledge and its command limits.
KNOWLEDGE_FIELDS = ("load_mass_estimate", "tilt_limit")


class TunableParameter(NamedTuple):
    """One coordinate the tuner moves: ``gains.<field>[indices]`` multiplied by one common factor.

    Attributes:
      name: parameter name (``kp_xy``).  field: gains field.  indices: entries of the field it scales.
      altitude: belongs to the altitude loop (tuned by default only when the altitude error is an objective).
      default: tuned when the caller does not choose the parameters.
      single: one gain entry on its own, an alternative to a tied coordinate that covers it (``kp_x`` beside
        ``kp_xy``); never tuned together with it (the tuner refuses overlaps).
    """

    name: str
    field: str
    indices: tuple
    altitude: bool = False
    default: bool = True
    single: bool = False


class ControllerEntry(NamedTuple):
    """How one family is built, stored, scaled and tuned.

    Attributes:
      family: ``pd``, ``smc`` or ``mpc``.
      factory: ``factory(**options) -> Controller``.
      default_gains: ``default_gains(dtype=None) -> gains`` (Table 2, or the MPC's documented defaults).
      gains_type: the gains NamedTuple class.
      file_fields: ``{field: (shape, kind)}`` a gains file must hold, kind ``'pos'`` (> 0), ``'nonneg'``
        (>= 0) or ``'fraction'`` (in [0, 1)); None: this family's gains are not saved to files.
      scalable: the fields a scalar ``--gain-scales`` multiplies (for the MPC the output weights, i.e. the
        move weights relative to them: a uniform scaling of every weight would change nothing).
      tunable: the :class:`TunableParameter` coordinates of the tuner (empty: not tunable).
      physics_dt_option: the factory takes ``physics_dt`` (its sample times are multiples of the step).
      switching_option: the factory takes ``switching`` (``sign``, ``sat``, ``tanh``).
      noise_option: the factory takes the measurement-noise variances ``noise_v`` (position, m^2) and
        ``noise_v_att`` (attitude, rad^2) of its estimator.
      param_sets: named sets of tunable parameters (``--params full``).
      latency_option: the factory takes ``latency`` (s): how late the state it reads is (the state sensor's
        delay), to predict the state forward over it.
    """

    family: str
    factory: Callable
    default_gains: Callable
    gains_type: type
    file_fields: dict | None
    scalable: tuple
    tunable: tuple = ()
    physics_dt_option: bool = False
    switching_option: bool = False
    noise_option: bool = False
    param_sets: dict = {}
    latency_option: bool = False


REGISTRY = {
    "pd": ControllerEntry(
        family="pd", factory=pd.make_pd, default_gains=pd.pd_gains, gains_type=pd.PDGains,
        file_fields={
            "kp_pos": ((3,), "pos"), "kd_pos": ((3,), "pos"), "kp_att": ((3,), "pos"),
            "kd_att": ((3,), "pos"), "load_mass_estimate": ((), "nonneg"), "tilt_limit": ((), "pos"),
        },
        scalable=("kp_pos", "kd_pos", "kp_att", "kd_att"),
        tunable=(
            TunableParameter("kp_xy", "kp_pos", (0, 1)),
            TunableParameter("kp_z", "kp_pos", (2,), altitude=True),
            TunableParameter("kd_xy", "kd_pos", (0, 1)),
            TunableParameter("kd_z", "kd_pos", (2,), altitude=True),
            TunableParameter("kp_att", "kp_att", (0, 1)),
            TunableParameter("kd_att", "kd_att", (0, 1)),
            # one gain each (the 12 of --params full): a mission without the square's x/y symmetry
            *(TunableParameter(f"{k}_{ax}", f, (i,), default=False, single=True)
              for k, f, axes in (("kp", "kp_pos", "xy"), ("kd", "kd_pos", "xy")) for i, ax in enumerate(axes)),
            *(TunableParameter(f"{k}_{ax}", f, (i,), default=False, single=True)
              for k, f in (("kp", "kp_att"), ("kd", "kd_att")) for i, ax in enumerate(("roll", "pitch", "yaw"))),
        ),
        param_sets={"full": ("kp_x", "kp_y", "kp_z", "kd_x", "kd_y", "kd_z", "kp_roll", "kp_pitch", "kp_yaw",
                             "kd_roll", "kd_pitch", "kd_yaw")},
    ),
    "smc": ControllerEntry(
        family="smc", factory=smc.make_smc, default_gains=smc.smc_gains, gains_type=smc.SMCGains,
        file_fields={
            "k": ((6,), "pos"), "lam": ((6,), "pos"), "boundary_layer": ((6,), "pos"),
            "load_mass_estimate": ((), "nonneg"), "tilt_limit": ((), "pos"), "rate_filter_tau": ((), "nonneg"),
        },
        scalable=("k", "lam"),
        # The switching gains k are not tuned by default: the gradient comes from the boundary-layer law,
        # where k acts only as k / Phi inside the layer, and what it learns does not transfer to 'sign'
        # (docs/autotuning.md).
        tunable=(
            TunableParameter("k_att", "k", (0, 1), default=False),
            TunableParameter("lam_att", "lam", (0, 1)),
            TunableParameter("k_xy", "k", (3, 4), default=False),
            TunableParameter("lam_xy", "lam", (3, 4)),
            TunableParameter("k_z", "k", (5,), altitude=True, default=False),
            TunableParameter("lam_z", "lam", (5,), altitude=True),
        ),
        switching_option=True,
        param_sets={"full": ("k_att", "lam_att", "k_xy", "lam_xy", "k_z", "lam_z")},
    ),
    "mpc": ControllerEntry(
        family="mpc", factory=mpc.make_mpc, default_gains=mpc.mpc_gains, gains_type=mpc.MPCGains,
        file_fields={
            "y_trans": ((3,), "pos"), "s_trans": ((3,), "pos"), "y_rot": ((3,), "pos"), "s_rot": ((3,), "pos"),
            "load_mass_estimate": ((), "nonneg"), "tilt_limit": ((), "pos"), "thrust_margin": ((), "fraction"),
            "thrust_min": ((), "fraction"), "yaw_share": ((), "fraction"), "disturbance_cov_scale": ((3,), "pos"),
        },
        scalable=("y_trans", "y_rot"), physics_dt_option=True, noise_option=True,
        # Per axis only the ratio S / Y shapes the QP's solution (and, with the Jacobi scaling, its
        # iterates), so the move weights are tuned against Y = 1; the y_* coordinates exist for --params.
        tunable=(
            TunableParameter("s_tilt", "s_trans", (0, 1)),
            TunableParameter("s_thrust", "s_trans", (2,), altitude=True),
            TunableParameter("s_att", "s_rot", (0, 1)),
            TunableParameter("s_yaw", "s_rot", (2,), altitude=True, default=False),
            TunableParameter("w_dist_xy", "disturbance_cov_scale", (0, 1)),
            TunableParameter("w_dist_z", "disturbance_cov_scale", (2,), altitude=True),
            TunableParameter("y_xy", "y_trans", (0, 1), default=False),
            TunableParameter("y_z", "y_trans", (2,), altitude=True, default=False),
            TunableParameter("y_att", "y_rot", (0, 1), default=False),
            TunableParameter("y_yaw", "y_rot", (2,), altitude=True, default=False),
        ),
        param_sets={"full": ("s_tilt", "s_thrust", "s_att", "s_yaw", "w_dist_xy", "w_dist_z")},
    ),
    "mpc-actuated": ControllerEntry(
        family="mpc-actuated", factory=mpc_actuated.make_mpc_actuated,
        default_gains=mpc_actuated.mpc_actuated_gains, gains_type=mpc_actuated.ActuatedMPCGains,
        file_fields={
            "y_pos": ((3,), "pos"), "y_vel": ((3,), "nonneg"), "s_move": ((3,), "pos"), "kp_att": ((3,), "pos"),
            "kd_att": ((3,), "pos"), "load_mass_estimate": ((), "nonneg"), "tilt_limit": ((), "pos"),
            "thrust_margin": ((), "fraction"), "thrust_min": ((), "fraction"), "disturbance_cov_scale": ((3,), "pos"),
        },
        scalable=("y_pos", "y_vel"), physics_dt_option=True, latency_option=True,
        # per axis only the ratios S / Y_p and Y_v / Y_p shape the QP's solution: the move and velocity weights
        # are tuned against Y_p = 1
        tunable=(
            TunableParameter("s_xy", "s_move", (0, 1)),
            TunableParameter("s_z", "s_move", (2,), altitude=True),
            TunableParameter("y_vel_xy", "y_vel", (0, 1)),
            TunableParameter("y_vel_z", "y_vel", (2,), altitude=True),
            TunableParameter("w_dist_xy", "disturbance_cov_scale", (0, 1)),
            TunableParameter("w_dist_z", "disturbance_cov_scale", (2,), altitude=True),
            TunableParameter("kp_att", "kp_att", (0, 1), default=False),
            TunableParameter("kd_att", "kd_att", (0, 1), default=False),
        ),
    ),
    "smc-adaptive": ControllerEntry(
        family="smc-adaptive", factory=smc_adaptive.make_smc_adaptive, default_gains=smc_adaptive.smc_adaptive_gains,
        gains_type=smc_adaptive.AdaptiveSMCGains,
        file_fields={
            "k": ((6,), "pos"), "lam": ((6,), "pos"), "boundary_layer": ((6,), "pos"), "lam_i": ((3,), "nonneg"),
            "integral_limit": ((3,), "pos"), "adapt_gain": ((), "nonneg"), "adapt_dead_zone": ((), "nonneg"),
            "load_mass_estimate": ((), "nonneg"), "tilt_limit": ((), "pos"), "rate_filter_tau": ((), "nonneg"),
        },
        scalable=("k", "lam"),
        # k enters inside the boundary layer only as k / Phi (as the SMC's): tuned as the loops' lam and k
        tunable=(
            TunableParameter("k_att", "k", (0, 1)),
            TunableParameter("lam_att", "lam", (0, 1)),
            TunableParameter("k_xy", "k", (3, 4)),
            TunableParameter("lam_xy", "lam", (3, 4)),
            TunableParameter("lam_i_xy", "lam_i", (0, 1)),
            TunableParameter("k_z", "k", (5,), altitude=True),
            TunableParameter("lam_z", "lam", (5,), altitude=True),
            TunableParameter("lam_i_z", "lam_i", (2,), altitude=True),
        ),
        switching_option=True,
    ),
    "pid-antiswing": ControllerEntry(
        family="pid-antiswing", factory=pid_antiswing.make_pid_antiswing,
        default_gains=pid_antiswing.pid_antiswing_gains, gains_type=pid_antiswing.PIDAntiSwingGains,
        file_fields={
            "kp_pos": ((3,), "pos"), "kd_pos": ((3,), "pos"), "ki_pos": ((3,), "nonneg"),
            "integral_limit": ((3,), "nonneg"), "kp_att": ((3,), "pos"), "kd_att": ((3,), "pos"),
            "kp_swing": ((2,), "nonneg"), "kd_swing": ((2,), "nonneg"), "observer_gain": ((2,), "nonneg"),
            "observer_damping": ((), "nonneg"), "swing_reference": ((), "nonneg"),
            "load_mass_estimate": ((), "nonneg"), "tilt_limit": ((), "pos"),
        },
        scalable=("kp_pos", "kd_pos", "ki_pos", "kp_att", "kd_att", "kp_swing", "kd_swing"),
        tunable=(
            TunableParameter("kp_xy", "kp_pos", (0, 1)),
            TunableParameter("kp_z", "kp_pos", (2,), altitude=True),
            TunableParameter("kd_xy", "kd_pos", (0, 1)),
            TunableParameter("kd_z", "kd_pos", (2,), altitude=True),
            TunableParameter("ki_xy", "ki_pos", (0, 1), default=False),
            TunableParameter("ki_z", "ki_pos", (2,), altitude=True),
            TunableParameter("kp_att", "kp_att", (0, 1)),
            TunableParameter("kd_att", "kd_att", (0, 1)),
            TunableParameter("kp_swing", "kp_swing", (0, 1)),
            TunableParameter("kd_swing", "kd_swing", (0, 1)),
        ),
    ),
}

#: name -> (family, factory options): the families under their own names, and the variants.
NAMES = {
    "pd": ("pd", {}),
    "smc": ("smc", {}),
    "mpc": ("mpc", {}),
    "smc-sat": ("smc", {"switching": "sat"}),
    "smc-tanh": ("smc", {"switching": "tanh"}),
    "mpc-plain": ("mpc", {"estimator": "plain"}),
    "mpc-actuated": ("mpc-actuated", {}),
    "smc-adaptive": ("smc-adaptive", {}),
    "pid-antiswing": ("pid-antiswing", {}),
    "pid-antiswing-observer": ("pid-antiswing", {"swing": "observer"}),
}


def controller_names() -> tuple:
    """Every name :func:`get_controller` accepts (families and variants)."""
    return tuple(NAMES)


def controller_family(name: str) -> str:
    """The family (``pd``, ``smc``, ``mpc``) of a registered name; ValueError for an unknown one."""
    if name not in NAMES:
        raise ValueError(f"unknown controller {name!r}; choose from {', '.join(NAMES)}")
    return NAMES[name][0]


def entry(name: str) -> ControllerEntry:
    """The :class:`ControllerEntry` of a name or family."""
    return REGISTRY[controller_family(name)]


def takes_switching(name: str) -> bool:
    """Whether ``--switching`` applies to ``name``: a family with a switching option, under its own name
    (a variant such as ``smc-sat`` fixes its law)."""
    return name in REGISTRY and REGISTRY[name].switching_option


def controller_options(name: str, *, physics_dt: float | None = None, switching: str | None = None,
                       measurement_noise: tuple | None = None, latency: float | None = None) -> dict:
    """Factory options of ``name``: its variant's, plus ``physics_dt`` where the family takes it,
    ``switching`` where :func:`takes_switching`, where the family has an estimator the measurement
    noise ``(position std m, attitude std rad)`` as its measurement covariances (a zero std keeps the
    estimator's default), and where it predicts over its measurement's delay the state sensor's ``latency``
    (s; :func:`quadload_jax.presets.state_latency`; 0 keeps the factory's default)."""
    family = controller_family(name)
    opts = dict(NAMES[name][1])
    if physics_dt is not None and REGISTRY[family].physics_dt_option:
        opts["physics_dt"] = physics_dt
    if measurement_noise is not None and REGISTRY[family].noise_option:
        pos_std, att_std = measurement_noise
        if pos_std > 0:
            opts["noise_v"] = float(pos_std) ** 2
        if att_std > 0:
            opts["noise_v_att"] = float(att_std) ** 2
    if switching is not None and takes_switching(name):
        opts["switching"] = switching
    if latency and REGISTRY[family].latency_option:
        opts["latency"] = float(latency)
    return opts


def get_controller(name: str, dtype=None, **options):
    """``(controller, default_gains)`` for a registered name: ``pd``, ``smc``, ``mpc``, or the variants
    ``smc-sat``, ``smc-tanh`` (boundary-layer switching) and ``mpc-plain`` (estimator without the
    disturbance state).

    ``options`` go to the family's factory on top of the variant's (e.g. ``switching='sat'`` for SMC,
    ``physics_dt=0.002`` for MPC when the physics step is not 1 ms).  ``dtype``: of the gains' leaves.
    """
    e = REGISTRY[controller_family(name)]
    return e.factory(**{**NAMES[name][1], **options}), e.default_gains(dtype=dtype)


def scalable_fields(name: str) -> tuple:
    """Fields a scalar gain scaling multiplies for ``name`` (a family or a variant: the same fields)."""
    return entry(name).scalable


def file_families() -> tuple:
    """Families whose gains can be saved to and loaded from files."""
    return tuple(f for f, e in REGISTRY.items() if e.file_fields is not None)


def tunable_families() -> tuple:
    """Families the tuner supports."""
    return tuple(f for f, e in REGISTRY.items() if e.tunable)


def with_load_estimate(gains, estimate):
    """Copy of ``gains`` with ``load_mass_estimate`` replaced (kg; may be batched)."""
    return gains._replace(load_mass_estimate=jnp.asarray(estimate, dtype=gains.load_mass_estimate.dtype))


def scaled_to_vehicle(name: str, gains, quad_mass: float, inertia, arm_length: float):
    """Default gains of ``name`` for a vehicle of mass ``quad_mass`` kg, inertia ``inertia`` (3,) kg m^2 and
    '+'-mixer arm ``arm_length`` m, from the Table 1 vehicle's: the same closed loop in its own units.

    The PD, SMC, PID and the actuated MPC work in accelerations (their laws multiply by the model's mass and
    inertia: ``controllers.laws.torque_inputs``, Eq. 13), so their gains carry over as they are.  Two gains are
    in the vehicle's units: the MPC's rotational move weights ``s_rot`` (1/N^2, 1/(N m)^2) keep its
    dimensionless r = Y b^2 dT^4 / S with the input gains b = (l/I_x, l/I_y, 1/I_z) (``mpc_weights``) by
    ``S b^2 / b_paper^2``, and the adaptive SMC's ``adapt_gain`` (kg s^2/m^2) scales with the mass, so that the
    relative mass estimate adapts at the same rate.  Returns ``gains`` itself for the Table 1 vehicle."""
    ref = (TABLE1["arm_length"] / TABLE1["inertia"][0], TABLE1["arm_length"] / TABLE1["inertia"][1],
           1.0 / TABLE1["inertia"][2])
    b = (arm_length / inertia[0], arm_length / inertia[1], 1.0 / inertia[2])
    if (quad_mass, tuple(inertia), arm_length) == (TABLE1["quad_mass"], tuple(TABLE1["inertia"]), TABLE1["arm_length"]):
        return gains
    family = controller_family(name)
    if family == "mpc":
        factor = jnp.asarray([(x / r) ** 2 for r, x in zip(ref, b)], gains.s_rot.dtype)
        return gains._replace(s_rot=gains.s_rot * factor)
    if family == "smc-adaptive":
        return gains._replace(adapt_gain=gains.adapt_gain * (quad_mass / TABLE1["quad_mass"]))
    return gains
