"""The geometry of a logged flight at chosen instants, NumPy only (no matplotlib, no JAX): what an animation
or a viewer draws.

World frame, z up, SI units (m, s, rad, N).  A log is a mapping of NumPy arrays keyed by the field names of
:class:`quadload_jax.simulation.records.Log` (``dict(np.load("run.npz"))`` of ``quadload simulate --out``, or
``result.log._asdict()``): ``t`` (n,), ``quad_pos`` (n, 3), ``euler`` (n, 3), ``load_pos`` (n, 3) and
``ref_pos`` (n, 3) are read; ``cable_tension`` (n,), ``ref_vel``/``ref_acc`` (n, 3), ``cable_model``
(a 0-d string array: 'rigid', 'hybrid' or 'elastic'), ``cable_tension_peak`` and ``cable_impulse`` are
optional (missing keys or None values are fine).

The vehicle (:func:`rotor_centres`): a '+' frame with its rotors on the body axes at ``arm_length`` from the
centre of gravity, in the order of the mixer (:mod:`quadload_jax.model.rotors`, Eq. 6: the roll torque is
``l (F3 - F1)``, the pitch torque ``l (F4 - F2)``): rotor 1 on body -y, rotor 2 on +x (the nose), rotor 3 on
+y, rotor 4 on -x (:data:`ROTOR_DIRECTIONS`).  The attitude is the ZYX Euler angles (phi, theta, psi) of the
log, body to world ``R = Rz(psi) Ry(theta) Rx(phi)`` (:func:`quadload_jax.model.dynamics.rotation`).

The cable is the segment vehicle -> load; its swing angle (:func:`swing_angle_deg`) is the angle of that
segment off the downward vertical, as in :func:`quadload_jax.missions.load_handling.scenario_metrics`.
A cable that can go slack (hybrid or elastic) is slack at a sample whose logged tension is 0
(:func:`slack_mask`).  The phase shown with a frame (:func:`phase_labels`) comes from the reference's motion
(and, for a run with a ground, from the load's height and the tension).
"""

from __future__ import annotations

import math
from typing import Mapping, NamedTuple

import numpy as np

#: Rotor directions in the body frame (unit vectors, (4, 3)), rotors 1..4 in the mixer's order.
ROTOR_DIRECTIONS = np.array([(0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0)])
#: A load at most this high above the ground (m) rests on it (as ``scenario_metrics``'s ``lift_height``).
ON_GROUND_M = 0.01
#: The reference moves where its speed exceeds this, m/s.
MOVING_SPEED = 1e-4


def rotation_matrices(euler) -> np.ndarray:
    """Body-to-world rotations ``R = Rz(psi) Ry(theta) Rx(phi)`` of ZYX Euler angles ``euler`` (..., 3) rad
    (phi, theta, psi): (..., 3, 3), the columns the body axes in the world frame."""
    e = np.asarray(euler, dtype=float)
    cf, sf = np.cos(e[..., 0]), np.sin(e[..., 0])
    ct, st = np.cos(e[..., 1]), np.sin(e[..., 1])
    cp, sp = np.cos(e[..., 2]), np.sin(e[..., 2])
    rows = ((cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf),
            (sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf),
            (-st, ct * sf, ct * cf))
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def rotor_centres(pos, euler, arm_length: float = 0.25) -> np.ndarray:
    """World positions of the four rotor centres, m: (..., 4, 3) for the vehicle's centre ``pos`` (..., 3) m
    and attitude ``euler`` (..., 3) rad; ``arm_length`` m from the centre along the body axes
    (:data:`ROTOR_DIRECTIONS`)."""
    rot = rotation_matrices(euler)
    arms = np.einsum("...ij,kj->...ki", rot, ROTOR_DIRECTIONS * float(arm_length))
    return np.asarray(pos, dtype=float)[..., None, :] + arms


def rotor_discs(pos, euler, arm_length: float = 0.25, radius: float | None = None, points: int = 16) -> np.ndarray:
    """Closed outlines of the four rotor discs, in the body x-y plane about each rotor centre, m:
    (..., 4, points + 1, 3) (the last point repeats the first).  ``radius`` m defaults to 0.4 arm_length."""
    radius = 0.4 * float(arm_length) if radius is None else float(radius)
    a = np.linspace(0.0, 2.0 * math.pi, points + 1)
    circle = radius * np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=-1)  # body frame, (p+1, 3)
    rot = rotation_matrices(euler)
    ring = np.einsum("...ij,pj->...pi", rot, circle)  # (..., p+1, 3)
    return rotor_centres(pos, euler, arm_length)[..., :, None, :] + ring[..., None, :, :]


