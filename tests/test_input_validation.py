"""Build-time input validation on damaged copies of the synthetic world: nothing bad gets into a cache quietly.

Each test damages one thing in a copy of the session's demo world, builds it with the real build path (tiny
teacher, no decode workers) and checks that the damage is recorded with its named reason (frame table,
build report) or stops the build with an error naming the input, while what does not depend on the damage
is kept.
"""

from __future__ import annotations

import logging
import json
import os
import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr
from click.testing import CliRunner

from cache import schema
from cache.index import read_frames_table, read_samples_table
from cache.reader import CacheReader
from cache.verify import verify_cache
from pipeline.build import run_build
from pipeline.build_config import BuildConfig
from pipeline.cli import main
from navsim_io.errors import DuplicateTokenError, ImageError
from navsim_io.images import image_path_problem, load_image
from pipeline.errors import SplitError
from pipeline.splits import TIMESTAMP_STEP_TOLERANCE_S, load_scene_filter

CAMERAS = ("CAM_L0", "CAM_F0", "CAM_R0")


def _copy(ds, tmp_path: Path):
    """A copy of the demo world with the three cameras a sample uses (the others are never read)."""
    root = tmp_path / "data"
    others = [c for c in ("CAM_B0", "CAM_L1", "CAM_L2", "CAM_R1", "CAM_R2") if c not in CAMERAS]
    shutil.copytree(ds.root, root, ignore=shutil.ignore_patterns(*others))
    return type(ds)(**{**ds.__dict__, "root": root, "devkit_root": root / ds.devkit_root.name})


def _config(ds, out: Path, **kw) -> BuildConfig:
    return BuildConfig(out=str(out), split=ds.train_split, data_root=str(ds.root), devkit_root=str(ds.devkit_root),
                       teacher="tiny", teacher_options={"feature_dim": 16}, frames_per_shard=8, batch_size=4,
                       workers=0, preprocess=ds.preprocess_config(), progress=False, **kw)


def _pkl(ds, log: str) -> Path:
    return ds.root / "navsim_logs" / ds.data_split / f"{log}.pkl"


def _edit_log(ds, log: str, edit) -> Path:
    pkl = _pkl(ds, log)
    frames = pickle.loads(pkl.read_bytes())
    edit(frames)
    pkl.write_bytes(pickle.dumps(frames))
    return pkl


def _frame_row(out: Path, log: str) -> dict[int, int]:
    """log index -> stored frame index, for the frames of ``log``."""
    frames = read_frames_table(out)
    return {int(frames.log_index[i]): i for i in range(len(frames)) if frames.log[i] == log}


def _report(out: Path) -> dict:
    return json.loads((out / schema.BUILD_REPORT).read_text())


# ---------------------------------------------------------------------------------------------------
# Corrupt JPEG payloads


def _corrupt_payload(jpg: Path, n: int = 200, seed: int = 0) -> bytes:
    """``n`` bytes inside the entropy-coded data (after the start-of-scan header, before the end marker)
    replaced by random ones; the JPEG structure (markers, size, end marker) stays intact."""
    data = bytearray(jpg.read_bytes())
    sos = data.index(b"\xff\xda")
    start = sos + 2 + int.from_bytes(data[sos + 2:sos + 4], "big") + 500
    assert start + n < len(data) - 64
    data[start:start + n] = np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()
    jpg.write_bytes(bytes(data))
    return bytes(data)


@pytest.mark.slow
def test_corrupt_jpeg_payload_is_recorded_as_corrupt_image(demo_dataset, tmp_path):
    ds = _copy(demo_dataset, tmp_path)
    log = sorted(ds.train_logs)[0]
    rel = ds.logs[log].data_paths["CAM_F0"][5]
    jpg = ds.root / "sensor_blobs" / ds.data_split / rel
    damaged = _corrupt_payload(jpg)
    # A decoder that only prints libjpeg's warning returns an image of the right size: the damage is silent.
    assert cv2.imdecode(np.frombuffer(damaged, np.uint8), cv2.IMREAD_COLOR).shape[:2] == (270, 480)
    with pytest.raises(ImageError, match=r"corrupt JPEG data") as info:
        load_image(jpg.parent, jpg.name)
    assert str(jpg) in str(info.value)

    out = tmp_path / "c.zarr"
    run_build(_config(ds, out))
    frames = read_frames_table(out)
    row = _frame_row(out, log)[5]
    assert frames.reason[row] == schema.REASON_CORRUPT_IMAGE and not frames.valid[row]
    assert str(jpg) in frames.detail[row] and "corrupt JPEG data" in frames.detail[row]
    assert [f["frame"] for f in _report(out)["bad_input_frames"]] == [row]
    assert sum(frames.valid) == len(frames) - 1  # only that frame
    assert verify_cache(out).ok


