"""``quadload sweep``'s trajectory options: ``--save-logs`` and ``--log-interval`` (each chunk's decimated log,
:mod:`quadload_jax.sweep.logs`), ``--animate DIR`` with ``--animate-layout``, ``--fps`` and ``--size`` (one
animation per controller of the saved runs, :func:`quadload_jax.viz.animate.animate_runs`), validated before
the sweep runs."""

from __future__ import annotations

import os

import numpy as np

from ..simulation import logfiles
from .common import CLIError, finite_float, output_dir

#: At most this many runs of a controller are drawn in its animation: more are thinned to this many rows,
#: evenly spaced over the controller's rows (the first and the last included).
MAX_ANIMATED_RUNS = 16
#: The animations' defaults (as ``quadload simulate``'s): frames per second, width x height in pixels.
DEFAULT_FPS = 20.0
DEFAULT_SIZE = "800x600"
#: The file type of the animations (``DIR/<controller>.mp4``).
SUFFIX = ".mp4"


def add_arguments(p) -> None:
    """The trajectory options of ``sweep``."""
    g = p.add_argument_group("trajectories (saved logs and animations; the results are the same with them)")
    g.add_argument("--save-logs", action="store_true",
                   help="also keep each member's trajectory: OUT/logs/<chunk>.npz per chunk, decimated to "
                        "--log-interval, verified like the chunks (quadload view OUT shows them)")
    g.add_argument("--log-interval", type=finite_float("--log-interval"), default=None, metavar="S",
                   help=f"seconds between saved samples (default {logfiles.DEFAULT_INTERVAL:g}: 20 Hz), a multiple "
                        "of the sweep's log interval (--log-every x --dt)")
    g.add_argument("--animate", default=None, metavar="DIR",
                   help=f"after the sweep, write DIR/<controller>{SUFFIX}: its saved runs overlaid (at most "
                        f"{MAX_ANIMATED_RUNS}, evenly spaced rows); implies --save-logs")
    g.add_argument("--animate-layout", default="overlay", metavar="overlay|grid",
                   help="overlay (all runs in one view, default) or grid (small multiples)")
    g.add_argument("--fps", type=finite_float("--fps"), default=None,
                   help=f"frames per second of the animations ({DEFAULT_FPS:g})")
    g.add_argument("--size", default=None, metavar="WxH",
                   help=f"animation size in pixels ({DEFAULT_SIZE})")


def check(args) -> None:
    """Validate the trajectory options before anything runs (CLIError, one line): ``--animate`` turns on
    ``--save-logs``; the animation options need ``--animate``, ``--log-interval`` needs saved logs; not with
    ``--scenario`` nor the Ray runner; ``--fps``, ``--size`` and ``--animate-layout`` as the animations
    take them; ``--animate DIR`` a folder that can be written (or one in ``--out``)."""
    if args.animate is not None:
        args.save_logs = True
    given = [f for f, v in (("--fps", args.fps), ("--size", args.size)) if v is not None]
    if args.animate_layout != "overlay":
        given.append("--animate-layout")
    if given and args.animate is None:
        raise CLIError(f"{given[0]} needs --animate DIR")
    if args.log_interval is not None and not args.save_logs:
        raise CLIError("--log-interval needs --save-logs (or --animate)")
    if not args.save_logs:
        return
    if args.scenario is not None:
        raise CLIError("--save-logs and --animate take a sweep of the square or a --mission, not a --scenario")
    if args.runner != "local":
        raise CLIError("--save-logs and --animate run on the local runner only (no --runner ray)")
    if args.log_interval is not None and not args.log_interval > 0:
        raise CLIError(f"--log-interval must be > 0 s, got {args.log_interval:g}")
    if args.animate is None:
        return
    from ..viz.animate import check_options, parse_size  # (matplotlib and imageio when an animation is made)

    args.fps = DEFAULT_FPS if args.fps is None else args.fps
    try:
        args.size = parse_size(DEFAULT_SIZE if args.size is None else args.size)
        check_options("x" + SUFFIX, args.fps, args.size, args.animate_layout)
    except ValueError as e:
        flag = "--fps" if "fps" in str(e) else "--animate-layout" if "layout" in str(e) else "--size"
        raise CLIError(f"{flag}: {e}") from None
    target = os.path.abspath(args.animate)
    if os.path.dirname(target) != os.path.abspath(args.out):  # (inside --out: created with it)
        output_dir(target, "--animate")


def pick_rows(n: int, k: int = MAX_ANIMATED_RUNS) -> list:
    """Indices of at most ``k`` of ``n`` runs, evenly spaced, the first and the last included."""
    if n <= k:
        return list(range(n))
    return sorted({int(i) for i in np.round(np.linspace(0, n - 1, k))})


def animate(args, out: str, file=None) -> list:
    """Write ``args.animate/<controller>.mp4`` for each controller of the sweep in ``out`` (its saved runs,
    :func:`pick_rows`, labelled by the grid values that vary); returns the paths."""
    from ..viz.animate import animate_runs

    try:
        runs = logfiles.folder_runs(out)
    except logfiles.LogFileError as e:
        raise CLIError(str(e)) from None
    os.makedirs(args.animate, exist_ok=True)
    paths = []
    for name in dict.fromkeys(r.controller for r in runs):
        mine = [r for r in runs if r.controller == name]
        shown = [mine[i] for i in pick_rows(len(mine))]
        names = logfiles.varying(mine)
        labels = [logfiles.value_label(r.values, names) or name for r in shown]
        path = os.path.join(os.path.abspath(args.animate), name + SUFFIX)
        thinned = f", {len(shown)} of {len(mine)} runs" if len(shown) < len(mine) else ""
        arm = shown[0].arm_length if np.isfinite(shown[0].arm_length) else 0.25
        n = animate_runs([r.log for r in shown], path, fps=args.fps, size=args.size, labels=labels,
                         title=f"{name}{thinned}", layout=args.animate_layout, arm_length=arm)
        print(f"wrote {path} ({n} frames, {len(shown)} runs)", file=file, flush=True)
        paths.append(path)
    return paths
