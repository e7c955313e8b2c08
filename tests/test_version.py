"""Provenance: caches and checkpoints record the commit of the checkout that produced them."""

from __future__ import annotations

import subprocess
from pathlib import Path

from wamcore.version import code_version, code_version_string

REPO = Path(__file__).resolve().parents[1]


def test_code_version_names_this_checkouts_commit():
    info = code_version()
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:
        assert info["git_commit"] == head.stdout.strip()
        assert code_version_string(info).startswith("git:" + info["git_describe"][:7])
    assert info["package"] == "0.1.0"


def test_code_version_string_falls_back_to_the_package_version():
    assert code_version_string({"git_describe": None, "package": "0.1.0"}) == "latent-wam 0.1.0"
    assert code_version_string({"git_describe": None, "package": None}) == "unknown"
    assert code_version_string({"git_describe": "abc1234-dirty", "package": "0.1.0"}) == "git:abc1234-dirty"
