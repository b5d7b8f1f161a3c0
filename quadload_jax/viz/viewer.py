"""A browser viewer of saved runs (``quadload view``), on viser: the vehicle, cable, load and reference of one
run at a time, a time slider, play/pause with a playback speed, and a pick of the run.

The scene is in the world frame (z up, m): the vehicle's arms and rotor discs at its logged position and ZYX
Euler angles (:mod:`.scene`'s geometry; the nose arm's half in red), the cable vehicle -> load coloured by its
tension over the run's tension range (:data:`TENSION_ANCHORS`, plasma: dark at 0, yellow at the run's
largest) and grey while a cable that can go slack is slack, the load as a sphere (orange while it rests on
the ground, z <= :data:`~.scene.ON_GROUND_M`), the reference path and point, the ground plane z = 0 when the
run has one, and a red marker where the vehicle touches the ground.  Positions and angles between two
samples are interpolated linearly, the tension and slack state are the nearest sample's
(:func:`~.scene.scene_frames`).

The pieces are testable without a browser: :func:`build_viewer` puts the scene and the GUI on a given
``viser.ViserServer`` and returns a :class:`Viewer` of their handles; :func:`show` sets the displayed run
and time (what the slider's and the run picker's callbacks call); :func:`advance` is one step of playback.
:func:`serve` loads a path, serves it and blocks.  viser is imported by :func:`serve` only (a caller of
:func:`build_viewer` has made its server).
"""

from __future__ import annotations

import threading
import time as _time
from typing import NamedTuple

import numpy as np

from ..simulation import logfiles
from . import scene

#: The tension colour map's anchors (RGB 0-255, evenly spaced over 0 .. the run's largest tension): plasma.
TENSION_ANCHORS = np.array([(13, 8, 135), (126, 3, 168), (204, 71, 120), (248, 149, 64), (240, 249, 33)], float)
SLACK_RGB = (150, 150, 150)
ARM_RGB, NOSE_RGB, DISC_RGB = (40, 40, 40), (220, 30, 30), (70, 110, 200)
LOAD_RGB, LOAD_GROUND_RGB = (30, 90, 220), (255, 140, 0)
REF_RGB, HIT_RGB = (0, 160, 80), (230, 20, 20)
#: Runs offered in the dropdown (more: the run number only).
MAX_DROPDOWN = 500
#: Playback speeds the speed field allows (x real time).
MIN_SPEED, MAX_SPEED = 0.05, 20.0
#: Points of the reference path drawn at most (the path is thinned evenly beyond).
MAX_PATH_POINTS = 2000


class Shown(NamedTuple):
    """What :func:`show` displays: ``run`` (index into the viewer's runs), ``t`` (s), ``quad_pos``,
    ``load_pos``, ``ref_pos`` (3,) m, ``cable_rgb`` (3,) uint8, ``slack``, ``tension`` (N, nan without a
    logged tension), ``load_on_ground``, ``vehicle_on_ground``."""

    run: int
    t: float
    quad_pos: np.ndarray
    load_pos: np.ndarray
    ref_pos: np.ndarray
    cable_rgb: np.ndarray
    slack: bool
    tension: float
    load_on_ground: bool
    vehicle_on_ground: bool


class Viewer:
    """The handles of a viewer on a server: ``gui`` (name -> GUI handle: ``time``, ``play``, ``speed``,
    ``run``, ``pick`` (the dropdown, None beyond :data:`MAX_DROPDOWN` runs), ``info``), ``nodes`` (name ->
    scene handle: ``arms``, ``discs``, ``cable``, ``load``, ``ref_path``, ``ref_point``, ``ground``, ``hit``),
    the runs (:class:`~quadload_jax.simulation.logfiles.SavedRun`), their labels, the displayed run and
    time, and whether it plays."""

    def __init__(self, server, runs, labels, arm_length: float):
        self.server, self.runs, self.labels, self.arm_length = server, list(runs), list(labels), float(arm_length)
        self.gui, self.nodes = {}, {}
        self.run, self.t, self.playing, self.shown = 0, 0.0, False, None
        self.busy = False  # (a callback fired by show's own updates does nothing)
        self.lock = threading.RLock()  # (the GUI's callbacks run on the server's thread, playback on another)


