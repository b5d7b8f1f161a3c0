"""Synthetic flights: a known attachment point, cable and drag, the load simulated by the prescribed-motion
model under a smooth analytic vehicle path, sampled at the record's tick and written in either format
(:func:`write_upstream`, :func:`write_simple`).  What the tests recover, and a way to see the formats.
"""

from __future__ import annotations

import functools
import gzip
import io

import jax
import jax.numpy as jnp
import numpy as np

from ..io import atomic_write
from ..model import plant, prescribed
from .record import UPSTREAM_COLUMNS, UPSTREAM_RATE, FlightRecord, make_record
from .rollout import FlightParams, plant_params, rig_params

#: (amplitude m, angular frequency rad/s, phase rad) of each axis's terms of the attachment point's path.
PATH = (((0.4, 0.35, 0.0), (0.15, 1.1, 0.5)),
        ((1.5, 0.3, 0.3), (0.5, 0.9, 1.0), (0.2, 2.1, 0.2)),
        ((0.1, 0.25, 0.0),))
#: (amplitude rad, angular frequency rad/s, phase rad) of roll, pitch and yaw.
ATTITUDE = ((0.15, 0.7, 0.0), (0.12, 0.55, 1.0), (0.08, 0.2, 0.4))
HEIGHT = 3.6  #: m, the attachment point's mean height
FINE = 2  #: RK4 steps of the truth per tick


def harmonic(terms, t, order: int):
    """The ``order``-th time derivative of ``sum a sin(w t + p)`` over ``terms`` at times ``t``."""
    out = jnp.zeros_like(t)
    for a, w, p in terms:
        out = out + a * w**order * jnp.sin(w * t + p + order * jnp.pi / 2)
    return out


def pivot(t) -> prescribed.Pivot:
    """The synthetic attachment point at time ``t`` s (scalar)."""
    comp = lambda order: tuple(harmonic(terms, t, order) + (HEIGHT if (j == 2 and order == 0) else 0.0)  # noqa: E731
                               for j, terms in enumerate(PATH))
    return prescribed.Pivot(comp(0), comp(1), comp(2), jnp.zeros_like(t))


def euler(t):
    """The synthetic vehicle's ZYX Euler angles (roll, pitch, yaw) rad at times ``t``, (..., 3)."""
    return jnp.stack([a * jnp.sin(w * t + p) for a, w, p in ATTITUDE], axis=-1)


@functools.partial(jax.jit, static_argnames=("n_ticks", "rate"))
def simulate_load(fp: FlightParams, swing0, *, n_ticks: int, rate: float):
    """The load marker's path (n_ticks + 1, 3) m at the ticks of a synthetic flight, from a start swung by
    ``swing0`` (r, s) m (at rest relative to the attachment point), with the rigid cable of ``fp``."""
    params = plant_params(rig_params(swing0.dtype), fp)
    k = prescribed.load_constants(params, fp.drag_linear)
    h = 1.0 / (rate * FINE)
    y0 = prescribed.Chart(swing0[0], swing0[1], jnp.zeros_like(swing0[0]), jnp.zeros_like(swing0[0]))

    def tick(y, j):
        for m in range(FINE):
            t = (j * FINE + m) * h
            y, _ = prescribed.rigid_step(k, y, (pivot(t), pivot(t + 0.5 * h), pivot(t + h)), h)
        pos, _ = prescribed.chart_load(k, y, pivot((j + 1) * FINE * h))
        return y, jnp.stack(pos)

    pos0, _ = prescribed.chart_load(k, y0, pivot(jnp.zeros_like(h)))
    _, path = jax.lax.scan(tick, y0, jnp.arange(n_ticks))
    return jnp.concatenate([jnp.stack(pos0)[None], path])


def quaternions(angles: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w) of ZYX Euler angles (roll, pitch, yaw), (n, 4)."""
    half = 0.5 * np.asarray(angles, float)
    cr, sr = np.cos(half[:, 0]), np.sin(half[:, 0])
    cp, sp = np.cos(half[:, 1]), np.sin(half[:, 1])
    cy, sy = np.cos(half[:, 2]), np.sin(half[:, 2])
    return np.stack([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
                     cr * cp * cy + sr * sp * sy], axis=1)


def synthetic_flight(fp: FlightParams, duration: float, *, rate: float = UPSTREAM_RATE, swing0=(0.3, -0.2),
                     noise_m: float = 0.0, seed: int = 0, name: str = "synthetic") -> FlightRecord:
    """A :class:`~quadload_jax.flight.record.FlightRecord` of ``duration`` s: the vehicle's motion-capture origin
    is the synthetic attachment point moved by ``-R fp.offset``, the load marker the simulated cable end;
    ``noise_m``: the standard deviation of Gaussian noise added to every position, m."""
    n = int(round(duration * rate))
    t = np.arange(n + 1) / rate
    load = np.asarray(simulate_load(fp, jnp.asarray(swing0, fp.cable_length.dtype), n_ticks=n, rate=rate), float)
    ang = np.asarray(euler(jnp.asarray(t)), float)
    rot = np.asarray(jax.vmap(plant.rotation_matrix)(jnp.asarray(ang)), float)
    p = pivot(jnp.asarray(t))
    attach = np.stack([np.asarray(c, float) for c in p.pos], axis=1)
    vehicle = attach - np.einsum("nij,j->ni", rot, np.asarray(fp.offset, float))
    rng = np.random.default_rng(seed)
    vehicle = vehicle + noise_m * rng.standard_normal(vehicle.shape)
    load = load + noise_m * rng.standard_normal(load.shape)
    return make_record(name, np.arange(n + 1), rate, vehicle, quaternions(ang), load)


def upstream_table(record: FlightRecord) -> np.ndarray:
    """The record's rows in the upstream 24-column layout (camera, load attitude and gimbal columns zero,
    the load quaternion the identity)."""
    table = np.zeros((len(record.tick), UPSTREAM_COLUMNS))
    table[:, 0:3], table[:, 3:7], table[:, 14:17] = record.vehicle_pos, record.vehicle_quat, record.load_pos
    table[:, 20] = 1.0
    return table


def write_upstream(path: str, record: FlightRecord, table: np.ndarray | None = None) -> str:
    """Write the upstream format (gzip-compressed when ``path`` ends in .gz), atomically; ``table``: rows to
    write instead of the record's (e.g. with a stall planted)."""
    buf = io.StringIO()
    np.savetxt(buf, upstream_table(record) if table is None else table, delimiter=",", fmt="%.17g")
    data = buf.getvalue().encode()
    return atomic_write(path, gzip.compress(data, mtime=0) if str(path).endswith(".gz") else data)


def write_simple(path: str, record: FlightRecord) -> str:
    """Write the simple CSV (header ``t,x,y,z,qx,qy,qz,qw,load_x,load_y,load_z``), atomically."""
    buf = io.StringIO()
    table = np.column_stack([record.time, record.vehicle_pos, record.vehicle_quat, record.load_pos])
    np.savetxt(buf, table, delimiter=",", fmt="%.17g", header="t,x,y,z,qx,qy,qz,qw,load_x,load_y,load_z", comments="")
    return atomic_write(path, buf.getvalue())