# ---------------------------------------------------------------------------------------------------
# Duplicate tokens


def test_duplicate_token_in_a_log_or_across_logs_is_an_error_naming_both_entries(demo_dataset, tmp_path):
    ds = _copy(demo_dataset, tmp_path)
    a, b = sorted(ds.train_logs)
    original = pickle.loads(_pkl(ds, a).read_bytes())

    def same_log(frames):
        frames[7]["token"] = frames[3]["token"]

    pkl = _edit_log(ds, a, same_log)
    with pytest.raises(DuplicateTokenError) as info:
        run_build(_config(ds, tmp_path / "dup.zarr"))
    e = info.value
    assert (e.path, e.index, e.other_path, e.other_index) == (str(pkl), 3, str(pkl), 7)
    assert f"token {original[3]['token']}" in str(e) and "entries 3 and 7" in str(e) and str(pkl) in str(e)
    assert not (tmp_path / "dup.zarr").exists()

    pkl.write_bytes(pickle.dumps(original))
    token_a10 = original[10]["token"]

    def across(frames):
        frames[2]["token"] = token_a10

    pkl_b = _edit_log(ds, b, across)
    r = CliRunner().invoke(main, ["build", "--split", ds.train_split, "--data-root", str(ds.root), "--devkit-root",
                                  str(ds.devkit_root), "--out", str(tmp_path / "dup2.zarr"), "--teacher", "tiny",
                                  "--workers", "0", "--source-size", "480x270"], catch_exceptions=False)
    assert r.exit_code == 2
    line = r.stderr.strip().splitlines()[-1]
    assert str(pkl) in line and str(pkl_b) in line and "entry 10" in line and "entry 2" in line and token_a10 in line


# ---------------------------------------------------------------------------------------------------
# Timestamp steps


@pytest.mark.slow
def test_timestamp_gaps_and_swaps_exclude_the_windows_they_fall_in(demo_dataset, tmp_path, caplog):
    ds = _copy(demo_dataset, tmp_path)
    a, b = sorted(ds.train_logs)

    def gap(frames):  # 2.5 s between frames 11 and 12
        for f in frames[12:]:
            f["timestamp"] += 2_000_000

    def swap(frames):  # frames 15 and 16 swap their times
        frames[15]["timestamp"], frames[16]["timestamp"] = frames[16]["timestamp"], frames[15]["timestamp"]

    def jitter(frames):  # within one 20 Hz tick: fine
        frames[5]["timestamp"] += int(TIMESTAMP_STEP_TOLERANCE_S * 1e6) - 1000

    _edit_log(ds, a, gap)
    _edit_log(ds, b, lambda f: (swap(f), jitter(f)))
    out = tmp_path / "t.zarr"
    with caplog.at_level(logging.INFO, logger="pipeline"):
        run_build(_config(ds, out))
    messages = [r.getMessage() for r in caplog.records]
    # A sample (current frame c) spans log frames c-3 .. c+8; scenes have current frames 3 .. 9.
    gap_hit = [c for c in range(3, 10) if c - 3 <= 11 and c + 8 >= 12]  # 4 .. 9
    swap_hit = [c for c in range(3, 10) if c + 8 >= 15]  # 7 .. 9 (both steps 14->15->16->17 are off)
    want = {ds.logs[a].tokens[c] for c in gap_hit} | {ds.logs[b].tokens[c] for c in swap_hit}
    rep = _report(out)
    assert rep["num_excluded_samples"] == len(want) == 9
    assert rep["excluded_samples_by_reason"] == {schema.SAMPLE_REASON_TIMESTAMP_STEP: 9}
    assert {e["token"] for e in rep["excluded_samples"]} == want
    gap_detail = next(e["detail"] for e in rep["excluded_samples"] if e["token"] == ds.logs[a].tokens[4])
    assert str(_pkl(ds, a)) in gap_detail and "frames 11 -> 12" in gap_detail and "2.500 s apart" in gap_detail
    swap_detail = next(e["detail"] for e in rep["excluded_samples"] if e["token"] == ds.logs[b].tokens[9])
    assert "frames 14 -> 15" in swap_detail and "1.000 s apart" in swap_detail and "3 such steps" in swap_detail
    samples = read_samples_table(out)
    assert not want & set(samples.token) and len(samples) == 14 - 9
    plan_line = next(m for m in messages if m.startswith("plan:"))
    assert "9 scenes excluded (timestamp_step 9" in plan_line
    assert verify_cache(out).ok


