"""``wam-cache import-release``: caches in both layouts the public Latent-WAM release writes, made here with
real safetensors, Parquet, gzip pickles and a SHA-256 manifest, imported through the real CLI.

Checked: the result passes `wam-cache verify`; each frame's crops are the source's (sharded: byte for byte;
v1: our preprocessing of the raw frames); features are the source's tokens 7.. within the cast error the
report states; shared frames are stored once; ego status and trajectories land in our sample contract's
columns; a flipped byte in a source shard is refused naming the file and both digests; pickles are refused
without --trust-pickle; a SIGKILLed import resumes to the same bytes.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import safetensors.numpy
import safetensors.torch
import torch
import zarr
from click.testing import CliRunner

from cache import schema
from cache.index import read_frames_table, read_samples_table
from cache.preprocess import PreprocessConfig, preprocess_image
from cache.quant import dequantize
from cache.sample import ACCELERATION_SLICE, CAMERAS, COMMAND_NAMES, COMMAND_SLICE, VELOCITY_SLICE
from cache.shard_writer import CacheWriter
from pipeline import import_release as ir
from pipeline.cli import main
from wamcore import faults

WAM = str(Path(sys.executable).with_name("wam-cache"))
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
D = 64  # teacher feature size (the release's WorldMirror has 2048)
TOKENS = ir.PATCH_START + ir.NUM_PATCHES  # 519 per view
OFFSETS = (-3, 0, 4, 8)
OFFSETS_S = [-1.5, 0.0, 2.0, 4.0]
SAMPLES = {"log-a": (3, 7), "log-b": (3,)}  # current frame of each sample, by log: log-a's two share 2 frames
RAW_HW = (270, 480)  # the v1 layout's raw camera frames (NAVSIM's are 1080x1920; small here)
RELEASE_FPS = 4  # frames per release shard: 10 frames -> 3 shards
FPS = 3  # frames per shard of ours: 4 shards, none aligned with the release's
WEIGHTS_SHA = "ab" * 32


@dataclass
class Frame:
    token: str
    log: str
    index: int
    timestamp: int
    image: np.ndarray  # (3, 224, 448, 3) uint8 crops (sharded layout)
    raw: np.ndarray  # (3, 270, 480, 3) uint8 raw frames (v1 layout)
    geometry: np.ndarray  # (3, 519, D) float32
    command: int
    dynamics: tuple[float, float, float, float]  # vx, vy, ax, ay

    @property
    def ego(self) -> np.ndarray:  # the release's row: command one-hot, vx, vy, ax, ay
        one_hot = np.eye(4, dtype=np.float32)[self.command]
        return np.concatenate([one_hot, np.asarray(self.dynamics, np.float32)])


@dataclass
class Sample:
    token: str
    log: str
    frames: list[str]  # frame tokens at OFFSETS
    trajectory: np.ndarray  # (8, 3) float32


def _token(log: str, i: int) -> str:
    return hashlib.md5(f"{log}/{i}".encode()).hexdigest()[:16]


def _world(seed: int = 3) -> tuple[dict[str, Frame], list[Sample]]:
    rng = np.random.default_rng(seed)
    frames: dict[str, Frame] = {}
    samples = []
    for n, (log, currents) in enumerate(SAMPLES.items()):
        for i in sorted({c + o for c in currents for o in OFFSETS}):
            geometry = rng.standard_normal((3, TOKENS, D)).astype(np.float32)
            geometry[..., :2] *= 60.0  # outlier channels, as ViTs have
            frames[_token(log, i)] = Frame(
                _token(log, i), log, i, 1_620_000_000_000_000 + n * 10**9 + i * 500_000,
                rng.integers(0, 256, (3, 224, 448, 3), dtype=np.uint8),
                rng.integers(0, 256, (3, *RAW_HW, 3), dtype=np.uint8), geometry, i % 3,
                (5.0 + i, 0.1 * i, -0.5 + 0.01 * i, 0.02 * i))
        for c in currents:
            samples.append(Sample(_token(log, c), log, [_token(log, c + o) for o in OFFSETS],
                                  rng.standard_normal((8, 3)).astype(np.float32)))
    return frames, samples


def _record(root: Path, rel: str, shape: list[int], dtype: str) -> dict:
    data = (root / rel).read_bytes()
    return {"path": rel, "size_bytes": len(data), "sha256": hashlib.sha256(data).hexdigest(), "shape": shape,
            "dtype": dtype}


def _parquet(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="zstd")


def write_sharded_release(root: Path, frames: dict[str, Frame], samples: list[Sample]) -> None:
    """The release's sharded layout: safetensors shards, Parquet indexes, schema and SHA-256 manifest."""
    ordered = sorted(frames.values(), key=lambda f: (f.log, f.timestamp, f.token))
    groups = [ordered[i : i + RELEASE_FPS] for i in range(0, len(ordered), RELEASE_FPS)]
    fingerprint = {
        "dataset": {"name": "NAVSIM", "version": "2.1.2", "split": "navtrain"}, "plan_sha256": "cd" * 32,
        "sample_count": len(samples), "logs": sorted(SAMPLES), "time_offsets_s": OFFSETS_S,
        "camera_names": list(ir.RELEASE_CAMERAS),
        "preprocessing": {"revision": 1, "resize_size": [256, 455], "crop_size": [224, 448],
                          "interpolation": "torch_bicubic_antialias"},
        "worldmirror": {"model_id": ir.WORLDMIRROR_MODEL_ID, "weights_sha256": WEIGHTS_SHA, "patch_start_index": 7},
        "geometry": {"shape_per_frame": [3, TOKENS, D], "dtype": "float32"}}
    fp_sha = hashlib.sha256(ir.release_canonical_json(fingerprint)).hexdigest()
    shards = []
    for k, group in enumerate(groups):
        (root / "images").mkdir(parents=True, exist_ok=True)
        (root / "geometry").mkdir(parents=True, exist_ok=True)
        img, geo = f"images/shard-{k:06d}.safetensors", f"geometry/shard-{k:06d}.safetensors"
        safetensors.numpy.save_file({"images": np.stack([f.image for f in group])}, root / img)
        safetensors.torch.save_file({"geometry": torch.from_numpy(np.stack([f.geometry for f in group])),
                                     "ego_status": torch.from_numpy(np.stack([f.ego for f in group]))}, root / geo)
        n, tokens = len(group), [f.token for f in group]
        shards.append({"id": k, "frame_count": n, "cache_fingerprint_sha256": fp_sha,
                       "frame_tokens_sha256": hashlib.sha256(ir.release_canonical_json(tokens)).hexdigest(),
                       "first_frame_token": tokens[0], "last_frame_token": tokens[-1],
                       "images": _record(root, img, [n, 3, 224, 448, 3], "uint8"),
                       "geometry": _record(root, geo, [n, 3, TOKENS, D], "float32"),
                       "ego_status": {"shape": [n, 8], "dtype": "float32"}})
    where = {f.token: (k, r) for k, g in enumerate(groups) for r, f in enumerate(g)}
    _parquet(root / "meta/frames.parquet", pa.table({
        "token": [f.token for f in ordered], "log_name": [f.log for f in ordered],
        "timestamp": pa.array([f.timestamp for f in ordered], pa.int64()),
        "shard_id": pa.array([where[f.token][0] for f in ordered], pa.int32()),
        "row_index": pa.array([where[f.token][1] for f in ordered], pa.int32())}))
    _parquet(root / "meta/samples.parquet", pa.table({
        "token": [s.token for s in samples], "log_name": [s.log for s in samples],
        "frame_tokens": [s.frames for s in samples],
        "trajectory": pa.array([s.trajectory.reshape(-1).tolist() for s in samples], pa.list_(pa.float32()))}))
    (root / "schema.json").write_text(json.dumps({**ir.RELEASE_SCHEMA, "time_offsets_s": OFFSETS_S}, indent=2))
    manifest = {"format": ir.RELEASE_FORMAT, "schema_revision": 1, "status": "complete",
                "frames_per_shard": RELEASE_FPS, "frame_count": len(ordered), "sample_count": len(samples),
                "fingerprint": fingerprint, "fingerprint_sha256": fp_sha,
                "schema": _record(root, "schema.json", [1], "uint8"),
                "indices": {"frames": _record(root, "meta/frames.parquet", [len(ordered)], "uint8"),
                            "samples": _record(root, "meta/samples.parquet", [len(samples)], "uint8")},
                "shards": shards}
    (root / ir.RELEASE_MANIFEST).write_text(json.dumps(manifest, sort_keys=True, indent=2))