def arm_segments(pos, euler, arm_length: float = 0.25) -> np.ndarray:
    """The two arms as segments through the centre, m: (..., 2, 2, 3): arm 0 from rotor 1 to rotor 3 (body
    y), arm 1 from rotor 4 to rotor 2 (body x, ending at the nose)."""
    c = rotor_centres(pos, euler, arm_length)
    return np.stack([np.stack([c[..., 0, :], c[..., 2, :]], axis=-2),
                     np.stack([c[..., 3, :], c[..., 1, :]], axis=-2)], axis=-3)


def swing_angle_deg(quad_pos, load_pos) -> np.ndarray:
    """Angle of the cable (vehicle -> load) off the downward vertical, deg, (...,): 0 hanging straight down,
    90 level with the vehicle."""
    d = np.asarray(load_pos, dtype=float) - np.asarray(quad_pos, dtype=float)
    return np.degrees(np.arctan2(np.hypot(d[..., 0], d[..., 1]), -d[..., 2]))


def _get(log: Mapping, key: str):
    value = log.get(key) if hasattr(log, "get") else getattr(log, key, None)
    return None if value is None else np.asarray(value)


def cable_model(log: Mapping) -> str:
    """'rigid', 'hybrid' or 'elastic': the log's ``cable_model`` if it has one; else 'slack' where the log has
    the slack-capable cable's series (``cable_tension_peak`` or ``cable_impulse``), 'rigid' otherwise."""
    name = _get(log, "cable_model")
    if name is not None:
        return str(name.item() if name.ndim == 0 else name)
    return "slack" if _get(log, "cable_tension_peak") is not None or _get(log, "cable_impulse") is not None else "rigid"


def slack_mask(log: Mapping) -> np.ndarray:
    """(n,) bool: the samples where a cable that can go slack logs zero tension; all False for the rigid
    cable or a log without ``cable_tension``."""
    tension = _get(log, "cable_tension")
    n = len(np.asarray(_get(log, "t")))
    if tension is None or cable_model(log) == "rigid":
        return np.zeros(n, dtype=bool)
    return np.asarray(tension, dtype=float) <= 0.0


def has_ground(log: Mapping) -> bool:
    """Whether the run has the ground plane z = 0: a cable that can go slack (the ground comes with it in
    ``quadload simulate``) or a load that touches z <= :data:`ON_GROUND_M`."""
    load_z = np.asarray(_get(log, "load_pos"), dtype=float)[:, 2]
    return cable_model(log) != "rigid" or bool(np.any(load_z <= ON_GROUND_M))


def _reference_motion(log: Mapping):
    """(vel (n, 3) m/s, acc (n, 3) m/s^2 or None) of the reference: the logged ones; without ``ref_vel``
    differences of ref_pos, without ``ref_acc`` None."""
    t = np.asarray(_get(log, "t"), dtype=float)
    pos = np.asarray(_get(log, "ref_pos"), dtype=float)
    vel = _get(log, "ref_vel")
    if vel is None:
        vel = np.gradient(pos, t, axis=0) if len(t) > 1 else np.zeros_like(pos)
    acc = _get(log, "ref_acc")
    return np.asarray(vel, dtype=float), None if acc is None else np.asarray(acc, dtype=float)


