"""Caches on object storage: ``s3://`` URLs against a real S3 server (moto's server mode on 127.0.0.1, spoken
to over HTTP by s3fs exactly as AWS or MinIO would be; no client mocks).

A build into ``s3://`` is whole (arrays, Parquet index, done markers, build report, manifest), byte-identical
to a local build, verifies, inspects and reads back equal; a batch costs one ranged GET per run of frames
and shard (counted on the HTTP client); spawn DataLoader workers open it lazily; a Slurm-style split build
and finalize work on S3; concurrent creators agree; corruption is found.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

pytest.importorskip("s3fs", reason="object-storage caches need the s3 extra (pip install -e '.[test]')")
pytest.importorskip("moto", reason="the S3 test server is moto[server] (pip install -e '.[test]')")

from cache import schema
from cache.create import check_output_writable, create_store
from cache.errors import CachePlanMismatchError, CacheWriteError
from cache.location import CacheLocation
from cache.reader import CacheReader, contiguous_runs
from pipeline.build import run_build
from pipeline.build_config import BuildConfig
from pipeline.cli import main

from test_cache_format import ReaderDataset, make_world

FPS = 3  # one log: 18 frames -> 6 shards


@pytest.fixture(scope="module")
def one_log_split(demo_dataset, tmp_path_factory) -> Path:
    """The first training log only (7 samples, 18 frames): every build of this module stays small."""
    ds = demo_dataset
    filt = yaml.safe_load((ds.split_dir / "scene_filter" / f"{ds.train_split}.yaml").read_text())
    filt["log_names"] = sorted(ds.train_logs)[:1]
    path = tmp_path_factory.mktemp("split") / "one_log.yaml"
    path.write_text(yaml.safe_dump(filt))
    return path


def build_args(ds, split_file, out, *extra):
    w, h = ds.image_size
    return ["build", "--split-file", str(split_file), "--data-split", ds.data_split, "--data-root", str(ds.root),
            "--out", str(out), "--teacher", "tiny", "--teacher-option", "feature_dim=32", "--frames-per-shard",
            str(FPS), "--batch-size", "4", "--workers", "0", "--source-size", f"{w}x{h}", *extra]


def run_cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def local_tree(store: Path) -> dict[str, bytes]:
    return {p.relative_to(store).as_posix(): p.read_bytes() for p in sorted(store.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def local_cache(demo_dataset, one_log_split, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "local.zarr"
    r = run_cli(*build_args(demo_dataset, one_log_split, out))
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="module")
def s3_cache(demo_dataset, one_log_split, s3, local_cache):
    url = "s3://wam/caches/demo.zarr"
    # endpoint + credentials as --storage-option
    r = run_cli(*build_args(demo_dataset, one_log_split, url, *s3.cli_options()))
    assert r.exit_code == 0, r.output
    assert f"store {url} created" in r.stderr and "finalized" in r.stderr
    return url


@pytest.fixture
def aws_env(s3, monkeypatch):
    """The endpoint and credentials from the AWS SDK's standard environment variables instead (what a
    trainer or a spawn worker that gets only a URL uses)."""
    for k, v in s3.env.items():
        monkeypatch.setenv(k, v)
    return s3


@pytest.mark.slow
def test_cache_on_s3_is_whole_identical_verifies_and_inspects(s3, s3_cache, local_cache):
    fs = s3.filesystem()
    remote = {p[len("wam/caches/demo.zarr/"):]: p for p in fs.find("wam/caches/demo.zarr")}
    local = local_tree(local_cache)
    # Every file of the local build is on S3 (no temporaries, no creation claim left): arrays, index,
    # markers, build report, manifest; byte-identical but for the manifest (creation time and host).
    assert set(remote) == set(local)
    assert {schema.MANIFEST, schema.BUILD_REPORT, schema.FRAMES_TABLE, schema.SAMPLES_TABLE} <= set(remote)
    assert len([k for k in remote if k.startswith(schema.DONE_DIR)]) == 6
    for key in local:
        if key != schema.MANIFEST:
            assert fs.cat_file(remote[key]) == local[key], key
    r = run_cli("verify", s3_cache, *s3.cli_options())
    assert r.exit_code == 0 and "OK — 6/6 shards, 18 frames, 7 samples" in r.stdout, r.output
    r = run_cli("inspect", s3_cache, "--json", *s3.cli_options())
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["path"] == s3_cache and d["finalized"] and d["shards_done"] == d["shards_total"] == 6
    assert d["num_samples"] == 7 and d["num_frames"] == 18 and d["failed_shards"] == []
    local_d = json.loads(run_cli("inspect", local_cache, "--json").stdout)
    assert set(d["arrays"]) == set(local_d["arrays"]) == set(schema.array_specs(CacheReader(local_cache).layout))
    for name in d["arrays"]:
        assert d["arrays"][name]["bytes_stored"] == local_d["arrays"][name]["bytes_stored"] > 0, name
    # An endpoint that does not answer is one clear line (no retries here: botocore options pass through).
    r = run_cli("inspect", s3_cache, "--storage-option", "endpoint_url=http://127.0.0.1:9", "--storage-option", "key=a",
                "--storage-option", "secret=b", "--storage-option", "config_kwargs={retries: {max_attempts: 1}}")
    assert r.exit_code == 2 and "EndpointConnectionError" in r.stderr and "check the endpoint" in r.stderr


@pytest.mark.slow
def test_reads_from_s3_equal_local_with_one_ranged_get_per_run_and_shard(aws_env, s3_cache, local_cache):
    remote, local = CacheReader(s3_cache), CacheReader(local_cache)  # endpoint from AWS_ENDPOINT_URL
    assert len(remote) == len(local) == 7 and remote.tokens == local.tokens and remote.attrs == local.attrs
    gets = []
    remote.location.fs.s3.meta.events.register("before-send.s3.GetObject", lambda request, **kw: gets.append(request))
    batch = [0, 1, 3, 6]
    a, b = remote.get_batch(batch), local.get_batch(batch)
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    fr = np.asarray(remote.group["sample_frames"][...])[batch]
    needed = np.unique(fr[fr >= 0])
    runs = contiguous_runs(needed)
    segments = sum(len({f // FPS for f in range(x, y)}) for x, y in runs)  # a run split at shard boundaries
    shards = len({int(f) // FPS for f in needed})
    # Per array: one suffix GET per shard for its index (first time only), one ranged GET per run and shard.
    assert remote.range_requests == len(gets) == 2 * (shards + segments)
    assert all("Range" in g.headers for g in gets)
    assert len(gets) < 2 * len(needed) + 2 * shards  # fewer than zarr's index + one GET per frame
    gets.clear()
    np.testing.assert_array_equal(remote.get_batch(batch)["features"], b["features"])
    assert len(gets) == 2 * segments  # indexes are cached: a finished store never changes
    one = remote[5]
    np.testing.assert_array_equal(one["images"], local[5]["images"])


@pytest.mark.slow
def test_spawn_dataloader_workers_open_the_s3_cache_lazily(aws_env, s3_cache, local_cache):
    import pickle

    import torch
    from torch.utils.data import DataLoader

    reader = CacheReader(s3_cache)
    len(reader)  # opened here: the pickled copy must still carry no connection, handle or loop
    clone = pickle.loads(pickle.dumps(reader))
    assert clone._state is None and clone.location._fs is None
    loader = DataLoader(ReaderDataset(reader), batch_size=3, num_workers=2, multiprocessing_context="spawn")
    got = list(loader)
    want = CacheReader(local_cache).get_batch(range(7))
    assert torch.equal(torch.cat([g["features"] for g in got]), torch.from_numpy(want["features"]))
    assert torch.equal(torch.cat([g["images"] for g in got]), torch.from_numpy(want["images"]))


@pytest.mark.slow
def test_slurm_style_split_build_on_s3_then_finalize_and_detect_corruption(demo_dataset, one_log_split, s3,
                                                                           local_cache):
    url = "s3://wam/caches/array.zarr"
    for k in (1, 0):  # two "array jobs", the second joins the store the first created
        r = run_cli(*build_args(demo_dataset, one_log_split, url, "--num-shards", "2", "--shard-index", str(k),
                                *s3.cli_options()))
        assert r.exit_code == 0, r.output
        assert "3 to write" in r.stderr
    assert "6/6 shards done, finalized" in r.stderr  # the last one to finish finalizes
    fs = s3.filesystem()
    for key, data in local_tree(local_cache).items():
        if key != schema.MANIFEST:
            assert fs.cat_file(f"wam/caches/array.zarr/{key}") == data, key
    # Finalize again by hand (idempotent), then a flipped byte in a shard object on S3 is found.
    r = run_cli("finalize", url, *s3.cli_options())
    assert r.exit_code == 0 and "7 samples, 18 frames, 6 shards" in r.stdout
    key = "wam/caches/array.zarr/features/c/4/0/0/0"
    data = bytearray(fs.cat_file(key))
    data[64] ^= 0xFF
    fs.pipe_file(key, bytes(data))
    r = run_cli("verify", url, *s3.cli_options())
    assert r.exit_code == 1 and "shard 4: features object features/c/4/0/0/0 checksum mismatch" in r.stdout


@pytest.mark.slow
def test_creators_on_s3_agree_and_other_plans_or_foreign_data_are_refused(s3, tmp_path):
    opts = s3.storage_options
    plan, *_ = make_world()
    results, errors = [], []

    def create():
        try:
            results.append(create_store(CacheLocation("s3://wam/race.zarr", opts), plan))
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=create) for _ in range(4)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert not errors and sorted(results) == [False, False, False, True]  # one creator, by conditional PUT
    create_store(tmp_path / "local.zarr", plan)
    fs = s3.filesystem()
    remote = {p[len("wam/race.zarr/"):]: fs.cat_file(p) for p in fs.find("wam/race.zarr")}
    assert remote == local_tree(tmp_path / "local.zarr")  # same bytes as a local creation; the claim is gone
    other, *_ = make_world(fps=8)
    with pytest.raises(CachePlanMismatchError, match="layout"):
        create_store(CacheLocation("s3://wam/race.zarr", opts), other)
    # A creation in progress from another plan is refused before anything is written.
    busy = CacheLocation("s3://wam/busy.zarr", opts)
    assert busy.create_bytes(schema.CREATE_CLAIM,
                             json.dumps({"plan_sha256": other.fingerprint(), "host": "n7"}).encode())
    with pytest.raises(CachePlanMismatchError, match="another process.*n7.*different plan"):
        create_store(busy, plan)
    assert busy.list_files() == {schema.CREATE_CLAIM: len(busy.read_bytes(schema.CREATE_CLAIM))}
    # Objects that are not a cache, and a bucket that is not there, fail at once.
    fs.pipe_file("wam/notacache/readme.txt", b"hello")
    with pytest.raises(CacheWriteError, match="not a cache"):
        check_output_writable(CacheLocation("s3://wam/notacache", opts))
    with pytest.raises(CacheWriteError, match="bucket 'nosuch' does not exist"):
        check_output_writable(CacheLocation("s3://nosuch/c.zarr", opts))
    # A build into a bucket that is not there stops before planning.
    cfg = BuildConfig(out="s3://nosuch/c.zarr", split="x", storage_options=opts)
    with pytest.raises(CacheWriteError, match="nosuch"):
        run_build(cfg)
