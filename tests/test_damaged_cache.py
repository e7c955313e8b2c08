"""Damaged bytes in a finished cache are found where they are read, never trained on quietly.

Each frame's chunk of ``images``/``features`` (and every chunk of the small arrays) ends with its CRC-32C
(schema version 2): flipped bytes inside one frame's features stop the reader with an error naming the store,
the array, the shard and the frame, and ``wam-cache verify`` reports that frame (it never raises). A shard
object deleted from a finished store is an error naming the shard, not black images or NaN features. A store
of schema version 1 (the same layout without the ``crc32c`` codec) still reads and is reported unchecked.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from _trainer_cache import FAST
from cache import schema
from cache.errors import CacheDamagedError, CacheVersionError
from cache.finalize import finalize
from cache.reader import CacheReader
from cache.shard_format import parse_shard_index, shard_index_nbytes
from cache.shard_writer import CacheWriter
from cache.summary import describe
from cache.verify import verify_cache
from latentwam.cli import main as train_cli
from pipeline.cli import main as cache_cli
from test_cache_format import finished_store, make_world, write_all
from test_trainer_refusals import DEMO, _sets


@pytest.fixture()
def store(tmp_path):
    return finished_store(tmp_path / "c.zarr")


def _frame_chunk(path, layout, name: str, frame: int):
    """(shard file, byte offset, nbytes) of ``frame``'s chunk of array ``name``, from the shard's own index."""
    P = layout.frames_per_shard
    k = frame // P
    file = path / schema.shard_chunk_key(schema.array_specs(layout)[name], k)
    data = file.read_bytes()
    index = parse_shard_index(data[-shard_index_nbytes(P):], P, k, str(file))
    off, nbytes = (int(v) for v in index[frame - k * P])
    return file, off, nbytes


def _flip(file, at: int, n: int = 3) -> None:
    data = bytearray(file.read_bytes())
    for i in range(at, at + n):
        data[i] ^= 0x5A
    file.write_bytes(bytes(data))


def _user_of(plan, frame: int) -> int:
    """A sample that reads ``frame``."""
    return int(np.flatnonzero((plan.samples.frame_indices == frame).any(axis=1))[0])


def _direct_off(reader: CacheReader) -> CacheReader:
    for src in reader._open().frames.values():
        src.direct = None  # zarr's own slicing
    return reader


def test_flipped_bytes_in_one_frames_features_are_refused_naming_array_shard_and_frame(store):
    path, plan = store
    frame = 9  # shard 2 of 4-frame shards, inside the shard (not its first frame)
    file, off, nbytes = _frame_chunk(path, plan.layout, schema.FEATURES, frame)
    _flip(file, off + nbytes // 2)  # in the middle of the frame's feature values: they still decode
    for reader in (CacheReader(path), _direct_off(CacheReader(path))):  # the fast path and zarr's path
        with pytest.raises(CacheDamagedError) as info:
            reader.get_batch([_user_of(plan, frame)])
        err = info.value
        assert (err.array, err.shard, err.frame) == (schema.FEATURES, 2, frame), str(err)
        assert str(path) in str(err) and "features" in str(err) and "frame 9" in str(err), str(err)
    # A batch that does not read the damaged frame reads as before: the check is per frame, not per shard.
    clean = [i for i in range(len(plan.samples.token)) if frame not in plan.samples.frame_indices[i]]
    assert CacheReader(path).get_batch(clean[:3])["features"].shape[0] == 3
    with pytest.raises(CacheDamagedError):
        CacheReader(path, images=False).get_batch([_user_of(plan, frame)])
    report = verify_cache(path)  # reported, not raised
    assert not report.ok and any("features chunk checksum mismatch in frames [9]" in p.message
                                 for p in report.problems), report.summary()
    r = CliRunner().invoke(cache_cli, ["verify", str(path)])
    assert r.exit_code == 1 and "frames [9]" in r.stdout and "Traceback" not in r.output, r.output


def test_flipped_bytes_in_one_frames_images_are_refused(store):
    path, plan = store
    frame = 6
    file, off, nbytes = _frame_chunk(path, plan.layout, schema.IMAGES, frame)
    _flip(file, off + 1)
    with pytest.raises(CacheDamagedError) as info:
        CacheReader(path, features=False).get_batch([_user_of(plan, frame)])
    assert (info.value.array, info.value.shard, info.value.frame) == (schema.IMAGES, 1, frame)


@pytest.mark.slow
@pytest.mark.parametrize("name", [schema.IMAGES, schema.FEATURES])
def test_a_deleted_shard_object_is_an_error_naming_the_shard_not_fill_values(store, name):
    path, plan = store
    spec = schema.array_specs(plan.layout)[name]
    (path / schema.shard_chunk_key(spec, 3)).unlink()
    frame = 13  # in shard 3
    for reader in (CacheReader(path), _direct_off(CacheReader(path))):
        with pytest.raises(CacheDamagedError, match=rf"array '{name}' shard 3 .*shard object is missing") as info:
            reader.get_batch([_user_of(plan, frame)])
        assert info.value.file == schema.shard_chunk_key(spec, 3) and str(path) in str(info.value)
    report = verify_cache(path)
    assert any(f"shard 3: {name} object" in p.message and "missing" in p.message for p in report.problems)


def test_a_damaged_small_array_chunk_fails_its_checksum(store):
    path, plan = store
    chunk = next(p for p in sorted((path / schema.EGO_STATUS / "c").rglob("*")) if p.is_file())
    data = bytearray(chunk.read_bytes())
    data[-1] ^= 0x01  # only the stored checksum changes: the zstd frame itself still decodes
    chunk.write_bytes(bytes(data))
    with pytest.raises(CacheDamagedError, match=r"array 'ego_status': chunk ego_status/c/0/0 cannot be read.*checksum"):
        CacheReader(path).get_batch([0])


@pytest.mark.slow
@pytest.mark.parametrize("array", [schema.SAMPLE_TRAJECTORY, schema.EGO_STATUS, schema.FRAME_VALID])
def test_inspect_names_the_store_array_and_chunk_of_a_damaged_small_array(store, array):
    """`wam-cache inspect` reads the small arrays whole (coverage): a chunk failing its checksum is one line
    naming the store, the array and the chunk, as verify and the trainer name them, not zarr's bare text."""
    path, _ = store
    chunk = next(p for p in sorted((path / array / "c").rglob("*")) if p.is_file())
    data = bytearray(chunk.read_bytes())
    data[-1] ^= 0x01  # the stored CRC-32C no longer matches
    chunk.write_bytes(bytes(data))
    key = chunk.relative_to(path).as_posix()
    for args in (["inspect", str(path)], ["inspect", str(path), "--json"]):
        r = CliRunner().invoke(cache_cli, args, prog_name="wam-cache")
        assert r.exit_code == 2 and "Traceback" not in r.output, (r.exit_code, r.output, r.exception)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"wam-cache: error: {path}: damaged cache: "), r.stderr
        assert f"array '{array}'" in lines[0] and f"chunk {key}" in lines[0] and "checksum" in lines[0], lines[0]


