"""``wam-cache build --executor ray`` on a real local Ray instance (2 CPUs) and a real S3 server (moto).

Ray tasks building straight into ``s3://`` produce the same shard bytes as the local executor writing a
directory; a shard whose storage write keeps failing is retried, then reported (summary, build report,
``_failed/`` record, exit status 1) while every other shard completes, and a re-run after the fix finishes
the cache bit-identically.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

ray = pytest.importorskip("ray", reason="the Ray executor needs the ray extra (pip install -e '.[test]')")

from cache import schema
from cache.errors import CacheIncompleteError
from cache.location import CacheLocation
from cache.reader import CacheReader
from cache.summary import describe
from cache.verify import verify_cache
from cache.shard_writer import CacheWriter
from pipeline.build import run_build
from pipeline.build_config import BuildConfig
from pipeline.cli import main


FPS = 3  # frames per shard: the 36 frames of the train logs -> 12 shards


def build_args(ds, out, *extra):
    w, h = ds.image_size
    return ["build", "--split", ds.train_split, "--data-root", str(ds.root), "--devkit-root", str(ds.devkit_root),
            "--out", str(out), "--teacher", "tiny", "--teacher-option", "feature_dim=32", "--frames-per-shard",
            str(FPS), "--batch-size", "4", "--workers", "0", "--source-size", f"{w}x{h}", *extra]


def run_cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def shard_files(store: Path) -> dict[str, bytes]:
    return {p.relative_to(store).as_posix(): p.read_bytes()
            for name in schema.SHARD_ARRAYS for p in sorted((store / name / "c").rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def ray_session():
    # One Ray instance for the module (start-up is the slow part); the build joins it (ray.is_initialized).
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def local_build(demo_dataset, tmp_path_factory):
    """The reference: the local executor in this process, on 1 torch thread like each 1-CPU Ray task."""
    import torch

    ds = demo_dataset
    out = tmp_path_factory.mktemp("local") / "local.zarr"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        result = run_build(BuildConfig(
            out=str(out), split=ds.train_split, data_root=str(ds.root), devkit_root=str(ds.devkit_root),
            teacher="tiny", teacher_options={"feature_dim": 32}, frames_per_shard=FPS, batch_size=4, workers=0,
            preprocess=ds.preprocess_config(), progress=False))
    finally:
        torch.set_num_threads(threads)
    assert result.finalized and result.shards_total == 12
    return out


@pytest.mark.slow
def test_ray_build_into_s3_is_bit_identical_to_the_local_executor(ray_session, s3, demo_dataset, local_build):
    url = "s3://wam/caches/ray.zarr"
    r = run_cli(*build_args(demo_dataset, url, "--executor", "ray", "--shards-per-task", "2", *s3.cli_options()))
    assert r.exit_code == 0, r.output
    assert "with Ray (cluster of 2 CPUs, 0 GPUs; each task 1 CPUs, 0 GPUs, 2 shards" in r.stderr
    assert "build: 36/36 frames" in r.stderr and "ETA" in r.stderr and "finalized" in r.stderr
    fs = s3.filesystem()
    local = shard_files(local_build)
    assert len(local) == 3 * 12
    for key, data in local.items():
        assert fs.cat_file(f"wam/caches/ray.zarr/{key}") == data, key
    # Metadata and index too: the store is the same whichever executor and storage wrote it.
    for key in ("zarr.json", "features/zarr.json", schema.SAMPLES_TABLE, schema.FRAMES_TABLE, schema.BUILD_REPORT):
        assert fs.cat_file(f"wam/caches/ray.zarr/{key}") == (local_build / key).read_bytes(), key
    loc = CacheLocation(url, s3.storage_options)
    assert verify_cache(loc).ok
    markers = CacheWriter(loc).markers()
    assert sorted(markers) == list(range(12)) and {m["writer"]["device"] for m in markers.values()} == {"cpu"}


def _unfinish(src: Path, dst: Path, shards: list[int]) -> None:
    """A copy of a finished store as an interrupted build leaves it: no manifest, ``shards`` not written."""
    shutil.copytree(src, dst)
    (dst / schema.MANIFEST).unlink()
    w = CacheWriter(dst)
    for k in shards:
        (dst / schema.done_marker_name(k)).unlink()
        for p in w.shard_files(k).values():
            p.unlink()


@pytest.mark.slow
def test_a_shard_that_keeps_failing_is_retried_reported_and_the_rest_completes(ray_session, demo_dataset,
                                                                                local_build, tmp_path):
    out = tmp_path / "flaky.zarr"
    _unfinish(local_build, out, [2, 5, 9])
    # A real storage failure: a regular file where shard 5's feature object must go (like a full or broken
    # volume) makes every write of that shard fail; shards 2 and 9 are fine.
    blocker = out / "features" / "c" / "5"
    shutil.rmtree(blocker)
    blocker.write_bytes(b"in the way")
    r = run_cli(*build_args(demo_dataset, out, "--executor", "ray", "--max-retries", "2"))
    assert r.exit_code == 1, r.output
    err = r.stderr
    assert "3 to write with Ray" in err
    assert "shard 5 failed (attempt 1 of 3), retrying" in err and "shard 5 failed (attempt 2 of 3), retrying" in err
    assert "shard 5 failed 3 times, giving up on it" in err
    assert "FAILED: 1 shards kept failing" in err and "shard 5 (frames 15-17) after 3 attempts" in err
    assert "wrote 2 shards" in err and "11/12 shards done" in err

    w = CacheWriter(out)
    assert w.done_shards() == [k for k in range(12) if k != 5]  # every other shard completed
    record = json.loads((out / schema.failed_record_name(5)).read_text())
    assert record["attempts"] == 3 and len(record["errors"]) == 3 and "features/c/5" in record["error"]
    report = json.loads((out / schema.BUILD_REPORT).read_text())
    assert report["finalized"] is False and report["shards_done"] == 11
    assert [f["shard"] for f in report["failed_shards"]] == [5] and report["frames_by_reason"]["pending"] == 3
    d = describe(out)
    assert d["failed_shards"][0]["shard"] == 5 and d["failed_shards"][0]["attempts"] == 3 and not d["finalized"]
    assert "FAILED shards: 5" in run_cli("inspect", out).stdout
    with pytest.raises(CacheIncompleteError):
        len(CacheReader(out))
    # The fix, then the same command: only shard 5 is built; the cache is whole and equal to the local one.
    blocker.unlink()
    r = run_cli(*build_args(demo_dataset, out, "--executor", "ray"))
    assert r.exit_code == 0, r.output
    assert "11 already done, 1 to write" in r.stderr and "finalized" in r.stderr
    assert not (out / schema.failed_record_name(5)).exists()
    assert json.loads((out / schema.BUILD_REPORT).read_text())["num_valid_frames"] == 36
    assert shard_files(out) == shard_files(local_build)
    assert verify_cache(out).ok
    a, b = CacheReader(out).get_batch(range(14)), CacheReader(local_build).get_batch(range(14))
    np.testing.assert_array_equal(a["features"], b["features"])
