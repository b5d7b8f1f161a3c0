"""What a sweep computes: :class:`SweepSpec` (plain JSON, everything a worker needs to run any chunk) and
the columns of its results.csv."""

from __future__ import annotations

import hashlib
import json
from typing import NamedTuple

import jax.numpy as jnp

from ..paper import CSV_COLUMNS
from ..presets import PlantPreset, preset, reference_noise
from .grid import LOAD_MASS, MISSION_SCALE, NOISE_SCALE, PEAK_ACCEL, PLANT_COLUMNS, Grid

#: Version of the manifest and of the spec digest (a change of either's meaning, or of the results a spec
#: gives, bumps it, so that --resume never mixes chunks of two versions).  2: a scalar gain scaling of a
#: variant (smc-sat, ...) scales its family's fields only; the MPC is built for the spec's dt.  3: the
#: spec carries the plant preset, seed and settle time; the rows have the swing metrics (swing_rms_deg,
#: t_swing_settle_s), which the chunks of a version-2 sweep lack.  4: the MPC solves its QPs exactly where no
#: bound binds (its rows move by up to the old solver's error) and runs on the fast plant.
MANIFEST_VERSION = 4

#: results.csv column of the plant preset's name (only when the plant is not ``paper``).
PLANT = "plant"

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
      plant: the :class:`~quadload_jax.presets.PlantPreset` (None: ``paper``, the ideal vehicle), in the
        manifest as plain JSON (:func:`plant_to_json`).
      seed: base seed of the noise and turbulence draws (a ``seed`` axis runs seed .. seed + N - 1).
      settle_time: hover before the mission's first edge, s, excluded from the metrics (in ``duration``).
      mission: a mission spec (:func:`quadload_jax.missions.library.parse_mission`: circle, lemniscate, climb,
        waypoints:FILE) or None for the square (absent from the JSON then, so older folders resume).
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
    plant: PlantPreset | None = None
    seed: int = 0
    settle_time: float = 0.0
    mission: str | None = None

    def to_json(self) -> dict:
        d = self._asdict()
        d["controllers"] = list(self.controllers)
        d["grid"] = self.grid.to_json()
        for k in _FLOAT_FIELDS:
            d[k] = None if d[k] is None else repr(float(d[k]))
        d["plant"] = None if self.plant is None else plant_to_json(self.plant)
        d["seed"] = int(self.seed)
        d["settle_time"] = repr(float(self.settle_time))
        if self.mission is None:  # the square: as before the option existed (same digest)
            del d["mission"]
        return d

    @staticmethod
    def from_json(d: dict) -> "SweepSpec":
        d = dict(d)
        d["controllers"] = tuple(d["controllers"])
        d["grid"] = Grid.from_json(d["grid"])
        for k in _FLOAT_FIELDS:
            d[k] = None if d[k] is None else float(d[k])
        d["plant"] = None if d.get("plant") is None else plant_from_json(d["plant"])
        d["seed"] = int(d.get("seed", 0))
        d["settle_time"] = float(d.get("settle_time", 0.0))
        d["mission"] = d.get("mission")
        return SweepSpec(**d)

    def digest(self) -> str:
        """SHA-256 of everything that changes the results (controller order excluded; no plant and the
        ``paper`` preset are the same)."""
        d = self.to_json()
        d["controllers"] = sorted(d["controllers"])
        d["grid"] = self.grid.digest()
        d["plant"] = plant_to_json(self.preset())
        d["version"] = MANIFEST_VERSION
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def preset(self) -> PlantPreset:
        """The plant preset (``paper`` when none is given)."""
        return preset("paper") if self.plant is None else self.plant

    def noise_base(self) -> dict:
        """The measurement noise (standard deviations, :data:`~quadload_jax.presets.NOISE_KEYS`) of a noise
        scale of 1: the preset's, or the reference noise of its sensors when the grid has a ``noise_scale``
        axis and the preset's noise is zero (the paper preset: :data:`~quadload_jax.presets.STATE_NOISE`)."""
        noise = dict(self.preset().noise)
        if self.grid.axis(NOISE_SCALE) is not None and not any(v > 0 for v in noise.values()):
            noise = reference_noise(self.preset())
        return noise

    def dtype(self):
        """The dtype every array of the sweep is built in."""
        return jnp.float64 if self.x64 else jnp.float32

    def metric_format(self) -> str:
        """``format`` spec of the metric cells: every digit the dtype holds (9 in float32, 17 in float64)."""
        return ".17g" if self.x64 else ".9g"


