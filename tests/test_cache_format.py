"""The cache format on its own (no pipeline): writer/reader round trip with deduplicated frames, batch reads,
DataLoader workers, plain zarr-python access, deterministic creation, plan checks, verify."""

from __future__ import annotations

import errno
import json
import os
import pickle
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st

from cache import schema
from cache.create import create_store
from cache.errors import CacheIncompleteError, CacheLayoutError, CachePlanMismatchError
from cache.finalize import finalize
from cache.index import SampleTable, read_frames_table, read_samples_table, write_samples_table
from cache.plan import CachePlan, FrameStatus
from cache.reader import CacheReader, contiguous_runs
from cache.shard_writer import CacheWriter
from cache.verify import verify_cache

OFFSETS = (-3, 0, 4, 8)
CAMS = ("CAM_L0", "CAM_F0", "CAM_R0")
HW = (8, 16)
S, D = 6, 5


def make_world(seed: int = 0, log_lengths=(30, 22), fps: int = 4, no_image_frames=(), feature_dtype="float16",
               image_codec="none"):
    """Two logs; one sample per frame with a full 8-frame future; frames referenced by any sample are stored
    once. Returns the plan and the per-frame data a build would produce."""
    rng = np.random.default_rng(seed)
    frame_keys, samples = [], []
    for li, n in enumerate(log_lengths):
        log = f"log{li}"
        for cur in range(0, n - 8):
            refs = [cur + o if 0 <= cur + o < n else None for o in OFFSETS]
            samples.append((log, cur, refs))
            frame_keys += [(log, r) for r in refs if r is not None]
    keys = sorted(set(frame_keys))
    index = {k: i for i, k in enumerate(keys)}
    F, N, M = len(keys), len(samples), len(CAMS)
    fi = np.array([[index[(log, r)] if r is not None else -1 for r in refs] for log, _, refs in samples], np.int32)
    layout = schema.CacheLayout(num_frames=F, num_samples=N, cameras=CAMS, crop_hw=HW, num_patches=S, feature_dim=D,
                                frame_offsets=OFFSETS, frames_per_shard=fps, feature_dtype=feature_dtype,
                                image_codec=image_codec)
    tokens = [f"{log}-{i:04d}" for log, i in keys]
    plan = CachePlan(
        layout=layout,
        frame_tokens=tokens,
        frame_logs=[log for log, _ in keys],
        frame_log_index=np.array([i for _, i in keys], np.int32),
        timestamp=np.array([1_000_000 + 500_000 * i for _, i in keys], np.int64),
        global_pose=rng.normal(size=(F, 3)),
        ego_status=rng.normal(size=(F, 8)).astype(np.float32),
        intrinsics=rng.normal(size=(F, M, 3, 3)).astype(np.float32),
        cam2ego=rng.normal(size=(F, M, 4, 4)).astype(np.float32),
        samples=SampleTable(
            token=[f"{log}-{cur:04d}" for log, cur, _ in samples],
            log=[log for log, _, _ in samples],
            current_frame=fi[:, 1].astype(np.int64),
            frame_indices=fi,
            command=rng.integers(0, 4, N).astype(np.int8),
            trajectory=rng.normal(size=(N, 8, 3)).astype(np.float32),
        ),
        teacher={"name": "test", "feature_dim": D, "weights_path": "/somewhere", "license_name": "none"},
        preprocess={"crop": list(HW)},
        build_config={"frames_per_shard": fps},
        source={"data_root": "/data"},
        code_version="test",
    )
    images = rng.integers(0, 256, (F, M, *HW, 3), dtype=np.uint8)
    feats = rng.normal(size=(F, M, S, D)).astype(feature_dtype)
    status = [FrameStatus(True)] * F
    for i in no_image_frames:
        status[i] = FrameStatus(False, schema.REASON_NO_IMAGES)
        images[i] = 0
    return plan, images, feats, status


