"""Both CLIs: --help exits 0, a library error is one line on stderr with exit code 2 (no traceback)."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize("module, prog", [("pipeline.cli", "wam-cache"), ("latentwam.cli", "wam-train")])
def test_help_exits_zero(module, prog):
    for args in (["--help"], ["build", "--help"] if prog == "wam-cache" else ["run", "--help"]):
        out = subprocess.run([sys.executable, "-c", f"from {module} import main; main(prog_name='{prog}')", *args],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        assert "Usage:" in out.stdout and "error:" not in out.stderr


def test_library_error_is_one_line_and_exit_code_2(tmp_path):
    missing = tmp_path / "nope.zarr"
    out = subprocess.run([sys.executable, "-c", "from pipeline.cli import main; main(prog_name='wam-cache')",
                          "inspect", str(missing)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("wam-cache: error:") and str(missing) in lines[0]
    assert "Traceback" not in out.stderr
