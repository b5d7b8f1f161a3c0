"""``quadload view PATH``: the saved runs of a ``quadload simulate --out`` file or of a sweep folder saved with
``--save-logs`` in the browser (:mod:`quadload_jax.viz.viewer`, viser: ``pip install -e ".[viewer]"``).  It
serves until Ctrl-C; a bad path, a folder without logs or a bad port is refused with one line."""

from __future__ import annotations

import importlib.util
import os

from ..simulation import logfiles
from .common import CLIError, finite_float
from .limits import whole_int

HELP = "the saved runs of a simulate --out file or a sweep folder (--save-logs) in the browser (viser)"
INSTALL_HINT = 'pip install -e ".[viewer]" (or pip install viser)'


def add_parser(subparsers):
    """Add ``view`` to ``subparsers``; returns its parser."""
    p = subparsers.add_parser("view", help=HELP)
    p.add_argument("path", help="a quadload simulate --out .npz, or a sweep folder run with --save-logs")
    p.add_argument("--port", type=whole_int("--port", 1, 65535), default=8080,
                   help="port of the viewer's web server (8080; the next free one when it is in use)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (127.0.0.1: this machine only; 0.0.0.0: every interface)")
    p.add_argument("--arm-length", type=finite_float("--arm-length"), default=0.25,
                   help="the vehicle's arm length as drawn where the file does not give it, m (0.25)")
    return p


def run(args) -> int:
    """Load the runs (refused with one line when they cannot be), then serve them until Ctrl-C."""
    path = os.path.abspath(args.path)
    if not os.path.exists(path):
        raise CLIError(f"{args.path} does not exist")
    if not (0.0 < args.arm_length <= 10.0):
        raise CLIError(f"--arm-length must be in (0, 10] m, got {args.arm_length:g}")
    if not args.host.strip():
        raise CLIError("--host is empty")
    try:
        runs = logfiles.load_runs(path)
    except logfiles.LogFileError as e:
        raise CLIError(str(e)) from None
    if importlib.util.find_spec("viser") is None:
        raise CLIError(f"quadload view needs the optional package viser: {INSTALL_HINT}")
    from ..viz.viewer import serve

    try:
        serve(runs, host=args.host.strip(), port=args.port, arm_length=args.arm_length)
    except KeyboardInterrupt:
        print("quadload view: stopped")
    except OSError as e:  # the address cannot be served (another host's, a port below 1024 without rights)
        raise CLIError(f"cannot serve on {args.host}:{args.port}: {e.strerror or e}") from None
    return 0
