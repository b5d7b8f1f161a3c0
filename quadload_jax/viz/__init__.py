"""Pictures of flights: the geometry of a logged run at chosen instants (:mod:`.scene`, NumPy only) and
headless animations of one or several runs to GIF or MP4 (:mod:`.animate`, matplotlib and imageio, imported
when an animation is made).  docs/animations.md."""

from .animate import animate_run, animate_runs

__all__ = ["animate_run", "animate_runs"]
