"""The progress reporter shows count, rate and a smoothed ETA; a log gets plain lines, each state once.

Every timing test drives the reporter with its own clock (``clock=``), so nothing depends on the machine's
uptime, the clock's origin or how fast the test runs.
"""

from __future__ import annotations

import io
import re

import pytest

from wamcore.progress import Progress, format_duration


class FakeClock:
    """A monotonic clock that starts at ``t`` seconds and moves only when told."""

    def __init__(self, t: float = 0.0):
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


class TTY(io.StringIO):
    def isatty(self) -> bool:
        return True


def eta_seconds(line: str) -> float:
    m = re.search(r"ETA (?:(\d+):)?(\d\d):(\d\d)", line)
    assert m, line
    h, mi, s = (int(g) if g else 0 for g in m.groups())
    return 3600 * h + 60 * mi + s


def test_log_lines_show_rate_and_eta_and_final_state_once():
    out, clock = io.StringIO(), FakeClock()
    with Progress(10, "build", unit="frames", stream=out, interval=0.0, clock=clock) as p:
        for _ in range(10):
            clock.advance(0.5)
            p.update(1)
    lines = out.getvalue().splitlines()
    assert len(lines) == 10  # one per update, and close() does not repeat the last one
    assert lines[0].startswith("build: 1/10 frames ( 10.0%) 2.00 frames/s") and "ETA 00:04" in lines[0]
    assert lines[-1] == "build: 10/10 frames (100.0%) done: 10 frames in 00:05, 2.00 frames/s"


@pytest.mark.parametrize("origin", [0.0, 1e-6, 5.0, 1e9])
def test_first_update_prints_whatever_the_clock_origin(origin):
    # A monotonic clock's origin is arbitrary (near zero on a freshly booted machine): the first update must
    # print even when the clock reads less than ``interval``.
    out, clock = io.StringIO(), FakeClock(origin)
    p = Progress(None, "scan", unit="logs", stream=out, interval=3600.0, clock=clock)
    assert out.getvalue() == ""  # nothing before the first update
    clock.advance(1.0)
    p.update(1)
    assert out.getvalue().splitlines() == ["scan: 1 logs 1.00 logs/s elapsed 00:01"]


def test_close_prints_the_final_state_when_updates_were_throttled():
    out, clock = io.StringIO(), FakeClock()
    p = Progress(None, "scan", unit="logs", stream=out, interval=3600.0, clock=clock)
    p.update(1)  # first update always prints (nothing printed for an hour before it)
    clock.advance(2.0)
    p.update(4)  # throttled
    p.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith("scan: 1 logs")
    assert lines[1] == "scan: 5 logs done: 5 logs in 00:02, 2.50 logs/s"


def test_unknown_total_ends_with_a_done_line():
    out, clock = io.StringIO(), FakeClock()
    with Progress(None, "scan", unit="logs", stream=out, clock=clock) as p:
        clock.advance(2.0)
        p.update(3)
    assert out.getvalue().splitlines() == ["scan: 3 logs 1.50 logs/s elapsed 00:02",
                                           "scan: 3 logs done: 3 logs in 00:02, 1.50 logs/s"]


def test_log_gets_one_plain_line_per_interval_and_a_final_line():
    out, clock = io.StringIO(), FakeClock(123.0)
    with Progress(100, "build", unit="frames", stream=out, interval=10.0, clock=clock) as p:
        for _ in range(100):  # 1 frame/s for 100 s
            clock.advance(1.0)
            p.update(1, postfix="shard 1/1")
    text = out.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    # the first update, then one line every 10 s (at 11, 21, ..., 91 frames), then 100/100 at close
    assert [int(re.match(r"build: (\d+)/100", s).group(1)) for s in lines] == [1, *range(11, 100, 10), 100]
    assert all(s.endswith("shard 1/1") for s in lines)
    assert lines[-1] == "build: 100/100 frames (100.0%) done: 100 frames in 01:40, 1.00 frames/s shard 1/1"


