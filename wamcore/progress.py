"""A small progress reporter for long commands: count, rate and ETA on stderr, with tqdm as the engine.

tqdm does the counting, the throttling (``mininterval``) and the smoothed rate (an exponential moving
average over the recent print intervals, ``smoothing``), so the ETA follows the current speed rather than
the whole-run average after a slow start. This module decides what a line says and where it goes:

* on a terminal the line is redrawn in place (tqdm's status printer);
* elsewhere (CI logs, Slurm output, files) it prints a plain full line at most every ``interval`` seconds
  and a final line, never carriage-return redraws, so the log stays readable;
* the first update always prints, whatever the clock's origin, and the final line says what was done in
  this run ("done: 40 steps in 00:20, 2.00 steps/s", or "nothing to do: 120/120 frames already done").
"""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING, Any, Callable, TextIO

from tqdm import tqdm

if TYPE_CHECKING:  # the stubs make tqdm generic in what it iterates; the class itself is not subscriptable
    _Tqdm = tqdm[Any]
else:
    _Tqdm = tqdm

# Weight of the newest print interval in tqdm's moving average of the rate; its own default. Samples are
# taken once per printed line (every ``interval`` seconds), so with 10 s in logs the ETA follows roughly
# the last half minute of work.
SMOOTHING = 0.3


def format_duration(seconds: float | None) -> str:
    if seconds is None or seconds != seconds or seconds == float("inf"):
        return "?"
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class _Sink:
    """Where tqdm writes when the lines go to a log: everything it would print there is our own line."""

    def write(self, s: str) -> int:
        return len(s)

    def flush(self) -> None:
        pass


class _Engine(_Tqdm):
    """tqdm with an injectable clock and with its display handed to the owning ``Progress``."""

    monitor_interval = 0  # no monitor thread: miniters=0 makes every update check the clock itself

    def __init__(self, owner: "Progress", clock: Callable[[], float], **kw: Any) -> None:
        self._owner = owner
        self._ready = False  # tqdm draws the empty bar while constructing; a log wants no "0/N" line
        super().__init__(**kw)
        # tqdm reads the clock through the instance attribute ``_time`` (wall-clock time.time by default,
        # which jumps when the system clock is set); start it afresh on ours.
        self._time = clock
        self.start_t = self.last_print_t = clock()
        self._ready = True

    def display(self, msg: str | None = None, pos: int | None = None) -> bool:
        if not self._ready:
            return False
        # tqdm's display returns a bool (its stubs say bool | None)
        return self._owner._show(self, lambda text: bool(super(_Engine, self).display(msg=text, pos=pos)))

    def __del__(self) -> None:
        # tqdm's __del__ closes the bar, which would print a final line whenever the garbage collector runs
        # (e.g. after an error message); a bar that was not closed just goes away silently.
        self.disable = True


class Progress:
    """``with Progress(total, "build", unit="frames") as p: p.update(n)``.

    ``initial`` is the count already done before this run (a resume): rates and the final line count only
    the work of this run. ``clock`` is any monotonic seconds counter; only differences are used.
    """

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
        smoothing: float = SMOOTHING,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.total = total
        self.desc = desc
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval = interval if interval is not None else (0.2 if self.tty else 10.0)
        self.enabled = enabled
        self.n = initial
        self.initial = initial
        self.postfix = ""
        self._shown_n: int | None = None  # count shown by the last line (None: nothing shown yet)
        self._shown_final = False  # whether that line was a final one
        self._closed = False
        self._bar: _Engine | None = None
        if enabled:
            self._bar = _Engine(
                self, clock, total=total, desc=desc, unit=unit, initial=initial, smoothing=smoothing,
                mininterval=self.interval, miniters=0, position=0, leave=True, dynamic_ncols=self.tty,
                file=self.stream if self.tty else _Sink(),
            )

    # -- what a line says ------------------------------------------------------------------------------

    @property
    def rate(self) -> float:
        """Units per second: the smoothed recent rate, else this run's average; 0.0 while unknown."""
        if self._bar is None:
            return 0.0
        d = self._bar.format_dict
        if d["rate"]:
            return float(d["rate"])
        done, elapsed = self.n - self.initial, d["elapsed"]
        return done / elapsed if done > 0 and elapsed > 0 else 0.0

    @property
    def finished(self) -> bool:
        """All of ``total`` is done; without a total, the run is done when it is closed."""
        return self.n >= self.total if self.total is not None else self._closed

    def line(self) -> str:
        text = self._final_text() if self.finished else self._running_text()
        return f"{text} {self.postfix}".rstrip()

    def _elapsed(self) -> float:
        return self._bar.format_dict["elapsed"] if self._bar is not None else 0.0

    def _running_text(self) -> str:
        rate, elapsed = self.rate, self._elapsed()
        speed = f"{rate:.2f} {self.unit}/s" if rate else f"? {self.unit}/s"
        if self.total is None:
            return f"{self.desc}: {self.n} {self.unit} {speed} elapsed {format_duration(elapsed)}"
        left = (self.total - self.n) / rate if rate else None
        pct = 100.0 * self.n / self.total if self.total else 100.0
        return (f"{self.desc}: {self.n}/{self.total} {self.unit} ({pct:5.1f}%) {speed} "
                f"elapsed {format_duration(elapsed)} ETA {format_duration(left)}")

    def _final_text(self) -> str:
        done, elapsed = self.n - self.initial, self._elapsed()
        count = f"{self.n}/{self.total} {self.unit}" if self.total is not None else f"{self.n} {self.unit}"
        if done <= 0:
            if not self.total:
                return f"{self.desc}: nothing to do ({count})"
            return f"{self.desc}: nothing to do: {count} already done"
        # The average over this run's work: the figure to compare runs by, unlike the smoothed rate.
        speed = f", {done / elapsed:.2f} {self.unit}/s" if elapsed > 0 else ""
        this_run = " this run" if self.initial else ""
        pct = " (100.0%)" if self.total else ""
        return f"{self.desc}: {count}{pct} done: {done} {self.unit}{this_run} in {format_duration(elapsed)}{speed}"

    # -- when and where a line goes --------------------------------------------------------------------

    def _show(self, bar: _Engine, redraw: Callable[[str], bool]) -> bool:
        """Called by tqdm whenever it would draw: a throttled update, or close."""
        if not self.tty and self._closed and self._shown_n == self.n and self._shown_final == self.finished:
            return False  # a log already shows this state; a terminal redraws it and ends the line
        text = self.line()
        self._shown_n, self._shown_final = self.n, self.finished
        if self.tty:
            ncols = bar.ncols or 0  # a line wider than the terminal would wrap and break the redraw
            return redraw(text[: ncols - 1] if ncols > 1 else text)
        self.stream.write(text + "\n")
        self.stream.flush()
        return True

    def update(self, n: int = 1, postfix: str | None = None) -> None:
        self.n += n
        if postfix is not None:
            self.postfix = postfix
        bar = self._bar
        if bar is None:
            return
        if self._shown_n is None:
            # The first update always prints: tqdm would wait ``interval`` from the start.
            bar.mininterval = 0.0
            try:
                bar.update(n)
            finally:
                bar.mininterval = self.interval
        else:
            bar.update(n)

    def close(self) -> None:
        if self._bar is None or self._closed:
            return
        self._closed = True
        self._bar.close()  # draws the final state (through _show) and, on a terminal, ends the line

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
