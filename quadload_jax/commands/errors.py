"""The command line's user errors: :class:`CLIError` (printed by :func:`quadload_jax.cli.main` as one line,
exit code 2) and the argparse :class:`Parser` that raises it."""

from __future__ import annotations

import argparse
import math


class CLIError(Exception):
    """A user error: printed as one line, exit code 2."""


class Parser(argparse.ArgumentParser):
    """argparse parser whose errors raise :class:`CLIError` (one line, exit 2) instead of printing usage."""

    def error(self, message):
        raise CLIError(message)


def nonnegative_number(text: str, not_a_number: str, out_of_range: str) -> float:
    """``float(text)`` if it is finite and >= 0; else :class:`CLIError` with ``not_a_number`` (not a number)
    or ``out_of_range`` (infinite, NaN or negative)."""
    try:
        value = float(text)
    except ValueError:
        raise CLIError(not_a_number) from None
    if not (math.isfinite(value) and value >= 0):
        raise CLIError(out_of_range)
    return value
