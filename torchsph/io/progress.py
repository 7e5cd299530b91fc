"""The one progress bar of the package (runs and dataset generation)."""

from __future__ import annotations

import sys
import time


class Progress:
    """A one-line progress bar on stderr (a line per 10 % when stderr is not a terminal).

    ``update(done, extra)`` with ``done`` out of ``total`` (seconds simulated, trajectories...);
    ``label`` prefixes the line and ``unit`` follows the numbers.
    """

    def __init__(self, total: float, stream=None, enabled: bool = True, *, label: str = "", unit: str = "s",
                 start: float = None):
        self.total, self.stream, self.enabled = total, stream or sys.stderr, enabled
        self.first = 0.0 if start is None else start  # where this process's share of the work starts
        self.label, self.unit = label, unit
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.start = time.perf_counter()
        self.last_print = -1.0
        self.last_decile = -1

    def update(self, done: float, extra: str = "", final: bool = False):
        if not self.enabled:
            return
        now = time.perf_counter()
        frac = min(1.0, done / self.total) if self.total > 0 else 1.0
        elapsed = now - self.start
        # the rate since this process started (a resumed run did the part before elsewhere)
        rate = (done - self.first) / elapsed if elapsed > 0 else 0.0
        eta = f"{(self.total - done) / rate:.0f}s" if rate > 0 else "?"
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        line = (f"{self.label}[{bar}] {100 * frac:5.1f}% {done:.4g}/{self.total:.4g} {self.unit} {extra} "
                f"elapsed {elapsed:.0f}s eta {eta}")
        if self.tty:
            if final or now - self.last_print > 0.2:
                self.stream.write("\r" + line + ("\n" if final else ""))
                self.stream.flush()
                self.last_print = now
        else:
            decile = int(10 * frac)
            if final or decile > self.last_decile:
                self.stream.write(line + "\n")
                self.stream.flush()
                self.last_decile = decile
