"""`wam-cache build --teacher-option KEY=VALUE` is parsed against the chosen teacher's constructor: an unknown
key or a value of the wrong type or out of the teacher's stated range is one error line naming the option,
what it expects and the value given, before any log is read; good values reach the cache as typed values.

The CLI runs for real: once as a process (the error boundary, exit code), the rest through click's runner.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import zarr
from click.testing import CliRunner

from pipeline.cli import main

REPO = Path(__file__).resolve().parents[1]


def _build_args(ds, out: Path, teacher: str, *options: str) -> list[str]:
    w, h = ds.image_size
    opts = [a for o in options for a in ("--teacher-option", o)]
    return ["build", "--split", ds.train_split, "--data-root", str(ds.root), "--devkit-root", str(ds.devkit_root),
            "--out", str(out), "--teacher", teacher, *opts, "--frames-per-shard", "8", "--workers", "0",
            "--source-size", f"{w}x{h}", "--device", "cpu"]


def _one_error_line(result) -> str:
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("wam-cache: error: "), result.stderr
    return lines[0]


@pytest.mark.slow
def test_a_non_integer_feature_dim_is_one_line_from_the_real_process(demo_dataset, tmp_path):
    out = tmp_path / "c.zarr"
    proc = subprocess.run([sys.executable, "-c", "from pipeline.cli import main; main(prog_name='wam-cache')",
                           *_build_args(demo_dataset, out, "tiny", "feature_dim=abc")],
                          capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "wam-cache: error: teacher 'tiny' option feature_dim: expected an integer >= 1, got 'abc'"]
    assert not out.exists()  # refused before the store was created


@pytest.mark.parametrize("teacher, option, message", [
    ("tiny", "feature_dim=1e1", "teacher 'tiny' option feature_dim: expected an integer >= 1, got '1e1'"),
    ("tiny", "feature_dim=0", "teacher 'tiny' option feature_dim: expected an integer >= 1, got '0'"),
    ("tiny", "depth=2.5", "teacher 'tiny' option depth: expected an integer >= 1, got '2.5'"),
    ("tiny", "dino_depth=-1", "teacher 'tiny' option dino_depth: expected an integer >= 0, got '-1'"),
    ("tiny", "seed=x", "teacher 'tiny' option seed: expected an integer, got 'x'"),
    ("tiny", "cond_flags=1,2,1",
     "teacher 'tiny' option cond_flags: expected a list (e.g. 1,0,1) of values each an integer in [0, 1], "
     "got '1,2,1'"),
    ("tiny", "max_frames_per_call=many",
     "teacher 'tiny' option max_frames_per_call: expected an integer >= 1 or none, got 'many'"),
    ("tiny", "feature_dims=64", "teacher 'tiny' has no option 'feature_dims'; its options: cond_flags, depth, "
     "dino_depth, embed_dim, feature_dim, max_frames_per_call, num_heads, patch_size, seed"),
    ("tiny", "device=cuda", "teacher 'tiny': device is not a teacher option; use --device"),
    ("tiny", "embed_dim=33", "teacher 'tiny': head dim 33 must be divisible by 4 for 2-D RoPE"),
    ("worldmirror", "compute_sha256=maybe",
     "teacher 'worldmirror' option compute_sha256: expected true or false, got 'maybe'"),
    ("worldmirror", "cond_flags=[1,0]", "teacher 'worldmirror': cond_flags must be three 0/1 values"),
    ("worldmirror", "feature_dim=64", "teacher 'worldmirror' has no option 'feature_dim'; its options: "
     "compute_sha256, cond_flags, max_frames_per_call"),
    ("vggt", "max_frames_per_call=0",
     "teacher 'vggt' option max_frames_per_call: expected an integer >= 1 or none, got '0'"),
    ("vggt", "compute_sha256=1", "teacher 'vggt' option compute_sha256: expected true or false, got '1'"),
])
def test_bad_teacher_options_name_the_option_the_type_and_the_value(demo_dataset, tmp_path, teacher, option,
                                                                    message):
    out = tmp_path / "c.zarr"
    result = CliRunner().invoke(main, _build_args(demo_dataset, out, teacher, option), prog_name="wam-cache")
    line = _one_error_line(result)
    assert line.removeprefix("wam-cache: error: ").startswith(message), line
    assert not out.exists()


@pytest.mark.slow
def test_good_teacher_options_reach_the_cache_typed(demo_dataset, tmp_path):
    out = tmp_path / "c.zarr"
    result = CliRunner().invoke(main, _build_args(demo_dataset, out, "tiny", "feature_dim=16", "seed=3",
                                                  "cond_flags=1,0,0", "max_frames_per_call=none"),
                                prog_name="wam-cache")
    assert result.exit_code == 0, result.stderr
    attrs = zarr.open_group(str(out), mode="r").attrs
    assert attrs["build_config"]["teacher_options"] == {
        "cond_flags": [1, 0, 0], "feature_dim": 16, "max_frames_per_call": None, "seed": 3}
    assert attrs["teacher"]["config"]["seed"] == 3 and attrs["teacher"]["config"]["cond_flags"] == [1, 0, 0]
    assert json.loads((out / "manifest.json").read_text())["num_frames"] > 0