# ---------------------------------------------------------------------------------------------------
# Scene filters


@pytest.mark.parametrize("text", ["", "# nothing here\n", "num_history_frames: 4\nhas_route: true\n"])
def test_scene_filter_naming_neither_logs_nor_tokens_is_an_error(demo_dataset, tmp_path, text):
    ds = demo_dataset
    path = tmp_path / "filter.yaml"
    path.write_text(text)
    with pytest.raises(SplitError, match="a scene filter must name logs or tokens") as info:
        load_scene_filter(path)
    assert str(path) in str(info.value)
    r = CliRunner().invoke(main, ["build", "--split-file", str(path), "--data-split", ds.data_split, "--data-root",
                                  str(ds.root), "--out", str(tmp_path / "x.zarr"), "--teacher", "tiny",
                                  "--source-size", "480x270"], catch_exceptions=False)
    assert r.exit_code == 2 and "a scene filter must name logs or tokens" in r.stderr and str(path) in r.stderr
    assert not (tmp_path / "x.zarr").exists()
    # Naming all logs on purpose, as NAVSIM's all_scenes.yaml does, and the demo splits' files still load.
    path.write_text(text + "log_names: null\ntokens: null\n")
    assert load_scene_filter(path).log_names is None
    for split in (ds.train_split, ds.test_split):
        assert load_scene_filter(ds.split_dir / "scene_filter" / f"{split}.yaml").log_names


# ---------------------------------------------------------------------------------------------------
# Image paths confined to the sensor root


@pytest.mark.slow
def test_image_paths_outside_the_sensor_root_are_recorded_and_never_read(demo_dataset, tmp_path):
    ds = _copy(demo_dataset, tmp_path)
    log = sorted(ds.train_logs)[0]
    sensor = ds.root / "sensor_blobs" / ds.data_split
    outside = tmp_path / "outside.jpg"  # a real, decodable image next to the data root
    shutil.copy(sensor / ds.logs[log].data_paths["CAM_F0"][6], outside)
    climbing = os.path.relpath(outside, sensor)  # ../../../outside.jpg

    def escape(frames):
        frames[6]["cams"]["CAM_F0"]["data_path"] = str(outside)
        frames[8]["cams"]["CAM_L0"]["data_path"] = climbing

    _edit_log(ds, log, escape)
    assert (sensor / climbing).resolve() == outside.resolve()  # the path does reach the file
    assert image_path_problem("CAM_F0/x.jpg") is None and image_path_problem("a/../CAM_F0/x.jpg") is None
    with pytest.raises(ImageError, match="absolute"):
        load_image(sensor, str(outside))

    out = tmp_path / "p.zarr"
    run_build(_config(ds, out))
    frames = read_frames_table(out)
    rows = _frame_row(out, log)
    for li, path in ((6, str(outside)), (8, climbing)):
        assert frames.reason[rows[li]] == schema.REASON_IMAGE_OUTSIDE_SENSOR_ROOT, li
        assert path in frames.detail[rows[li]]
    g = zarr.open_group(str(out), mode="r")
    assert not g[schema.IMAGES][rows[6]].any()  # nothing was decoded from it
    # The frames' poses still give the trajectories through them.
    assert np.isfinite(g[schema.GLOBAL_POSE][...][[rows[6], rows[8]]]).all()
    r = CacheReader(out)
    assert r.get_batch(range(len(r)))["trajectory_valid"].all()
    assert {f["reason"] for f in _report(out)["bad_input_frames"]} == {schema.REASON_IMAGE_OUTSIDE_SENSOR_ROOT}


# ---------------------------------------------------------------------------------------------------
# A bad field invalidates only what depends on it