def tension_rgb(tension: float, top: float) -> np.ndarray:
    """RGB (3,) uint8 of ``tension`` N on the colour map over [0, ``top``] N (:data:`TENSION_ANCHORS`)."""
    x = 0.0 if not top > 0 else float(np.clip(tension / top, 0.0, 1.0))
    grid = np.linspace(0.0, 1.0, len(TENSION_ANCHORS))
    return np.array([np.interp(x, grid, TENSION_ANCHORS[:, j]) for j in range(3)]).round().astype(np.uint8)


def run_labels(runs) -> list:
    """Unique labels of ``runs``: ``row 3: pd, m_L = 0.1 kg`` (the values that vary among them)."""
    names = logfiles.varying(runs)
    out = []
    for i, r in enumerate(runs):
        head = f"row {r.row}" if r.row is not None else f"run {i}"
        vals = logfiles.value_label(r.values, names)
        out.append(f"{head}: {r.controller}" + (f", {vals}" if vals else ""))
    return out


def _span(runs) -> tuple:
    t0 = min(float(r.log["t"][0]) for r in runs)
    t1 = max(float(r.log["t"][-1]) for r in runs)
    steps = [float(np.median(np.diff(r.log["t"]))) for r in runs if len(r.log["t"]) > 1]
    return t0, t1, min(steps) if steps else 0.01


def _extent(runs) -> float:
    """Half the width of the ground grid, m: beyond every run's vehicle and load."""
    pts = np.concatenate([np.asarray(r.log[k], float)[:, :2] for r in runs for k in ("quad_pos", "load_pos")])
    return float(np.max(np.abs(pts[np.isfinite(pts)]), initial=1.0)) + 1.0


def build_viewer(server, runs, *, arm_length: float = 0.25) -> Viewer:
    """Put the scene and the GUI of ``runs`` (non-empty) on ``server`` (a ``viser.ViserServer``) and show the
    first run at its first instant; returns the :class:`Viewer`.  ``arm_length``: the drawn vehicle's, m, for
    a run whose file does not give its own."""
    if not runs:
        raise ValueError("no runs to show")
    v = Viewer(server, runs, run_labels(runs), arm_length)
    t0, t1, step = _span(runs)
    g = server.gui
    v.gui["time"] = g.add_slider("time (s)", min=t0, max=t1, step=step, initial_value=t0)
    v.gui["play"] = g.add_button("Play")
    v.gui["speed"] = g.add_number("speed (x real time)", 1.0, min=MIN_SPEED, max=MAX_SPEED, step=0.05)
    v.gui["run"] = g.add_number("run", 0, min=0, max=len(runs) - 1, step=1)
    v.gui["pick"] = g.add_dropdown("pick a run", v.labels, initial_value=v.labels[0]) \
        if len(runs) <= MAX_DROPDOWN else None
    v.gui["info"] = g.add_markdown("")
    _add_nodes(v, runs)
    _connect(v)
    show(v, run=0, time=t0)
    return v


def _add_nodes(v: Viewer, runs) -> None:
    s = v.server.scene
    zero = np.zeros((1, 2, 3))
    v.nodes["arms"] = s.add_line_segments("/vehicle/arms", np.zeros((3, 2, 3)), ARM_RGB, thickness=0.015)
    v.nodes["discs"] = s.add_line_segments("/vehicle/discs", np.zeros((4 * 16, 2, 3)), DISC_RGB, thickness=0.006)
    v.nodes["cable"] = s.add_line_segments("/cable", zero, SLACK_RGB, thickness=0.008)
    v.nodes["load"] = s.add_icosphere("/load", radius=0.05, color=LOAD_RGB)
    v.nodes["ref_path"] = s.add_line_segments("/reference/path", zero, REF_RGB, thickness=0.004)
    v.nodes["ref_point"] = s.add_icosphere("/reference/point", radius=0.025, color=REF_RGB, opacity=0.6)
    half = _extent(runs)
    v.nodes["ground"] = s.add_grid("/ground", width=2 * half, height=2 * half, plane="xy", cell_size=0.5,
                                   plane_color=(225, 225, 215), plane_opacity=0.5)
    v.nodes["hit"] = s.add_icosphere("/ground_hit", radius=0.12, color=HIT_RGB, opacity=0.5, visible=False)