def write_all(path, plan, images, feats, status, shards=None):
    create_store(path, plan)
    w = CacheWriter(path)
    for k in range(w.num_shards) if shards is None else shards:
        a, b = w.layout.shard_range(k)
        w.write_shard(k, images[a:b], feats[a:b], status[a:b])
    return w


def finished_store(path, fps: int = 4):
    """(path, plan): ``make_world(fps=fps)`` written whole and finalized at ``path``."""
    plan, images, feats, status = make_world(fps=fps)
    write_all(path, plan, images, feats, status)
    finalize(path)
    return path, plan


@pytest.fixture()
def built(tmp_path):
    plan, images, feats, status = make_world(no_image_frames=(5,))
    path = tmp_path / "c.zarr"
    write_all(path, plan, images, feats, status)
    finalize(path)
    return path, plan, images, feats, status


def test_round_trip_stores_each_frame_once(built):
    path, plan, images, feats, status = built
    L = plan.layout
    refs = plan.samples.frame_indices
    # Overlapping samples: many more references than frames, yet the arrays hold F frames.
    assert (refs >= 0).sum() > 2.4 * L.num_frames
    g = zarr.open_group(str(path), mode="r")
    assert g[schema.IMAGES].shape[0] == g[schema.FEATURES].shape[0] == L.num_frames
    r = CacheReader(path)
    assert len(r) == L.num_samples
    for i in range(len(r)):
        s = r[i]
        for t, f in enumerate(refs[i]):
            if f < 0:
                assert not s["frame_mask"][t] and not s["images"][t].any() and not s["features"][t].any()
                continue
            # The frame the sample points at is the (log, index) it was planned from.
            assert plan.frame_logs[f] == plan.samples.log[i]
            assert plan.frame_log_index[f] == plan.frame_log_index[refs[i][1]] + OFFSETS[t]
            np.testing.assert_array_equal(s["images"][t], images[f])
            np.testing.assert_array_equal(s["intrinsics"][t], plan.intrinsics[f])
            np.testing.assert_array_equal(s["cam2ego"][t], plan.cam2ego[f])
            np.testing.assert_array_equal(s["ego_status"][t], plan.ego_status[f])
            assert s["frame_mask"][t] == status[f].valid
            if status[f].valid:
                np.testing.assert_array_equal(s["features"][t], feats[f])
            else:
                assert not s["features"][t].any()
        np.testing.assert_array_equal(s["trajectory"], plan.samples.trajectory[i])
        assert s["command"] == plan.samples.command[i] and s["current_index"] == 1 and s["sample_index"] == i
    assert r.tokens == plan.samples.token
    assert r.frame_tokens == plan.frame_tokens
    # frame 5 had no images: every sample that uses it keeps it masked
    users = np.flatnonzero((refs == 5).any(axis=1))
    assert users.size and all(not r[int(u)]["frame_mask"][list(refs[u]).index(5)] for u in users)
    frames = read_frames_table(path)
    assert frames.reason[5] == schema.REASON_NO_IMAGES and not frames.valid[5] and frames.valid.sum() == len(frames) - 1
    report = json.loads((path / schema.BUILD_REPORT).read_text())
    assert report["num_frames_without_images"] == 1 and report["num_bad_input_frames"] == 0


def test_batch_read_equals_sample_reads_with_few_storage_calls(built):
    path, plan, *_ = built
    r = CacheReader(path)
    idx = [3, 4, 5, 6, 0, 11]
    batch = r.get_batch(idx)
    calls = r.storage_reads
    for b, i in enumerate(idx):
        one = CacheReader(path)[i]
        assert set(one) == set(batch)
        for k in one:
            np.testing.assert_array_equal(batch[k][b], one[k], err_msg=k)
    needed = np.unique(plan.samples.frame_indices[idx])
    needed = needed[needed >= 0]
    runs = contiguous_runs(needed)
    assert calls == 2 * len(runs)  # one slice per run for images and one for features
    assert len(runs) < len(needed)  # the batch's 20-odd frames came in a handful of runs
    no_img = CacheReader(path, images=False, features=False).get_batch(idx)
    assert "images" not in no_img and "features" not in no_img
    np.testing.assert_array_equal(no_img["frame_mask"], batch["frame_mask"])


