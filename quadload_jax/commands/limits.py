"""The bounded options' argparse types: each option's limit (a constant of :mod:`quadload_jax.options`,
docs/inputs.md) checked once, where argparse reads the option, so every command that takes it refuses a bad
value alike, before anything runs or is written (argparse turns the message into one line, exit 2)."""

from __future__ import annotations

import argparse
import math

from ..options import DT_MAX, DT_MIN, SEED_LIMIT


def finite_float(name, low=None, high=None, *, above: bool = False, unit: str = ""):
    """argparse ``type`` for a finite float option ``name``, at least ``low`` (more than it with ``above``)
    and at most ``high`` where given (``unit``: of the messages, ``' s'``): the one check of the option."""

    def conv(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{name} must be finite, got {text!r}")
        if low is not None and not (v > low if above else v >= low):
            raise argparse.ArgumentTypeError(f"{name} must be {'>' if above else '>='} {low:g}{unit}, got {text}")
        if high is not None and not v <= high:
            raise argparse.ArgumentTypeError(f"{name} must be at most {high:g}{unit}, got {text}")
        return v

    return conv


def whole_int(name, low: int, high: int | None = None):
    """argparse ``type`` for a whole-number option ``name`` within ``low`` .. ``high`` (where given)."""

    def conv(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a whole number, got {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{name} must be >= {low}, got {v}")
        if high is not None and v > high:
            raise argparse.ArgumentTypeError(f"{name} must be at most {high:.3g}, got {v}")
        return v

    return conv


def seed_int(text) -> int:
    """argparse ``type`` of ``--seed``: a whole number 0 <= seed < 2^31 (every command alike)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seed must be a whole number, got {text!r}") from None
    if not 0 <= v < SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"--seed must satisfy 0 <= seed < 2^31, got {v}")
    return v


def dt_float(text) -> float:
    """argparse ``type`` of ``--dt``: a physics step within [:data:`DT_MIN`, :data:`DT_MAX`] s."""
    v = finite_float("--dt", 0.0, above=True, unit=" s")(text)
    if v < DT_MIN:
        raise argparse.ArgumentTypeError(f"--dt {v:g} s is too fine: at least {DT_MIN:g} s")
    if v > DT_MAX:
        raise argparse.ArgumentTypeError(f"--dt {v:g} s is too coarse: the bound for a stable, accurate loop is "
                                         f"{DT_MAX} s")
    return v


#: ``--dt``'s help (every command that takes it).
DT_HELP = f"physics step, s (1e-3; {DT_MIN:g} .. {DT_MAX})"
