"""What a sweep computes: :class:`SweepSpec` (plain JSON, everything a worker needs to run any chunk) and
the columns of its results.csv."""

from __future__ import annotations

import hashlib
import json
from typing import NamedTuple

import jax.numpy as jnp

from ..paper import CSV_COLUMNS
from .grid import LOAD_MASS, PLANT_COLUMNS, Grid

#: Version of the manifest and of the spec digest (a change of either's meaning, or of the results a spec
#: gives, bumps it, so that --resume never mixes chunks of two versions).  2: a scalar gain scaling of a
#: variant (smc-sat, ...) scales its family's fields only; the MPC is built for the spec's dt.
MANIFEST_VERSION = 2

_FLOAT_FIELDS = ("dt", "duration", "cable_length", "rotor_speed_max", "max_total_thrust", "edge_length", "band_deg")


class SweepSpec(NamedTuple):
    """What a sweep computes (not how it is chunked).  JSON round-trips exactly.

    Attributes:
      controllers: names in output order.  controller_options: name -> factory options (``switching``).
      grid: :class:`~quadload_jax.sweep.grid.Grid`.  dt, duration: s.  log_every: name -> physics steps per
      sample.  cable_length: base L, m.  rotor_speed_max: base per-rotor limit, rad/s (None: the default,
      inf: none).  max_total_thrust: base total thrust limit, N (alternative to rotor_speed_max).
      edge_length: m.  band_deg: stabilisation band, deg.  load_estimate: 'none' or 'true'.
      x64: float64 (the process, or a Ray worker, must run JAX with x64 enabled).
      gains: controller family -> gains fields (from gains files); None: the registry's defaults (Table 2).
    """

    controllers: tuple
    controller_options: dict
    grid: Grid
    dt: float
    duration: float
    log_every: dict
    cable_length: float = 0.5
    rotor_speed_max: float | None = None
    max_total_thrust: float | None = None
    edge_length: float = 1.0
    band_deg: float = 0.2
    load_estimate: str = "none"
    x64: bool = False
    gains: dict | None = None

    def to_json(self) -> dict:
        d = self._asdict()
        d["controllers"] = list(self.controllers)
        d["grid"] = self.grid.to_json()
        for k in _FLOAT_FIELDS:
            d[k] = None if d[k] is None else repr(float(d[k]))
        return d

    @staticmethod
    def from_json(d: dict) -> "SweepSpec":
        d = dict(d)
        d["controllers"] = tuple(d["controllers"])
        d["grid"] = Grid.from_json(d["grid"])
        for k in _FLOAT_FIELDS:
            d[k] = None if d[k] is None else float(d[k])
        return SweepSpec(**d)

    def digest(self) -> str:
        """SHA-256 of everything that changes the results (controller order excluded)."""
        d = self.to_json()
        d["controllers"] = sorted(d["controllers"])
        d["grid"] = self.grid.digest()
        d["version"] = MANIFEST_VERSION
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def dtype(self):
        """The dtype every array of the sweep is built in."""
        return jnp.float64 if self.x64 else jnp.float32

    def metric_format(self) -> str:
        """``format`` spec of the metric cells: every digit the dtype holds (9 in float32, 17 in float64)."""
        return ".17g" if self.x64 else ".9g"


def columns(spec: SweepSpec) -> tuple:
    """results.csv columns: controller, member_id, the plant columns, the gain-scale columns, then
    :data:`quadload_jax.paper.CSV_COLUMNS` (load_estimate, e_max_m, phi_max_deg, t_smax_s, status, ...)."""
    gain_cols = tuple(c for c in spec.grid.columns(spec.controllers) if c not in PLANT_COLUMNS)
    rest = tuple(c for c in CSV_COLUMNS if c not in ("controller", LOAD_MASS))
    return ("controller", "member_id") + PLANT_COLUMNS + gain_cols + rest

