"""A one-line progress bar on stderr (tqdm is not a dependency): step, loss, speed, time left."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """Redraws in place on a terminal (at most every ``min_interval`` s); elsewhere writes a line
    only when ``update(..., force=True)`` is called, so logs stay short."""

    def __init__(self, total: int, start: int = 0, stream: TextIO | None = None, enabled: bool = True, min_interval: float = 0.2):
        self.total, self.start = total, start
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.min_interval = min_interval
        self.t0 = time.perf_counter()
        self._last = 0.0

    def rate(self, step: int) -> float:
        """Steps per second since the bar started."""
        elapsed = time.perf_counter() - self.t0
        return (step - self.start) / elapsed if elapsed > 0 else 0.0

    def update(self, step: int, loss: float, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.tty and not force and now - self._last < self.min_interval and step < self.total:
            return
        if not self.tty and not force:
            return
        self._last = now
        rate = self.rate(step)
        left = (self.total - step) / rate if rate > 0 else float("nan")
        width = 24
        filled = int(width * step / max(self.total, 1))
        bar = "#" * filled + "-" * (width - filled)
        text = f"[{bar}] step {step}/{self.total}  loss {loss:.4f}  {rate:.2f} step/s  left {_hms(left)}"
        self.stream.write(("\r" + text + "\x1b[K") if self.tty else text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _hms(seconds: float) -> str:
    if seconds != seconds or seconds == float("inf"):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"
