"""``quadload stability``: the sampled closed loop linearised about a hover trim (:mod:`quadload_jax.stability`).

Prints the spectral radius of one controller cycle's Jacobian (growth per cycle of the dominant mode; > 1:
unstable), that mode's frequency and, with ``--sweep NAME=start:stop:count``, the first value of the swept
parameter where the radius crosses 1.  Runs in float64 on the plant preset's vehicle (``--plant`` and its
overrides, as every command reads them: mixer, rotor lag and rate limit, drag, latency, a steady wind) with a
taut cable (a hybrid cable's taut mode: the rigid cable) and the measurement noise and turbulence left out (the
loop's fixed point and its linearisation are those of the noise-free loop).
"""

from __future__ import annotations

import argparse
import json
import math

from ..model.params import make_params
from ..presets import environment_of, params_kwargs
from ..simulation.records import SimConfig
from ..stability import critical_value, linearisable, stability, sweep
from ..sweep.grid import parse_values
from .common import (sensor_delay, CLIError, build_controller, check_liftable, check_load_masses, controller_names, grid_call,
                     measurement_noise, set_precision, vehicle_gains)
from .limits import DT_HELP, dt_float, finite_float
from .plant_options import add_preset_args, plant_model, plant_preset, vehicle_of

#: ``--sweep`` names -> the parameter they vary (:data:`quadload_jax.stability.SWEEPABLE`)
SWEEP_NAMES = {"motor-tau": "motor_tau", "load-mass": "load_mass", "cable-length": "cable_length",
               "latency": "latency"}
#: ``--sweep`` names that vary the loop's structure (a delay line's length), not a parameter: one program each
STRUCTURAL = ("latency",)
#: the laws a linearisation refuses: they switch discontinuously
DISCONTINUOUS = ("smc",)


def add_parser(subparsers):
    p = subparsers.add_parser("stability", help="linearise the sampled closed loop about a hover trim: spectral "
                                                "radius, dominant mode, critical value of a swept parameter")
    p.add_argument("--controller", required=True, help=f"one of {', '.join(controller_names())} (not the "
                                                       "discontinuous 'smc'; its 'smc-sat' and 'smc-tanh' are smooth)")
    p.add_argument("--load-mass", type=finite_float("--load-mass", 0.0, unit=" kg"), default=None,
                   help="m_L, kg (default: the vehicle's, paper 0.3), unknown to the controller")
    p.add_argument("--cable-length", type=finite_float("--cable-length", 0.0, above=True, unit=" m"), default=None,
                   help="L, m (default: the vehicle's, paper 0.5)")
    p.add_argument("--dt", type=dt_float, default=1e-3, help=DT_HELP)
    p.add_argument("--sweep", default=None, metavar="NAME=VALUES",
                   help=f"vary one of {', '.join(SWEEP_NAMES)} over VALUES (a,b,c or start:stop:count)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the text")
    add_preset_args(p)

#: the hover the loop is linearised about, m (world)
START = (0.0, 0.0, 1.5)


def _sweep_option(text: str | None):
    """``(parameter name, values)`` of ``--sweep`` or None."""
    if text is None:
        return None
    name, sep, spec = text.partition("=")
    if not sep or name.strip() not in SWEEP_NAMES:
        raise CLIError(f"--sweep must be NAME=VALUES with NAME one of {', '.join(SWEEP_NAMES)}, got {text!r}")
    values = grid_call(parse_values, spec, "--sweep")
    if len(values) > 200:
        raise CLIError(f"--sweep takes at most 200 values, got {len(values)}")
    key = SWEEP_NAMES[name.strip()]
    if key == "latency" and max(values) > 1.0:
        raise CLIError(f"--sweep latency: values must be at most 1 s, got {spec!r}")
    if any(v < 0 for v in values) or (key == "cable_length" and any(v <= 0 for v in values)):
        raise CLIError(f"--sweep {name.strip()}: values must be >= 0 (a cable length > 0), got {spec!r}")
    return key, values


def _result_dict(s) -> dict:
    return {"spectral_radius": s.spectral_radius, "dominant_hz": s.dominant_hz, "cycle_s": s.cycle_s,
            "n_states": s.n_states, "trim_residual": s.trim_residual}


def _linearised_plant(args, controller, swept, dtype):
    """``(SimConfig, Environment, preset)`` of the options for the linearisation: the preset's loop, noise-free,
    its cable taut, its wind's steady part (:func:`quadload_jax.stability.linearisable`); one line (CLIError) for
    what has no trim to linearise about."""
    plant = plant_preset(args)
    lengths = [args.cable_length] + (list(swept[1]) if swept and swept[0] == "cable_length" else [])
    if plant.ground and max(lengths) >= START[2]:
        raise CLIError(f"a {max(lengths):g} m cable puts the load on the ground below the {START[2]:g} m hover")
    taus = [plant.motor_tau] + (list(swept[1]) if swept and swept[0] == "motor_tau" else [])
    model = plant_model(args, controller, motors=any(t > 0 for t in taus))
    try:
        config, environment = linearisable(SimConfig(dt=args.dt, duration=1.0, model=model),
                                           environment_of(plant, dtype))
    except ValueError as e:
        raise CLIError(f"{'--cable' if plant.cable == 'elastic' else '--wind'}: {e}") from None
    return config, environment, plant