def _segments(moving: np.ndarray) -> list:
    """(start, stop) index ranges of the runs of True in ``moving``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], moving.astype(int), [0]])))
    return list(zip(edges[::2], edges[1::2]))


def _segment_name(vel: np.ndarray, displacement: np.ndarray):
    """('x', '+') for a straight, axis-aligned segment (every velocity parallel to the displacement), else
    None."""
    norm = np.linalg.norm(displacement)
    if norm == 0.0:
        return None
    unit = displacement / norm
    speed = np.linalg.norm(vel, axis=1)
    if np.any(vel @ unit < 0.999 * speed):
        return None
    axis = int(np.argmax(np.abs(unit)))
    if abs(unit[axis]) < 0.999:
        return None
    return "xyz"[axis], "+" if unit[axis] > 0 else "-"


def reference_phases(log: Mapping) -> list:
    """Per-sample phase of the reference, (n,) list of str.  Where the reference rests: 'hover'.  Each run
    of samples where it moves (speed > :data:`MOVING_SPEED`) is a segment: a straight horizontal one along an
    axis is an edge, 'edge k/N (+x), accelerating' (cruising, decelerating: from the sign of a_ref . v_ref;
    without a logged ``ref_acc`` no such part; the paper's square has the edges 1/4 +x, 2/4 +y, 3/4 -x,
    4/4 -y, then its hover); a vertical one 'climbing' or 'descending'; any other 'moving'.  A run of equal
    labels shorter than 0.1 s (the instant of rest between two edges) takes the label after it."""
    vel, acc = _reference_motion(log)
    ref = np.asarray(_get(log, "ref_pos"), dtype=float)
    speed = np.linalg.norm(vel, axis=1)
    moving = speed > MOVING_SPEED
    unit = vel / np.where(moving, speed, 1.0)[:, None]
    turn = np.concatenate([[False], np.einsum("ij,ij->i", unit[1:], unit[:-1]) < 0.9])  # a corner starts a segment
    labels = ["hover"] * len(moving)
    named = []
    for a, b in [s for a0, b0 in _segments(moving) for s in _split(a0, b0, turn)]:
        named.append((a, b, _segment_name(vel[a:b], ref[min(b, len(ref) - 1)] - ref[max(a - 1, 0)])))
    edges = [s for s in named if s[2] is not None and s[2][0] != "z"]
    for a, b, name in named:
        power = np.zeros(b - a) if acc is None else np.einsum("ij,ij->i", acc[a:b], vel[a:b])
        scale = np.max(np.abs(power)) if b > a else 0.0
        k = [e[0] for e in edges].index(a) + 1 if name is not None and name[0] != "z" else 0
        for i in range(a, b):
            if name is None:
                labels[i] = "moving"
            elif name[0] == "z":
                labels[i] = "climbing" if name[1] == "+" else "descending"
            else:
                sub = ("" if acc is None else ", accelerating" if power[i - a] > 1e-3 * scale else
                       ", decelerating" if power[i - a] < -1e-3 * scale else ", cruising")
                labels[i] = f"edge {k}/{len(edges)} ({name[1]}{name[0]}){sub}"
    return _merge_blips(labels, np.asarray(_get(log, "t"), dtype=float))


def _split(a: int, b: int, turn: np.ndarray) -> list:
    """The range [a, b) cut before every sample where ``turn`` is True."""
    cuts = [a] + [i for i in range(a + 1, b) if turn[i]] + [b]
    return list(zip(cuts[:-1], cuts[1:]))


def _merge_blips(labels: list, t: np.ndarray, min_s: float = 0.1) -> list:
    """``labels`` with every run of equal labels shorter than ``min_s`` s (a rest of one instant between two
    edges, a corner sample) relabelled as the run after it (the last run: as the one before)."""
    starts = [i for i in range(len(labels)) if i == 0 or labels[i] != labels[i - 1]] + [len(labels)]
    runs = list(zip(starts[:-1], starts[1:]))
    out = list(labels)
    for j, (a, b) in enumerate(runs):
        if len(runs) > 1 and t[b - 1] - t[a] < min_s:
            src = runs[j + 1][0] if j + 1 < len(runs) else runs[j - 1][0]
            out[a:b] = [labels[src]] * (b - a)
    return out


def load_states(log: Mapping) -> list:
    """Per-sample state of the load for a run with a ground, (n,) list of str: 'on the ground' (at most
    :data:`ON_GROUND_M` above it, the cable slack), 'lifting' (the cable pulls, with the load still on the
    ground or the reference climbing), 'carried' (airborne, the cable pulls), 'slack' (airborne, zero
    tension).  Without ``cable_tension`` the cable counts as pulling whenever the load is airborne."""
    z = np.asarray(_get(log, "load_pos"), dtype=float)[:, 2]
    tension = _get(log, "cable_tension")
    pulls = np.ones(len(z), dtype=bool) if tension is None else np.asarray(tension, dtype=float) > 0.0
    climbing = _reference_motion(log)[0][:, 2] > MOVING_SPEED
    ground = z <= ON_GROUND_M
    out = np.where(ground & ~pulls, "on the ground",
                   np.where(pulls & (ground | climbing), "lifting", np.where(pulls, "carried", "slack")))
    return [str(s) for s in out]


def phase_labels(log: Mapping) -> list:
    """Per-sample phase text, (n,) list of str: :func:`reference_phases`, followed for a run with a ground
    (:func:`has_ground`) by the load's state (:func:`load_states`), e.g. 'climbing; load lifting'."""
    ref = reference_phases(log)
    if not has_ground(log):
        return ref
    return [f"{r}; load {s}" for r, s in zip(ref, load_states(log))]