def _connect(v: Viewer) -> None:
    """The GUI's callbacks: the slider and the run pickers show, the button plays and pauses."""

    @v.gui["time"].on_update
    def _(_event):
        if not v.busy:
            show(v, time=float(v.gui["time"].value))

    @v.gui["run"].on_update
    def _(_event):
        if not v.busy:
            show(v, run=int(round(float(v.gui["run"].value))))

    if v.gui["pick"] is not None:
        @v.gui["pick"].on_update
        def _(_event):
            if not v.busy and v.gui["pick"].value in v.labels:
                show(v, run=v.labels.index(v.gui["pick"].value))

    @v.gui["play"].on_click
    def _(_event):
        set_playing(v, not v.playing)


def set_playing(v: Viewer, on: bool) -> None:
    """Play (``on``) or pause; the button's label says what a click does next."""
    v.playing = bool(on)
    v.gui["play"].label = "Pause" if v.playing else "Play"


def _select_run(v: Viewer, run: int) -> None:
    """Show run ``run``'s reference path and ground, and its number in the pickers."""
    r = v.runs[run]
    ref = np.asarray(r.log["ref_pos"], float)
    ref = ref[np.unique(np.linspace(0, len(ref) - 1, min(len(ref), MAX_PATH_POINTS)).astype(int))]
    v.nodes["ref_path"].points = np.stack([ref[:-1], ref[1:]], axis=1) if len(ref) > 1 else np.repeat(ref[:, None], 2, 1)
    v.nodes["ground"].visible = bool(r.ground or scene.has_ground(r.log))
    v.gui["run"].value = run
    if v.gui["pick"] is not None:
        v.gui["pick"].value = v.labels[run]


def show(v: Viewer, *, run: int | None = None, time: float | None = None) -> Shown:
    """Display run ``run`` (index into ``v.runs``; None: the one shown) at flight time ``time`` s (None: the
    time shown, clipped to the run's span): the scene's nodes, the slider and pickers, the info text.
    Returns what is shown."""
    with v.lock:
        return _show_locked(v, run, time)


def _show_locked(v: Viewer, run, time) -> Shown:
    v.busy = True
    try:
        if run is not None and int(run) != v.run or v.shown is None:
            v.run = int(np.clip(int(run if run is not None else v.run), 0, len(v.runs) - 1))
            _select_run(v, v.run)
        r = v.runs[v.run]
        t = float(np.clip(v.t if time is None else float(time), r.log["t"][0], r.log["t"][-1]))
        v.t = t
        shown = _place(v, r, t)
        if abs(float(v.gui["time"].value) - t) > 1e-9:
            v.gui["time"].value = t
        v.gui["info"].content = info_text(v, r, shown)
        v.shown = shown
        return shown
    finally:
        v.busy = False


