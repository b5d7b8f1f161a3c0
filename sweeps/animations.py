"""Regenerate the animations of docs/animations.md: docs/paper_square.gif and docs/pickup.gif.

    python sweeps/animations.py [--out-dir docs] [--fps 10] [--size 480x360] [--square-speed 3]

* ``paper_square.gif``: the PD controller (knowing only m_q) on the paper's square, 75 s, for four of the
  paper's eleven load masses overlaid (0.005, 0.1, 0.3 and 0.5 kg: both ends of the range and two between).
  All eleven would put eleven vehicles, cables and loads on top of one another (their paths differ by
  millimetres) and eleven colours in the legend; four span the range and stay apart in the swing inset.
  The masses run as one batch (``sweep_load_masses``) and play as a ``--square-speed`` time-lapse.
* ``pickup.gif``: ``quadload simulate --controller pd --load-mass 0.3 --cable hybrid --scenario pickup``
  (run in-process through ``quadload_jax.cli.main`` with ``--out``), in real time.

Each GIF is kept under 2 MB by its frame rate, size and time-lapse factor; the script prints each file's
frames, size and render time.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

from quadload_jax.cli import main as quadload
from quadload_jax.controllers.registry import get_controller
from quadload_jax.missions.square import mission_duration, square_mission
from quadload_jax.model.params import make_params
from quadload_jax.simulation.batch import slice_log, sweep_load_masses
from quadload_jax.simulation.records import SimConfig
from quadload_jax.viz.animate import animate_run, animate_runs, parse_size

SQUARE_MASSES = (0.005, 0.1, 0.3, 0.5)


def square_logs(masses=SQUARE_MASSES) -> list:
    """The PD runs of the paper's square, one log (dict of NumPy arrays) per load mass (kg)."""
    ctrl, gains = get_controller("pd")
    mission = square_mission()
    config = SimConfig(duration=mission_duration(mission), log_every=10)
    res = sweep_load_masses(list(masses), ctrl, gains, make_params(0.3), mission, config)
    return [{**slice_log(res.log, i)._asdict(), "cable_model": np.array("rigid")} for i in range(len(masses))]


def pickup_log() -> dict:
    """The log of ``quadload simulate --controller pd --load-mass 0.3 --cable hybrid --scenario pickup``."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "pickup.npz")
        code = quadload(["simulate", "--controller", "pd", "--load-mass", "0.3", "--cable", "hybrid",
                         "--scenario", "pickup", "--out", out])
        if code != 0:
            raise SystemExit(code)
        with np.load(out) as data:
            return dict(data)


def _report(path: str, frames: int, seconds: float) -> None:
    print(f"{path}: {frames} frames, {os.path.getsize(path) / 1e6:.2f} MB, rendered in {seconds:.1f} s", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", default="docs", help="where the GIFs go (docs)")
    ap.add_argument("--fps", type=float, default=10.0, help="frames per second of the GIFs (10)")
    ap.add_argument("--size", default="480x360", help="frame size WxH in pixels (480x360)")
    ap.add_argument("--square-speed", type=float, default=3.0,
                    help="time-lapse factor of the square: flight seconds per second of the GIF (3)")
    args = ap.parse_args(argv)
    size = parse_size(args.size)
    os.makedirs(args.out_dir, exist_ok=True)

    logs = square_logs()
    path = os.path.join(args.out_dir, "paper_square.gif")
    t0 = time.perf_counter()
    n = animate_runs(logs, path, fps=args.fps, size=size, labels=[f"m_L = {m:g} kg" for m in SQUARE_MASSES],
                     title=f"PD on the paper's square ({args.square_speed:g}x time-lapse)", speed=args.square_speed)
    _report(path, n, time.perf_counter() - t0)

    log = pickup_log()
    path = os.path.join(args.out_dir, "pickup.gif")
    t0 = time.perf_counter()
    n = animate_run(log, path, fps=args.fps, size=size, title="PD, m_L = 0.3 kg, pickup, hybrid cable")
    _report(path, n, time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