def _write_version_1_store(path, monkeypatch):
    """A store as schema version 1 wrote it: the same arrays without the ``crc32c`` codec."""
    plan, images, feats, status = make_world(fps=4)
    with monkeypatch.context() as m:
        m.setattr(schema, "SCHEMA_VERSION", 1)
        write_all(path, plan, images, feats, status)
        finalize(path)
    return plan, images, feats


def test_a_version_1_store_reads_and_is_reported_unchecked(tmp_path, monkeypatch):
    path = tmp_path / "v1.zarr"
    plan, images, feats = _write_version_1_store(path, monkeypatch)
    meta = json.loads((path / schema.FEATURES / "zarr.json").read_text())
    assert [c["name"] for c in meta["codecs"][0]["configuration"]["codecs"]] == ["bytes"]
    r = CacheReader(path)
    assert r.schema_version == 1 and not r.chunk_checksums
    b = r.get_batch([0, 5])
    f = plan.samples.frame_indices[5, 1]
    np.testing.assert_array_equal(b["images"][1, 1], images[f])
    assert describe(path)["chunk_checksums"] == "unchecked"
    assert "UNCHECKED" in CliRunner().invoke(cache_cli, ["inspect", str(path)]).stdout
    report = verify_cache(path)
    assert report.ok and not report.chunk_checksums and "chunks unchecked" in report.summary()
    assert CacheReader(tmp_path / "v1.zarr").chunk_checksums is False
    with pytest.raises(CacheVersionError, match="reads but does not write"):
        CacheWriter(path)  # shards of another layout are never added to an old store
    # A missing shard is found in an old store too (the index, not the checksum, says it is gone).
    (path / schema.shard_chunk_key(schema.array_specs(plan.layout, 1)[schema.IMAGES], 0)).unlink()
    with pytest.raises(CacheDamagedError, match="shard object is missing"):
        CacheReader(path).get_batch([0])