def plant_to_json(p: PlantPreset) -> dict:
    """A preset as plain JSON (floats as exact Python reprs, ``inf`` included)."""
    r = lambda v: repr(float(v))  # noqa: E731
    return {"name": p.name, "mixer": p.mixer, "motor_tau": r(p.motor_tau), "motor_rate_max": r(p.motor_rate_max),
            "vehicle_drag": [r(v) for v in p.vehicle_drag], "load_drag": r(p.load_drag),
            "noise": {k: r(v) for k, v in sorted(p.noise.items())}, "latency": r(p.latency), "wind": p.wind,
            "cable": p.cable, "ground": bool(p.ground),
            **({} if p.sensors == "state" else {"sensors": p.sensors, "mocap_hz": r(p.mocap_hz),
                                                "imu_hz": r(p.imu_hz), "imu_latency": r(p.imu_latency)}),
            **({} if p.motor_tau_down is None else {"motor_tau_down": r(p.motor_tau_down)}),
            **({} if p.vehicle == "paper" else {"vehicle": p.vehicle})}


def plant_from_json(d: dict) -> PlantPreset:
    """Inverse of :func:`plant_to_json` (a file without a cable: rigid, no ground; without sensors: the state
    sensor; without a vehicle: ``paper``; without ``motor_tau_down``: a symmetric lag)."""
    return PlantPreset(name=d["name"], mixer=d["mixer"], motor_tau=float(d["motor_tau"]),
                       motor_rate_max=float(d["motor_rate_max"]),
                       vehicle_drag=tuple(float(v) for v in d["vehicle_drag"]), load_drag=float(d["load_drag"]),
                       noise={k: float(v) for k, v in d["noise"].items()}, latency=float(d["latency"]),
                       wind=d["wind"], cable=d.get("cable", "rigid"), ground=bool(d.get("ground", False)),
                       sensors=d.get("sensors", "state"), mocap_hz=float(d.get("mocap_hz", 120.0)),
                       imu_hz=float(d.get("imu_hz", 1000.0)), imu_latency=float(d.get("imu_latency", 0.001)),
                       motor_tau_down=None if d.get("motor_tau_down") is None else float(d["motor_tau_down"]),
                       vehicle=d.get("vehicle", "paper"))


def columns(spec: SweepSpec) -> tuple:
    """results.csv columns: controller, member_id, ``plant`` (the preset's name, only when it is not
    ``paper``), the plant columns, the other grid columns in grid order (mission scale, realistic plant
    axes, gain scalings, seed; a ``peak_accel`` axis comes with the member's ``mission_scale`` before it),
    then :data:`quadload_jax.paper.CSV_COLUMNS` (load_estimate, e_max_m, phi_max_deg, t_smax_s, status,
    ...)."""
    grid_cols = tuple(c for c in spec.grid.columns(spec.controllers) if c not in PLANT_COLUMNS)
    if PEAK_ACCEL in grid_cols:
        i = grid_cols.index(PEAK_ACCEL)
        grid_cols = grid_cols[:i] + (MISSION_SCALE,) + grid_cols[i:]
    rest = tuple(c for c in CSV_COLUMNS if c not in ("controller", LOAD_MASS))
    plant = (PLANT,) if spec.preset().name != "paper" else ()
    return ("controller", "member_id") + plant + PLANT_COLUMNS + grid_cols + rest

