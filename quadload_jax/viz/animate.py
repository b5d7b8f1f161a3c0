"""Headless 3-D animations of logged flights, written as GIF (Pillow) or MP4 (ffmpeg through imageio-ffmpeg).

Each frame shows, in the world frame (z up, m): the vehicle (its arms and rotor discs at its logged position
and ZYX Euler angles, the nose arm in red), the cable vehicle -> load (coloured by its tension when the log
has ``cable_tension``; grey and dashed while a cable that can go slack is slack), the load (a dot), the
mission's path (dotted) and the current reference point (a cross), fading trails of the load and the vehicle
over the last ``trail_s`` s, the ground z = 0 when a run has one (:func:`~.scene.has_ground`), the flight time
and the phase (:func:`~.scene.phase_labels`), and an inset of the swing angle over time with a cursor.  The
geometry is :mod:`.scene`'s (NumPy only); docs/animations.md.

Frame k shows flight time ``t0 + k speed / fps`` (``speed`` 1: real time), from the first logged instant t0
to the last, so an animation has ``floor(span fps / speed) + 1`` frames (:func:`~.scene.frame_times`);
positions and angles are interpolated linearly between the log's samples, the tension, slack state and
phase are the nearest sample's.  The figure is drawn once and each frame redraws only what moves (blitting
on a matplotlib Agg canvas), so nothing is shown on screen.  matplotlib, Pillow and imageio-ffmpeg are
imported when an animation is made.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import warnings

import numpy as np

from ..io import atomic_write

FORMATS = (".gif", ".mp4")
LAYOUTS = ("overlay", "grid")
#: Bounds of the options (the command line holds its inputs to the same).
MAX_FPS = 120.0
MIN_SIDE, MAX_SIDE = 16, 4096
REQUIRED = ("t", "quad_pos", "euler", "load_pos", "ref_pos")


def check_options(path, fps: float, size, layout: str = "overlay", speed: float = 1.0):
    """``(suffix, fps, (width, height))`` of valid options, else ValueError (one line): ``path`` ends in
    .gif or .mp4; 0 < fps <= :data:`MAX_FPS`; width and height whole numbers of pixels in
    [:data:`MIN_SIDE`, :data:`MAX_SIDE`], even for .mp4 (the H.264 encoder's 4:2:0 chroma needs them);
    ``layout`` one of :data:`LAYOUTS`; speed > 0."""
    suffix = os.path.splitext(os.fspath(path))[1].lower()
    if suffix not in FORMATS:
        raise ValueError(f"an animation is written as .gif or .mp4, got {os.fspath(path)!r}")
    fps = float(fps)
    if not (math.isfinite(fps) and 0.0 < fps <= MAX_FPS):
        raise ValueError(f"fps must be in (0, {MAX_FPS:g}], got {fps:g}")
    try:
        w, h = (int(v) for v in size)
        ok = all(float(v) == int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be (width, height) in pixels, got {size!r}") from None
    if not ok or not (MIN_SIDE <= w <= MAX_SIDE and MIN_SIDE <= h <= MAX_SIDE):
        raise ValueError(f"size must be whole pixels, each in [{MIN_SIDE}, {MAX_SIDE}], got {size!r}")
    if suffix == ".mp4" and (w % 2 or h % 2):
        raise ValueError(f"an .mp4 needs an even width and height, got {w}x{h}")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if not (math.isfinite(float(speed)) and float(speed) > 0.0):
        raise ValueError(f"speed must be positive, got {speed!r}")
    return suffix, fps, (w, h)


def parse_size(text: str) -> tuple:
    """``'WxH'`` (e.g. '800x600') -> (width, height), whole pixels; ValueError (one line) otherwise (the
    bounds are :func:`check_options`')."""
    w, sep, h = str(text).strip().lower().partition("x")
    if not sep or not w.strip().isdigit() or not h.strip().isdigit():
        raise ValueError(f"size must be WIDTHxHEIGHT in pixels, e.g. 800x600, got {text!r}")
    return int(w), int(h)


def as_arrays(log) -> dict:
    """A log (mapping, or a record with ``_asdict``) as a dict of NumPy arrays without None values;
    ValueError if a field of :data:`REQUIRED` is missing or the series have different lengths."""
    items = log._asdict() if hasattr(log, "_asdict") else dict(log)
    out = {k: np.asarray(v) for k, v in items.items() if v is not None}
    missing = [k for k in REQUIRED if k not in out]
    if missing:
        raise ValueError(f"the log has no {', '.join(missing)}")
    n = len(out["t"])
    if n < 1 or any(len(out[k]) != n for k in REQUIRED):
        raise ValueError("the log's t, quad_pos, euler, load_pos and ref_pos must have the same number of "
                         "samples (>= 1)")
    return out




def write_gif(path, frames, first: np.ndarray, fps: float, samples=()) -> None:
    """Write ``first`` and the arrays of the iterator ``frames`` ((h, w, 3) uint8 each) as a looping GIF at
    ``fps``, atomically: Pillow's encoder, fed one frame at a time, every frame mapped without dithering onto
    one 255-colour palette (median cut of ``first`` and the arrays ``samples``); each frame lasts
    round(1000 / fps) ms, which the format keeps in 10 ms units."""
    from PIL import Image

    palette = Image.fromarray(np.concatenate([first, *samples])).quantize(colors=255, method=Image.Quantize.MEDIANCUT)

    def indexed(frame):
        return Image.fromarray(frame).quantize(palette=palette, dither=Image.Dither.NONE)

    images = (indexed(f) for f in frames)
    atomic_write(path, lambda fh: indexed(first).save(
        fh, format="GIF", save_all=True, append_images=images, duration=int(round(1000.0 / fps)), loop=0))


def write_mp4(path, frames, first: np.ndarray, fps: float) -> None:
    """Write ``first`` and the frames of the iterator ``frames`` as an H.264 MP4 (yuv420p) at ``fps``
    through imageio-ffmpeg's ffmpeg, without resizing (``macro_block_size=1``; the sides must be even), into
    a temporary file that is then copied to ``path`` atomically."""
    import imageio_ffmpeg

    h, w = first.shape[:2]
    with tempfile.TemporaryDirectory(dir=os.path.dirname(os.path.abspath(os.fspath(path)))) as tmp:
        part = os.path.join(tmp, "animation.mp4")
        writer = imageio_ffmpeg.write_frames(part, (w, h), fps=fps, codec="libx264", macro_block_size=1,
                                             ffmpeg_log_level="error", output_params=["-threads", "2"])
        with warnings.catch_warnings():  # ffmpeg is started by fork + exec at once: JAX's threads are not copied
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
            writer.send(None)
        try:
            writer.send(np.ascontiguousarray(first))
            for f in frames:
                writer.send(np.ascontiguousarray(f))
        finally:
            writer.close()
        with open(part, "rb") as src:
            atomic_write(path, lambda fh: shutil.copyfileobj(src, fh))


def animate_runs(logs, path, *, fps: float = 20.0, size=(800, 600), labels=None, title=None, layout: str = "overlay",
                 arm_length: float = 0.25, trail_s: float = 3.0, progress: bool = False, speed: float = 1.0) -> int:
    """Animate N logged runs into ``path`` (.gif or .mp4, by its suffix); returns the number of frames.

    Args:
      logs: sequence of logs, each a mapping of arrays keyed by the fields of
        :class:`~quadload_jax.simulation.records.Log` (``dict(np.load("run.npz"))``, ``log._asdict()``, or the
        ``Log`` itself): t (n,) s, quad_pos, load_pos, ref_pos (n, 3) m world, euler (n, 3) rad ZYX are needed;
        cable_tension (n,) N, ref_vel, ref_acc, cable_model and the other fields are used when present.
      path: the file; an existing one is replaced atomically.
      fps: frames per second of the file (0 < fps <= 120).  size: (width, height) of every frame, pixels
        (16..4096 each, even for .mp4).
      labels: one per run (the legend, the grid's titles); default 'run 1', 'run 2', ...  title: above all.
      layout: 'overlay' (one 3-D view, a colour per run) or 'grid' (one 3-D view per run, the same limits).
      arm_length: the drawn arms, rotor centre to centre of gravity, m.  trail_s: the trails' length, s.
      progress: a tqdm bar over the frames.
      speed: flight seconds per second of the file (1: real time; 3: a three-times time-lapse).

    Frame k shows flight time t0 + k speed / fps: ``floor((t_end - t0) fps / speed) + 1`` frames, t0 and
    t_end the earliest first and latest last logged instants.  ValueError (one line) for a bad option or log;
    nothing is written then.
    """
    suffix, fps, size = check_options(path, fps, size, layout, speed)
    runs = [as_arrays(lg) for lg in logs]
    if not runs:
        raise ValueError("no runs to animate")
    if labels is not None and len(labels) != len(runs):
        raise ValueError(f"{len(labels)} labels for {len(runs)} runs")
    from .canvas import FlightAnimation

    anim = FlightAnimation(runs, fps=fps, size=size, labels=labels, title=title, layout=layout,
                           arm_length=float(arm_length), trail_s=float(trail_s), speed=float(speed))
    count = len(anim.times)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=count, unit="frame", desc=os.path.basename(os.fspath(path)))

    def rest():
        for k in range(1, count):
            yield anim.frame(k)
            if bar is not None:
                bar.update(1)

    first = anim.frame(0)
    if bar is not None:
        bar.update(1)
    try:
        if suffix == ".gif":  # a few frames across the flight for the palette
            write_gif(path, rest(), first, fps, [anim.frame(int(k)) for k in np.linspace(0, count - 1, 5)[1:]])
        else:
            write_mp4(path, rest(), first, fps)
    finally:
        if bar is not None:
            bar.close()
    return count


def animate_run(log, path, **options) -> int:
    """:func:`animate_runs` of one run (the same options); returns the number of frames."""
    return animate_runs([log], path, **options)
