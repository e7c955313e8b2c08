"""``wam-cache build`` on the synthetic world: real logs, real JPEGs, real processes.

Features equal the teacher run on the stored crops; a SIGKILLed build resumes bit-identical to a clean one;
several --shard-index processes give the same shard bytes as one; bad input is recorded (or, with --strict,
fails naming the file and token) and nothing already written is lost.
"""

from __future__ import annotations

import logging
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from cache import schema
from wamcore import faults
from cache.index import read_frames_table, read_samples_table
from cache.reader import CacheReader
from cache.shard_writer import CacheWriter
from cache.verify import verify_cache
from pipeline.build import run_build
from pipeline.build_config import BuildConfig
from cache.preprocess import adjust_intrinsics, preprocess_image
from navsim_io.images import load_image
from pipeline.errors import BuildInputError
from wamcore.rigid import relative_cam2world

WAM = str(Path(sys.executable).with_name("wam-cache"))
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}  # same thread count in every build process: same bits
FPS = 3  # frames per shard: 36 frames -> 12 shards


def cli_args(ds, out, *extra):
    w, h = ds.image_size
    return [WAM, "build", "--split", ds.train_split, "--data-root", str(ds.root), "--devkit-root",
            str(ds.devkit_root), "--out", str(out), "--teacher", "tiny", "--teacher-option", "feature_dim=64",
            "--frames-per-shard", str(FPS), "--batch-size", "4", "--workers", "1", "--source-size", f"{w}x{h}",
            *extra]


def config(ds, out, **kw):
    return BuildConfig(out=str(out), split=ds.train_split, data_root=str(ds.root), devkit_root=str(ds.devkit_root),
                       teacher="tiny", teacher_options={"feature_dim": 64}, frames_per_shard=FPS, batch_size=4,
                       preprocess=ds.preprocess_config(), progress=False, **kw)


def _expected_xy(log, cur):
    """The generator's future positions in the current ego frame (NAVSIM SE(2) convention)."""
    x0, y0, h0 = log.poses[cur]
    d = log.poses[cur + 1 : cur + 9, :2] - (x0, y0)
    c, s = np.cos(h0), np.sin(h0)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def shard_files(store: Path) -> dict[str, bytes]:
    out = {}
    for name in schema.SHARD_ARRAYS:
        for p in sorted((store / name / "c").rglob("*")):
            if p.is_file():
                out[p.relative_to(store).as_posix()] = p.read_bytes()
    return out