def _place(v: Viewer, r, t: float) -> Shown:
    """Set the vehicle, cable, load, reference point and ground marker of run ``r`` at ``t`` s."""
    f = scene.scene_frames(r.log, [t], r.arm_length if np.isfinite(r.arm_length) else v.arm_length)
    quad, load, ref = f.quad_pos[0], f.load_pos[0], f.ref_pos[0]
    arms = f.arms[0]  # (2, 2, 3): body y (rotor 1 -> 3), body x (rotor 4 -> nose)
    nose = np.stack([quad, arms[1, 1]])
    v.nodes["arms"].points = np.stack([arms[0], np.stack([arms[1, 0], quad]), nose])
    v.nodes["arms"].colors = np.array([[ARM_RGB] * 2, [ARM_RGB] * 2, [NOSE_RGB] * 2], np.uint8)
    ring = f.discs[0]  # (4, p + 1, 3)
    v.nodes["discs"].points = np.stack([ring[:, :-1], ring[:, 1:]], axis=2).reshape(-1, 2, 3)
    tension = float("nan") if f.tension is None else float(f.tension[0])
    slack = bool(f.slack[0])
    logged = r.log.get("cable_tension")
    top = float(np.nanmax(logged)) if logged is not None and np.size(logged) else 0.0
    rgb = np.array(SLACK_RGB, np.uint8) if slack or not np.isfinite(tension) else tension_rgb(tension, top)
    v.nodes["cable"].points = np.stack([quad, load])[None]
    v.nodes["cable"].colors = np.broadcast_to(rgb, (1, 2, 3)).copy()
    on_ground = bool(load[2] <= scene.ON_GROUND_M)
    v.nodes["load"].position = tuple(load)
    v.nodes["load"].color = LOAD_GROUND_RGB if on_ground else LOAD_RGB
    v.nodes["ref_point"].position = tuple(ref)
    hit = bool(v.nodes["ground"].visible and quad[2] <= scene.ON_GROUND_M)
    v.nodes["hit"].position = (float(quad[0]), float(quad[1]), 0.0)
    v.nodes["hit"].visible = hit
    return Shown(v.run, t, quad, load, ref, rgb, slack, tension, on_ground, hit)


def info_text(v: Viewer, r, shown: Shown) -> str:
    """The info panel's Markdown: the run, its grid values and metrics, and the state at the time shown."""
    lines = [f"**{v.labels[shown.run]}**", ""]
    lines += [f"- {logfiles.value_label(r.values, [k])}" for k in r.values]
    metrics = {k: val for k, val in r.metrics.items() if k not in ("controller", "member_id") and k not in r.values}
    if metrics:
        lines += ["", "metrics:"] + [f"- {k}: {_fmt(val)}" for k, val in metrics.items()]
    state = "slack" if shown.slack else (f"{shown.tension:.3g} N" if np.isfinite(shown.tension) else "n/a")
    lines += ["", f"t = {shown.t:.3f} s; cable {state}"]
    if shown.load_on_ground:
        lines.append("- the load is on the ground")
    if shown.vehicle_on_ground:
        lines.append("- **the vehicle touches the ground**")
    return "\n".join(lines)


def _fmt(value) -> str:
    try:
        return f"{float(value):.4g}"
    except (TypeError, ValueError):
        return str(value)


def advance(v: Viewer, wall_s: float) -> float:
    """One step of playback: while playing, move the time on by ``wall_s`` s of wall time x the speed
    (from the start again after the end) and show it; returns the time shown, s."""
    if not v.playing:
        return v.t
    speed = float(np.clip(float(v.gui["speed"].value), MIN_SPEED, MAX_SPEED))
    t = v.runs[v.run].log["t"]
    nxt = v.t + wall_s * speed
    if nxt > float(t[-1]) + 1e-9:
        nxt = float(t[0])
    return show(v, time=nxt).t


def serve(runs, *, host: str = "127.0.0.1", port: int = 8080, arm_length: float = 0.25, frame_s: float = 0.05,
          file=None) -> None:
    """Serve ``runs`` (:class:`~quadload_jax.simulation.logfiles.SavedRun`) at ``http://host:port`` (viser
    takes the next free port when that one is in use) and play them until interrupted (Ctrl-C)."""
    import viser  # the optional extra: pip install -e ".[viewer]"

    server = viser.ViserServer(host=host, port=port, verbose=False)
    try:
        v = build_viewer(server, runs, arm_length=arm_length)
        print(f"quadload view: {len(runs)} run(s) at http://{host}:{server.get_port()} (Ctrl-C ends)", file=file,
              flush=True)
        last = _time.perf_counter()
        while True:
            _time.sleep(frame_s)
            now = _time.perf_counter()
            advance(v, now - last)
            last = now
    finally:
        server.stop()
