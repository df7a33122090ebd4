"""A one-line progress report for long renders: rewritten in place on a terminal, silent
in logs.

The line goes to ``stream`` (stderr by default) only when that stream is a TTY, so
redirected output (``2> log``, CI, pipes) holds no carriage-return clutter; the caller's
own summary lines are the record. Progress is counted in units of work (render passes)
reported after each one: Mitsuba's ``mi.render`` gives no progress within a call.
"""

from __future__ import annotations

import sys
import time


def duration(seconds: float) -> str:
    """``4.2 s`` below a minute, else ``m:ss`` or ``h:mm:ss``."""
    if seconds < 60:
        return f"{seconds:.1f} s"
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """Progress over ``total`` units of work, e.g. ``total`` render passes.

    Call :meth:`start` before each unit with what it is (``"pass 2/4"``) and
    :meth:`clear` before printing anything else to the same terminal. The ETA is the
    remaining units times the mean time of the finished ones, leaving out the first
    once a second has finished: the first includes JIT compilation.
    """

    def __init__(self, total: int, prefix: str = "", stream=None):
        self.total = total
        self.prefix = prefix
        self.stream = sys.stderr if stream is None else stream
        isatty = getattr(self.stream, "isatty", None)
        self.enabled = bool(isatty and isatty())
        self.done = 0
        self._t0 = time.perf_counter()
        self._t_first = None         # end of the first unit
        self._width = 0              # length of the line on screen, to blank it

    def eta(self) -> float | None:
        """Seconds left, or None before the first unit has finished."""
        now = time.perf_counter()
        if self.done == 0:
            return None
        if self.done == 1:
            per_unit = self._t_first - self._t0
        else:
            per_unit = (now - self._t_first) / (self.done - 1)
        return per_unit * (self.total - self.done)

    def start(self, what: str):
        """Show that the unit ``what`` (one of ``total``) is running."""
        if not self.enabled:
            return
        eta = self.eta()
        line = (f"{self.prefix}{what}  elapsed {duration(time.perf_counter() - self._t0)}"
                f"  ETA {'?' if eta is None else duration(eta)}")
        # Pad with blanks over the end of a longer previous line
        self.stream.write("\r" + line.ljust(self._width))
        self.stream.flush()
        self._width = len(line)

    def finish(self):
        """Count one unit as done."""
        self.done += 1
        if self.done == 1:
            self._t_first = time.perf_counter()

    def clear(self):
        """Blank the line (the cursor back at its start) before other output."""
        if self.enabled and self._width:
            self.stream.write("\r" + " " * self._width + "\r")
            self.stream.flush()
            self._width = 0
