"""The progress reporter shows count, rate and ETA, and a log gets each state once."""

from __future__ import annotations

import io

from wamcore.progress import Progress, format_duration


def test_log_lines_show_rate_and_eta_and_final_state_once():
    out = io.StringIO()
    with Progress(10, "build", unit="frames", stream=out, interval=0.0) as p:
        for _ in range(10):
            p.update(1)
    lines = out.getvalue().splitlines()
    assert len(lines) == 10  # one per update, and close() does not repeat the last one
    assert lines[-1].startswith("build: 10/10 frames (100.0%)")
    assert "frames/s" in lines[0] and "ETA" in lines[0]


def test_close_prints_the_final_state_when_updates_were_throttled():
    out = io.StringIO()
    p = Progress(None, "scan", unit="logs", stream=out, interval=3600.0)
    p.update(1)  # first update always prints (nothing printed for an hour before it)
    p.update(4)
    p.close()
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("scan: 1 logs") and lines[-1].startswith("scan: 5 logs") and len(lines) == 2


def test_format_duration():
    assert format_duration(59) == "00:59"
    assert format_duration(3725) == "1:02:05"
    assert format_duration(float("inf")) == "?"