def write_v1_release(root: Path, frames: dict[str, Frame], samples: list[Sample]) -> None:
    """The release's v1 layout: one gzip pickle of torch tensors per sample (raw frames), one of its target."""
    for s in samples:
        folder = root / s.log / s.token
        folder.mkdir(parents=True)
        fs = [frames[t] for t in s.frames]
        features = {"images": torch.from_numpy(np.stack([f.raw for f in fs])),
                    "ego_status": torch.from_numpy(np.stack([f.ego for f in fs])),
                    "geometry": torch.from_numpy(np.stack([f.geometry for f in fs])),
                    "schema_version": torch.tensor(1)}
        for name, obj in ((ir.V1_FEATURES, features), (ir.V1_TARGETS, {"trajectory": torch.from_numpy(s.trajectory)})):
            with gzip.open(folder / name, "wb", compresslevel=1) as f:
                pickle.dump(obj, f)


def cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False, prog_name="wam-cache")


def error_lines(result) -> list[str]:
    return [line for line in result.stderr.splitlines() if line.startswith("wam-cache: error: ")]


@pytest.fixture(scope="module")
def world():
    return _world()


@pytest.fixture(scope="module")
def sharded_src(world, tmp_path_factory):
    root = tmp_path_factory.mktemp("release") / "sharded"
    write_sharded_release(root, *world)
    return root


