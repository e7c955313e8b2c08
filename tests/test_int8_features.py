"""`wam-cache build --feature-dtype int8`: 8-bit teacher features that plain zarr + numpy can dequantise.

The whole demo world is built with the tiny teacher as int8 (token_channel scheme) through the real CLI, beside
the shared float16 trainer cache of the same logs (same teacher, same crops). The int8 store verifies, says
what it is, and its arrays read by plain zarr and dequantised with the documented formula equal what the
trainer's path delivers (codes + scales from the reader, dequantised on the device by
latentwam.teacher_features) and stay within half a code step of the float16 features; L_align on the same
student output differs by < 1e-3; a run trains on it through DataLoader workers with shared slots and evaluates
on it; and resuming
the float16 store with --feature-dtype int8 is refused naming the field.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from click.testing import CliRunner

from _trainer_cache import FAST, ensure_trainer_cache
from cache import schema
from cache.quant import dequantize
from cache.reader import CacheReader
from latentwam.cli import main as train_cli
from latentwam.losses import alignment_loss
from latentwam.teacher_features import teacher_features
from pipeline.cli import main as cache_cli

REPO = Path(__file__).resolve().parents[1]


def _build(demo_dataset, split_file: Path, out: Path, *extra: str):
    w, h = demo_dataset.image_size
    return CliRunner().invoke(cache_cli, list(map(str, [
        "build", "--split-file", split_file, "--data-split", demo_dataset.data_split, "--data-root", demo_dataset.root,
        "--out", out, "--teacher", "tiny", "--teacher-option", "feature_dim=64", "--workers", "0",
        "--source-size", f"{w}x{h}", "--device", "cpu", *extra])), prog_name="wam-cache")


@pytest.fixture(scope="module")
def caches(demo_dataset, tmp_path_factory):
    """(float16 trainer cache, the same logs built as int8, held-out logs)."""
    base = tmp_path_factory.getbasetemp()
    fp16, _, test_logs = ensure_trainer_cache(demo_dataset, base)
    out = tmp_path_factory.mktemp("int8") / "int8.zarr"
    r = _build(demo_dataset, base / "trainer_all_logs.yaml", out, "--feature-dtype", "int8")
    assert r.exit_code == 0, r.stderr
    return fp16, out, test_logs


@pytest.mark.slow
def test_int8_store_verifies_and_inspect_shows_its_bytes(caches):
    fp16, int8, _ = caches
    layout = CacheReader(int8).layout
    assert (layout.feature_dtype, layout.feature_quant) == ("int8", "token_channel")
    assert layout.feature_arrays == ("features", "feature_scale", "feature_channel_scale")
    r = CliRunner().invoke(cache_cli, ["verify", str(int8)])
    assert r.exit_code == 0, r.stdout + r.stderr
    shown = CliRunner().invoke(cache_cli, ["inspect", str(int8)]).stdout
    per = schema.frame_nbytes(layout)
    assert per["features"] == 3 * layout.num_patches * 64 and per["feature_scale"] == 3 * layout.num_patches * 4
    assert "(int8, token_channel scales); per frame" in shown and "feature_scale" in shown, shown
    js = json.loads(CliRunner().invoke(cache_cli, ["inspect", str(int8), "--json"]).stdout)
    assert js["frame_nbytes"] == per and js["feature_quant"] == "token_channel"
    # Half the feature bytes of the float16 store (the scales add S*4 + D*4 bytes per camera).
    fp = schema.frame_nbytes(CacheReader(fp16).layout)
    assert per["features"] * 2 == fp["features"]


def test_plain_zarr_dequantised_equals_the_trainer_path_and_stays_near_float16(caches):
    fp16, int8, _ = caches
    group = zarr.open_group(str(int8), mode="r")  # plain zarr, no project code
    frame_valid = np.asarray(group["frame_valid"][:])
    frames = np.flatnonzero(frame_valid)[:6]
    plain = dequantize(np.asarray(group["features"][frames]), np.asarray(group["feature_scale"][frames]),
                       np.asarray(group["feature_channel_scale"][frames]))  # (n, M, S, D)
    ref = np.asarray(zarr.open_group(str(fp16), mode="r")["features"][frames], np.float32)
    # Within half a code step of every float16 value (step = token scale x channel scale).
    step = (np.asarray(group["feature_scale"][frames])[..., None]
            * np.asarray(group["feature_channel_scale"][frames])[..., None, :])
    assert (np.abs(plain - ref) <= 0.5 * step * (1 + 1e-5) + 1e-6).all()
    # The trainer's path: the reader hands out codes + scales, dequantised on the device.
    reader = CacheReader(int8)
    b = reader.get_batch(np.arange(len(reader)))
    assert b["features"].dtype == np.int8 and b["feature_scale"].dtype == np.float32
    x = teacher_features({k: torch.from_numpy(v) for k, v in b.items()}).numpy()  # (B, T, M, S, D)
    sf = reader._open().small[schema.SAMPLE_FRAMES][np.arange(len(reader))]
    hits = 0
    for i, t in zip(*np.nonzero(np.isin(sf, frames) & b["frame_mask"])):
        np.testing.assert_array_equal(x[i, t], plain[list(frames).index(sf[i, t])])
        hits += 1
    assert hits > 0
    # L_align on the same student output: the float16 and the int8 features give the same loss to < 1e-3.
    f16 = CacheReader(fp16).get_batch(np.arange(len(reader)))
    valid = torch.from_numpy(b["frame_mask"])
    pred = torch.from_numpy(f16["features"]).float() + 0.5 * torch.randn(f16["features"].shape,
                                                                          generator=torch.Generator().manual_seed(0))
    out = {"geometry_pred": pred, "geometry_frames": torch.arange(pred.shape[1])}
    la16 = alignment_loss(out, {"features": torch.from_numpy(f16["features"])}, valid)
    la8 = alignment_loss(out, {k: torch.from_numpy(b[k]) for k in layout_arrays(reader)}, valid)
    assert 0.01 < float(la16) < 0.99 and abs(float(la8) - float(la16)) < 1e-3, (float(la16), float(la8))


def layout_arrays(reader: CacheReader) -> tuple[str, ...]:
    return reader.layout.feature_arrays


@pytest.mark.slow
def test_training_runs_on_an_int8_cache_through_shared_slots(caches, tmp_path):
    _, int8, test_logs = caches
    sets = [*FAST, "train.global_batch_size=2", "train.micro_batch_size=1", "data.num_workers=1",
            "data.shared_batches=true", f"data.val_logs={json.dumps(test_logs)}", "train.max_steps=2"]
    r = CliRunner().invoke(train_cli, ["run", "--config", str(REPO / "configs/demo.yaml"), "--cache", str(int8),
                                       "--out", str(tmp_path / "run"), "--quiet",
                                       *[a for s in sets for a in ("--set", s)]], prog_name="wam-train")
    assert r.exit_code == 0, r.stderr
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    steps = [rec for rec in records if "loss/align" in rec]
    assert len(steps) == 2 and all(0 < rec["loss/align"] < 2 for rec in steps), steps
    # ... and its checkpoint evaluates on it (planning reads no features).
    ev = CliRunner().invoke(train_cli, ["eval", "--checkpoint", str(tmp_path / "run"), "--cache", str(int8), "--json",
                                        "--no-ego-baseline", "--no-vision-check"], prog_name="wam-train")
    assert ev.exit_code == 0, ev.stderr
    assert json.loads(ev.stdout)["num_samples"] == 21


def test_resuming_a_float16_store_as_int8_is_refused_naming_the_field(demo_dataset, caches, tmp_path):
    fp16, _, _ = caches
    copy = tmp_path / "fp16.zarr"
    shutil.copytree(fp16, copy)
    r = _build(demo_dataset, Path(fp16).parent / "trainer_all_logs.yaml", copy, "--feature-dtype", "int8")
    assert r.exit_code == 2, r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("wam-cache: error: ") and "feature_dtype" in line, line
