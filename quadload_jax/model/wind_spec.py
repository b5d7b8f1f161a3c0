"""The command line's wind descriptions (``--wind``): ``calm``, a mean wind, steps, gusts and Dryden
turbulence joined by ``+``, parsed into a :class:`~quadload_jax.model.wind.Wind`."""

from __future__ import annotations

import math
import re

from .wind import DRYDEN_ALTITUDE, W20_LEVELS, Wind, dryden_low_altitude, make_wind

def _floats(term: str, body: str, count: int, form: str) -> list:
    parts = body.split(",") if body else []
    if len(parts) != count:
        raise ValueError(f"bad wind term {term!r}: expected {form}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"bad wind term {term!r}: expected {form} (numbers)") from None
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"bad wind term {term!r}: values must be finite")
    return vals


def parse_wind(text: str, dtype=None) -> Wind:
    """Parse a command-line wind description into a :class:`Wind`.

    Terms, joined by ``+``: ``calm`` (alone); ``const:VX,VY,VZ`` or a bare number ``SPEED`` (mean wind SPEED
    m/s along +x; at most one mean term); ``step:T,VX,VY,VZ``; ``gust:T0,DURATION,VX,VY,VZ``;
    ``dryden:W20`` (W20 m/s) or ``dryden:light|moderate|severe`` (15/30/45 kn): low-altitude Dryden
    turbulence at :data:`DRYDEN_ALTITUDE` (1.5 m), with a mean wind of W20 along +x unless a mean term is
    given (at most one dryden term).  Example: ``const:3,0,0+gust:20,2,2,0,0+dryden:light``.

    Raises:
      ValueError: one line naming the bad term.
    """
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"wind must be 'calm', SPEED or terms const:/step:/gust:/dryden: joined by '+', got {text!r}")
    terms = [t.strip() for t in re.split(r"(?<![0-9.][eE])\+", text.strip())]  # not the '+' of 1e+3
    mean, steps, gusts, dryden = None, [], [], None
    for term in terms:
        kind, colon, body = term.partition(":")
        kind = kind.strip().lower()
        if kind == "calm" and not body:
            if len(terms) > 1:
                raise ValueError(f"bad wind term {term!r}: 'calm' cannot be combined with other terms")
        elif not colon and _is_number(term):
            if mean is not None:
                raise ValueError(f"bad wind term {term!r}: more than one mean-wind term (const: or SPEED)")
            mean = _floats(term, term, 1, "SPEED") + [0.0, 0.0]
        elif kind == "const":
            if mean is not None:
                raise ValueError(f"bad wind term {term!r}: more than one mean-wind term (const: or SPEED)")
            mean = _floats(term, body, 3, "const:VX,VY,VZ")
        elif kind == "step":
            t, *v = _floats(term, body, 4, "step:T,VX,VY,VZ")
            steps.append((t, v))
        elif kind == "gust":
            t0, dur, *v = _floats(term, body, 5, "gust:T0,DURATION,VX,VY,VZ")
            if dur <= 0:
                raise ValueError(f"bad wind term {term!r}: gust duration must be > 0 s")
            gusts.append((t0, dur, v))
        elif kind == "dryden":
            if dryden is not None:
                raise ValueError(f"bad wind term {term!r}: more than one dryden term")
            level = body.strip().lower()
            if level in W20_LEVELS:
                dryden = W20_LEVELS[level]
            else:
                (dryden,) = _floats(term, body, 1, "dryden:W20 (m/s) or dryden:light|moderate|severe")
                if dryden < 0:
                    raise ValueError(f"bad wind term {term!r}: W20 must be >= 0 m/s")
        else:
            raise ValueError(f"bad wind term {term!r}: expected calm, SPEED, const:, step:, gust: or dryden:")
    turbulence = None
    if dryden is not None:
        turbulence = dryden_low_altitude(DRYDEN_ALTITUDE, dryden)
        if mean is None:
            mean = [dryden, 0.0, 0.0]
    return make_wind(mean=mean if mean is not None else (0.0, 0.0, 0.0), steps=steps, gusts=gusts,
                     turbulence=turbulence, dtype=dtype)


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True