@settings(max_examples=60, deadline=None)
@given(st.sets(st.integers(0, 200), max_size=40), st.integers(0, 3))
def test_contiguous_runs_cover_exactly_the_needed_frames(frames, gap):
    needed = np.array(sorted(frames), np.int64)
    runs = contiguous_runs(needed, max_gap=gap)
    covered = set().union(*(range(a, b) for a, b in runs)) if runs else set()
    assert set(frames) <= covered
    # Each run starts and ends on a needed frame; runs closer than the gap would have been merged.
    assert all(a in frames and b - 1 in frames for a, b in runs)
    assert all(runs[i + 1][0] - runs[i][1] > gap for i in range(len(runs) - 1))
    assert len(covered - set(frames)) <= gap * max(0, len(frames) - 1)


class ReaderDataset:
    """A minimal map-style dataset over the reader, as a trainer would write it."""

    def __init__(self, reader):
        self.reader = reader

    def __len__(self):
        return len(self.reader)

    def __getitem__(self, i):
        return self.reader[i]


@pytest.mark.slow
def test_reader_in_spawn_dataloader_workers(built):
    import torch
    from torch.utils.data import DataLoader

    path, *_ = built
    reader = CacheReader(path)
    len(reader)  # opened in the parent: the pickled copy must still carry no handles
    assert pickle.loads(pickle.dumps(reader))._state is None
    loader = DataLoader(ReaderDataset(reader), batch_size=4, num_workers=2, multiprocessing_context="spawn",
                        shuffle=False)
    got = list(loader)
    assert sum(len(b["sample_index"]) for b in got) == len(reader)
    direct = reader.get_batch(range(4))
    torch.testing.assert_close(got[0]["features"], torch.from_numpy(direct["features"]))
    assert torch.equal(got[0]["images"], torch.from_numpy(direct["images"]))