def _at_latency(args, params, gains, swept, latency: float, dtype):
    """:func:`~quadload_jax.stability.stability` of the loop with the measurement ``latency`` (s): the state
    sensor's, or the motion capture's with ``--sensors mocap-imu`` (its delay line's samples are states); a
    controller that predicts over the state sensor's delay is built for each."""
    at = argparse.Namespace(**{**vars(args), "latency": latency})
    controller, _ = build_controller(args.controller, dt=args.dt, x64=True, measurement_noise=measurement_noise(at),
                                     latency=sensor_delay(at))
    config, environment, _ = _linearised_plant(at, controller, swept, dtype)
    return stability(params, gains, controller, config, START, environment)


def run(args) -> int:
    if args.controller in DISCONTINUOUS:
        raise CLIError(f"--controller {args.controller}: its sign switching has no derivative at the trim; "
                       "linearise smc-sat or smc-tanh instead")
    swept = _sweep_option(args.sweep)
    vehicle = vehicle_of(args)  # --vehicle, and its load and cable where none is given
    masses = [args.load_mass] + (list(swept[1]) if swept and swept[0] == "load_mass" else [])
    check_load_masses(masses, "--load-mass" if len(masses) == 1 else "--sweep load-mass")
    check_liftable(masses, None, vehicle_name=vehicle.name)
    dtype = set_precision(True)
    # the controller every other command flies on these options: its estimator's covariances from the sensors' noise
    controller, gains = build_controller(args.controller, dt=args.dt, x64=True, measurement_noise=measurement_noise(args),
                                         latency=sensor_delay(args))
    gains = vehicle_gains(args, args.controller, gains)
    config, environment, plant = _linearised_plant(args, controller, swept, dtype)
    params = make_params(args.load_mass, cable_length=args.cable_length, dtype=dtype, **params_kwargs(plant))
    try:
        if swept is None:
            results = [stability(params, gains, controller, config, START, environment)]
        elif swept[0] in STRUCTURAL:
            results = [_at_latency(args, params, gains, swept, v, dtype) for v in swept[1]]
        else:
            results = sweep(params, gains, controller, config, swept[0], swept[1], START, environment)
    except ValueError as e:
        raise CLIError(str(e)) from None
    out = {"controller": args.controller, "plant": plant.name, "load_mass_kg": args.load_mass,
           "motor_tau_s": plant.motor_tau, "latency_s": plant.latency, "cable_length_m": args.cable_length}
    if swept is None:
        out.update(_result_dict(results[0]))
    else:
        radii = [r.spectral_radius for r in results]
        out.update(sweep=swept[0], values=list(swept[1]), spectral_radius=radii,
                   dominant_hz=[r.dominant_hz for r in results], cycle_s=results[0].cycle_s,
                   critical_value=critical_value(list(swept[1]), radii))
    _print(args, out, swept)
    return 0


def _print(args, out: dict, swept) -> None:
    if args.json:
        print(json.dumps(out))
        return
    cycle_ms = out["cycle_s"] * 1e3
    if swept is None:
        verdict = "unstable" if out["spectral_radius"] > 1.0 else "stable"
        print(f"controller {args.controller}, plant {out['plant']}, load mass {args.load_mass:g} kg, motor tau "
              f"{out['motor_tau_s']:g} s, latency {out['latency_s']:g} s: {out['n_states']} states, "
              f"cycle {cycle_ms:g} ms")
        print(f"  spectral radius  {out['spectral_radius']:.6f} per cycle ({verdict}; "
              f"{math.log(out['spectral_radius']) / out['cycle_s']:+.4g} 1/s)")
        print(f"  dominant mode    {out['dominant_hz']:.4g} Hz")
        return
    print(f"controller {args.controller}, cycle {cycle_ms:g} ms; {swept[0]} swept")
    print(f"  {swept[0]:>14s}  spectral_radius  dominant_hz")
    for v, r, f in zip(out["values"], out["spectral_radius"], out["dominant_hz"]):
        print(f"  {v:14.6g}  {r:15.6f}  {f:11.4g}")
    crit = out["critical_value"]
    print(f"  critical {swept[0]}: " + ("none in the range (the radius does not cross 1)" if crit is None
                                       else f"{crit:.6g}"))