# ---- the trainer ----------------------------------------------------------------------------------------------
def _run(cache, out, test_logs, *sets):
    return CliRunner().invoke(train_cli, ["run", "--config", DEMO, "--cache", str(cache), "--out", str(out),
                                          "--quiet", *_sets(*FAST, f"data.val_logs={json.dumps(test_logs)}",
                                                            "train.max_steps=2", *sets)], prog_name="wam-train")


# In the trainer's process, in a DataLoader worker with shared batch slots, and in one without them (the
# DataLoader's own transfer): the same one line, naming the shard (a worker's error is sent as the batch).
@pytest.mark.slow
@pytest.mark.parametrize("name, sets", [
    (schema.FEATURES, ()), (schema.IMAGES, ()),
    (schema.FEATURES, ("data.num_workers=1", "data.shared_batches=true")),
    (schema.IMAGES, ("data.num_workers=1", "data.shared_batches=false")),
], ids=["features-main", "images-main", "features-worker-slots", "images-worker-plain"])
def test_training_on_a_cache_with_a_deleted_shard_stops_naming_it(trainer_cache, tmp_path, name, sets):
    src, _, test_logs = trainer_cache
    bad = tmp_path / "bad.zarr"
    shutil.copytree(src, bad)
    layout = CacheReader(bad).layout
    for k in range(layout.num_shards):  # every shard: whichever the first batches read
        (bad / schema.shard_chunk_key(schema.array_specs(layout)[name], k)).unlink()
    r = _run(bad, tmp_path / "run", test_logs, *sets)
    assert r.exit_code == 2 and "Traceback" not in r.stderr, (r.exit_code, r.stderr, r.exception)
    line = r.stderr.strip().splitlines()[-1]  # after the start prints: one error line
    assert line.startswith("wam-train: error: "), r.stderr
    assert f"{bad}: damaged cache: array '{name}' shard" in line and "shard object is missing" in line, line
    assert "non-finite" not in line and line.count("damaged cache") == 1, line


@pytest.mark.slow
def test_training_on_an_unchecked_cache_says_so(trainer_cache, tmp_path):
    src, _, test_logs = trainer_cache
    old = tmp_path / "old.zarr"
    shutil.copytree(src, old)
    # The start print follows the recorded version; the store's bytes are otherwise those of version 2.
    meta = json.loads((old / "zarr.json").read_text())
    meta["attributes"][schema.ATTR_SCHEMA_VERSION] = 1
    meta["consolidated_metadata"] = None
    (old / "zarr.json").write_text(json.dumps(meta))
    r = _run(old, tmp_path / "run", test_logs)
    assert r.exit_code == 0, r.stderr
    assert f"cache {old} is unchecked (schema version 1" in r.stderr, r.stderr
    assert "is unchecked (schema version" not in _run(src, tmp_path / "run2", test_logs).stderr