@pytest.mark.slow
def test_a_bad_field_invalidates_only_what_depends_on_it(demo_dataset, tmp_path):
    ds = _copy(demo_dataset, tmp_path)
    log = sorted(ds.train_logs)[0]

    def damage(frames):
        del frames[12]["cams"]["CAM_R0"]  # a trajectory frame (and the +8 / +4 frame of some samples)
        frames[13]["ego_dynamic_state"] = np.array([np.nan, 0.0, 0.0, 0.0])
        frames[14]["cams"]["CAM_F0"]["cam_intrinsic"] = np.eye(4)
        del frames[6]["cams"]["CAM_L0"]  # the current frame of one sample

    _edit_log(ds, log, damage)
    out = tmp_path / "f.zarr"
    run_build(_config(ds, out))
    frames = read_frames_table(out)
    rows = _frame_row(out, log)
    assert [frames.reason[rows[li]] for li in (6, 12, 13, 14)] == [
        schema.REASON_MISSING_CAMERA, schema.REASON_MISSING_CAMERA, schema.REASON_OK, schema.REASON_BAD_FRAME]
    assert "ego_dynamic_state" in frames.detail[rows[13]] and frames.valid[rows[13]]  # its images are fine
    assert "CAM_R0" in frames.detail[rows[12]] and "CAM_F0" in frames.detail[rows[14]]
    r = CacheReader(out)
    g = zarr.open_group(str(out), mode="r")
    pose = g[schema.GLOBAL_POSE][...]
    assert np.isfinite(pose[[rows[li] for li in (6, 12, 13, 14)]]).all()  # every pose survives
    ego = g[schema.EGO_STATUS][...]
    assert np.isnan(ego[rows[13]]).all() and np.isfinite(ego[[rows[6], rows[12], rows[14]]]).all()
    b = r.get_batch(range(len(r)))
    truth = ds.logs[log]
    mine = [i for i, t in enumerate(r.tokens) if t in truth.tokens]
    assert len(mine) == 7 and b["trajectory_valid"][mine].all()  # no trajectory lost (3 of 7 were before)
    sf = read_samples_table(out).frame_indices
    for li in (6, 12, 14):  # no images: masked wherever a sample uses it
        assert not b["frame_mask"][sf == rows[li]].any()
    assert b["frame_mask"][sf == rows[13]].all() and not b["ego_valid"][sf == rows[13]].any()
    cur6 = truth.tokens.index(r.tokens[mine[3]])
    assert cur6 == 6 and not b["frame_mask"][mine[3], r.layout.current_offset_index]  # not a usable current frame
    rep = _report(out)
    assert rep["num_frames_without_ego_status"] == 1 and rep["frames_without_ego_status"][0]["frame"] == rows[13]
    assert verify_cache(out).ok


@pytest.mark.slow
def test_the_build_summary_counts_the_frames_that_got_a_recorded_problem(demo_dataset, tmp_path):
    """A frame whose ego dynamics are non-finite keeps reason ``ok`` (its images are fine) and was listed only
    in build_report.json while the console said ``frames: ok ...``: the summary counts every frame with a
    recorded problem, by reason, the ok ones by what they lost."""
    ds = _copy(demo_dataset, tmp_path)
    log = sorted(ds.train_logs)[0]

    def damage(frames):
        frames[13]["ego_dynamic_state"] = np.array([np.nan, 0.0, 0.0, 0.0])  # ok, without an ego status
        frames[11]["roadblock_ids"] = None  # ok, without a route
        del frames[12]["cams"]["CAM_R0"]  # missing_camera

    _edit_log(ds, log, damage)
    out = tmp_path / "s.zarr"
    w, h = ds.image_size
    r = CliRunner().invoke(main, ["build", "--split", ds.train_split, "--data-root", str(ds.root), "--devkit-root",
                                  str(ds.devkit_root), "--out", str(out), "--teacher", "tiny", "--teacher-option",
                                  "feature_dim=16", "--frames-per-shard", "8", "--workers", "0", "--source-size",
                                  f"{w}x{h}"], prog_name="wam-cache")
    assert r.exit_code == 0, (r.output, r.exception)
    lines = r.stderr.splitlines()
    frames_line = next(line for line in lines if line.startswith("  frames: "))
    assert "missing_camera 1" in frames_line, r.stderr
    recorded = [line for line in lines if "recorded problem" in line]
    assert len(recorded) == 1, r.stderr
    assert "3 frames" in recorded[0] and "missing_camera 1" in recorded[0], recorded[0]
    assert "ok without ego status 1" in recorded[0] and "ok without route 1" in recorded[0], recorded[0]
    assert schema.BUILD_REPORT in recorded[0], recorded[0]
    assert _report(out)["num_frames_without_ego_status"] == 1
