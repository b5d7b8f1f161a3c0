"""The animation's figure: a matplotlib Agg canvas drawn once, then per frame only the moving artists
(blitting), so that a frame costs a few milliseconds; headless (no pyplot, no window).

World frame, z up, m; times s.  :class:`FlightAnimation` lays out one 3-D axes with every run (``overlay``)
or one 3-D axes per run (``grid``, the same limits in each), a strip below with the swing angle of every run
over time and a cursor, the flight time and the phase; :mod:`.animate` writes its frames to a file.
"""

from __future__ import annotations

import numpy as np

from . import scene

#: The cable's style while slack: colour and line style.
SLACK_COLOR, SLACK_STYLE = "0.55", "--"
TENSION_CMAP = "plasma"
DPI = 100.0
GROUND_COLOUR = (0.55, 0.45, 0.3, 0.22)
#: At most this many logged samples make a trail (the newest always; evenly spaced).
TRAIL_POINTS = 60


def run_colours(n: int) -> list:
    """Colours of ``n`` runs (RGBA tuples): a single run's vehicle black; tab10 for up to 10, else viridis."""
    from matplotlib import colormaps

    if n == 1:
        return [(0.0, 0.0, 0.0, 1.0)]
    if n <= 10:
        return [colormaps["tab10"](i) for i in range(n)]
    return [colormaps["viridis"](v) for v in np.linspace(0.0, 0.92, n)]


def scene_limits(logs: list, arm_length: float, ground: bool) -> np.ndarray:
    """(3, 2) axis limits, m, holding every run's vehicle, load and reference (and z = 0 with a ground),
    padded by ``arm_length``; each side at least 1 m; with a ground z from 0."""
    pts = np.concatenate([np.asarray(lg[k], float).reshape(-1, 3) for lg in logs
                          for k in ("quad_pos", "load_pos", "ref_pos")])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    lo, hi = pts.min(axis=0) - arm_length, pts.max(axis=0) + arm_length
    mid, half = (lo + hi) / 2.0, np.maximum((hi - lo) / 2.0, 0.5)
    out = np.stack([mid - half, mid + half], axis=1)
    if ground:  # the ground is the box's floor
        out[2] = (0.0, max(out[2, 1], 1.0))
    return out


def project(ax, pts) -> np.ndarray:
    """World points ``pts`` (..., 3) m -> the 3-D axes' projected 2-D coordinates (..., 2), which its
    ``transData`` maps to the canvas (the camera of its last full draw; NaN stays NaN)."""
    from mpl_toolkits.mplot3d import proj3d

    p = np.asarray(pts, dtype=float)
    x, y, _ = proj3d.proj_transform(p[..., 0].ravel(), p[..., 1].ravel(), p[..., 2].ravel(), ax.M)
    return np.stack([np.asarray(x), np.asarray(y)], axis=-1).reshape(p.shape[:-1] + (2,))


def vehicle_outline(frames: scene.Frames, k: int) -> np.ndarray:
    """The vehicle of frame ``k`` as one polyline with NaN breaks (m, (p, 3)): both arms and the four rotor
    outlines."""
    gap = np.full((1, 3), np.nan)
    parts = [frames.arms[k, 0], gap, frames.arms[k, 1]]
    for disc in frames.discs[k]:
        parts += [gap, disc]
    return np.concatenate(parts)


