"""The sweep's progress bar (tqdm) on stderr: members done, members/s, ETA.

On a terminal the bar is redrawn in place.  In a file (a log of a batch job) it is one line per redraw, at
most one every ``min_interval`` seconds, plus the last one.  The rate counts only the time spent running
chunks: the time between a controller's last chunk and the next controller's first (its compile) is left
out.
"""

from __future__ import annotations

import sys
import time

from tqdm import tqdm

BAR_FORMAT = "{desc:<11s} [{bar:24}] {n}/{total} members ({percentage:5.1f} %)  {rate_fmt}  ETA {remaining}"


class _Lines:
    """A text file as tqdm's output: each redraw (``\\r`` + text) becomes a line of its own."""

    def __init__(self, fh):
        self.fh = fh

    def write(self, s):
        for part in str(s).split("\r"):
            part = part.rstrip()
            if part:
                self.fh.write(part + "\n")

    def flush(self):
        self.fh.flush()


class Progress:
    """Progress over ``total`` members, ``done`` of them finished before (a resumed sweep).

    Args:
      file: where to draw (default stderr).  enabled: False draws nothing.
      min_interval: seconds between two lines when ``file`` is not a terminal.
    """

    def __init__(self, total: int, done: int = 0, file=None, *, enabled: bool = True, min_interval: float = 5.0):
        self.total, self.done = int(total), int(done)
        self.file = file or sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.file, "isatty", lambda: False)())
        self.min_interval = min_interval
        self._bar = None
        self._last = None

    def start(self, label: str = "") -> None:
        """Set the label (the controller) and restart the rate clock after the pause (its compile)."""
        if not self.enabled:
            return
        now = time.time()
        if self._bar is None:
            self._bar = tqdm(total=self.total, initial=self.done, desc=f"sweep {label}", unit=" members",
                             file=self.file if self.tty else _Lines(self.file), bar_format=BAR_FORMAT,
                             mininterval=0.1 if self.tty else self.min_interval, miniters=1, smoothing=0,
                             ascii=None if self.tty else " #", dynamic_ncols=self.tty, leave=self.tty)
        else:
            self._bar.set_description_str(f"sweep {label}", refresh=False)
            self._bar.start_t += now - self._last  # tqdm's elapsed time: leave the pause out
        self._last = now

    def update(self, n: int) -> None:
        """``n`` more members done."""
        self.done += n
        if not self.enabled:
            return
        if self._bar is None:
            self.start()
        self._bar.update(n)
        self._last = time.time()
        if self.done >= self.total and self._bar.last_print_n < self._bar.n:
            self._bar.refresh()  # the last line, whatever the interval

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
