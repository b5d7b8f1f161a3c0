"""Randomised plants for robust tuning: every member of the tuning batch is a load mass flown by a plant
whose uncertain parameters are drawn around the nominal ones, and the held-out judgement draws new ones.

A *spread* ``s`` of a parameter draws its factor uniformly from [1 - s, 1 + s] (per entry for the (3,)
leaves ``inertia`` and ``vehicle_drag``), times the nominal value.  Draws are reproducible and disjoint:
member ``i`` of the tuning batch uses the NumPy generator seeded with ``[DRAW_STREAM, seed_i]`` where
``seed_i`` is its noise seed (``seed + i``, :func:`~quadload_jax.tune.optimise.tuning_seeds`), and a
held-out run with validation seed ``v`` (``seed + 1000 + j``) and mass index ``k`` uses
``[DRAW_STREAM, v, k]``: the held-out plants never repeat a tuning plant's draw.  The noise and turbulence
of a member come from ``jax.random.PRNGKey(seed_i)`` as before.
"""

from __future__ import annotations


import numpy as np

from ..options import parse_options
from ..model.params import Params

#: Parameters a spread may randomise: name -> (what it is, whether the plant model must enable it).
RANDOMISABLE = {
    "cable_length": "cable length L, m",
    "inertia": "principal moments of inertia (each axis drawn on its own), kg m^2",
    "motor_tau": "rotor time constant, s (needs a plant with motor dynamics)",
    "vehicle_drag": "vehicle linear drag per body axis, N s/m (needs a plant with aerodynamics)",
    "load_drag": "load quadratic drag, kg/m (needs a plant with aerodynamics)",
}
DRAW_STREAM = 7919  #: first entry of every draw's seed sequence (keeps it apart from other NumPy streams)


def parse_randomise(text: str | None) -> dict:
    """``name=spread,...`` -> ``{name: spread}`` (spreads in [0, 1)); ``None`` or ``''`` -> ``{}``.

    ValueError (one line) for an unknown name, a repeated name, a non-number or a spread outside [0, 1).
    """
    return parse_options(text, "--randomise", RANDOMISABLE, noun="parameter", check=lambda s: 0 <= s < 1,
                         requirement="must be a spread in [0, 1)")


def draw_factors(spreads: dict, seed_sequence, shapes: dict) -> dict:
    """``{name: factor array of shapes[name]}`` uniform in [1 - s, 1 + s] from ``seed_sequence`` (a list of
    ints), one generator per draw, names in sorted order (so adding a parameter never moves the others)."""
    rng = np.random.default_rng(list(seed_sequence))
    out = {}
    for name in sorted(RANDOMISABLE):
        u = rng.uniform(-1.0, 1.0, shapes[name])  # drawn even at spread 0: the stream stays aligned
        if name in spreads:
            out[name] = 1.0 + spreads[name] * u
    return out


def member_overrides(base: Params, spreads: dict, seed_sequences) -> dict:
    """Per-member parameter overrides ``{name: (B, ...) float array}`` for ``seed_sequences`` (B lists of
    ints): the nominal value of ``base`` times :func:`draw_factors`.  ``{}`` without spreads."""
    if not spreads:
        return {}
    nominal = {n: np.asarray(getattr(base, n), dtype=float) for n in RANDOMISABLE}
    shapes = {n: v.shape for n, v in nominal.items()}
    rows = [draw_factors(spreads, seq, shapes) for seq in seed_sequences]
    return {n: np.stack([nominal[n] * r[n] for r in rows]) for n in spreads}


def tuning_sequences(seeds) -> list:
    """Draw seed sequences of the tuning members (their noise seeds ``seeds``)."""
    return [[DRAW_STREAM, int(s)] for s in seeds]


def validation_sequences(masses, seeds) -> list:
    """Draw seed sequences of the held-out runs, mass-major: (mass k, validation seed v) at k N + j."""
    return [[DRAW_STREAM, int(v), k] for k in range(len(masses)) for v in seeds]


def check_model(spreads: dict, model) -> None:
    """Refuse spreads of parameters the plant model does not use (ValueError, one line)."""
    if "motor_tau" in spreads and not model.motors:
        raise ValueError("--randomise motor_tau needs a plant with motor dynamics (e.g. --plant realistic)")
    for name in ("vehicle_drag", "load_drag"):
        if name in spreads and not model.aero:
            raise ValueError(f"--randomise {name} needs a plant with aerodynamics (e.g. --plant realistic)")
