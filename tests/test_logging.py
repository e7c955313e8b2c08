"""Logging (wamcore.logs): library modules log, the CLIs print the records in their voice on stderr, info only
from rank 0 and warnings from every rank; --quiet leaves warnings only, wherever it stands on the command line;
used as a library, the records reach the root logger (an application's own logging, pytest's caplog)."""

from __future__ import annotations

import logging

import pytest
from click.testing import CliRunner

from pipeline.cli import main as cache_cli
from wamcore.logs import reset_logging, setup_logging


def _build(demo_dataset, out, before: tuple[str, ...] = (), after: tuple[str, ...] = ()):
    """`wam-cache [before] build ... [after]` of the demo test split without a teacher (seconds)."""
    w, h = demo_dataset.image_size
    args = [*before, "build", "--split", demo_dataset.test_split, "--data-root", demo_dataset.root,
            "--devkit-root", demo_dataset.devkit_root, "--out", out, "--teacher", "none", "--workers", "0",
            "--source-size", f"{w}x{h}", "--device", "cpu", *after]
    return CliRunner().invoke(cache_cli, list(map(str, args)), prog_name="wam-cache")


@pytest.mark.slow
def test_the_build_logs_info_lines_in_the_cli_voice_and_quiet_leaves_them_out(demo_dataset, tmp_path):
    loud = _build(demo_dataset, tmp_path / "a.zarr")
    assert loud.exit_code == 0, loud.output
    lines = loud.stderr.splitlines()
    assert any(line.startswith("wam-cache: plan: ") for line in lines), lines
    assert any(line.startswith("wam-cache: store ") and " created: " in line for line in lines), lines
    # --quiet before the sub-command (a group option) or after it (every sub-command takes it): no info lines.
    for i, (before, after) in enumerate(((("--quiet",), ()), ((), ("--quiet",)), ((), ("-q",)))):
        quiet = _build(demo_dataset, tmp_path / f"quiet{i}.zarr", before, after)
        assert quiet.exit_code == 0, quiet.output
        assert not [line for line in quiet.stderr.splitlines() if line.startswith("wam-cache: ")], quiet.stderr


def _records(capsys, rank: int, monkeypatch) -> list[str]:
    reset_logging()
    monkeypatch.setenv("RANK", str(rank))
    setup_logging("wam-train")
    log = logging.getLogger("latentwam.some_module")
    log.info("an info line")
    log.warning("a warning")
    log.debug("a debug line")
    return capsys.readouterr().err.splitlines()


def test_info_from_rank_0_only_warnings_from_every_rank(capsys, monkeypatch):
    assert _records(capsys, 0, monkeypatch) == ["wam-train: an info line", "wam-train: warning: a warning"]
    assert _records(capsys, 3, monkeypatch) == ["wam-train: warning: a warning"]
    setup_logging("wam-train", "verbose")
    logging.getLogger("cache.x").debug("a debug line")
    assert capsys.readouterr().err.splitlines() == []  # rank 3: no debug either
    monkeypatch.setenv("RANK", "0")
    reset_logging()
    setup_logging("wam-train", "verbose")
    logging.getLogger("cache.x").debug("a debug line")
    assert capsys.readouterr().err.splitlines() == ["wam-train: a debug line"]
    with pytest.raises(ValueError, match="verbosity 'loud'"):
        setup_logging("wam-train", "loud")


def test_without_a_cli_the_records_reach_the_root_logger(caplog):
    with caplog.at_level(logging.INFO):
        logging.getLogger("pipeline.build").info("planned")
    assert [(r.name, r.getMessage()) for r in caplog.records] == [("pipeline.build", "planned")]