def frame_times(t0: float, t1: float, fps: float, speed: float = 1.0) -> np.ndarray:
    """Instants of the frames, s: frame k shows flight time ``t0 + k speed / fps`` for every k with that
    time at most ``t1`` (``floor((t1 - t0) fps / speed) + 1`` frames, up to round-off 1e-9)."""
    count = int(math.floor((float(t1) - float(t0)) * float(fps) / float(speed) + 1e-9)) + 1
    return float(t0) + np.arange(max(count, 1)) * (float(speed) / float(fps))


class Frames(NamedTuple):
    """A log at the frame instants (leading axis f, the frames), world frame, SI.

    Attributes:
      t: the frame's flight time, s (f,).
      index: the log sample nearest each frame (f,) int (for the discrete fields below).
      quad_pos, load_pos, ref_pos: m (f, 3), linear between samples.  euler: rad (f, 3), linear between
        samples of the unwrapped angles.
      rotors: rotor centres (f, 4, 3); arms: (f, 2, 2, 3); discs: rotor outlines (f, 4, p + 1, 3), m.
      swing_deg: cable angle off the downward vertical, deg (f,).
      tension: N (f,) at the nearest sample (None without ``cable_tension``).  slack: (f,) bool, the nearest
        sample's :func:`slack_mask`.  phase: (f,) list of str, the nearest sample's :func:`phase_labels`.
    """

    t: np.ndarray
    index: np.ndarray
    quad_pos: np.ndarray
    load_pos: np.ndarray
    ref_pos: np.ndarray
    euler: np.ndarray
    rotors: np.ndarray
    arms: np.ndarray
    discs: np.ndarray
    swing_deg: np.ndarray
    tension: np.ndarray | None
    slack: np.ndarray
    phase: list


def _interp(t, values, times) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    return np.stack([np.interp(times, t, values[:, j]) for j in range(values.shape[1])], axis=-1)


def nearest_samples(t, times) -> np.ndarray:
    """Index of the sample of ``t`` (n,) s, ascending, nearest each of ``times`` (f,) s: (f,) int."""
    t = np.asarray(t, dtype=float)
    right = np.clip(np.searchsorted(t, times), 1, max(len(t) - 1, 1))
    left = right - 1
    pick = np.where(np.abs(times - t[left]) <= np.abs(t[np.minimum(right, len(t) - 1)] - times), left, right)
    return np.minimum(pick, len(t) - 1)


def scene_frames(log: Mapping, times, arm_length: float = 0.25) -> Frames:
    """:class:`Frames` of ``log`` at ``times`` (f,) s (clipped to the log's span)."""
    t = np.asarray(_get(log, "t"), dtype=float)
    times = np.clip(np.asarray(times, dtype=float), t[0], t[-1])
    quad = _interp(t, _get(log, "quad_pos"), times)
    load = _interp(t, _get(log, "load_pos"), times)
    euler = _interp(t, np.unwrap(np.asarray(_get(log, "euler"), dtype=float), axis=0), times)
    idx = nearest_samples(t, times)
    tension = _get(log, "cable_tension")
    phases = phase_labels(log)
    return Frames(t=times, index=idx, quad_pos=quad, load_pos=load, ref_pos=_interp(t, _get(log, "ref_pos"), times),
                  euler=euler, rotors=rotor_centres(quad, euler, arm_length),
                  arms=arm_segments(quad, euler, arm_length),
                  discs=rotor_discs(quad, euler, arm_length), swing_deg=swing_angle_deg(quad, load),
                  tension=None if tension is None else np.asarray(tension, dtype=float)[idx],
                  slack=slack_mask(log)[idx], phase=[phases[i] for i in idx])
