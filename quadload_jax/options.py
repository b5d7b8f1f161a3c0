"""The command line's inputs: ``key=value,...`` option lists of its spec strings (mission options
``circle:radius=1``, scenario options ``pickup:rate=0.2``, ``--randomise cable_length=0.2``, ``--noise
pos=0.001``; one parser, so every spec reads and fails the same way), the limits every input is held to
(one constant per class, docs/inputs.md) and the bounded read of an input file."""

from __future__ import annotations

import math
import os
from typing import Callable, Iterable, Mapping

# ---------------------------------------------------------------------------------------------------------
# Limits (docs/inputs.md): fixed per class and portable, never derived from this machine's free memory.
# Each option is checked against its class in one place, where the command line parses it.

#: Longest simulated span, s: a run, a settle hover, a mission, a scenario, a tuning horizon, a hold.
MAX_RUN_TIME = 1e6
#: Shortest and longest physics step, s.  Below 1e-5 s a run is mostly round-off.  PD is stable up to ~0.1 s
#: (saturates at 0.12 s), but the metrics move by ~5 % at 10 ms against 1 ms and the 'sign' SMC chatters in
#: proportion to dt: 20 ms is the upper bound.
DT_MIN = 1e-5
DT_MAX = 0.02
#: Most physics steps of one run: the rollout counts its steps in int32 (2^31 - 1).
MAX_STEPS = 10**9
#: Most logged samples of a run that keeps its log (``simulate``, a scenario sweep's members).
MAX_LOG_SAMPLES = 10**7
#: Longest measurement latency, s: the delay line holds latency / control period samples per run.
MAX_LATENCY = 1.0
#: Most runs of one sweep or study (all controllers' members together), and most values of one grid axis.
MAX_GRID_RUNS = 10**7
#: Seeds are whole numbers 0 <= seed < SEED_LIMIT, for every command (and every seed a command derives).
SEED_LIMIT = 2**31
#: Largest input file (a waypoints CSV, a gains JSON), bytes (10 MB).
MAX_FILE_BYTES = 10**7
#: Most waypoints of a minimum-snap mission (a dense solve of 8 per segment unknowns).
MAX_WAYPOINTS = 256
#: Smallest step between two times of a mission file, s, in the run's dtype (1 ms, the default dt).
MIN_TIME_SPACING = 1e-3
#: Lightest load mass, kg (1 mg; far above float32's smallest normal, 1.2e-38, so it never becomes 0).
MIN_LOAD_MASS = 1e-6
#: Range of a gain scale factor: > 0 (a zero or negative gain is not a controller) and within 1e+-6 of the
#: gains, so a scaled gain stays a finite float32.
GAIN_SCALE_MIN, GAIN_SCALE_MAX = 1e-6, 1e6
#: CPU devices one host may be split into: this many per core of the machine (``os.cpu_count()``), and at
#: least :data:`MIN_CPU_DEVICE_CAP` (XLA aborts near a thousand).
CPU_DEVICES_PER_CORE = 4
MIN_CPU_DEVICE_CAP = 8
#: A mission may ask this much (relative) more than the rotors' thrust limit at its peak instant: the
#: paper's square with Table 1's 0.6 kg asks 5e-6 more (a saturation the run flags), 1e9 m edges 1e9.
REACH_MARGIN = 1e-4


def max_cpu_devices() -> int:
    """The most CPU devices ``--cpu-devices`` may ask for on this machine."""
    return max(MIN_CPU_DEVICE_CAP, CPU_DEVICES_PER_CORE * (os.cpu_count() or 1))


def read_limited(path: str, what: str, limit: int = MAX_FILE_BYTES) -> bytes:
    """The bytes of the file ``path`` (``what``: its name in messages), refused (ValueError, one line) when
    it holds more than ``limit`` bytes: its size is checked before reading, and at most ``limit + 1`` bytes
    are read (a device such as ``/dev/zero``, or a pipe, has no size)."""
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            data = fh.read(limit + 1) if size <= limit else b""
    except OSError as e:
        raise ValueError(f"cannot read {what} {path!r}: {e.strerror or e}") from None
    if size > limit or len(data) > limit:
        raise ValueError(f"{what} {path!r} is larger than {limit / 1e6:g} MB (the limit of an input file)")
    return data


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


def whole_number(text: str, error, not_whole: str, low: int, too_small, high: int, too_large) -> int:
    """``int(text)`` within ``low .. high``; otherwise ``error`` (an exception class) with the message
    ``not_whole`` (not a whole number), ``too_small(n)`` (below ``low``) or ``too_large(n)`` (above ``high``)."""
    try:
        n = int(text)
    except ValueError:
        raise error(not_whole) from None
    if n < low:
        raise error(too_small(n))
    if n > high:
        raise error(too_large(n))
    return n
