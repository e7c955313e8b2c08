"""scripts/setup_env.sh: its stamps record the torch request and the extras, and `--check` tells from them
whether a run would (re)install, without installing anything. The stamps used here are the ones a real
install wrote: those of the venv this suite runs in (scripts/test.sh sets it up with the test extras)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from packaging.requirements import Requirement

REPO = Path(__file__).resolve().parents[1]
SUITE_VENV = Path(sys.prefix)
STAMPS = (".wam-torch", ".wam-installed-test")


def _check(venv: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k not in ("WAM_TORCH_SPEC", "WAM_TORCH_INDEX")}
    return subprocess.run(["bash", str(REPO / "scripts/setup_env.sh"), "--check", *args],
                          env={**base, "WAM_VENV": str(venv), **env}, capture_output=True, text=True, timeout=60)


def _recorded(stamp: Path) -> dict[str, str]:
    return dict(line.split("=", 1) for line in stamp.read_text().splitlines())


def _scripted_suite_venv() -> bool:
    return all((SUITE_VENV / name).is_file() for name in STAMPS)


@pytest.fixture
def venv(tmp_path) -> Path:
    """A real, empty venv holding the stamps of a real install: copies of the suite venv's when the suite runs
    in scripts/test.sh's venv, else the stamps a default install writes (the format the script documents)."""
    v = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(v)], check=True, timeout=120)
    if _scripted_suite_venv():
        for name in STAMPS:
            shutil.copy(SUITE_VENV / name, v / name)
    else:
        torch_rec = "torch_spec=torch==2.13.0\ntorch_index=\n"
        (v / ".wam-torch").write_text(torch_rec)
        (v / ".wam-installed-test").write_text(torch_rec + "extras=test\n")
    return v


@pytest.mark.skipif(not _scripted_suite_venv(), reason="the suite runs outside scripts/setup_env.sh's venv "
                    "(e.g. pip install -e '.[test]' into an own environment): there is no install record to check")
def test_the_suites_own_install_recorded_its_torch_and_extras():
    torch_rec = _recorded(SUITE_VENV / ".wam-torch")
    stamp = _recorded(SUITE_VENV / ".wam-installed-test")
    assert stamp == {**torch_rec, "extras": "test"}
    # The recorded request is what is installed: e.g. torch==2.13.0 is met by 2.13.0+cpu.
    req = Requirement(torch_rec["torch_spec"])
    assert req.name == "torch" and req.specifier.contains(torch.__version__, prereleases=True)
    res = _check(SUITE_VENV, "test")
    assert res.returncode == 0 and res.stdout.startswith("up-to-date:"), res.stdout + res.stderr
    assert torch_rec["torch_spec"] in res.stdout


def test_check_is_up_to_date_for_the_recorded_request_and_stale_for_another(venv):
    spec = _recorded(venv / ".wam-torch")["torch_spec"]
    assert _check(venv, "test").returncode == 0  # unset: the venv keeps the torch it has
    same = _check(venv, "test", WAM_TORCH_SPEC=spec)
    assert same.returncode == 0 and same.stdout.startswith("up-to-date:"), same.stdout
    other = _check(venv, "test", WAM_TORCH_SPEC="torch")
    assert other.returncode == 1
    assert other.stdout.strip() == f"stale: torch installed as '{spec}', asked for 'torch'"
    index = _check(venv, "test", WAM_TORCH_SPEC=spec, WAM_TORCH_INDEX="https://download.pytorch.org/whl/cu126")
    assert index.returncode == 1 and "from https://download.pytorch.org/whl/cu126" in index.stdout


def test_check_is_stale_when_pyproject_is_newer_or_the_extras_differ(venv):
    stamp = venv / ".wam-installed-test"
    old = (REPO / "pyproject.toml").stat().st_mtime - 3600
    os.utime(stamp, (old, old))
    res = _check(venv, "test")
    assert res.returncode == 1 and "pyproject.toml is newer" in res.stdout
    res = _check(venv)  # no extras: its own stamp, which no install wrote here
    assert res.returncode == 1 and "project not installed yet" in res.stdout and ".wam-installed missing" in res.stdout
    (venv / ".wam-installed").write_text(stamp.read_text())  # the test extras' record under the plain name
    res = _check(venv)
    assert res.returncode == 1 and "records another install" in res.stdout


def test_check_installs_nothing(tmp_path, venv):
    missing = tmp_path / "no_venv"
    res = _check(missing, "test")
    assert res.returncode == 1 and res.stdout.strip() == f"stale: no virtual environment at {missing}"
    assert not missing.exists()
    (venv / ".wam-torch").unlink()
    before = sorted(p.name for p in venv.iterdir())
    res = _check(venv, "test", WAM_TORCH_SPEC="torch")
    assert res.returncode == 1 and "not installed by this script yet" in res.stdout
    assert sorted(p.name for p in venv.iterdir()) == before
