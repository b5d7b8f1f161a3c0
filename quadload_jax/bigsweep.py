"""Dense sweeps that scale: ``quadload sweep`` over grids of load mass, cable length, thrust limit and gain
scalings, run as batched chunks that are written as they finish and can be resumed.

How a sweep runs (see docs/sweeps.md):

* The grid (:mod:`quadload_jax.grid`) is flattened per controller into members with stable ids.
* Members are run in chunks of a fixed *batch shape* C (one compiled, jitted, vmapped call each: the
  metrics are accumulated online in the scan's carry, so memory does not grow with the number of time
  steps).  C is sized to the memory available (the compiled program's own memory analysis is checked; an
  estimate from the carry's size picks the first candidate) or set with ``--chunk-size``.  The last chunk
  is padded to C by repeating its last member, so every chunk runs the *same* program: a member's result
  does not depend on which chunk it falls in, or on whether the sweep was interrupted.
* The batch axis is sharded over all local devices (``jax.sharding.NamedSharding`` on a 1-D mesh ``batch``;
  C is a multiple of the device count).  The partitioned program needs no communication.
* Each finished chunk is written atomically to ``OUT/chunks/<controller>-<index>.csv`` (temporary file,
  fsync, ``os.replace``), then the manifest ``OUT/manifest.json`` (spec, its SHA-256, the batch shape per
  controller, the chunk ids done) is rewritten the same way.  ``--resume`` skips the chunks the manifest
  lists; a kill loses at most the chunk in flight.  At the end the chunks are merged into
  ``OUT/results.csv`` sorted by controller (in ``--controllers`` order) and member id.
* A member that diverges, goes slack or lifts its load is flagged in its ``status``/``status_text`` and keeps
  its row; the rollout freezes its state so the other members of its chunk are unaffected.
* ``--runner ray`` sends the chunks as Ray tasks instead (:mod:`quadload_jax.ray_runner`); the files are the
  same.

With the paper's masses (or any short list of masses and nothing else varied) the tables of
:func:`quadload_jax.paper.print_tables` are printed and ``--figures`` writes the Figs. 5-11 analogues with
:func:`quadload_jax.plots.comparison_figures`.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import sys
import tempfile
import time
from typing import NamedTuple

import numpy as np

from . import grid as _grid
from .grid import GridError

MANIFEST = "manifest.json"
CHUNK_DIR = "chunks"
RESULTS = "results.csv"
RESULTS_JSON = "results.json"
#: results.json is written besides results.csv up to this many rows.
JSON_MAX_ROWS = 100_000
MANIFEST_VERSION = 1
#: Default largest batch per device (members in one call).  On CPU the throughput peaks near 256 members
#: (their working set stays in L2; benchmarks/bench_sweep.py, section sizes) and smaller chunks lose less
#: on a kill; on accelerators larger batches pay.
DEFAULT_CAP_PER_DEVICE = {"cpu": 256}
DEFAULT_CAP_ACCEL = 16384
#: Fraction of the available memory one batched call may use by default.
DEFAULT_MEMORY_FRACTION = 0.5
#: Lane multiple the per-device batch is rounded up to (vector width; keeps members in vector code).
LANES = 8
#: Tables are printed when only the load mass varies and there are at most this many masses.
TABLE_MAX_MASSES = 64


def _cli_module():
    """quadload_jax.cli, imported late (cli imports this module), and the very module object that runs as
    ``python -m quadload_jax.cli`` when it does, so that its ``except CLIError`` catches ours."""
    from . import _legacy_cli

    return _legacy_cli


class _CLIProxy:
    def __getattr__(self, name):
        return getattr(_cli_module(), name)


_cli = _CLIProxy()


class SweepError(Exception):
    """A sweep that cannot go on (bad output folder, a manifest of another sweep, failed chunks)."""


# --------------------------------------------------------------------------------------------------------
# The sweep's specification: everything a worker needs to run any chunk (plain JSON).


class SweepSpec(NamedTuple):
    """What a sweep computes (not how it is chunked).  JSON round-trips exactly.

    Attributes:
      controllers: names in output order.  controller_options: name -> factory options (``switching``).
      grid: :class:`~quadload_jax.grid.Grid`.  dt, duration: s.  log_every: name -> physics steps per sample.
      cable_length: base L, m.  rotor_speed_max: base per-rotor limit, rad/s (None: the default, inf: none).
      max_total_thrust: base total thrust limit, N (alternative to rotor_speed_max).  edge_length: m.
      band_deg: stabilisation band, deg.  load_estimate: 'none' or 'true'.  x64: float64.
    """

    controllers: tuple
    controller_options: dict
    grid: _grid.Grid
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
    gains: dict | None = None  #: controller family -> gains fields (from --gains files); None: Table 2

    def to_json(self) -> dict:
        d = self._asdict()
        d["controllers"] = list(self.controllers)
        d["grid"] = self.grid.to_json()
        for k in ("dt", "duration", "cable_length", "rotor_speed_max", "max_total_thrust", "edge_length",
                  "band_deg"):
            d[k] = None if d[k] is None else repr(float(d[k]))
        return d

    @staticmethod
    def from_json(d: dict) -> "SweepSpec":
        d = dict(d)
        d["controllers"] = tuple(d["controllers"])
        d["grid"] = _grid.Grid.from_json(d["grid"])
        for k in ("dt", "duration", "cable_length", "rotor_speed_max", "max_total_thrust", "edge_length",
                  "band_deg"):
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
        import jax.numpy as jnp

        return jnp.float64 if self.x64 else jnp.float32


def columns(spec: SweepSpec) -> tuple:
    """results.csv columns: controller, member_id, the plant columns, the gain-scale columns, then
    :data:`quadload_jax.paper.CSV_COLUMNS` (load_estimate, e_max_m, phi_max_deg, t_smax_s, status, ...)."""
    from .paper import CSV_COLUMNS

    plant_cols = (_grid.LOAD_MASS, _grid.CABLE_LENGTH, _grid.MAX_THRUST, _grid.ROTOR_SPEED_MAX)
    gain_cols = tuple(c for c in spec.grid.columns(spec.controllers) if c not in plant_cols)
    rest = tuple(c for c in CSV_COLUMNS if c not in ("controller", _grid.LOAD_MASS))
    return ("controller", "member_id") + plant_cols + gain_cols + rest


# --------------------------------------------------------------------------------------------------------
# Files: atomic writes, manifest, chunks.


def atomic_write(path: str, data: bytes | str) -> None:
    """Write ``data`` to a temporary file beside ``path``, fsync it, rename it into place."""
    parent = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=parent, prefix=".tmp-", suffix=os.path.splitext(path)[1])
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data.encode() if isinstance(data, str) else data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:  # make the rename itself durable
        dfd = os.open(parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def chunk_id(controller: str, index: int) -> str:
    return f"{controller}-{index:06d}"


def chunk_path(out_dir: str, cid: str) -> str:
    return os.path.join(out_dir, CHUNK_DIR, cid + ".csv")


def read_manifest(out_dir: str) -> dict | None:
    path = os.path.join(out_dir, MANIFEST)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError) as e:
        raise SweepError(f"cannot read the manifest {path}: {e}") from None


def write_manifest(out_dir: str, manifest: dict) -> None:
    manifest["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    atomic_write(os.path.join(out_dir, MANIFEST), json.dumps(manifest, indent=1))


def rows_to_csv(rows, cols) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def read_csv_rows(path: str) -> list:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


_INT_COLS = ("member_id", "status")
_STR_COLS = ("controller", "load_estimate", "status_text")


def typed_row(row: dict) -> dict:
    """A results.csv row (strings) as Python values (ints, floats, None for empty cells)."""
    out = {}
    for k, v in row.items():
        if k in _STR_COLS:
            out[k] = v
        elif v == "" or v is None:
            out[k] = None
        elif k in _INT_COLS:
            out[k] = int(v)
        else:
            out[k] = float(v)
    return out


# --------------------------------------------------------------------------------------------------------
# Devices and memory.


def local_devices():
    import jax

    return list(jax.local_devices())


def available_memory_per_device(devices) -> int:
    """Bytes one device can still give: the accelerator's free memory, or (CPU) MemAvailable shared."""
    d = devices[0]
    if d.platform != "cpu":
        try:
            st = d.memory_stats() or {}
        except Exception:  # noqa: BLE001 - not every backend has it
            st = {}
        if "bytes_limit" in st:
            return int(st["bytes_limit"] - st.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024 // len(devices)
    except OSError:
        pass
    return (2 << 30) // len(devices)


def round_up(n: int, k: int) -> int:
    return -(-int(n) // int(k)) * int(k)


def auto_batch_shape(n_members: int, per_member_bytes: float, budget_per_device: float, n_devices: int,
                     platform: str) -> int:
    """Members per batched call: as many as the memory budget allows, capped per device, a multiple of the
    device count (and, per device, of :data:`LANES`), never more than the sweep needs."""
    cap = DEFAULT_CAP_PER_DEVICE.get(platform, DEFAULT_CAP_ACCEL)
    by_memory = int(budget_per_device // max(per_member_bytes, 1.0))
    per_dev = max(LANES, min(cap, by_memory))
    per_dev = 1 << int(math.floor(math.log2(per_dev)))  # powers of two: the same shapes run to run
    need = round_up(-(-n_members // n_devices), LANES)
    return n_devices * max(1, min(per_dev, need))


# --------------------------------------------------------------------------------------------------------
# Running chunks.


# Compiled programs of this process, keyed by everything that defines them (controller name and options,
# config, episodes, batch shape, dtype, devices): a resumed sweep or a second runner does not recompile.
_COMPILED: dict = {}
_COMPILED_MAX = 8


class ChunkResult(NamedTuple):
    """Rows of one chunk (CSV-ready strings) and the number of members with a fatal status."""

    controller: str
    index: int
    rows: list
    n_fatal: int


class ChunkRunner:
    """Runs chunks of one controller's grid: builds the batched inputs, compiles ``run_batch`` once for the
    fixed batch shape (sharded over ``devices``), and formats the rows.

    Args:
      spec: the sweep.
      controller: a name in ``spec.controllers``.
      batch_shape: members per call (a multiple of the device count; None: sized to the memory).
      devices: the devices to shard over (default: all local devices).
      memory_budget: bytes one device may use for a call (default: half of what is available).
      keep_log: keep the logged series (for figures of single members; batch shape 1).
    """

    def __init__(self, spec: SweepSpec, controller: str, batch_shape: int | None = None, devices=None,
                 memory_budget: float | None = None, keep_log: bool = False):
        import jax

        if spec.x64:
            jax.config.update("jax_enable_x64", True)
        from .metrics import episodes
        from .mission import square_mission
        from .params import make_params
        from .rollout import SimConfig
        from .sweep import get_controller

        self.spec = spec
        self.name = controller
        self.dtype = spec.dtype()
        self.devices = list(devices) if devices is not None else local_devices()
        self.n_dev = len(self.devices)
        self.ctrl, self.gains = get_controller(controller, dtype=self.dtype,
                                               **spec.controller_options.get(controller, {}))
        from .gains_io import dict_to_gains
        from .sweep import controller_family

        fields = (spec.gains or {}).get(controller_family(controller))
        if fields:
            self.gains = dict_to_gains(controller_family(controller), fields, dtype=self.dtype)
        self.mission = square_mission(edge_length=spec.edge_length, dtype=self.dtype)
        self.base = make_params(0.3, cable_length=spec.cable_length, rotor_speed_max=spec.rotor_speed_max,
                                max_total_thrust=spec.max_total_thrust, dtype=self.dtype)
        self.config = SimConfig(dt=spec.dt, duration=spec.duration, log_every=int(spec.log_every[controller]))
        self.eps = episodes(self.mission, self.config.duration)
        self.keep_log = keep_log
        axes = spec.grid.axes_for(controller)
        self.batch_gains = spec.load_estimate == "true" or any(
            a.name == _grid.GAIN_SCALE or a.field is not None for a in axes)
        self.n_members = spec.grid.size(controller)
        self.memory_budget = (memory_budget if memory_budget is not None
                              else DEFAULT_MEMORY_FRACTION * available_memory_per_device(self.devices))
        self.per_member_estimate = self.estimate_member_bytes()
        if batch_shape is None:
            batch_shape = auto_batch_shape(self.n_members, self.per_member_estimate, self.memory_budget,
                                           self.n_dev, self.devices[0].platform)
        self.batch_shape = round_up(batch_shape, self.n_dev)
        self._exe = None
        self.compile_s = 0.0
        self.memory_bytes = None
        if self.n_dev > 1:
            from jax.sharding import Mesh, NamedSharding, PartitionSpec

            self.mesh = Mesh(np.array(self.devices), ("batch",))
            self._batched = NamedSharding(self.mesh, PartitionSpec("batch"))
            self._replicated = NamedSharding(self.mesh, PartitionSpec())
        else:
            self.mesh = None

    # -- sizes -----------------------------------------------------------------------------------------
    def estimate_member_bytes(self) -> float:
        """Rough bytes per member of one call, before compiling: 2 x the scan carry (plant state,
        controller state, online metrics) + 1 KiB of inputs, outputs and temporaries.  An upper bound of
        the compiled programs' own analysis (PD 1.3 KiB vs 0.6, SMC 1.3 vs 0.7, MPC 62 vs 53 KiB)."""
        import jax
        import jax.numpy as jnp

        from . import plant
        from .controllers.common import Observation
        from .metrics import online_init
        from .mission import reference

        def carry():
            s0 = plant.hover_state(self.base, self.mission.start)
            obs = Observation(s0, jnp.zeros(3, self.dtype))
            cs = self.ctrl.init(self.gains, self.base, obs, lambda t: reference(self.mission, t),
                                jnp.zeros((), self.dtype))
            return s0, cs, online_init(self.eps, self.dtype)

        leaves = jax.tree_util.tree_leaves(jax.eval_shape(carry))
        nbytes = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in leaves)
        return 2.0 * nbytes + 1024.0

    # -- inputs ----------------------------------------------------------------------------------------
    def member_values(self, start: int, stop: int) -> dict:
        """Grid values of members [start, stop) plus their plant values (float64, unpadded)."""
        from .params import max_total_thrust

        m = self.spec.grid.members(self.name, start, stop)
        n = stop - start
        b = float(self.base.thrust_coeff)
        if _grid.CABLE_LENGTH not in m:
            m[_grid.CABLE_LENGTH] = np.full(n, float(self.base.cable_length))
        if _grid.MAX_THRUST in m:
            m[_grid.ROTOR_SPEED_MAX] = np.sqrt(m[_grid.MAX_THRUST] / (4.0 * b))
        elif _grid.ROTOR_SPEED_MAX in m:
            m[_grid.MAX_THRUST] = 4.0 * b * m[_grid.ROTOR_SPEED_MAX] ** 2
        else:
            m[_grid.ROTOR_SPEED_MAX] = np.full(n, float(self.base.rotor_speed_max))
            m[_grid.MAX_THRUST] = np.full(n, float(max_total_thrust(self.base)))
        return m

    def inputs(self, start: int, stop: int):
        """``(params_b, gains, init_state_b, values)`` for members [start, stop), padded to the batch shape
        by repeating the last member."""
        import jax
        import jax.numpy as jnp

        from .sweep import batch_params, hover_states

        n = stop - start
        if not (0 < n <= self.batch_shape):
            raise ValueError(f"a chunk holds 1..{self.batch_shape} members, got {n}")
        vals = self.member_values(start, stop)
        pad = self.batch_shape - n

        def padded(x):
            return np.concatenate([x, np.repeat(x[-1:], pad)]) if pad else x

        masses = padded(vals[_grid.LOAD_MASS])
        params_b = batch_params(self.base, load_mass=masses, cable_length=padded(vals[_grid.CABLE_LENGTH]),
                                rotor_speed_max=padded(vals[_grid.ROTOR_SPEED_MAX]))
        s0 = hover_states(params_b, self.mission)
        gains = self.gains
        if self.batch_gains:
            c = self.batch_shape
            gains = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (c,) + jnp.shape(x)), gains)
            mult = _grid.gain_multipliers(self.spec.grid, self.name, self.gains, vals)
            fields = {}
            for f, k in mult.items():
                leaf = getattr(gains, f)
                k = jnp.asarray(padded(k), leaf.dtype).reshape((c,) + (1,) * (leaf.ndim - 1))
                fields[f] = leaf * k
            if self.spec.load_estimate == "true":
                fields["load_mass_estimate"] = jnp.asarray(masses, gains.load_mass_estimate.dtype)
            gains = gains._replace(**fields)
        mission = self.mission
        if self.mesh is not None:
            params_b = jax.device_put(params_b, self._batched)
            s0 = jax.device_put(s0, self._batched)
            gains = jax.device_put(gains, self._batched if self.batch_gains else self._replicated)
            mission = jax.device_put(mission, self._replicated)
        return params_b, gains, mission, s0, vals

    # -- compile and run -------------------------------------------------------------------------------
    def _lower(self, args):
        from .sweep import run_batch

        params_b, gains, mission, s0 = args
        return run_batch.lower(params_b, gains, mission, s0, self.ctrl, self.config, episodes=self.eps,
                               keep_log=self.keep_log, batch_gains=self.batch_gains, band_deg=self.spec.band_deg)

    def compile(self, shrink: bool = True):
        """Compile for the batch shape; with ``shrink``, halve it while the compiled program's memory
        analysis exceeds the budget (per device).  Returns the compile time, s."""
        t0 = time.perf_counter()
        while True:
            key = self._cache_key()
            if key in _COMPILED:
                exe, mem = _COMPILED[key]
                self.memory_bytes = mem
                break
            n = min(self.batch_shape, max(self.n_members, 1))
            args = self.inputs(0, n)[:4]
            exe = self._lower(args).compile()
            mem = None
            try:
                ma = exe.memory_analysis()
                mem = int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
            except Exception:  # noqa: BLE001 - memory analysis is optional on some backends
                pass
            self.memory_bytes = mem
            if (shrink and mem is not None and mem > self.memory_budget
                    and self.batch_shape // 2 >= self.n_dev * LANES):
                self.batch_shape = round_up(self.batch_shape // 2, self.n_dev)
                continue
            if len(_COMPILED) >= _COMPILED_MAX:
                _COMPILED.pop(next(iter(_COMPILED)))
            _COMPILED[key] = (exe, mem)
            break
        self._exe = exe
        self.compile_s = time.perf_counter() - t0
        return self.compile_s

    def _cache_key(self):
        import jax

        opts = tuple(sorted(self.spec.controller_options.get(self.name, {}).items()))
        return (self.name, opts, self.config, self.eps, self.keep_log, self.batch_gains, self.spec.band_deg,
                self.batch_shape, bool(self.spec.x64), bool(jax.config.jax_enable_x64),
                tuple(d.id for d in self.devices), self.devices[0].platform)

    def run(self, start: int, stop: int):
        """Metrics dict (name -> (n,) NumPy), status (n,) int and logs (or None) of members [start, stop)."""
        if self._exe is None:
            self.compile()
        params_b, gains, mission, s0, vals = self.inputs(start, stop)
        res = self._exe(params_b, gains, mission, s0)
        n = stop - start
        metrics = {k: np.asarray(v)[:n] for k, v in res.metrics.items()}
        status = np.asarray(res.status)[:n].astype(np.int64)
        return metrics, status, vals, res.log

    def rows(self, start: int, stop: int, index: int = 0) -> ChunkResult:
        """Run members [start, stop) and format their results.csv rows."""
        from . import plant
        from .metrics import METRIC_NAMES

        metrics, status, vals, _ = self.run(start, stop)
        fmt = ".17g" if self.spec.x64 else ".9g"
        gain_cols = [c for c in vals if c.startswith(_grid.GAIN_SCALE)]
        rows = []
        for i in range(stop - start):
            s = int(status[i])
            row = {"controller": self.name, "member_id": int(vals["member_id"][i])}
            for c in (_grid.LOAD_MASS, _grid.CABLE_LENGTH, _grid.MAX_THRUST, _grid.ROTOR_SPEED_MAX, *gain_cols):
                row[c] = repr(float(vals[c][i]))
            row["load_estimate"] = self.spec.load_estimate
            row["status"] = s
            row["status_text"] = plant.describe_status(s)
            for k in METRIC_NAMES:
                row[k] = format(float(metrics[k][i]), fmt)
            rows.append(row)
        n_fatal = int(np.sum((status & plant.STATUS_FATAL) != 0))
        return ChunkResult(self.name, index, rows, n_fatal)


# --------------------------------------------------------------------------------------------------------
# Progress.


def _hms(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m{sec:02d}s" if h else (f"{m}m{sec:02d}s" if m else f"{sec}s")


class Progress:
    """A one-line progress bar on stderr: members done, rate, ETA.  On a terminal it redraws in place; in
    a log file it prints a line per update, at most every ``min_interval`` seconds (and the last one)."""

    def __init__(self, total: int, done: int = 0, file=None, enabled: bool = True, min_interval: float = 5.0):
        self.total, self.done, self.file = int(total), int(done), file or sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.file, "isatty", lambda: False)())
        self.min_interval = min_interval
        self.t0 = None
        self.done_here = 0
        self._last = -1e9
        self.label = ""

    def start(self, label: str = ""):
        """(Re)start the rate clock (after a compile) and set the label."""
        self.label = label
        self.t0 = time.perf_counter()
        self.done_here = 0

    def update(self, n: int):
        self.done += n
        self.done_here += n
        self.draw()

    def draw(self, force: bool = False):
        if not self.enabled:
            return
        now = time.perf_counter()
        final = self.done >= self.total
        if not (self.tty or force or final or now - self._last >= self.min_interval):
            return
        self._last = now
        el = now - (self.t0 or now)
        rate = self.done_here / el if el > 0 and self.done_here else float("nan")
        eta = (self.total - self.done) / rate if rate == rate and rate > 0 else float("nan")
        width = 24
        fill = int(width * self.done / max(self.total, 1))
        bar = "#" * fill + "." * (width - fill)
        pct = 100.0 * self.done / max(self.total, 1)
        rate_s = f"{rate:,.1f} members/s" if rate == rate else "- members/s"
        text = (f"sweep {self.label:<5s} [{bar}] {self.done}/{self.total} members ({pct:5.1f} %)  {rate_s}  "
                f"ETA {_hms(eta)}")
        if self.tty:
            self.file.write("\r" + text + ("\n" if final else ""))
        else:
            self.file.write(text + "\n")
        self.file.flush()

    def close(self):
        if self.enabled and self.tty and self.done < self.total:
            self.file.write("\n")
            self.file.flush()


# --------------------------------------------------------------------------------------------------------
# The sweep.


def _plan_chunks(n_members: int, batch_shape: int) -> list:
    return [(k, s, min(s + batch_shape, n_members)) for k, s in enumerate(range(0, n_members, batch_shape))]


def _prepare_out_dir(out_dir: str, spec: SweepSpec, resume: bool, restart: bool, err) -> dict:
    """Create the folder and return the manifest to continue (a fresh one unless resuming)."""
    os.makedirs(os.path.join(out_dir, CHUNK_DIR), exist_ok=True)
    for name in os.listdir(os.path.join(out_dir, CHUNK_DIR)):  # temporary files of a killed write
        if name.startswith(".tmp-"):
            os.unlink(os.path.join(out_dir, CHUNK_DIR, name))
    digest = spec.digest()
    old = read_manifest(out_dir)
    if old is not None and not restart:
        same = old.get("spec_hash") == digest
        if resume and not same:
            theirs = old.get("spec_hash", "?")[:12]
            raise SweepError(f"{out_dir} holds a sweep with other settings (spec hash {theirs}, this one "
                             f"{digest[:12]}): resume it with its own options, or use another --out")
        if resume and same:
            return old
        if not old.get("complete", False):
            n_done = len(old.get("chunks_done", []))
            raise SweepError(f"{out_dir} holds an unfinished sweep ({n_done} chunks done): pass --resume to "
                             f"continue it or --restart to discard it")
    if old is not None:
        for cid in old.get("chunks_done", []):
            p = chunk_path(out_dir, cid)
            if os.path.exists(p):
                os.unlink(p)
        if old.get("complete") is False or restart:
            print(f"quadload: starting over in {out_dir} (the earlier sweep there is discarded)", file=err)
    for name in (RESULTS, RESULTS_JSON):
        p = os.path.join(out_dir, name)
        if os.path.exists(p):
            os.unlink(p)
    manifest = {"version": MANIFEST_VERSION, "spec_hash": digest, "spec": spec.to_json(), "controllers": {},
                "chunks_done": [], "complete": False, "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    write_manifest(out_dir, manifest)
    return manifest


def _record_chunk(out_dir: str, manifest: dict, res: ChunkResult, cols) -> None:
    """Write a finished chunk (atomically), then list it in the manifest (atomically)."""
    cid = chunk_id(res.controller, res.index)
    atomic_write(chunk_path(out_dir, cid), rows_to_csv(res.rows, cols))
    done = manifest["chunks_done"]
    if cid not in done:
        done.append(cid)
    entry = manifest["controllers"][res.controller]
    entry["fatal"] = entry.get("fatal", 0) + res.n_fatal
    write_manifest(out_dir, manifest)


def merge(out_dir: str, spec: SweepSpec, manifest: dict) -> list:
    """Merge the finished chunks into results.csv (and results.json); returns the rows as strings.

    Raises SweepError if a chunk is missing or a member appears twice or not at all."""
    cols = columns(spec)
    rows = []
    done = set(manifest["chunks_done"])
    for name in spec.controllers:
        entry = manifest["controllers"][name]
        got = []
        for k in range(entry["chunks_total"]):
            cid = chunk_id(name, k)
            if cid not in done:
                raise SweepError(f"chunk {cid} is not done")
            got.extend(read_csv_rows(chunk_path(out_dir, cid)))
        ids = [int(r["member_id"]) for r in got]
        if sorted(ids) != list(range(entry["n_members"])):
            raise SweepError(f"the chunks of {name} do not hold members 0..{entry['n_members'] - 1} exactly once")
        got.sort(key=lambda r: int(r["member_id"]))
        rows.extend(got)
    atomic_write(os.path.join(out_dir, RESULTS), rows_to_csv(rows, cols))
    if len(rows) <= JSON_MAX_ROWS:
        atomic_write(os.path.join(out_dir, RESULTS_JSON), json.dumps([typed_row(r) for r in rows], indent=1))
    manifest["complete"] = True
    write_manifest(out_dir, manifest)
    return rows


def run_sweep(spec: SweepSpec, out_dir: str, *, resume: bool = False, restart: bool = False,
              chunk_size: int | None = None, memory_limit: float | None = None, runner: str = "local",
              ray_address: str | None = None, max_retries: int = 2, progress: bool = True, file=None,
              err=None) -> list:
    """Run (or continue) a sweep into ``out_dir``; returns the merged rows (typed).

    Args:
      chunk_size: members per batched call (default: sized to the memory); on resume the manifest's.
      memory_limit: bytes one call may use per device (default: half of what is available).
      runner: 'local' (this process, all local devices) or 'ray' (:mod:`quadload_jax.ray_runner`).
      max_retries: times a failed chunk is tried again before the sweep gives up on it.
      progress: draw the progress bar on ``err``.
    """
    file = file or sys.stdout
    err = err or sys.stderr
    out_dir = os.path.abspath(out_dir)
    manifest = _prepare_out_dir(out_dir, spec, resume, restart, err)
    cols = columns(spec)
    done = set(manifest["chunks_done"])
    done = {c for c in done if os.path.exists(chunk_path(out_dir, c))}
    manifest["chunks_done"] = [c for c in manifest["chunks_done"] if c in done]

    total = sum(spec.grid.size(c) for c in spec.controllers)
    done_members = 0
    for name in spec.controllers:
        entry = manifest["controllers"].get(name)
        if entry:
            for k, s, e in _plan_chunks(entry["n_members"], entry["batch_shape"]):
                if chunk_id(name, k) in done:
                    done_members += e - s
    bar = Progress(total, done_members, err, enabled=progress)
    if resume and done_members:
        print(f"resuming: {done_members} of {total} members already done", file=err, flush=True)

    if runner == "ray":
        from . import ray_runner

        ray_runner.run_sweep_ray(spec, out_dir, manifest, cols, chunk_size=chunk_size, memory_limit=memory_limit,
                                 address=ray_address, max_retries=max_retries, progress=bar, file=file)
    elif runner == "local":
        _run_local(spec, out_dir, manifest, cols, chunk_size, memory_limit, max_retries, bar, file, err)
    else:
        raise SweepError(f"unknown runner {runner!r} (local or ray)")
    bar.close()
    rows = merge(out_dir, spec, manifest)
    return [typed_row(r) for r in rows]


def _controller_entry(manifest: dict, name: str, n_members: int, batch_shape: int, n_dev: int) -> dict:
    entry = manifest["controllers"].get(name)
    if entry is None:
        entry = {"n_members": n_members, "batch_shape": batch_shape, "devices": n_dev,
                 "chunks_total": len(_plan_chunks(n_members, batch_shape)), "fatal": 0}
        manifest["controllers"][name] = entry
    return entry


def _run_local(spec, out_dir, manifest, cols, chunk_size, memory_limit, max_retries, bar, file, err):
    done = set(manifest["chunks_done"])
    for name in spec.controllers:
        n_members = spec.grid.size(name)
        entry = manifest["controllers"].get(name)
        if entry is not None:
            chunks = _plan_chunks(entry["n_members"], entry["batch_shape"])
            todo = [c for c in chunks if chunk_id(name, c[0]) not in done]
            if not todo:
                continue
            if chunk_size is not None and chunk_size != entry["batch_shape"]:
                print(f"quadload: resuming {name} with the manifest's chunk size {entry['batch_shape']}", file=err)
            runner = ChunkRunner(spec, name, entry["batch_shape"], memory_budget=memory_limit)
            if runner.batch_shape != entry["batch_shape"]:
                print(f"quadload: {name}: the manifest's chunk size {entry['batch_shape']} is padded to "
                      f"{runner.batch_shape} for {runner.n_dev} devices (results may differ in the last digits)",
                      file=err)
            if entry.get("devices", runner.n_dev) != runner.n_dev:
                print(f"quadload: {name} was started on {entry['devices']} device(s), resumed on {runner.n_dev}: "
                      f"its rows may differ from an uninterrupted run in the last digits", file=err)
            runner.compile(shrink=False)
        else:
            runner = ChunkRunner(spec, name, chunk_size, memory_budget=memory_limit)
            runner.compile(shrink=chunk_size is None)
            entry = _controller_entry(manifest, name, n_members, runner.batch_shape, runner.n_dev)
            write_manifest(out_dir, manifest)
            chunks = _plan_chunks(n_members, runner.batch_shape)
            todo = chunks
        mem = f", {_size(runner.memory_bytes)} per call and device" if runner.memory_bytes else ""
        print(f"[{name}] {n_members} members x {spec.duration:g} s in chunks of {runner.batch_shape} on "
              f"{runner.n_dev} {runner.devices[0].platform} device(s){mem}; compiled in {runner.compile_s:.1f} s",
              file=file, flush=True)
        bar.start(name)
        t0 = time.perf_counter()
        for k, s, e in todo:
            res = _with_retries(lambda: runner.rows(s, e, k), max_retries, chunk_id(name, k), err)
            _record_chunk(out_dir, manifest, res, cols)
            bar.update(e - s)
        el = time.perf_counter() - t0
        n_run = sum(e - s for _, s, e in todo)
        print(f"[{name}] {n_run} closed loops in {el:.1f} s ({n_run * spec.duration / max(el, 1e-9):.1f} simulated "
              f"s per s); {entry.get('fatal', 0)} with fatal status", file=file, flush=True)


def _size(n: float) -> str:
    for unit, k in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= k:
            return f"{n / k:.1f} {unit}"
    return f"{int(n)} B"


def _with_retries(fn, max_retries, what, err):
    for attempt in range(max_retries + 1):
        try:
            return fn()
        except Exception as e:  # noqa: BLE001 - a failed chunk is retried, then reported
            if attempt == max_retries:
                raise SweepError(f"chunk {what} failed {attempt + 1} time(s): {type(e).__name__}: {e}") from e
            print(f"quadload: chunk {what} failed ({type(e).__name__}: {e}); retrying", file=err, flush=True)


# --------------------------------------------------------------------------------------------------------
# Reports: tables (paper), summary, figures.


def is_table_grid(spec: SweepSpec) -> bool:
    """Only the load mass varies (for every controller) and there are few enough masses for a table."""
    masses = spec.grid.axis(_grid.LOAD_MASS).values
    return len(masses) <= TABLE_MAX_MASSES and all(
        set(spec.grid.varied(c)) <= {_grid.LOAD_MASS} for c in spec.controllers)


def print_summary(rows, spec: SweepSpec, file=None):
    """Per controller: members, fatal count, ranges of the headline metrics."""
    from . import plant

    file = file or sys.stdout
    print("\nSummary (min / median / max over members with no fatal status):", file=file)
    for name in spec.controllers:
        rs = [r for r in rows if r["controller"] == name]
        ok = [r for r in rs if not (r["status"] & plant.STATUS_FATAL)]
        parts = [f"  {name}: {len(rs)} members, {len(rs) - len(ok)} fatal"]
        for k, scale, unit in (("e_max_m", 1e3, "mm"), ("phi_max_deg", 1.0, "deg"), ("t_smax_s", 1.0, "s")):
            v = np.array([r[k] for r in ok], dtype=float) * scale
            if v.size:
                parts.append(f"{k} {v.min():.4g} / {np.median(v):.4g} / {v.max():.4g} {unit}")
        print("; ".join(parts), file=file)


def figure_member(spec: SweepSpec, controller: str, mass: float = 0.3) -> int:
    """Member id of ``controller`` at the grid mass nearest ``mass``, the other axes at their first value."""
    axes = spec.grid.axes_for(controller)
    idx = [int(np.argmin(np.abs(np.asarray(a.values) - mass))) if a.name == _grid.LOAD_MASS else 0 for a in axes]
    return int(np.ravel_multi_index(idx, spec.grid.shape(controller))) if axes else 0


def write_figures(spec: SweepSpec, out_dir: str, mass: float = 0.3) -> list:
    """Figs. 5-11 analogues (quadload_jax.plots) for one member per controller, rerun with its log."""
    from .plots import comparison_figures
    from .sweep import slice_log

    logs = {}
    m_fig = None
    for name in spec.controllers:
        i = figure_member(spec, name, mass)
        r = ChunkRunner(spec, name, batch_shape=1, devices=local_devices()[:1], keep_log=True)
        _, _, vals, log = r.run(i, i + 1)
        logs[name] = slice_log(log, 0)
        m_fig = float(vals[_grid.LOAD_MASS][0])
    return comparison_figures(logs, out_dir, m_fig)


# --------------------------------------------------------------------------------------------------------
# CLI.


def add_sweep_arguments(parser) -> None:
    """Add the ``quadload sweep`` options to ``parser`` (an argparse parser of :class:`quadload_jax.cli._Parser`)."""
    p = parser
    p.add_argument("--controllers", default="pd,smc,mpc", help="comma-separated: pd,smc,mpc")
    p.add_argument("--masses", default="paper",
                   help="load masses, kg: 'paper' (0.005, 0.05, ..., 0.5), a comma list, or start:stop:count")
    p.add_argument("--out", required=True, help="output directory (results.csv, manifest.json, chunks/)")
    p.add_argument("--figures", action="store_true", help="also write the Figs. 5-11 analogues (PNG)")
    p.add_argument("--gains", action="append", default=None, metavar="FILE",
                   help="gains file (as written by quadload tune) for the controllers of its family; repeatable")
    _cli._add_plant_args(p)
    g = p.add_argument_group("grids (each a comma list or start:stop:count; the sweep is their Cartesian product)")
    g.add_argument("--cable-lengths", default=None, help="cable lengths L, m (instead of --cable-length)")
    g.add_argument("--max-thrusts", default=None, help="total thrust limits 4 b w_max^2, N ('inf': none)")
    g.add_argument("--rotor-speeds-max", default=None, help="per-rotor speed limits w_max, rad/s ('inf': none)")
    g.add_argument("--gain-scales", action="append", default=None, metavar="[[CTRL.]FIELD=]VALUES",
                   help="scale all gains by each value, or one gains field (kp_att=0.5:2:4, pd.kd_att=1,2); "
                        "repeatable")
    r = p.add_argument_group("execution")
    r.add_argument("--chunk-size", type=int, default=None,
                   help="members per batched call (default: sized to the memory available)")
    r.add_argument("--memory-limit", type=_cli._finite_float("--memory-limit"), default=None,
                   help="GB one batched call may use per device (default: half of what is available)")
    r.add_argument("--resume", action="store_true", help="continue the interrupted sweep in --out")
    r.add_argument("--restart", action="store_true", help="discard an unfinished sweep in --out and start over")
    r.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    r.add_argument("--runner", default="local", help="'local' (all local devices, default) or 'ray'")
    r.add_argument("--ray-address", default=None, help="Ray cluster address (default: start or join a local one)")
    r.add_argument("--max-retries", type=int, default=2, help="retries of a failed chunk (2)")
    r.add_argument("--cpu-devices", default=None, metavar="N|auto",
                   help="on a CPU-only host, split it into N JAX devices (auto: one per core) so the sharded "
                        "batch uses every core (default: 1 device; results differ in the last digits)")


def _grid_error(fn, *a, **k):
    try:
        return fn(*a, **k)
    except GridError as e:
        raise _cli.CLIError(str(e)) from None


def spec_from_args(args) -> SweepSpec:
    """Validate the ``sweep`` options (CLIError on bad input) and build the :class:`SweepSpec`."""
    from .params import GRAVITY
    from .sweep import PAPER_MASSES

    CLIError = _cli.CLIError
    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    if not names:
        raise CLIError("--controllers is empty")
    if len(set(names)) != len(names):
        raise CLIError(f"--controllers names a controller twice: {args.controllers!r}")
    masses = _grid_error(_grid.parse_values, args.masses, "--masses", paper=PAPER_MASSES, positive=True)
    cable = None
    if args.cable_lengths is not None:
        if args.cable_length != 0.5:
            raise CLIError("give --cable-length or --cable-lengths, not both")
        cable = _grid_error(_grid.parse_values, args.cable_lengths, "--cable-lengths", positive=True)
    thrusts = speeds = None
    if args.max_thrusts is not None or args.rotor_speeds_max is not None:
        if args.max_thrust is not None or args.no_thrust_limit:
            raise CLIError("give --max-thrust/--no-thrust-limit or a thrust grid (--max-thrusts, --rotor-speeds-max), "
                           "not both")
        if args.max_thrusts is not None and args.rotor_speeds_max is not None:
            raise CLIError("give --max-thrusts or --rotor-speeds-max, not both")
        if args.max_thrusts is not None:
            thrusts = _grid_error(_grid.parse_values, args.max_thrusts, "--max-thrusts", positive=True, allow_inf=True)
        else:
            speeds = _grid_error(_grid.parse_values, args.rotor_speeds_max, "--rotor-speeds-max", positive=True,
                                 allow_inf=True)
    gain_axes = [_grid_error(_grid.parse_gain_scale, t, names) for t in (args.gain_scales or [])]
    grid = _grid_error(_grid.make_grid, masses, cable, thrusts, speeds, gain_axes)
    if args.chunk_size is not None and args.chunk_size < 1:
        raise CLIError(f"--chunk-size must be >= 1, got {args.chunk_size}")
    if args.memory_limit is not None and not args.memory_limit > 0:
        raise CLIError(f"--memory-limit must be > 0 GB, got {args.memory_limit}")
    if args.max_retries < 0:
        raise CLIError(f"--max-retries must be >= 0, got {args.max_retries}")
    if args.runner not in ("local", "ray"):
        raise CLIError(f"--runner must be 'local' or 'ray', got {args.runner!r}")
    if args.ray_address is not None and args.runner != "ray":
        raise CLIError("--ray-address needs --runner ray")
    if args.resume and args.restart:
        raise CLIError("give --resume or --restart, not both")
    if args.runner == "ray":
        from . import ray_runner

        if not ray_runner.available():
            raise CLIError(f"--runner ray needs the optional package ray ({ray_runner.INSTALL_HINT})")

    out = _cli.check_output_dir(args.out)

    controllers = {n: _cli._controller(args, n) for n in names}
    _grid_error(_grid.check_gain_fields, grid, {n: g for n, (_, g) in controllers.items()})
    params, mission, duration, dtype = _cli._common_setup(args, [min(masses)])
    estimate = _cli._load_estimate(args)
    if estimate not in ("none", "true"):
        raise CLIError("sweep takes --load-estimate none or true")

    # The heaviest load must be liftable at the largest thrust limit of the grid; members that cannot
    # hover at a smaller limit are run and flagged (saturation, altitude loss).
    # (In float64 from the options: the float32 leaves would put the default limit, exactly M_max = 0.6 kg,
    # a hair below 0.6.)
    from .params import TABLE1

    b, m_q = TABLE1["thrust_coeff"], TABLE1["quad_mass"]
    if thrusts is not None:
        top = max(thrusts)
    elif speeds is not None:
        top = 4.0 * b * max(speeds) ** 2
    elif args.no_thrust_limit:
        top = math.inf
    elif args.max_thrust is not None:
        top = float(args.max_thrust)
    else:
        top = (m_q + TABLE1["max_payload"]) * GRAVITY
    lift = top / GRAVITY - m_q
    if max(masses) > lift * (1.0 + 1e-12):
        where = " (the largest of the grid)" if (thrusts or speeds) else ""
        raise CLIError(f"load mass {max(masses)} kg is beyond what the rotors can lift: the maximum total thrust "
                       f"{top:.2f} N{where} holds at most {lift:.3f} kg besides the {m_q} kg vehicle")
    log_every = {n: _cli._config(args, duration, c).log_every for n, (c, _) in controllers.items()}
    opts = {n: ({"switching": args.switching} if (args.switching is not None and n == "smc") else {}) for n in names}
    gains = _gains_from_files(args.gains or [], names)
    return SweepSpec(
        controllers=tuple(names), controller_options=opts, grid=grid, dt=float(args.dt), duration=float(duration),
        log_every=log_every, cable_length=float(args.cable_length if cable is None else cable[0]),
        rotor_speed_max=math.inf if args.no_thrust_limit else None, max_total_thrust=args.max_thrust,
        edge_length=float(args.edge_length), band_deg=float(args.band_deg), load_estimate=estimate,
        x64=bool(args.x64), gains=gains or None,
    )


def _gains_from_files(paths, names) -> dict:
    """``--gains`` files -> {controller family: gains fields}; each family once, and one that is swept."""
    from ._legacy_cli import CLIError
    from .gains_io import gains_to_dict, load_gains
    from .sweep import controller_family

    out = {}
    families = {controller_family(n) for n in names}
    for path in paths:
        try:
            fam, g = load_gains(path)
        except ValueError as e:
            raise CLIError(str(e)) from None
        if fam in out:
            raise CLIError(f"--gains gives {fam} gains twice")
        if fam not in families:
            raise CLIError(f"--gains {path} holds {fam} gains but no {fam} controller is swept")
        out[fam] = gains_to_dict(fam, g)
    return out


def set_cpu_devices(text) -> int | None:
    """Apply ``--cpu-devices`` (``jax_num_cpu_devices``); must run before JAX executes anything."""
    if text is None:
        return None
    if text == "auto":
        n = os.cpu_count() or 1
    else:
        try:
            n = int(text)
        except ValueError:
            raise _cli.CLIError(f"--cpu-devices must be a count or 'auto', got {text!r}") from None
        if n < 1:
            raise _cli.CLIError(f"--cpu-devices must be >= 1, got {n}")
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:
        raise _cli.CLIError("--cpu-devices must be set before JAX has run anything in this process") from None
    return n


def cmd_sweep(args) -> int:
    """``quadload sweep``: validate, run (or resume) the chunked sweep, merge, print tables or a summary."""
    from .paper import print_tables

    set_cpu_devices(args.cpu_devices)
    spec = spec_from_args(args)
    out = os.path.abspath(args.out)
    n = sum(spec.grid.size(c) for c in spec.controllers)
    shape = " x ".join(f"{len(a.values)} {a.name}" for a in spec.grid.axes)
    print(f"sweep: {', '.join(spec.controllers)} over {shape} ({n} closed loops of {spec.duration:g} s)", flush=True)
    try:
        rows = run_sweep(spec, out, resume=args.resume, restart=args.restart, chunk_size=args.chunk_size,
                         memory_limit=None if args.memory_limit is None else args.memory_limit * 1e9,
                         runner=args.runner, ray_address=args.ray_address, max_retries=args.max_retries,
                         progress=not args.no_progress)
    except SweepError as e:
        raise _cli.CLIError(str(e)) from None
    if is_table_grid(spec):
        print_tables(rows, file=sys.stdout)  # (its default binds the sys.stdout of import time)
    else:
        print_summary(rows, spec)
    if args.figures:
        paths = write_figures(spec, out)
        print(f"\nfigures: {', '.join(os.path.basename(p) for p in paths)}")
    print(f"\nwrote {os.path.join(out, RESULTS)} ({len(rows)} rows)")
    return 0


def build_parser():
    parser = _cli._Parser(prog="python -m quadload_jax.bigsweep",
                          description="dense, chunked, resumable sweeps (the 'quadload sweep' subcommand)")
    add_sweep_arguments(parser)
    return parser


def main(argv=None) -> int:
    """``python -m quadload_jax.bigsweep OPTIONS``: the same as ``quadload sweep OPTIONS``."""
    return _cli.main(argv, parser=build_parser())


if __name__ == "__main__":
    sys.exit(main())
