"""A progress bar for long work (simulation runs, exports) that stays readable in logs.

On a terminal the bar redraws one line in place:

    [########............]  40%  frame 36/90  t=1.20 s  particles=2048  3.1 ms/step  ETA 0:12

When the stream is not a terminal (a log file, CI, a pipe) carriage returns would pile up,
so a full line is written instead after the first unit (it shows the speed once compilation
is over), each time another tenth of the work is done, and at the end.
"""

from __future__ import annotations

import sys
import time


def format_duration(seconds: float) -> str:
    """`h:mm:ss` or `m:ss`; "?" when unknown."""
    if seconds != seconds or seconds < 0 or seconds == float("inf"):
        return "?"
    seconds = round(seconds)
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class Progress:
    """Progress of `total` units of work, starting at `start` done.

    Args:
      total: units of work (frames) in all; start: units already done (a resumed run).
      label: name of a unit in the line ("frame").
      stream: where to write (default stderr); tty: override the terminal detection.
      width: characters of the bar.

    The ETA is the mean wall time per unit so far times the units left; the first unit of a
    session (which includes compilation) is left out of the mean once a second one is done.
    """

    def __init__(
        self, total: int, *, start: int = 0, label: str = "frame", stream=None, tty=None, width=20
    ):
        self.total = max(1, int(total))
        self.start = int(start)
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        isatty = getattr(self.stream, "isatty", lambda: False)
        self.tty = bool(isatty()) if tty is None else bool(tty)
        self.width = width
        self._started = time.perf_counter()
        self._first_done_at = None
        self._last_tenth = (10 * self.start) // self.total
        self._open_line = False
        self.last_line = ""

    def eta(self, done: int) -> float:
        """Seconds left at `done` units, from the mean time per unit so far."""
        now = time.perf_counter()
        units = done - self.start
        if units <= 0:
            return float("nan")
        if self._first_done_at is not None and units > 1:
            per_unit = (now - self._first_done_at) / (units - 1)
        else:
            per_unit = (now - self._started) / units
        return per_unit * (self.total - done)

    def line(self, done: int, text: str = "") -> str:
        fraction = min(1.0, done / self.total)
        filled = round(fraction * self.width)
        bar = "#" * filled + "." * (self.width - filled)
        eta = format_duration(self.eta(done)) if done < self.total else "0:00"
        parts = [f"[{bar}] {100 * fraction:3.0f}%  {self.label} {done}/{self.total}"]
        if text:
            parts.append(text)
        parts.append(f"ETA {eta}")
        return "  ".join(parts)

    def update(self, done: int, text: str = "") -> None:
        """Report `done` units finished, with `text` (e.g. "t=0.40 s  3.1 ms/step")."""
        if self._first_done_at is None and done > self.start:
            self._first_done_at = time.perf_counter()
        self.last_line = self.line(done, text)
        if self.tty:
            self.stream.write("\r" + self.last_line + "  ")
            self._open_line = True
        else:
            tenth = (10 * done) // self.total
            first = done == self.start + 1
            if tenth <= self._last_tenth and done < self.total and not first:
                return
            self._last_tenth = tenth
            self.stream.write(self.last_line + "\n")
        self.stream.flush()

    def message(self, text: str) -> None:
        """Print a line of its own without garbling the bar."""
        self.close()
        self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line (on a terminal)."""
        if self._open_line:
            self.stream.write("\n")
            self.stream.flush()
            self._open_line = False