def trail_segments(t, pos, now: float, current, trail_s: float, most: int = TRAIL_POINTS):
    """The trail of ``pos`` (n, 3) m logged at ``t`` (n,) s over the ``trail_s`` s before ``now`` s, ending at
    ``current`` (3,): ``(points (m, 3), age (m,) s)``, oldest first; every j-th sample, j the least that
    keeps at most ``most`` of them."""
    a = np.searchsorted(t, now - trail_s)
    b = np.searchsorted(t, now, side="right")
    step = max(1, -(-(b - a) // most))
    pick = np.arange(b - 1, a - 1, -step)[::-1]  # the newest logged sample always in
    pts = np.concatenate([np.asarray(pos, float)[pick].reshape(-1, 3), np.asarray(current, float).reshape(1, 3)])
    age = np.concatenate([now - np.asarray(t, float)[pick], [0.0]])
    return pts, age


def faded(points2d: np.ndarray, age: np.ndarray, colour, trail_s: float, peak: float):
    """``(segments (m - 1, 2, 2), colours (m - 1, 4))`` of a trail: each segment's opacity falls linearly
    from ``peak`` (new) to 0 (``trail_s`` s old)."""
    if len(points2d) < 2:
        return np.zeros((0, 2, 2)), np.zeros((0, 4))
    segs = np.stack([points2d[:-1], points2d[1:]], axis=1)
    rgba = np.tile(np.asarray(colour, float), (len(segs), 1))
    rgba[:, 3] = peak * np.clip(1.0 - 0.5 * (age[:-1] + age[1:]) / max(trail_s, 1e-9), 0.0, 1.0)
    return segs, rgba


class RunArtists:
    """The moving artists of one run, 2-D artists drawn in ``ax``'s projected coordinates (all
    ``animated``): ``trails`` (a LineCollection: the load's trail, then the vehicle's), ``cable``,
    ``vehicle`` (arms and rotor discs), ``nose`` (the arm to rotor 2, body +x), ``load``, ``ref``
    (Line2D's)."""

    def __init__(self, fig, ax, colour, linewidth: float, single: bool):
        from matplotlib.collections import LineCollection
        from matplotlib.lines import Line2D

        lw = linewidth
        self.ax, self.colour = ax, colour
        self.load_colour = (0.1, 0.3, 0.8, 1.0) if single else colour

        def add(artist):
            artist.set_transform(ax.transData)
            artist.set_clip_box(ax.bbox)
            artist.set_animated(True)
            return fig.add_artist(artist)

        self.trails = add(LineCollection([], linewidths=lw, capstyle="round"))
        self.cable = add(Line2D([], [], color=colour, lw=1.3 * lw, solid_capstyle="round"))
        self.vehicle = add(Line2D([], [], color=colour, lw=1.2 * lw))
        self.nose = add(Line2D([], [], color="red", lw=1.6 * lw))
        self.load = add(Line2D([], [], color=self.load_colour, marker="o", ms=4.0 * lw + 2.0, ls="none"))
        self.ref = add(Line2D([], [], color="green", marker="x", ms=3.0 * lw + 2.0, mew=lw, ls="none"))

    def artists(self) -> list:
        return [self.trails, self.cable, self.vehicle, self.nose, self.load, self.ref]


def cable_style(tension, slack: bool, colour, norm, cmap) -> tuple:
    """``(colour, linestyle)`` of the cable at a frame: :data:`SLACK_COLOR` dashed while slack; else solid,
    ``cmap(norm(tension))`` with a tension (N), the run's colour without one."""
    if slack:
        return SLACK_COLOR, SLACK_STYLE
    if tension is None:
        return colour, "-"
    return cmap(norm(float(tension))), "-"


def setup_axes3d(ax, limits: np.ndarray, fontsize: float) -> None:
    """Fix a 3-D axes' view: ``limits`` (3, 2) m, true proportions, labelled axes, a fixed camera."""
    ax.set_xlim(*limits[0])
    ax.set_ylim(*limits[1])
    ax.set_zlim(*limits[2])
    ax.set_box_aspect(tuple(np.ptp(limits, axis=1)), zoom=1.0)
    ax.locator_params(nbins=4)
    ax.view_init(elev=22.0, azim=-58.0)
    for name, setter in (("x", ax.set_xlabel), ("y", ax.set_ylabel), ("z", ax.set_zlabel)):
        setter(f"{name} (m)", fontsize=fontsize, labelpad=-fontsize * 0.4)
    ax.tick_params(labelsize=0.8 * fontsize, pad=-fontsize * 0.25)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.pane.set_alpha(0.35)


def draw_ground(ax, limits: np.ndarray) -> None:
    """The ground z = 0 over the axes' x-y extent (static, translucent)."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    (x0, x1), (y0, y1) = limits[0], limits[1]
    quad = [[(x0, y0, 0.0), (x1, y0, 0.0), (x1, y1, 0.0), (x0, y1, 0.0)]]
    ax.add_collection3d(Poly3DCollection(quad, facecolor=GROUND_COLOUR, edgecolor=(0.45, 0.35, 0.2, 0.5)))


class FlightAnimation:
    """The frames of N logged runs (dicts of NumPy arrays, :func:`~.animate.as_arrays`) on one Agg canvas.

    ``times`` (f,) s are the frames' flight times (:func:`~.scene.frame_times` from the earliest first sample
    to the latest last one; a shorter run holds its last sample); ``frames`` the runs'
    :class:`~.scene.Frames`; ``runs`` their :class:`RunArtists`; ``frame(k)`` renders frame k as an
    (height, width, 3) uint8 array of exactly ``size`` = (width, height) pixels.
    """

    def __init__(self, logs: list, *, fps: float, size: tuple, labels=None, title=None, layout: str = "overlay",
                 arm_length: float = 0.25, trail_s: float = 3.0, speed: float = 1.0):
        from matplotlib import colormaps
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.colors import Normalize
        from matplotlib.figure import Figure

        self.logs, self.size, self.trail_s, self.layout = logs, tuple(size), float(trail_s), layout
        t0 = min(float(lg["t"][0]) for lg in logs)
        t1 = max(float(lg["t"][-1]) for lg in logs)
        self.times = scene.frame_times(t0, t1, fps, speed)
        self.clock_format = ".2f" if speed / fps >= 0.0199 else ".3f"  # consecutive frames read differently
        self.frames = [scene.scene_frames(lg, self.times, arm_length) for lg in logs]
        self.labels = list(labels) if labels is not None else [f"run {i + 1}" for i in range(len(logs))]
        self.colours = run_colours(len(logs))
        tmax = max([float(np.nanmax(lg["cable_tension"])) for lg in logs if "cable_tension" in lg] or [0.0])
        self.cmap = colormaps[TENSION_CMAP]
        self.norm = Normalize(0.0, tmax if tmax > 0 else 1.0)
        self.has_tension = any("cable_tension" in lg for lg in logs)
        w, h = self.size
        self.fontsize = max(3.5, 8.0 * min(w / 800.0, h / 600.0) ** 0.6)  # smaller frames: relatively larger
        self.fig = Figure(figsize=((w + 0.01) / DPI, (h + 0.01) / DPI), dpi=DPI)
        self.canvas = FigureCanvasAgg(self.fig)
        ground = any(scene.has_ground(lg) for lg in logs)
        self.limits = scene_limits(logs, arm_length, ground)
        self.axes = self._layout_axes(ground)
        self._inset((t0, t1))
        self._texts(title)
        self.canvas.draw()
        self.background = self.canvas.copy_from_bbox(self.fig.bbox)

    def _layout_axes(self, ground: bool) -> list:
        """The 3-D axes (one, or one per run), their static content and each run's artists."""
        n, fs = len(self.logs), self.fontsize
        if self.layout == "overlay":
            rects = [(0.0, 0.26, 1.0, 0.68)]
        else:
            cols = int(np.ceil(np.sqrt(n)))
            rows = int(np.ceil(n / cols))
            cw, rh = 1.0 / cols, 0.68 / rows
            rects = [((i % cols) * cw, 0.26 + (rows - 1 - i // cols) * rh, cw, rh) for i in range(n)]
        axes = []
        for rect in rects:
            ax = self.fig.add_axes(rect, projection="3d")
            ax.set_facecolor("none")
            setup_axes3d(ax, self.limits, fs if self.layout == "overlay" else fs * 0.8)
            if ground:
                draw_ground(ax, self.limits)
            axes.append(ax)
        lw = max(0.6, 1.4 * fs / 8.0)
        self.runs = []
        for i, lg in enumerate(self.logs):
            ax = axes[0] if self.layout == "overlay" else axes[i]
            ref = np.asarray(lg["ref_pos"], float)
            ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], ":", color="0.35", lw=0.8 * lw)
            self.runs.append(RunArtists(self.fig, ax, self.colours[i], lw, single=n == 1))
            if self.layout == "grid":
                ax.set_title(self.labels[i], fontsize=fs, pad=0.0)
        if self.layout == "overlay" and n > 1:
            from matplotlib.lines import Line2D

            handles = [Line2D([], [], color=c, lw=2.0, label=lab) for c, lab in zip(self.colours, self.labels)]
            axes[0].legend(handles=handles, loc="upper right", fontsize=0.85 * fs, ncol=1 + (n > 6),
                           framealpha=0.7)
        return axes

    def _inset(self, span: tuple) -> None:
        """The strip with every run's swing angle over time (static), a cursor and a dot per run (moving)."""
        fs = self.fontsize
        ax = self.fig.add_axes((0.08, 0.055, 0.62 if self.has_tension else 0.88, 0.12))
        peak = 0.0
        self.dots = []
        for lg, c in zip(self.logs, self.colours):
            swing = scene.swing_angle_deg(lg["quad_pos"], lg["load_pos"])
            ax.plot(lg["t"], swing, color=c, lw=0.8)
            peak = max(peak, float(np.nanmax(swing)) if np.any(np.isfinite(swing)) else 0.0)
            (dot,) = ax.plot([], [], "o", color=c, ms=0.5 * fs, animated=True)
            self.dots.append(dot)
        self.cursor = ax.axvline(span[0], color="k", lw=0.8, animated=True)
        ax.set_xlim(span[0], max(span[1], span[0] + 1e-3))
        ax.set_ylim(0.0, max(1.15 * peak, 1.0))
        ax.set_ylabel("swing (deg)", fontsize=0.85 * fs)
        ax.set_xlabel("t (s)", fontsize=0.85 * fs, labelpad=0.0)
        ax.tick_params(labelsize=0.8 * fs, pad=1.0)
        ax.grid(True, alpha=0.3)
        self.inset = ax
        if self.has_tension:
            from matplotlib.cm import ScalarMappable
            from matplotlib.ticker import MaxNLocator

            cax = self.fig.add_axes((0.76, 0.13, 0.21, 0.022))
            bar = self.fig.colorbar(ScalarMappable(self.norm, self.cmap), cax=cax, orientation="horizontal")
            bar.set_label("cable tension (N)", fontsize=0.8 * fs, labelpad=1.0)
            bar.ax.tick_params(labelsize=0.75 * fs, pad=1.0)
            bar.locator = MaxNLocator(4)
            bar.update_ticks()
            if any(scene.cable_model(lg) != "rigid" for lg in self.logs):
                self.fig.text(0.76, 0.03, "grey, dashed: slack", fontsize=0.8 * fs, color=SLACK_COLOR)

    def _texts(self, title) -> None:
        """The title (static), the flight time and the phase (moving): one phase line, or one per grid axes."""
        fs = self.fontsize
        if title:
            self.fig.text(0.5, 0.99, title, ha="center", va="top", fontsize=1.15 * fs)
        self.clock = self.fig.text(0.015, 0.99, "", va="top", fontsize=fs, animated=True)
        if self.layout == "overlay":
            below = 0.99 - 1.5 * fs * DPI / 72.0 / self.size[1]  # one text line below the clock
            self.phases = [self.fig.text(0.015, below, "", va="top", fontsize=0.9 * fs, animated=True)]
        else:
            self.phases = [ax.text2D(0.0, 0.92, "", transform=ax.transAxes, fontsize=0.7 * fs, animated=True)
                           for ax in self.axes]

    def update(self, k: int) -> list:
        """Move every artist to frame ``k``; returns them in drawing order."""
        now = float(self.times[k])
        drawn = []
        for lg, fr, arts in zip(self.logs, self.frames, self.runs):
            self._update_run(lg, fr, arts, k, now)
            drawn += arts.artists()
        self.clock.set_text(f"t = {now:{self.clock_format}} s")
        for i, text in enumerate(self.phases):
            text.set_text(self.frames[i].phase[k])
        self.cursor.set_xdata([now, now])
        for dot, fr in zip(self.dots, self.frames):
            dot.set_data([fr.t[k]], [fr.swing_deg[k]])
        return drawn + [self.clock, *self.phases, self.cursor, *self.dots]

    def _update_run(self, lg: dict, fr: scene.Frames, arts: RunArtists, k: int, now: float) -> None:
        """Move one run's artists to frame ``k`` (flight time ``now`` s): one projection of all its points."""
        t = np.asarray(lg["t"], float)
        load_pts, load_age = trail_segments(t, lg["load_pos"], now, fr.load_pos[k], self.trail_s)
        quad_pts, quad_age = trail_segments(t, lg["quad_pos"], now, fr.quad_pos[k], self.trail_s)
        outline = vehicle_outline(fr, k)
        pieces = [load_pts, quad_pts, outline, fr.quad_pos[k:k + 1], fr.rotors[k, 1:2], fr.load_pos[k:k + 1],
                  fr.ref_pos[k:k + 1]]
        flat = project(arts.ax, np.concatenate(pieces))
        cuts = np.cumsum([len(p) for p in pieces])[:-1]
        load2, quad2, outline2, centre2, nose2, mass2, ref2 = np.split(flat, cuts)
        s1, c1 = faded(load2, load_age, arts.load_colour, self.trail_s, 0.9)
        s2, c2 = faded(quad2, quad_age, arts.colour, self.trail_s, 0.45)
        arts.trails.set_segments(list(s1) + list(s2))
        arts.trails.set_color(np.concatenate([c1, c2]) if len(c1) + len(c2) else "none")
        cable = np.concatenate([centre2, mass2])
        arts.cable.set_data(cable[:, 0], cable[:, 1])
        colour, style = cable_style(None if fr.tension is None else fr.tension[k], bool(fr.slack[k]), arts.colour,
                                    self.norm, self.cmap)
        arts.cable.set_color(colour)
        arts.cable.set_linestyle(style)
        arts.vehicle.set_data(outline2[:, 0], outline2[:, 1])
        nose = np.concatenate([centre2, nose2])
        arts.nose.set_data(nose[:, 0], nose[:, 1])
        arts.load.set_data(mass2[:, 0], mass2[:, 1])
        arts.ref.set_data(ref2[:, 0], ref2[:, 1])

    def frame(self, k: int) -> np.ndarray:
        """Frame ``k`` as an (height, width, 3) uint8 RGB array."""
        self.canvas.restore_region(self.background)
        for artist in self.update(k):
            self.fig.draw_artist(artist)
        rgba = np.asarray(self.canvas.buffer_rgba())
        w, h = self.size
        if rgba.shape[:2] == (h, w):
            return rgba[:, :, :3].copy()
        out = np.full((h, w, 3), 255, dtype=np.uint8)  # the canvas is the size asked for; pad or crop if not
        hh, ww = min(h, rgba.shape[0]), min(w, rgba.shape[1])
        out[:hh, :ww] = rgba[:hh, :ww, :3]
        return out
