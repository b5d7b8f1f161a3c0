"""``key=value,...`` option lists of the command line's spec strings: mission options (``circle:radius=1``),
scenario options (``pickup:rate=0.2``), ``--randomise cable_length=0.2`` and ``--noise pos=0.001``.  One
parser, so every spec reads and fails the same way."""

from __future__ import annotations

import math
from typing import Callable, Iterable, Mapping


def parse_options(body: str, what: str, keys: Iterable[str], *, noun: str = "option",
                  check: Callable[[float], bool] | None = None, requirement: str = "",
                  words: Mapping[str, Iterable[str]] | None = None) -> dict:
    """The options given in ``body`` (``'k=v,k=v'``; blanks and empty items ignored) as ``{key: value}``
    in the order given.

    Args:
      body: the text after the spec's name (``'radius=1,period=8'``); ``''`` or ``None`` gives ``{}``.
      what: the start of every message, naming the spec (``'mission circle'``, ``'--randomise'``).
      keys: the allowed keys, in the order the messages list them.
      noun: what a key is called in the messages (``'option'``, ``'parameter'``, ``'key'``).
      check: a predicate every number must pass (after the always-applied finiteness check), with
        ``requirement`` the phrase of its message (``'must be positive'``).
      words: ``{key: words}``, lower-case words a key takes instead of a number (``{'yaw': ['heading']}``);
        returned as the lower-case word.

    Values are floats (or a word of ``words``).  ValueError, one line that names the spec and the item, for
    an item without ``=``, an unknown or repeated key, a value that is not a number, not finite, or fails
    ``check``.
    """
    keys = tuple(keys)
    words = {k: tuple(w) for k, w in (words or {}).items()}
    out = {}
    for item in filter(None, (x.strip() for x in str(body or "").split(","))):
        key, eq, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or key not in keys:
            raise ValueError(f"{what}: unknown {noun} {item!r}; use key=value with key in {', '.join(keys)}")
        if key in out:
            raise ValueError(f"{what} gives {key} twice")
        if value.lower() in words.get(key, ()):
            out[key] = value.lower()
            continue
        v = finite_number(value, f"{what}: {key}")
        if check is not None and not check(v):
            raise ValueError(f"{what}: {key} {requirement}, got {v:g}")
        out[key] = v
    return out


def finite_number(text: str, what: str) -> float:
    """``float(text)``, or ValueError ``'<what> must be a number, got ...'`` / ``'... must be finite ...'``."""
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{what} must be a number, got {text!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite, got {v}")
    return v
