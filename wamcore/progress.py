"""A small progress reporter for long commands: count, rate and ETA on stderr.

On a terminal it redraws one line; elsewhere (CI logs, files) it prints a line at most every
``interval`` seconds and once at the end, so logs stay short but a user always sees the rate and ETA.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


def format_duration(seconds: float) -> str:
    if seconds != seconds or seconds == float("inf"):
        return "?"
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """``with Progress(total, "build", unit="frames") as p: p.update(n)``."""

    def __init__(
        self,
        total: int | None,
        desc: str,
        *,
        unit: str = "it",
        stream: TextIO | None = None,
        interval: float | None = None,
        enabled: bool = True,
        initial: int = 0,
    ):
        self.total = total
        self.desc = desc
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval = interval if interval is not None else (0.2 if self.tty else 10.0)
        self.enabled = enabled
        self.n = initial
        self._start_n = initial
        self._t0 = time.perf_counter()
        self._last = 0.0
        self._emitted_n: int | None = None  # count shown by the last line, so close() does not repeat it
        self.postfix = ""

    @property
    def rate(self) -> float:
        dt = time.perf_counter() - self._t0
        return (self.n - self._start_n) / dt if dt > 0 else 0.0

    def line(self) -> str:
        rate = self.rate
        elapsed = time.perf_counter() - self._t0
        if self.total:
            left = (self.total - self.n) / rate if rate > 0 else float("inf")
            pct = 100.0 * self.n / self.total
            text = (
                f"{self.desc}: {self.n}/{self.total} {self.unit} ({pct:5.1f}%) "
                f"{rate:.2f} {self.unit}/s elapsed {format_duration(elapsed)} ETA {format_duration(left)}"
            )
        else:
            text = f"{self.desc}: {self.n} {self.unit} {rate:.2f} {self.unit}/s elapsed {format_duration(elapsed)}"
        return f"{text} {self.postfix}".rstrip()

    def update(self, n: int = 1, postfix: str | None = None) -> None:
        self.n += n
        if postfix is not None:
            self.postfix = postfix
        now = time.perf_counter()
        if self.enabled and now - self._last >= self.interval:
            self._last = now
            self._emit(final=False)

    def _emit(self, final: bool) -> None:
        self._emitted_n = self.n
        if self.tty:
            self.stream.write("\r\x1b[2K" + self.line() + ("\n" if final else ""))
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def close(self) -> None:
        if not self.enabled:
            return
        if self.tty:
            self._emit(final=True)  # redraw the final state and end the line
        elif self._emitted_n != self.n:
            self._emit(final=True)

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