@pytest.fixture(scope="module")
def v1_src(world, tmp_path_factory):
    root = tmp_path_factory.mktemp("release") / "v1"
    write_v1_release(root, *world)
    return root


@pytest.fixture(scope="module")
def sharded_import(sharded_src, tmp_path_factory):
    out = tmp_path_factory.mktemp("imported") / "sharded.zarr"
    r = cli("import-release", sharded_src, "--out", out, "--frames-per-shard", FPS, "--workers", 1)
    assert r.exit_code == 0, r.output
    return out, r


def _cast_report(out: Path) -> dict:
    return json.loads((out / schema.BUILD_REPORT).read_text())["import"]["cast_error"]


def _check_verify(out: Path) -> None:
    v = cli("verify", out)
    assert v.exit_code == 0 and ": OK" in v.output, v.output


def _check_samples(out: Path, frames: dict[str, Frame], samples: list[Sample]) -> None:
    """Trajectories from the release, frame references by token, the command of the current frame's one-hot."""
    table, ftable = read_samples_table(out), read_frames_table(out)
    assert sorted(table.token) == sorted(s.token for s in samples)
    for i, token in enumerate(table.token):
        s = next(s for s in samples if s.token == token)
        np.testing.assert_array_equal(table.trajectory[i], s.trajectory)
        cur = frames[s.frames[OFFSETS.index(0)]]
        assert table.command[i] == cur.command
        tokens = [ftable.token[f] for f in table.frame_indices[i]]
        assert tokens[OFFSETS.index(0)] == token and table.log[i] == s.log
        if all(not t.startswith(ir.V1_FRAME_PREFIX) for t in tokens):
            assert tokens == s.frames


def _check_ego(stored: np.ndarray, f: Frame) -> None:
    """Our sample contract's columns, by name: command one-hot (left, forward, right, unknown), velocity,
    acceleration."""
    assert COMMAND_NAMES[int(np.argmax(stored[COMMAND_SLICE]))] == COMMAND_NAMES[f.command]
    np.testing.assert_array_equal(stored[COMMAND_SLICE], np.eye(4, dtype=np.float32)[f.command])
    np.testing.assert_array_equal(stored[VELOCITY_SLICE], np.float32(f.dynamics[:2]))
    np.testing.assert_array_equal(stored[ACCELERATION_SLICE], np.float32(f.dynamics[2:]))


