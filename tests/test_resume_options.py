"""Only what changes a cache's bytes blocks a resume (issue 26 item 4): the build record (``build_config``) holds
the options that determine the stored bytes; a resume, array task or Ray driver with other workers, device or
(without a teacher) batch size goes on and gives the same bytes, one that changes a recorded option is refused
naming it and both values."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from cache.errors import CachePlanMismatchError
from cache.verify import verify_cache
from pipeline.build import run_build
from pipeline.build_config import BuildConfig
from wamcore import faults

WAM = str(Path(sys.executable).with_name("wam-cache"))
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
FPS = 3  # frames per shard: the demo world's train split gives 12 shards


def _args(ds, out, *extra):
    w, h = ds.image_size
    return [WAM, "build", "--split", ds.train_split, "--data-root", str(ds.root), "--devkit-root", str(ds.devkit_root),
            "--out", str(out), "--frames-per-shard", str(FPS), "--source-size", f"{w}x{h}", "--quiet", *extra]


def _config(ds, out, **kw):
    return BuildConfig(out=str(out), split=ds.train_split, data_root=str(ds.root), devkit_root=str(ds.devkit_root),
                       frames_per_shard=FPS, preprocess=ds.preprocess_config(), progress=False, **kw)


def _files(store: Path) -> dict[str, bytes]:
    """Every file's bytes but the provenance records': the manifest and the build report (times, code version)
    and each shard's done marker, which records who wrote it (device, the teacher batch it ran)."""
    return {p.relative_to(store).as_posix(): p.read_bytes() for p in sorted(store.rglob("*"))
            if p.is_file() and p.name not in ("manifest.json", "build_report.json") and p.parent.name != "_done"}


@pytest.mark.slow
def test_a_teacherless_resume_with_other_batch_size_and_workers_goes_on_to_the_same_bytes(demo_dataset, tmp_path):
    clean = tmp_path / "clean.zarr"
    run_build(_config(demo_dataset, clean, teacher="none", batch_size=8, workers=0))
    out = tmp_path / "killed.zarr"
    killed = subprocess.run(_args(demo_dataset, out, "--teacher", "none", "--batch-size", "8", "--workers", "1"),
                            env={**ENV, faults.ENV_VAR: "after_rename:*/_done/shard_*.json@4"}, capture_output=True,
                            text=True, timeout=300)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    resumed = subprocess.run(_args(demo_dataset, out, "--teacher", "none", "--batch-size", "2", "--workers", "2"),
                             env=ENV, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert _files(out) == _files(clean) and len(_files(out)) > 20  # arrays, index, attributes: the same bytes
    assert verify_cache(out).ok
    # A recorded option is still compared: another chunking is another store, named with both values.
    again = subprocess.run(_args(demo_dataset, out, "--teacher", "none", "--frames-per-shard", "4"), env=ENV,
                           capture_output=True, text=True, timeout=300)
    assert again.returncode != 0
    assert "build_config.frames_per_shard (stored 3, this build 4)" in again.stderr, again.stderr


def test_a_teacher_builds_batch_size_is_part_of_its_record(demo_dataset, tmp_path):
    """With a teacher the batch size is recorded and compared: it is the teacher's GEMM shape, whose blocking
    can change the features' float rounding."""
    teacher = dict(teacher="tiny", teacher_options={"feature_dim": 8}, workers=0)
    assert _config(demo_dataset, tmp_path / "a", batch_size=4, **teacher).plan_config()["batch_size"] == 4
    assert "batch_size" not in _config(demo_dataset, tmp_path / "a", teacher="none", batch_size=4).plan_config()
    out = tmp_path / "t.zarr"
    run_build(_config(demo_dataset, out, batch_size=4, num_shards=6, shard_index=0, **teacher))  # 2 of 12 shards
    with pytest.raises(CachePlanMismatchError, match=r"build_config\.batch_size \(stored 4, this build 2\)"):
        run_build(_config(demo_dataset, out, batch_size=2, **teacher))


def test_a_teacherless_store_that_recorded_its_batch_size_still_resumes(demo_dataset, tmp_path, monkeypatch):
    """A teacher-less store created by code that still recorded ``batch_size`` (cache.plan.RETIRED_RECORD_KEYS)
    resumes with today's record: its shards are kept and the store finishes whole."""
    out = tmp_path / "old.zarr"
    old_record = BuildConfig.plan_config
    monkeypatch.setattr(BuildConfig, "plan_config", lambda self: {**old_record(self), "batch_size": self.batch_size})
    run_build(_config(demo_dataset, out, teacher="none", batch_size=8, num_shards=6, shard_index=0, workers=0))
    monkeypatch.setattr(BuildConfig, "plan_config", old_record)
    result = run_build(_config(demo_dataset, out, teacher="none", batch_size=2, workers=0))
    assert verify_cache(out).ok and not result.failed_shards
    # Not a loophole: a store whose record differs in anything else is still another build.
    other = tmp_path / "other.zarr"
    monkeypatch.setattr(BuildConfig, "plan_config", lambda self: {**old_record(self), "batch_size": 8, "x": 1})
    run_build(_config(demo_dataset, other, teacher="none", num_shards=6, shard_index=0, workers=0))
    monkeypatch.setattr(BuildConfig, "plan_config", old_record)
    with pytest.raises(CachePlanMismatchError, match=r"build_config\.x"):
        run_build(_config(demo_dataset, other, teacher="none", workers=0))