@pytest.mark.slow
def test_plain_zarr_reads_a_frame_without_project_code(built, tmp_path):
    path, plan, images, feats, _ = built
    script = f"""
import sys, numpy as np, zarr, pyarrow.parquet as pq
g = zarr.open_group({str(path)!r}, mode="r")
sf = g["sample_frames"][...]
f = int(sf[2, 1])
img, feat = g["images"][f], g["features"][f]
assert g.attrs["format"] == "latent-wam-cache" and g.attrs["layout"]["cameras"][1] == "CAM_F0"
samples = pq.read_table({str(path / 'index/samples.parquet')!r})
np.save({str(tmp_path / 'img.npy')!r}, img); np.save({str(tmp_path / 'feat.npy')!r}, feat)
print(f, samples.column("token")[2].as_py())
ours = [m for m in sys.modules if m.split(".")[0] in ("cache", "pipeline", "latentwam", "wamcore", "navsim_io",
                                                      "navsim_agent", "demoworld")]
assert not ours, ours
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path,
                         env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    assert out.returncode == 0, out.stderr
    f, token = out.stdout.split()
    f = int(f)
    assert f == plan.samples.frame_indices[2, 1] and token == plan.samples.token[2]
    np.testing.assert_array_equal(np.load(tmp_path / "img.npy"), images[f])
    np.testing.assert_array_equal(np.load(tmp_path / "feat.npy"), feats[f])


def _tree(path: Path) -> dict[str, bytes]:
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_create_is_deterministic_and_safe_to_race(tmp_path):
    plan, *_ = make_world()
    create_store(tmp_path / "a.zarr", plan)
    create_store(tmp_path / "b.zarr", plan)
    a, b = _tree(tmp_path / "a.zarr"), _tree(tmp_path / "b.zarr")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)  # identical bytes whoever creates it
    # Eight creators at once: exactly one wins the rename, all end with the same store.
    results, errors = [], []

    def create():
        try:
            results.append(create_store(tmp_path / "race.zarr", plan))
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=create) for _ in range(8)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert not errors and sorted(results) == [False] * 7 + [True]
    assert _tree(tmp_path / "race.zarr") == a
    assert not [p for p in tmp_path.iterdir() if "creating" in p.name]  # no temp dirs left behind


def test_other_plan_is_refused_naming_what_differs(tmp_path):
    plan, *_ = make_world()
    create_store(tmp_path / "c.zarr", plan)
    other, *_ = make_world(fps=8)
    with pytest.raises(CachePlanMismatchError, match=r"layout\.frames_per_shard \(stored 4, this build 8\)") as e:
        create_store(tmp_path / "c.zarr", other)
    assert "build_config.frames_per_shard (stored 4, this build 8)" in str(e.value)
    zstd, *_ = make_world(image_codec="zstd")
    with pytest.raises(CachePlanMismatchError, match=r"layout\.image_codec \(stored 'none', this build 'zstd'\)"):
        create_store(tmp_path / "c.zarr", zstd)
    moved = make_world()[0]
    moved.source = {"data_root": "/elsewhere"}  # paths are not part of the plan
    assert create_store(tmp_path / "c.zarr", moved) is False


def test_writer_checks_shapes_and_finiteness(tmp_path):
    plan, images, feats, status = make_world()
    create_store(tmp_path / "c.zarr", plan)
    w = CacheWriter(tmp_path / "c.zarr")
    with pytest.raises(CacheLayoutError, match="images"):
        w.write_shard(0, images[:3], feats[:4], status[:4])
    bad = feats[:4].copy()
    bad[2, 0, 0, 0] = np.nan
    with pytest.raises(CacheLayoutError, match="non-finite"):
        w.write_shard(0, images[:4], bad, status[:4])
    assert not w.is_done(0)


def test_incomplete_store_refuses_readers_and_finalize(tmp_path):
    plan, images, feats, status = make_world()
    path = tmp_path / "c.zarr"
    write_all(path, plan, images, feats, status, shards=[0, 2])
    with pytest.raises(CacheIncompleteError, match=r"shards 1, 3"):
        finalize(path)
    with pytest.raises(CacheIncompleteError, match="not finalized"):
        len(CacheReader(path))
    report = verify_cache(path)
    assert not report.ok and any("shard 1" in p.message for p in report.problems)


def test_shard_of_only_invalid_frames_is_stored_and_verifies(tmp_path):
    # Frames 4-7 (shard 1) all without images: every object still exists, reads back masked, verifies.
    plan, images, feats, status = make_world(no_image_frames=(4, 5, 6, 7))
    path = tmp_path / "c.zarr"
    w = write_all(path, plan, images, feats, status)
    assert all(p.is_file() for p in w.shard_files(1).values())
    finalize(path)
    assert verify_cache(path).ok
    r = CacheReader(path, max_gap=2)
    users = np.flatnonzero(np.isin(plan.samples.frame_indices, [4, 5, 6, 7]).any(axis=1))
    b = r.get_batch(users)
    hit = np.isin(plan.samples.frame_indices[users], [4, 5, 6, 7])
    assert not b["frame_mask"][hit].any() and b["frame_mask"][~hit & (plan.samples.frame_indices[users] >= 0)].all()
    assert not b["features"][hit].any()


def test_verify_passes_clean_and_finds_corruption_and_bad_index(built):
    path, plan, *_ = built
    assert verify_cache(path).ok
    # A flipped byte in a feature shard: the checksum catches it.
    shard = path / schema.shard_chunk_key(schema.array_specs(plan.layout)[schema.FEATURES], 1)
    data = bytearray(shard.read_bytes())
    data[100] ^= 0xFF
    shard.write_bytes(bytes(data))
    report = verify_cache(path)
    assert not report.ok and any("shard 1" in p.message and "checksum" in p.message for p in report.problems)
    shard.write_bytes(bytes(data[:100]) + bytes([data[100] ^ 0xFF]) + bytes(data[101:]))
    assert verify_cache(path).ok
    # A sample that points into another log, in both the table and the array.
    samples = read_samples_table(path)
    other = plan.frame_logs.index("log1")
    samples.frame_indices[0, 3] = other
    write_samples_table(path, samples, OFFSETS)
    g = zarr.open_group(str(path), mode="r+")
    g[schema.SAMPLE_FRAMES][0, 3] = other
    report = verify_cache(path)
    assert not report.ok and any("another log" in p.message for p in report.problems)


@pytest.mark.slow
@pytest.mark.parametrize("image_codec", schema.IMAGE_CODECS)
def test_local_fast_path_matches_plain_zarr_and_bypasses_it(tmp_path, image_codec):
    # F = 43 frames in shards of 5: the last shard is partial (3 frames; its index marks 2 chunks empty).
    # Frames 5 and 12 are invalid (stored as NaN), samples at a log start have missing (-1) frames, and
    # overlapping samples share frames within one batch. Images uncompressed (preadv) or zstd (decoded).
    plan, images, feats, status = make_world(log_lengths=(30, 21), fps=5, no_image_frames=(5, 12),
                                             image_codec=image_codec)
    path = tmp_path / "c.zarr"
    write_all(path, plan, images, feats, status)
    finalize(path)
    L, refs = plan.layout, plan.samples.frame_indices
    assert L.num_frames % L.frames_per_shard != 0
    g = zarr.open_group(str(path), mode="r")
    meta = json.loads((path / schema.FEATURES / "zarr.json").read_text())
    # Uncompressed, each frame's chunk followed by its CRC-32C.
    assert [c["name"] for c in meta["codecs"][0]["configuration"]["codecs"]] == ["bytes", "crc32c"]
    meta = json.loads((path / schema.IMAGES / "zarr.json").read_text())
    assert [c["name"] for c in meta["codecs"][0]["configuration"]["codecs"]] == (
        ["bytes", "crc32c"] if image_codec == "none" else ["bytes", "zstd", "crc32c"])
    plain_feats, plain_images = g[schema.FEATURES][...], g[schema.IMAGES][...]  # plain zarr slicing
    assert np.isnan(plain_feats[[5, 12]]).all()

    class NoZarr:  # stands in for the zarr arrays: the fast path must never slice them
        def __getitem__(self, key):
            raise AssertionError("features/images read through zarr")

    last = L.num_frames - 1
    batches = [
        [0, 1, 2, 3],  # missing frames (-1) and frames shared between the samples
        [int(np.flatnonzero((refs == 5).any(axis=1))[0]), 4, 13, 9],  # an invalid frame
        [int(np.flatnonzero((refs == last).any(axis=1))[0]), 0, len(refs) - 2, 7, 7],  # partial shard, repeat
        list(range(len(refs))),
    ]
    for max_gap in (0, 2):
        fast = CacheReader(path, max_gap=max_gap)
        for src in fast._open().frames.values():
            src.array = NoZarr()
        slow = CacheReader(path, max_gap=max_gap)
        for src in slow._open().frames.values():
            src.direct = None  # the generic zarr path
        runs_total = 0
        for idx in batches:
            got, ref = fast.get_batch(idx), slow.get_batch(idx)
            assert set(got) == set(ref)
            for k in ref:
                assert got[k].dtype == ref[k].dtype and got[k].shape == ref[k].shape, k
                np.testing.assert_array_equal(got[k], ref[k], err_msg=k)
            fr = refs[idx]
            for b in range(len(idx)):
                for t in range(fr.shape[1]):
                    f = fr[b, t]
                    ok = f >= 0 and status[f].valid
                    want = plain_feats[f] if ok else np.zeros_like(plain_feats[0])
                    assert got["features"][b, t].tobytes() == want.tobytes()
                    want_img = plain_images[f] if f >= 0 else np.zeros_like(plain_images[0])
                    np.testing.assert_array_equal(got["images"][b, t], want_img)
            needed = np.unique(fr[fr >= 0])
            runs_total += len(contiguous_runs(needed, max_gap))
        assert fast.direct_reads == {schema.FEATURES: runs_total, schema.IMAGES: runs_total}
        assert slow.direct_reads == {schema.FEATURES: 0, schema.IMAGES: 0}
        assert fast.storage_reads == slow.storage_reads == 2 * runs_total
    # One preadv per run and shard (plus a break at each frame a max_gap run does not need).
    assert fast._open().frames[schema.FEATURES].direct.reads >= runs_total


@pytest.mark.slow
@pytest.mark.parametrize("feature_dtype, image_codec", [("float16", "none"), ("float32", "none"), ("float16", "zstd")])
def test_writer_lays_out_shards_byte_identical_to_zarr(tmp_path, feature_dtype, image_codec):
    """The writer lays out image and feature shard objects itself (features written straight from the
    caller's array); the bytes must be exactly what zarr-python's own sharded encoder writes, so the store
    stays a plain Zarr v3 store. 43 frames in shards of 5: a partial last shard; frames 5, 12 invalid (NaN)."""
    from cache.shard_format import encode_shard

    plan, images, feats, status = make_world(log_lengths=(30, 21), fps=5, no_image_frames=(5, 12),
                                             feature_dtype=feature_dtype, image_codec=image_codec)
    path = tmp_path / "c.zarr"
    w = write_all(path, plan, images, feats, status)
    L = w.layout
    for k in range(L.num_shards):
        a, b = L.shard_range(k)
        valid = np.array([s.valid for s in status[a:b]])
        f = feats[a:b].copy()
        f[~valid] = np.nan
        ref = encode_shard(w.specs, k, a, b, {schema.IMAGES: images[a:b], schema.FEATURES: f,
                                              schema.FRAME_VALID: valid})
        for name, path_k in w.shard_files(k).items():
            assert path_k.read_bytes() == ref[name].tobytes(), (k, name)
    g = zarr.open_group(str(path), mode="r")  # and plain zarr decodes them
    np.testing.assert_array_equal(g[schema.IMAGES][...], images)
    ok = np.array([s.valid for s in status])
    stored = g[schema.FEATURES][...]
    np.testing.assert_array_equal(stored[ok], feats[ok])
    assert np.isnan(stored[~ok]).all()


def test_atomic_write_of_many_buffers_is_their_concatenation(tmp_path):
    from cache._io import atomic_write_bytes

    rng = np.random.default_rng(0)
    # More buffers than one writev takes (IOV_MAX 1024), empty ones, numpy views and bytes.
    bufs = [rng.integers(0, 256, int(n), dtype=np.uint8) for n in rng.integers(0, 300, 2500)]
    bufs[7] = bufs[7][:0]
    bufs += [b"tail", memoryview(np.arange(10, dtype=np.float16))]
    p = tmp_path / "obj"
    atomic_write_bytes(p, bufs)
    assert p.read_bytes() == b"".join(memoryview(b).cast("B").tobytes() for b in bufs)
    atomic_write_bytes(p, b"whole")  # and plain bytes replace it whole
    assert p.read_bytes() == b"whole" and [q.name for q in tmp_path.iterdir()] == ["obj"]


def test_finite_frames_finds_nan_and_inf_anywhere():
    from cache.shard_format import finite_frames

    x = np.zeros((5, 3, 70_001), np.float16)  # frames span several test blocks
    x[1, 2, -1] = np.nan  # last value of a frame
    x[2, 0, 65_536] = np.inf  # first value of the second block
    x[3, 1, 3] = -np.inf
    x[4] = 65504  # the largest finite float16 is finite
    assert finite_frames(x).tolist() == [True, False, False, False, True]
    assert finite_frames(x.astype(np.float32)).tolist() == [True, False, False, False, True]


def _evict(root: Path) -> None:
    """Drop a store's (clean, fsync'd) pages from the page cache."""
    for p in root.rglob("*"):
        if p.is_file():
            fd = os.open(p, os.O_RDONLY)
            try:
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            finally:
                os.close(fd)


@pytest.mark.parametrize("image_codec", schema.IMAGE_CODECS)
def test_cold_batches_are_announced_to_the_kernel_and_warm_ones_are_not(tmp_path, image_codec):
    """A batch whose bytes are not in the page cache has all its byte ranges announced (POSIX_FADV_WILLNEED)
    before the first blocking read, so the kernel fetches them together; a warm batch is read from the page
    cache alone (RWF_NOWAIT) with no announcement. Either way the batch is the same."""
    plan, images, feats, status = make_world(log_lengths=(30, 21), fps=5, no_image_frames=(5, 12),
                                             image_codec=image_codec)
    path = tmp_path / "c.zarr"
    write_all(path, plan, images, feats, status)
    finalize(path)
    r = CacheReader(path)
    idx = [0, 9, 17, 30, 31]
    ref = r.get_batch(idx)  # warms the page cache and the shard indexes
    direct = [r._open().frames[n].direct for n in (schema.IMAGES, schema.FEATURES)]
    probe = tmp_path / "probe"
    probe.write_bytes(b"x" * 4096)
    fd = os.open(probe, os.O_RDONLY)
    try:  # does this file system take page-cache-only reads? (ext4, xfs, btrfs do; some overlays refuse)
        refused = os.preadv(fd, [bytearray(4096)], 0, os.RWF_NOWAIT) < 0
    except OSError as e:
        refused = e.errno == errno.EOPNOTSUPP
    finally:
        os.close(fd)
    assert all(d.nowait for d in direct) == (not refused)
    _evict(path)
    before = [d.hints for d in direct]
    cold = r.get_batch(idx)
    if refused:  # plain blocking reads, nothing announced
        assert [d.hints for d in direct] == before == [0, 0]
    else:
        assert all(d.hints > h for d, h in zip(direct, before))  # both arrays' ranges announced
    after = [d.hints for d in direct]
    warm = r.get_batch(idx)
    assert [d.hints for d in direct] == after
    for k in ref:
        np.testing.assert_array_equal(cold[k], ref[k], err_msg=k)
        np.testing.assert_array_equal(warm[k], ref[k], err_msg=k)


def test_reads_fall_back_to_blocking_where_page_cache_only_reads_are_refused(built, monkeypatch):
    """A file system that rejects RWF_NOWAIT (EOPNOTSUPP) gets plain blocking reads, the same batch."""
    import cache.frame_reads as frame_reads

    path, plan, images, feats, status = built
    ref = CacheReader(path).get_batch([0, 3, 7])
    real = os.preadv

    def preadv(fd, buffers, offset, *flags):
        if flags and flags[0] & os.RWF_NOWAIT:
            raise OSError(errno.EOPNOTSUPP, "not supported")
        return real(fd, buffers, offset, *flags)

    monkeypatch.setattr(frame_reads.os, "preadv", preadv)
    r = CacheReader(path)
    got = r.get_batch([0, 3, 7])
    direct = r._open().frames[schema.FEATURES].direct
    assert direct is not None and not direct.nowait and direct.hints == 0
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)


def test_get_batch_into_given_arrays_overwrites_every_element(built):
    """``out=`` (a DataLoader worker's reused shared slot) gets the same batch as fresh arrays: every element
    written, missing (-1) frames and invalid frames zeroed, whatever the slot held before."""
    path, plan, images, feats, status = built
    r = CacheReader(path)
    refs = plan.samples.frame_indices
    idx = [0, int(np.flatnonzero((refs == 5).any(axis=1))[0]), len(r) - 1]  # a missing frame, an invalid frame
    ref = r.get_batch(idx)
    assert not ref["frame_mask"].all() and (refs[idx] < 0).any()
    out = {"images": np.full((5, *ref["images"].shape[1:]), 7, np.uint8),
           "features": np.full((5, *ref["features"].shape[1:]), np.nan, ref["features"].dtype)}
    got = r.get_batch(idx, out=out)
    assert np.shares_memory(got["images"], out["images"]) and np.shares_memory(got["features"], out["features"])
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)
    with pytest.raises(CacheLayoutError, match="cannot hold the batch"):
        r.get_batch(idx, out={"features": out["features"][:2]})
