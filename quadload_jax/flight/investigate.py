"""Why the position holds fit worse: the checks of docs/flight.md, "Why the position holds fit worse".

``python -m quadload_jax.flight.investigate PATH [PATH ...] [--json]`` prints, per flight:

* **geometry** (:func:`geometry_fit`): the body-frame point of the vehicle from which the measured load marker
  stays at one distance (``scipy.optimize.least_squares`` on ``|p_L - p_v - R o| - L`` over every valid row),
  and that distance's RMS scatter; a compliant or hinged attachment would scatter it.
* **load tilt** (:func:`load_tilt`): the slope and scatter of the load body's tilt against the cable's (a load
  swinging on its own below the cable, a double pendulum, would not follow it).
* **force balance** (:func:`force_balance`): per phase and horizontal axis, the slope of the measured
  horizontal load acceleration against what the cable's pull gives, ``-(a_z + g) d_h / zeta`` (the pull read
  off the vertical balance): model-free, clock-free to first order, 1 where a taut cable in still air is the
  whole story.
* **holds** (:func:`hold_stiffness`): per position hold, the outward acceleration per metre of horizontal
  cable offset that the force balance leaves, kx and ky 1/s^2, with the load's height above the floor.

``--variants TRAIN,TRAIN`` instead fits each model variant (:data:`VARIANTS`: the wake, the time scale or the
attachment offset left out) on the training flights and judges it on PATHS, by phase.
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from ..model import plant
from ..model.prescribed import rotation_derivatives
from .motion import euler_angles, flight_motion
from .phases import HOLD, PHASES, runs
from .record import UPSTREAM_COLUMNS, FlightRecord, parse_table, read_flight, read_text
from .identify import FIT_NAMES
from .rollout import RIG
from .windows import flight_phases

EDGE = 15  #: ticks left out at each segment's ends (the splines' ends)


def geometry_fit(record: FlightRecord) -> dict:
    """The attachment point (body frame, m) and marker distance L (m) that make the measured distance
    constant, with its RMS scatter before and after (m)."""
    from scipy.optimize import least_squares

    rows = record.valid
    rot = rotations(euler_angles(record.vehicle_quat[rows]))
    rel = record.load_pos[rows] - record.vehicle_pos[rows]

    def residual(x):
        return np.linalg.norm(rel - np.einsum("nij,j->ni", rot, x[:3]), axis=1) - x[3]

    res = least_squares(residual, np.r_[0.0, 0.0, 0.0, RIG["cable_length"]])
    raw = np.linalg.norm(rel, axis=1)
    return {"offset_m": res.x[:3].tolist(), "length_m": float(res.x[3]), "scatter_m": float(np.std(res.fun)),
            "raw_scatter_m": float(np.std(raw))}


def rotations(angles: np.ndarray) -> np.ndarray:
    """Body-to-world rotations (n, 3, 3) of ZYX Euler angles (n, 3) (the model's rotation_matrix)."""
    return np.asarray(jax.jit(jax.vmap(plant.rotation_matrix))(angles))


def sampled(record: FlightRecord, offset):
    """Per tick inside every segment (its ends left out): ``(d, load acceleration, R, phase, load)``: the cable
    vector from the attachment point ``offset`` to the smoothed load (n, 3), the load's acceleration (second
    differences of its spline on the stage grid), the vehicle's rotation (n, 3, 3), the tick's phase and the
    smoothed load's position (n, 3)."""
    motion = flight_motion(record, min_ticks=4 * EDGE)
    labels = flight_phases(record, motion)
    rot_fn = jax.jit(jax.vmap(rotation_derivatives))
    out = []
    h = 1.0 / (2 * motion.substeps * record.rate)
    for s in np.where(motion.segment_start >= 0)[0]:
        a, b = motion.segment_ticks[s]
        ticks = np.arange(a + EDGE, b - EDGE)
        idx = motion.grid_index(s, ticks)
        rot = np.asarray(rot_fn(*(motion.euler[k][idx] for k in range(3)))[0])
        pivot = motion.vehicle[0][idx] + rot @ np.asarray(offset)
        lp = motion.load[0]
        acc = (lp[idx + 1] - 2 * lp[idx] + lp[idx - 1]) / h**2
        out.append((lp[idx] - pivot, acc, rot, labels[ticks - record.tick[0]], lp[idx]))
    return tuple(np.concatenate([o[k] for o in out]) for k in range(5))


def cable_pull(d, acc):
    """The horizontal acceleration the cable gives (n, 2): ``-(a_z + g) d_h / zeta``."""
    return -((acc[:, 2] + RIG["gravity"]) / -d[:, 2])[:, None] * d[:, :2]


def force_balance(d, acc, phase) -> dict:
    """``{phase: [slope x, slope y]}``: least-squares slope of the measured horizontal load acceleration on
    :func:`cable_pull`."""
    pred = cable_pull(d, acc)
    out = {}
    for p, name in enumerate(PHASES):
        m = phase == p
        out[name] = [float(np.sum(pred[m, j] * acc[m, j]) / np.sum(pred[m, j] ** 2)) for j in range(2)]
    return out


def hold_stiffness(d, acc, phase, load, rate: float) -> list:
    """Per hold of at least 4 s: ``{kx, ky, load_z_m, attach_xy_m, ticks}``, the outward acceleration per metre
    of cable offset left by :func:`cable_pull` (1/s^2), the load's mean height and the attachment point's mean
    horizontal position (m)."""
    resid = acc[:, :2] - cable_pull(d, acc)
    out = []
    for a, b in runs(phase == HOLD):
        if b - a < 4 * rate:
            continue
        k = [float(np.sum(resid[a:b, j] * d[a:b, j]) / np.sum(d[a:b, j] ** 2)) for j in range(2)]
        attach = np.mean(load[a:b, :2] - d[a:b, :2], axis=0)
        out.append({"kx": k[0], "ky": k[1], "load_z_m": float(np.mean(load[a:b, 2])),
                    "attach_xy_m": attach.tolist(), "ticks": int(b - a)})
    return out


def load_tilt(path: str, record: FlightRecord, offset) -> dict | None:
    """Per horizontal axis, the slope and RMS scatter (deg) of the load body's tilt (its z axis, from the
    upstream format's load quaternion, columns 17-20) against the cable's (attachment point to load marker);
    None for a simple CSV (no load attitude)."""
    text = read_text(path)
    if text.lstrip()[:1].lower() == "t":
        return None
    table = parse_table(text, path, UPSTREAM_COLUMNS, 0)[record.valid]
    body_z = rotations(euler_angles(table[:, 17:21]))[:, :, 2]
    rot = rotations(euler_angles(record.vehicle_quat[record.valid]))
    up = record.vehicle_pos[record.valid] + rot @ np.asarray(offset) - record.load_pos[record.valid]
    out = {}
    for j, axis in enumerate("xy"):
        cable = np.degrees(np.arctan2(up[:, j], up[:, 2]))
        body = np.degrees(np.arctan2(body_z[:, j], body_z[:, 2]))
        slope, icpt = np.polyfit(cable, body, 1)
        out[axis] = {"slope": float(slope), "scatter_deg": float(np.std(body - (slope * cable + icpt)))}
    return out


def investigate(path: str) -> dict:
    """Every check of the module docstring for one flight."""
    record = read_flight(path)
    geometry = geometry_fit(record)
    d, acc, _, phase, load = sampled(record, geometry["offset_m"])
    holds = hold_stiffness(d, acc, phase, load, record.rate)
    return {"flight": record.name, "geometry": geometry, "load_tilt": load_tilt(path, record, geometry["offset_m"]),
            "force_balance": force_balance(d, acc, phase),
            "holds": holds, "median_hold": {k: float(np.median([h[k] for h in holds])) for k in ("kx", "ky", "load_z_m")}
            if holds else None}


def text(result: dict) -> str:
    g = result["geometry"]
    lines = [f"{result['flight']}: attachment {np.round(g['offset_m'], 4).tolist()} m (body), marker distance "
             f"{g['length_m']:.4f} m, scatter {1e3 * g['scatter_m']:.2f} mm (marker to marker "
             f"{1e3 * g['raw_scatter_m']:.2f} mm)"]
    if result["load_tilt"] is not None:
        lines.append("  load tilt against the cable's: " + ", ".join(
            f"{a} slope {v['slope']:.3f}, scatter {v['scatter_deg']:.2f} deg" for a, v in result["load_tilt"].items()))
    for name, (sx, sy) in result["force_balance"].items():
        lines.append(f"  force balance, {name:>7}: slope x {sx:.3f}, y {sy:.3f}")
    for h in result["holds"]:
        lines.append(f"  hold of {h['ticks']:4d} ticks at x, y = {h['attach_xy_m'][0]:5.2f}, {h['attach_xy_m'][1]:5.2f} m: "
                     f"kx {h['kx']:6.3f}, ky {h['ky']:6.3f} 1/s^2, load {h['load_z_m']:.2f} m above the floor")
    return "\n".join(lines)


#: The model variants of :func:`variants`: name -> the parameters fitted (the others stay at the fit's start:
#: no wake, offset 0, time scale 1).
VARIANTS = {"full": FIT_NAMES,
            "no wake": tuple(n for n in FIT_NAMES if n not in ("wake", "hover_speed")),
            "no time scale": tuple(n for n in FIT_NAMES if n != "time_scale"),
            "no attachment offset": tuple(n for n in FIT_NAMES if n != "offset")}


def variants(train, test) -> dict:
    """Each of :data:`VARIANTS` fitted on the flights at ``train`` and judged on those at ``test``:
    ``{variant: {"fit": {parameter: value}, "loss_m2", "windows": {length: fields}, "by_phase": ...}}``."""
    from .study import identify, judge

    fit_on = [read_flight(p) for p in train]
    judge_on = [read_flight(p) for p in test]
    out = {}
    for name, names in VARIANTS.items():
        doc = identify(fit_on, names=names, per_flight=False)
        result, _ = judge(judge_on, doc["fp"])
        out[name] = {"fit": {n: np.asarray(v).tolist() for n, v in doc["fp"]._asdict().items()},
                     "loss_m2": doc["loss_m2"], "windows": result["windows"], "by_phase": result["by_phase"]}
    return out


def variants_text(result: dict) -> str:
    lines = [f"{'variant':>21}  {'loss m^2':>9}  " + "  ".join(f"{p + ' 10 s':>11}" for p in ("all",) + PHASES)]
    for name, r in result.items():
        cells = [r["windows"]["10"]["median_rms_m"]] + [r["by_phase"][p]["10"]["median_rms_m"] for p in PHASES]
        lines.append(f"{name:>21}  {r['loss_m2']:9.5f}  " + "  ".join(f"{c:11.3f}" for c in cells))
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m quadload_jax.flight.investigate", description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", nargs="+", help="flights (with --variants: the held-out ones)")
    parser.add_argument("--variants", default=None, metavar="PATH,PATH",
                        help="fit each model variant on these flights and judge it on PATHS (10 s windows)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.variants:
        result = variants(args.variants.split(","), args.paths)
        print(json.dumps(result) if args.json else variants_text(result))
        return 0
    results = [investigate(p) for p in args.paths]
    print(json.dumps(results) if args.json else "\n".join(text(r) for r in results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