def test_sharded_release_is_imported_exactly_and_verifies(world, sharded_import, tmp_path):
    frames, samples = world
    out, r = sharded_import
    _check_verify(out)
    ftable = read_frames_table(out)
    expected = sorted(frames.values(), key=lambda f: (f.log, f.timestamp))
    assert ftable.token == [f.token for f in expected]  # each unique frame once: 10 frames for 12 references
    assert len(ftable) == 10 and sum(len(s.frames) for s in samples) == 12
    g = zarr.open_group(str(out), mode="r")
    assert g.attrs["layout"]["cameras"] == list(CAMERAS)
    report = _cast_report(out)
    worst = 0.0
    for i, f in enumerate(expected):
        np.testing.assert_array_equal(g["images"][i], f.image)  # the release's crops, byte for byte
        stored = g["features"][i]
        np.testing.assert_array_equal(stored, f.geometry[:, ir.PATCH_START:].astype(np.float16))
        worst = max(worst, float(np.abs(stored.astype(np.float64) - f.geometry[:, ir.PATCH_START:]).max()))
        _check_ego(g["ego_status"][i], f)
        assert g["timestamp"][i] == f.timestamp
    assert worst == report["max_abs_error"] and report["tokens"] == 10 * 3 * ir.NUM_PATCHES
    assert 0 < report["max_rel_error"] < 1e-3 and report["min_token_cosine"] > 0.999999
    assert np.isnan(g["intrinsics"][...]).all() and np.isnan(g["cam2ego"][...]).all()
    _check_samples(out, frames, samples)
    teacher, pre, source = g.attrs["teacher"], g.attrs["preprocess"], g.attrs["source"]
    assert teacher["weights_sha256"] == WEIGHTS_SHA and teacher["source"] == ir.WORLDMIRROR_MODEL_ID
    assert teacher["patch_start_idx"] == 7 and teacher["feature_dim"] == D
    assert pre["interpolation"] == "torch_bicubic_antialias" and pre["resize_size_wh"] == [455, 256]
    assert set(source["not_in_release"]) == set(ir.NOT_IN_RELEASE)
    assert "max abs error" in r.stderr and "worst token cosine" in r.stderr and "ETA" in r.stderr, r.stderr
    assert cli("inspect", out).exit_code == 0
    # No calibration to project the trajectory with: the crops are drawn alone (not a singular-matrix error).
    png = tmp_path / "sample.png"
    rendered = cli("inspect", out, "--render", 0, "--out", png)
    assert rendered.exit_code == 0 and png.is_file() and "0 trajectory points" in rendered.stderr, rendered.output


def test_int8_features_are_within_the_reported_cast_error(world, sharded_src, tmp_path):
    frames, _ = world
    out = tmp_path / "int8.zarr"
    r = cli("import-release", sharded_src, "--out", out, "--feature-dtype", "int8", "--frames-per-shard", 4,
            "--workers", 1)
    assert r.exit_code == 0, r.output
    _check_verify(out)
    g, report = zarr.open_group(str(out), mode="r"), _cast_report(out)
    worst, cos = 0.0, 1.0
    for i, token in enumerate(read_frames_table(out).token):
        x = frames[token].geometry[:, ir.PATCH_START:].astype(np.float64)  # (3, 512, D)
        s, c = g["feature_scale"][i], g["feature_channel_scale"][i]
        y = dequantize(g["features"][i], s, c).astype(np.float64)
        err = np.abs(y - x)
        assert (err <= s[..., None] * c[:, None, :] * 0.5 * (1 + 1e-5) + 1e-7).all()  # half a code step
        worst = max(worst, float(err.max()))
        cos = min(cos, float(((x * y).sum(-1) / np.linalg.norm(x, axis=-1) / np.linalg.norm(y, axis=-1)).min()))
    assert worst == pytest.approx(report["max_abs_error"], rel=1e-12)
    assert cos == pytest.approx(report["min_token_cosine"], abs=1e-12) and report["min_token_cosine"] > 0.99
    assert "int8" in r.stderr and "max abs error" in r.stderr


def test_v1_pickles_import_with_trust_pickle(world, v1_src, tmp_path):
    frames, samples = world
    out = tmp_path / "v1.zarr"
    r = cli("import-release", v1_src, "--out", out, "--trust-pickle", "--frames-per-shard", FPS, "--workers", 1)
    assert r.exit_code == 0, r.output
    _check_verify(out)
    ftable, g = read_frames_table(out), zarr.open_group(str(out), mode="r")
    assert len(ftable) == 10  # the 2 frames log-a's samples share are stored once
    by_content = {ir.frame_key(f.raw, f.geometry): f for f in frames.values()}
    currents = {s.frames[OFFSETS.index(0)] for s in samples}
    pp = PreprocessConfig(source_hw=RAW_HW, interpolation="pil_bicubic")  # as the release's processor cut them
    for i, token in enumerate(ftable.token):
        if token.startswith(ir.V1_FRAME_PREFIX):
            f = next(f for k, f in by_content.items() if token == f"{ir.V1_FRAME_PREFIX}{k[:32]}")
            assert f.token not in currents
        else:
            f = frames[token]
            assert token in currents  # a current frame is named by its sample's token
        for m in range(3):
            np.testing.assert_array_equal(g["images"][i, m], preprocess_image(f.raw[m], pp))
        np.testing.assert_array_equal(g["features"][i], f.geometry[:, ir.PATCH_START:].astype(np.float16))
        _check_ego(g["ego_status"][i], f)
    assert [ftable.timestamp[i] for i in range(len(ftable)) if ftable.log[i] == "log-b"] == [0, 1, 2, 3]
    _check_samples(out, frames, samples)
    assert g.attrs["preprocess"]["interpolation"] == "pil_bicubic" and g.attrs["teacher"]["weights_sha256"] is None
    assert set(g.attrs["source"]["not_in_release"]) == set(ir.NOT_IN_RELEASE) | set(ir.NOT_IN_V1)