def test_eta_follows_the_recent_rate_after_a_slow_start():
    # 60 s at 1 frame/s, then 10 frames/s: the ETA must reflect the recent rate, not the whole-run average.
    out, clock = io.StringIO(), FakeClock()
    total = 2000
    p = Progress(total, "build", unit="frames", stream=out, interval=10.0, clock=clock)
    for _ in range(60):
        clock.advance(1.0)
        p.update(1)
    for _ in range(120):
        clock.advance(1.0)
        p.update(10)
    last = out.getvalue().splitlines()[-1]
    assert last.startswith("build: 1170/2000 frames")  # lines every 10 s: the last at t = 171 s
    true_eta = (total - 1170) / 10  # 83 s at the current rate
    average_eta = (total - 1170) / (1170 / 171)  # 121 s at the whole-run average: what the old reporter said
    # The eleven 10-s samples at the fast rate weigh all but 0.7**11 = 2% of the smoothed rate: within 5%.
    assert abs(eta_seconds(last) - true_eta) <= 0.05 * true_eta, last
    assert abs(eta_seconds(last) - average_eta) > 0.2 * average_eta
    p.close()


def test_empty_run_and_finished_resume_say_nothing_to_do():
    out = io.StringIO()
    with Progress(120, "build", unit="frames", stream=out, initial=120, clock=FakeClock()):
        pass
    with Progress(0, "build", unit="frames", stream=out, clock=FakeClock()):
        pass
    assert out.getvalue().splitlines() == ["build: nothing to do: 120/120 frames already done",
                                           "build: nothing to do (0/0 frames)"]
    assert "ETA" not in out.getvalue() and "0.00" not in out.getvalue()


def test_resumed_run_counts_only_this_runs_work():
    out, clock = io.StringIO(), FakeClock()
    with Progress(100, "train", unit="steps", stream=out, initial=60, interval=0.0, clock=clock) as p:
        clock.advance(4.0)
        p.update(20)
        assert out.getvalue().splitlines()[-1].startswith("train: 80/100 steps ( 80.0%) 5.00 steps/s")
        assert "ETA 00:04" in out.getvalue()
        clock.advance(4.0)
        p.update(20)
    assert out.getvalue().splitlines()[-1] == ("train: 100/100 steps (100.0%) done: 40 steps this run in 00:08, "
                                               "5.00 steps/s")


def test_interrupted_run_keeps_its_last_state_and_eta():
    out, clock = io.StringIO(), FakeClock()
    with pytest.raises(KeyboardInterrupt):
        with Progress(10, "eval", unit="samples", stream=out, interval=60.0, clock=clock) as p:
            clock.advance(1.0)
            p.update(2)
            clock.advance(1.0)
            p.update(2)
            raise KeyboardInterrupt
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and lines[-1].startswith("eval: 4/10 samples ( 40.0%)") and "ETA 00:03" in lines[-1]


def test_terminal_redraws_one_line():
    out, clock = TTY(), FakeClock()
    with Progress(3, "eval", unit="samples", stream=out, clock=clock) as p:
        for _ in range(3):
            clock.advance(1.0)
            p.update(1)
    text = out.getvalue()
    assert text.count("\n") == 1 and text.endswith("\n")  # one line, ended when the bar closes
    assert text.count("\r") >= 3  # each state redrawn over the previous one
    assert text.rstrip().split("\r")[-1].rstrip() == ("eval: 3/3 samples (100.0%) done: 3 samples in 00:03, "
                                                      "1.00 samples/s")


def test_disabled_reporter_counts_silently():
    out = io.StringIO()
    with Progress(5, "build", stream=out, enabled=False) as p:
        p.update(5)
    assert out.getvalue() == "" and p.n == 5


def test_format_duration():
    assert format_duration(59) == "00:59"
    assert format_duration(3725) == "1:02:05"
    assert format_duration(float("inf")) == "?"
    assert format_duration(None) == "?"
