"""``quadload flight``: hold the model against a measured flight (docs/flight.md).

``--data PATH`` predicts the load over the flight's windows with the vehicle's measured motion prescribed
(the nominal model, or ``--params FIT.json``) and prints, per window length, ``median_rms_m``, ``p90_rms_m``,
``median_max_m`` and ``swing_rms_deg`` beside the baselines (``--json``: one JSON object, ``windows`` and
``by_phase``); ``--fit PATH,PATH,... --out FIT.json`` identifies the parameters on those flights.
"""

from __future__ import annotations

import json
import math
import os

from ..flight import report
from ..flight.fitfile import FitFileError, read_fit, write_fit
from ..flight.identify import FIT_LENGTH, STEPS
from ..flight.record import FlightError, read_flight
from ..flight.windows import DEFAULT_LENGTHS
from ..io import atomic_write
from .common import CLIError, names_list, output_file

#: Window lengths a user may ask for, s.
MIN_WINDOW_S, MAX_WINDOW_S = 1.0, 120.0
MAX_WINDOWS = 8
MAX_STEPS = 5000


def add_parser(subparsers):
    """Add ``flight`` to ``subparsers``; returns its parser."""
    p = subparsers.add_parser("flight", help="predict a measured flight's load with the vehicle's motion "
                                             "prescribed, or fit the cable and load to flights")
    p.add_argument("--data", default=None, metavar="PATH",
                   help="a flight: the upstream dataset.csv (or .csv.gz) or the simple CSV (docs/flight.md); "
                        "PATH,PATH,...: several flights' windows pooled")
    p.add_argument("--params", default=None, metavar="FIT.json", help="parameters written by --fit (default: "
                   "the nominal model, the upstream constants without drag)")
    p.add_argument("--windows", default=None, metavar="S,S,...",
                   help=f"window lengths, s ({','.join(f'{x:g}' for x in DEFAULT_LENGTHS)}; each in "
                        f"[{MIN_WINDOW_S:g}, {MAX_WINDOW_S:g}], at most {MAX_WINDOWS})")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", default=None, metavar="PNG", help="with --data: draw the window of median RMS error "
                   "(the 10 s windows, else the first length) to this .png")
    p.add_argument("--fit", default=None, metavar="PATH,PATH,...", help="fit the parameters on these flights")
    p.add_argument("--out", default=None, metavar="FIT.json", help="with --fit: write the fit here")
    p.add_argument("--steps", type=int, default=STEPS, help=f"with --fit: Adam steps ({STEPS}; 1..{MAX_STEPS})")
    p.add_argument("--check", action="store_true",
                   help="with --fit: also minimise the loss by scipy.optimize.least_squares and record it")
    return p


def parse_windows(text: str | None) -> tuple:
    """The ``--windows`` lengths, s (None: the defaults)."""
    if text is None:
        return DEFAULT_LENGTHS
    items = [x.strip() for x in text.split(",")]
    if not items or any(not x for x in items):
        raise CLIError(f"--windows must be a comma list of lengths in s, got {text!r}")
    out = []
    for x in items:
        try:
            v = float(x)
        except ValueError:
            raise CLIError(f"--windows: {x!r} is not a number (s)") from None
        if not (math.isfinite(v) and MIN_WINDOW_S <= v <= MAX_WINDOW_S):
            raise CLIError(f"--windows: {x} s is outside [{MIN_WINDOW_S:g}, {MAX_WINDOW_S:g}] s")
        out.append(v)
    if len(set(out)) != len(out):
        raise CLIError(f"--windows repeats a length: {text}")
    if len(out) > MAX_WINDOWS:
        raise CLIError(f"--windows gives {len(out)} lengths, more than {MAX_WINDOWS}")
    return tuple(out)


def _read(path: str):
    try:
        return read_flight(path)
    except FlightError as e:
        raise CLIError(str(e)) from None


def run(args) -> int:
    """Run ``quadload flight``."""
    if (args.data is None) == (args.fit is None):
        raise CLIError("give --data PATH (judge a flight) or --fit PATH,PATH,... --out FIT.json (fit), one of them")
    return _run_data(args) if args.data is not None else _run_fit(args)


def _run_data(args) -> int:
    from ..flight.figure import plot_window  # matplotlib, only when a figure is asked for
    from ..flight.study import judge

    if args.out is not None or args.check or args.steps != STEPS:
        raise CLIError("--out, --steps and --check go with --fit, not --data")
    lengths = parse_windows(args.windows)
    plot = output_file(args.plot, "--plot", (".png",)) if args.plot else None
    fp = None
    if args.params is not None:
        try:
            fp, _ = read_fit(args.params)
        except FitFileError as e:
            raise CLIError(str(e)) from None
    records = [_read(p) for p in names_list(args.data, "--data")]
    try:
        result, (windows, predicted, metrics) = judge(records, fp, lengths)
    except FlightError as e:
        raise CLIError(str(e)) from None
    print(json.dumps(result) if args.json else report.judged_text(result))
    if plot:
        li = lengths.index(FIT_LENGTH) if FIT_LENGTH in lengths else 0
        title = f"{result['model']} model, {lengths[li]:g} s window"
        atomic_write(plot, lambda fh: plot_window(fh, windows, predicted, metrics, li, title))
    return 0


def _run_fit(args) -> int:
    from ..flight.study import identify

    if args.params is not None or args.plot is not None or args.windows is not None:
        raise CLIError("--params, --plot and --windows go with --data, not --fit")
    if args.out is None:
        raise CLIError("--fit needs --out FIT.json")
    if not 1 <= args.steps <= MAX_STEPS:
        raise CLIError(f"--steps must be in 1..{MAX_STEPS}, got {args.steps}")
    out = output_file(args.out, "--out", (".json",))
    paths = names_list(args.fit, "--fit")
    if any(os.path.abspath(p) == out for p in paths):
        raise CLIError(f"--out {out} is one of the flights")
    records = [_read(p) for p in paths]
    try:
        doc = identify(records, steps=args.steps, check=args.check)
    except FlightError as e:
        raise CLIError(str(e)) from None
    write_fit(out, doc["fp"], flights=doc["flights"], time_scales=doc["time_scales"], loss_m2=doc["loss_m2"],
              fit={**doc["fit"], "total_seconds": doc["seconds"]}, spread=doc["spread"], check=doc.get("check"))
    if args.json:
        with open(out) as fh:
            print(fh.read().strip())
    else:
        print(report.fit_text(doc, out))
    return 0