@pytest.fixture(scope="module")
def clean_build(demo_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "clean.zarr"
    r = subprocess.run(cli_args(demo_dataset, out), env=ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "license: Apache-2.0" in r.stderr and "frames/s" in r.stderr and "ETA" in r.stderr
    return out


@pytest.mark.slow
def test_build_stores_teacher_features_of_the_stored_crops(demo_dataset, tmp_path):
    from pipeline.teachers.base import build_teacher

    ds = demo_dataset
    out = tmp_path / "c.zarr"
    result = run_build(config(ds, out, workers=2))
    assert result.finalized and result.statuses == {"ok": result.frames_written}
    r = CacheReader(out)
    frames = read_frames_table(out)
    # Dedupe: each (log, frame) once, in (log, timestamp) order; samples point at the right log frames.
    keys = list(zip(frames.log, frames.log_index.tolist()))
    assert len(set(keys)) == len(keys) == r.layout.num_frames and keys == sorted(keys)
    assert len(r) == 2 * (20 - 14 + 1)  # 2 train logs x 7 NAVSIM windows
    samples = read_samples_table(out)
    batch = r.get_batch(range(len(r)))
    refs = 0
    for i, token in enumerate(r.tokens):
        log = ds.logs[samples.log[i]]
        cur = log.tokens.index(token)
        for t, off in enumerate(r.layout.frame_offsets):
            f = samples.frame_indices[i, t]
            if 0 <= cur + off < len(log.tokens):
                assert frames.token[f] == log.tokens[cur + off] and batch["frame_mask"][i, t]
                refs += 1
            else:
                assert f == -1 and not batch["frame_mask"][i, t]
        assert batch["command"][i] == log.commands[cur]
        np.testing.assert_allclose(batch["trajectory"][i][:, :2], _expected_xy(log, cur), atol=1e-4)
    assert refs > r.layout.num_frames  # overlapping samples share frames

    # The stored crops are the real pixels: decode + the paper's resize/crop of the JPEG.
    pp = ds.preprocess_config()
    f = 4
    log = ds.logs[frames.log[f]]
    stored = zarr.open_group(str(out), mode="r")  # plain zarr: what a user of the cache sees
    for m, cam in enumerate(r.layout.cameras):
        img = load_image(ds.sensor_root, log.data_paths[cam][frames.log_index[f]])
        np.testing.assert_array_equal(stored["images"][f, m], preprocess_image(img, pp))
        np.testing.assert_allclose(stored[schema.INTRINSICS][f, m], adjust_intrinsics(ds.rig[cam].intrinsic, pp),
                                   rtol=1e-6)
    # Features = the teacher run directly on those crops with K' and camera-to-world relative to view 0.
    teacher = build_teacher("tiny", feature_dim=64)
    sel = [0, 4, 17, 30]
    imgs = np.stack([stored["images"][i] for i in sel])
    k = stored[schema.INTRINSICS][sel]
    c2w = np.stack([relative_cam2world(stored[schema.CAM2EGO][i]) for i in sel]).astype(np.float32)
    import torch

    direct = teacher(torch.from_numpy(imgs), torch.from_numpy(k), torch.from_numpy(c2w)).numpy()  # (4, M, S, D)
    feats = np.stack([stored["features"][i] for i in sel]).astype(np.float32)
    assert feats.shape == (4, 3, 512, 64)
    np.testing.assert_allclose(feats, direct, rtol=2e-3, atol=2e-3)  # fp16 storage rounding
    assert not np.array_equal(feats[0], feats[1])


@pytest.mark.slow
def test_sigkill_then_resume_is_bit_identical(demo_dataset, clean_build, tmp_path):
    out = tmp_path / "killed.zarr"
    proc = subprocess.Popen(cli_args(demo_dataset, out), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while not list((out / schema.DONE_DIR).glob("shard_*.json")) and time.time() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    done = CacheWriter(out).done_shards()
    total = CacheWriter(out).num_shards
    assert 1 <= len(done) < total and not (out / schema.MANIFEST).exists()
    # A shard caught mid-write has no marker; make one certainly partial: garbage bytes, no marker.
    victim = next(k for k in range(total) if k not in done)
    junk = out / schema.shard_chunk_key(CacheWriter(out).specs[schema.FEATURES], victim)
    junk.parent.mkdir(parents=True, exist_ok=True)
    junk.write_bytes(b"half a shard")
    r = subprocess.run(cli_args(demo_dataset, out), env=ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"{len(done)} already done" in r.stderr
    assert shard_files(out) == shard_files(clean_build)
    assert verify_cache(out).ok
    a, b = CacheReader(out), CacheReader(clean_build)
    np.testing.assert_array_equal(a.get_batch(range(len(a)))["features"], b.get_batch(range(len(b)))["features"])


# Named crash points (wamcore.faults): before the temp file is written, before and after each rename, of a
# shard object, a shard's done marker, and the index and manifest that finalize writes last.
KILL_POINTS = [
    "before_write:*/features/c/*@3",
    "before_rename:*/images/c/*@4",
    "after_rename:*/features/c/*@5",
    "before_rename:*/_done/shard_*.json@2",
    "after_rename:*/_done/shard_*.json@6",
    "before_rename:*/index/samples.parquet",  # mid-finalize
    "before_rename:*/manifest.json",  # finalize's last write
    "after_rename:*/manifest.json",
]


def _store_files(store: Path) -> set[str]:
    return {p.relative_to(store).as_posix() for p in store.rglob("*") if p.is_file()}


@pytest.mark.slow
@pytest.mark.parametrize("point", KILL_POINTS)
def test_kill_at_a_named_point_then_resume_is_bit_identical(demo_dataset, clean_build, tmp_path, point):
    """SIGKILL at each named write/rename point, then resume: the store is the clean build's, byte for byte,
    with no temp file left; a kill after the manifest's rename leaves a finished store the resume keeps."""
    out = tmp_path / "killed.zarr"
    killed = subprocess.run(cli_args(demo_dataset, out), env={**ENV, faults.ENV_VAR: point}, capture_output=True,
                            text=True, timeout=300)
    assert killed.returncode == -signal.SIGKILL, (point, killed.returncode, killed.stderr[-2000:])
    r = subprocess.run(cli_args(demo_dataset, out), env=ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert shard_files(out) == shard_files(clean_build)
    assert _store_files(out) == _store_files(clean_build)  # nothing missing, no temp file left over
    for name in ("index/frames.parquet", "index/samples.parquet", "zarr.json"):
        assert (out / name).read_bytes() == (clean_build / name).read_bytes(), name
    assert verify_cache(out).ok


@pytest.mark.slow
def test_a_killed_decode_worker_stops_the_build_naming_it_and_a_rerun_resumes(demo_dataset, clean_build, tmp_path):
    """A decode worker SIGKILLed mid-build (the OOM killer's way) broke the pool with "A child process terminated
    abruptly", naming no worker and not saying how to go on: the build stops with one line naming the worker's
    pid and the shard and saying that the same command resumes; it does, bit-identical to a clean build."""
    out = tmp_path / "broken.zarr"
    frame = 20  # shard 6 of 12: shards before it are written and kept
    killed = subprocess.run(cli_args(demo_dataset, out), env={**ENV, faults.ENV_VAR: f"decode:{frame}"},
                            capture_output=True, text=True, timeout=300)
    assert killed.returncode == 2, (killed.returncode, killed.stderr[-3000:])
    assert "Traceback" not in killed.stderr and "terminated abruptly" not in killed.stderr, killed.stderr[-3000:]
    errors = [line for line in killed.stderr.splitlines() if line.startswith("wam-cache: error: ")]
    assert len(errors) == 1 and killed.stderr.rstrip().endswith(errors[0]), killed.stderr[-3000:]
    done = CacheWriter(out).done_shards()  # the shards before the one being built (decoding runs ahead)
    assert done == list(range(len(done))) and 1 <= len(done) <= frame // FPS, done
    assert not (out / schema.MANIFEST).exists()
    line = errors[0]
    assert str(out) in line and "decode worker" in line and "killed by signal SIGKILL" in line, line
    assert re.search(r"pid \d+", line) and f"shard {len(done)} " in line, line
    assert "re-run the same command to resume" in line, line
    r = subprocess.run(cli_args(demo_dataset, out), env=ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"{len(done)} already done" in r.stderr, r.stderr
    assert shard_files(out) == shard_files(clean_build)
    assert verify_cache(out).ok


@pytest.mark.slow
def test_rerun_over_a_finished_cache_says_nothing_to_do(demo_dataset, clean_build, tmp_path):
    out = tmp_path / "again.zarr"
    shutil.copytree(clean_build, out)
    r = subprocess.run(cli_args(demo_dataset, out), env=ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "nothing to do this run: 12/12 owned shards already done" in r.stderr, r.stderr
    assert "frames/s" not in r.stderr and "over 0.0 s" not in r.stderr, r.stderr  # no rate over no work
    assert shard_files(out) == shard_files(clean_build)


@pytest.mark.slow
def test_parallel_shard_writers_give_the_same_bytes(demo_dataset, clean_build, tmp_path):
    out = tmp_path / "par.zarr"
    procs = [subprocess.Popen(cli_args(demo_dataset, out, "--num-shards", "3", "--shard-index", str(k)), env=ENV,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for k in range(3)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err.decode()
    r = subprocess.run([WAM, "finalize", str(out)], env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert shard_files(out) == shard_files(clean_build)
    arrays = schema.array_specs(CacheReader(clean_build).layout)  # every array of this store
    for meta in ("zarr.json", *(f"{n}/zarr.json" for n in arrays)):
        assert (out / meta).read_bytes() == (clean_build / meta).read_bytes(), meta
    assert verify_cache(out).ok


def _bad_copy(ds, tmp_path):
    """A copy of the train logs with: frame 4 CAM_L0 JPEG truncated, frame 6 CAM_R0 deleted (both are
    history/current frames), all images of frame 17 deleted (used only as a +8 future frame: like navtrain),
    and a NaN pose on frame 12 (a trajectory frame)."""
    root = tmp_path / "data"
    shutil.copytree(ds.root, root, ignore=shutil.ignore_patterns("CAM_B0", "CAM_L1", "CAM_L2", "CAM_R1", "CAM_R2"))
    log = ds.train_logs[0]
    truth = ds.logs[log]
    sensor = root / "sensor_blobs" / ds.data_split
    jpg = sensor / truth.data_paths["CAM_L0"][4]
    jpg.write_bytes(jpg.read_bytes()[: len(jpg.read_bytes()) // 2])
    (sensor / truth.data_paths["CAM_R0"][6]).unlink()
    for cam in ("CAM_L0", "CAM_F0", "CAM_R0"):
        (sensor / truth.data_paths[cam][17]).unlink()
    pkl = root / "navsim_logs" / ds.data_split / f"{log}.pkl"
    frames = pickle.loads(pkl.read_bytes())
    frames[12]["ego2global_translation"] = np.array([np.nan, 0.0, 0.0])
    pkl.write_bytes(pickle.dumps(frames))
    bad = type(ds)(**{**ds.__dict__, "root": root, "devkit_root": root / ds.devkit_root.name})
    return bad, log, truth, jpg, pkl


@pytest.mark.slow
def test_bad_input_is_recorded_and_strict_fails_naming_it(demo_dataset, tmp_path, caplog):
    ds, log, truth, jpg, pkl = _bad_copy(demo_dataset, tmp_path)
    out = tmp_path / "bad.zarr"
    with caplog.at_level(logging.INFO, logger="pipeline"):
        result = run_build(config(ds, out, workers=0))
    messages = [r.getMessage() for r in caplog.records if r.name == "pipeline.build"]
    assert result.finalized
    frames = read_frames_table(out)
    where = {frames.log_index[i]: i for i in range(len(frames)) if frames.log[i] == log}
    reason = {li: frames.reason[where[li]] for li in (4, 6, 12, 17)}
    assert reason == {4: "corrupt_image", 6: "missing_image", 12: "nonfinite_pose", 17: "no_images"}
    assert str(jpg) in frames.detail[where[4]] and "truncated" in frames.detail[where[4]]
    assert truth.data_paths["CAM_R0"][6] in frames.detail[where[6]]
    assert str(pkl) in frames.detail[where[12]] and truth.tokens[12] in frames.detail[where[12]]
    assert sum(frames.valid) == len(frames) - 4
    summary = messages[-1]
    assert "corrupt_image 1" in summary and "no_images 1" in summary and "nonfinite_pose 1" in summary
    report = verify_cache(out)
    assert report.ok, report.summary()  # invalid frames are recorded, not corruption
    # Shard buffers are reused across shards: what an invalid frame stores must not be an earlier shard's.
    g = zarr.open_group(str(out), mode="r")
    for li in (4, 6, 12, 17):
        assert np.isnan(g[schema.FEATURES][where[li]]).all(), li
    for li in (12, 17):  # never decoded: no pixels at all
        assert not g[schema.IMAGES][where[li]].any(), li
    m_r0 = list(CacheReader(out).layout.cameras).index("CAM_R0")
    assert not g[schema.IMAGES][where[6]][m_r0].any()  # the missing camera of frame 6
    assert g[schema.IMAGES][where[6]].any()  # its other cameras decoded
    import json

    rep = json.loads((out / schema.BUILD_REPORT).read_text())
    assert rep["num_frames_without_images"] == 1 and rep["num_bad_input_frames"] == 3
    assert {f["reason"] for f in rep["bad_input_frames"]} == {"corrupt_image", "missing_image", "nonfinite_pose"}
    # Samples keep the frames masked; a trajectory through the NaN pose is flagged, not handed out as NaN.
    r = CacheReader(out)
    b = r.get_batch(range(len(r)))
    sf = read_samples_table(out).frame_indices
    for li in (4, 6, 12, 17):
        uses = sf == where[li]
        assert uses.any() and not b["frame_mask"][uses].any()
    cur = [truth.tokens.index(t) if t in truth.tokens else -99 for t in r.tokens]
    through_nan = [i for i, c in enumerate(cur) if c < 12 <= c + 8]
    assert through_nan and not b["trajectory_valid"][through_nan].any()
    assert np.isfinite(b["trajectory"]).all()

    # --strict: the NaN pose is known from the log alone, so it fails before anything is written.
    with pytest.raises(BuildInputError, match=rf"nonfinite_pose.*{pkl.name}.*token {truth.tokens[12]}|"
                                              rf"token {truth.tokens[12]}.*nonfinite_pose.*{pkl.name}"):
        run_build(config(ds, tmp_path / "strict.zarr", workers=0, strict=True))
    assert not (tmp_path / "strict.zarr").exists()
    # Without it, strict stops at the corrupt JPEG (shard 1), after shard 0 is safely written.
    frames_raw = pickle.loads(pkl.read_bytes())
    frames_raw[12]["ego2global_translation"] = np.array([0.0, 0.0, 0.0]) + frames_raw[11]["ego2global_translation"]
    pkl.write_bytes(pickle.dumps(frames_raw))
    with pytest.raises(BuildInputError, match=rf"token {truth.tokens[4]}.*corrupt_image.*{jpg.name}"):
        run_build(config(ds, tmp_path / "strict2.zarr", workers=0, strict=True))
    w = CacheWriter(tmp_path / "strict2.zarr")
    assert w.done_shards() == [0] and not (tmp_path / "strict2.zarr" / schema.MANIFEST).exists()