def test_v1_pickles_are_refused_without_trust_pickle(v1_src, tmp_path):
    out = tmp_path / "refused.zarr"
    r = cli("import-release", v1_src, "--out", out)
    assert r.exit_code == 2
    lines = error_lines(r)
    assert len(lines) == 1 and r.stderr.strip() == lines[0], r.stderr
    assert "--trust-pickle" in lines[0] and "runs" in lines[0] and "code" in lines[0]
    assert not out.exists()


@pytest.mark.parametrize("victim_name", [
    "images/shard-000001.safetensors",  # found when our second shard is converted (the first is written)
    "geometry/shard-000002.safetensors",  # found while planning (ego status): nothing is written
])
def test_a_flipped_byte_in_a_source_shard_is_refused_naming_the_file(sharded_src, tmp_path, victim_name):
    src = tmp_path / "damaged"
    shutil.copytree(sharded_src, src)
    victim = src / victim_name
    data = bytearray(victim.read_bytes())
    expected = hashlib.sha256(data).hexdigest()
    data[len(data) // 2] ^= 0x01
    victim.write_bytes(bytes(data))
    r = cli("import-release", src, "--out", tmp_path / "out.zarr", "--frames-per-shard", FPS, "--workers", 1)
    assert r.exit_code == 2
    lines = error_lines(r)
    assert len(lines) == 1, r.stderr
    assert str(victim) in lines[0] and "SHA-256" in lines[0], lines[0]
    assert expected in lines[0] and hashlib.sha256(data).hexdigest() in lines[0], lines[0]
    assert not (tmp_path / "out.zarr" / schema.MANIFEST).exists()


@pytest.mark.parametrize("change, needle", [
    ({"status": "writing"}, "did not finish"),
    ({"fingerprint_sha256": "00" * 32}, "fingerprint_sha256"),
    ({"format": "latent-wam-cache"}, "manifest format"),
])
def test_a_manifest_that_is_not_a_finished_release_is_refused(sharded_src, tmp_path, change, needle):
    src = tmp_path / "src"
    shutil.copytree(sharded_src, src)
    manifest = json.loads((src / ir.RELEASE_MANIFEST).read_text())
    (src / ir.RELEASE_MANIFEST).write_text(json.dumps({**manifest, **change}))
    r = cli("import-release", src, "--out", tmp_path / "out.zarr")
    assert r.exit_code == 2 and len(error_lines(r)) == 1 and needle in error_lines(r)[0], r.stderr


def _store_bytes(store: Path) -> dict[str, bytes]:
    """Every file of a store but the manifest (its creation time and host differ from run to run)."""
    return {p.relative_to(store).as_posix(): p.read_bytes() for p in sorted(store.rglob("*"))
            if p.is_file() and p.name != schema.MANIFEST}


@pytest.mark.slow
def test_a_killed_import_resumes_to_the_same_bytes(sharded_src, sharded_import, tmp_path):
    """SIGKILL right after the second shard's done marker; the re-run (with two worker processes, one writer
    per shard) skips the two done shards and ends with the bytes of an uninterrupted import."""
    clean, _ = sharded_import
    out = tmp_path / "killed.zarr"
    args = [WAM, "import-release", str(sharded_src), "--out", str(out), "--frames-per-shard", str(FPS)]
    point = "after_rename:*/_done/shard_*.json@2"  # wamcore.faults: SIGKILL once the second marker is in place
    killed = subprocess.run(args + ["--workers", "1"], env={**ENV, faults.ENV_VAR: point}, capture_output=True,
                            text=True, timeout=120)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert CacheWriter(out).done_shards() == [0, 1] and not (out / schema.MANIFEST).exists()
    r = subprocess.run(args + ["--workers", "2"], env=ENV, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "2 already done, 2 to write" in r.stderr and "finalized" in r.stderr, r.stderr
    assert _store_bytes(out) == _store_bytes(clean)
    _check_verify(out)


def test_the_worldmirror_license_text_is_the_teachers():
    from pipeline.teachers import worldmirror

    assert (ir.WORLDMIRROR_LICENSE_NAME, ir.WORLDMIRROR_LICENSE_NOTICE, ir.WORLDMIRROR_MODEL_ID) == \
        (worldmirror.LICENSE_NAME, worldmirror.LICENSE_NOTICE, worldmirror.SOURCE)
