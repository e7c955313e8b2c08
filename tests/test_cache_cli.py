"""The ``wam-cache`` commands a person runs: build errors that fail at once, inspect (text, --json,
--render), verify (exit status on corruption and on a bad index), finalize of an unfinished store."""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from cache import schema
from cache.errors import CacheDamagedError
from cache.index import read_samples_table, write_samples_table
from cache.reader import CacheReader
from cache.render import TRAJECTORY_BGR
from cache.shard_writer import CacheWriter
from pipeline.cli import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def build_args(ds, out, *extra):
    w, h = ds.image_size
    return ["build", "--split", ds.train_split, "--data-root", ds.root, "--devkit-root", ds.devkit_root,
            "--out", out, "--teacher", "tiny", "--teacher-option", "feature_dim=32", "--frames-per-shard", "8",
            "--workers", "0", "--source-size", f"{w}x{h}", *extra]


@pytest.fixture(scope="module")
def store(demo_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "c.zarr"
    r = run(*build_args(demo_dataset, out))
    assert r.exit_code == 0, r.output
    assert "frames/s" in r.stderr and "finalized" in r.stderr
    return out


@pytest.mark.slow
def test_inspect_json_and_summary(store, demo_dataset):
    r = run("inspect", store, "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    for key in ("schema_version", "num_samples", "num_frames", "num_invalid_frames", "shards_done", "shards_total",
                "teacher", "arrays"):
        assert key in d, key
    assert d["schema_version"] == schema.SCHEMA_VERSION and d["num_samples"] == 14 and d["num_frames"] == 36
    assert d["shards_done"] == d["shards_total"] == 5 and d["num_invalid_frames"] == 0
    assert d["teacher"]["name"] == "tiny" and d["teacher"]["feature_dim"] == 32
    feats = d["arrays"]["features"]
    assert (feats["shape"] == [36, 3, 512, 32] and feats["chunks"] == [1, 3, 512, 32]
            and feats["shards"] == [8, 3, 512, 32])
    assert feats["dtype"] == "float16" and feats["codec"] == "none"
    assert feats["bytes_raw"] == 36 * 3 * 512 * 32 * 2 and feats["bytes_stored"] >= feats["bytes_raw"]
    img = d["arrays"]["images"]
    assert img["codec"] == "none" and img["bytes_stored"] >= img["bytes_raw"]  # the default: uncompressed crops
    assert set(d["arrays"]) == set(schema.array_specs(CacheReader(store).layout))  # every array of the store
    for name in d["arrays"]:
        assert {"shape", "dtype", "chunks", "shards", "bytes_stored", "bytes_raw"} <= set(d["arrays"][name])
    text = run("inspect", store).stdout
    for needle in ("samples: 14", "frames: 36", "logs: 2", "shards done: 5/5", "license: Apache-2.0", "features",
                   demo_dataset.train_split):
        assert needle in text, needle


@pytest.mark.slow
def test_zstd_image_codec_stores_the_same_pixels_in_fewer_bytes(store, demo_dataset, tmp_path):
    out = tmp_path / "z.zarr"
    r = run(*build_args(demo_dataset, out, "--image-codec", "zstd"))
    assert r.exit_code == 0, r.output
    d = json.loads(run("inspect", out, "--json").stdout)
    img = d["arrays"]["images"]
    assert img["codec"] == "zstd(level=3)" and 0 < img["bytes_stored"] < img["bytes_raw"]
    assert "zstd(level=3)" in run("inspect", out).stdout
    assert run("verify", out).exit_code == 0
    a, b = CacheReader(store), CacheReader(out)
    idx = list(range(len(a)))
    got, ref = b.get_batch(idx), a.get_batch(idx)
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)


def test_render_draws_the_trajectory_into_the_front_view(store, tmp_path):
    png = tmp_path / "s.png"
    r = run("inspect", store, "--render", "3", "--out", png)
    assert r.exit_code == 0, r.output
    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] == 3 * 448 and img.shape[0] >= 224
    hit = np.all(img[:224] == np.array(TRAJECTORY_BGR, np.uint8), axis=-1)  # (224, 1344)
    per_view = [int(hit[:, m * 448 : (m + 1) * 448].sum()) for m in range(3)]
    assert per_view[1] > 50 and per_view[0] == per_view[2] == 0  # only in CAM_F0 (view 1)
    rows, cols = np.nonzero(hit[:, 448:896])
    assert rows.mean() > 224 / 2  # on the road, below the horizon
    token = read_samples_table(store).token[3]
    r2 = run("inspect", store, "--render", token, "--out", tmp_path / "t.png")
    assert r2.exit_code == 0 and np.array_equal(cv2.imread(str(tmp_path / "t.png")), img)


def test_verify_ok_then_corruption_and_bad_index_exit_nonzero(store, tmp_path):
    import shutil

    r = run("verify", store)
    assert r.exit_code == 0 and "OK" in r.stdout
    bad = tmp_path / "bad.zarr"
    shutil.copytree(store, bad)
    shard = bad / schema.shard_chunk_key(CacheWriter(bad).specs[schema.IMAGES], 2)
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x55
    shard.write_bytes(bytes(data))
    r = run("verify", bad)
    assert r.exit_code == 1 and "shard 2" in r.stdout and "checksum" in r.stdout
    shutil.rmtree(bad)
    shutil.copytree(store, bad)
    samples = read_samples_table(bad)
    samples.frame_indices[5, 2] = 10_000  # out of range
    write_samples_table(bad, samples, (-3, 0, 4, 8))
    r = run("verify", bad, "--json")
    assert r.exit_code == 1
    problems = json.loads(r.stdout)["problems"]
    assert any("sample_frames array differs" in p["message"] and "5" in p["message"] for p in problems)


def test_finalize_refuses_unfinished_store(store, tmp_path):
    import shutil

    part = tmp_path / "part.zarr"
    shutil.copytree(store, part)
    (part / schema.MANIFEST).unlink()
    (part / schema.done_marker_name(3)).unlink()
    r = run("finalize", part)
    assert r.exit_code == 2 and "1 of 5 shards are not done (shards 3)" in r.stderr
    r = run("verify", part)
    assert r.exit_code == 1
    assert r.stderr.splitlines()[-1].startswith("verify: 5/5 shards (100.0%) done: 5 shards in")  # none left out
    assert "shards done: 4/5" in run("inspect", part).stdout


def test_bad_invocations_fail_at_once_with_a_clear_message(demo_dataset, tmp_path):
    ds = demo_dataset
    t0 = time.perf_counter()
    r = run(*build_args(ds, tmp_path / "x.zarr")[:2], "nosuch", *build_args(ds, tmp_path / "x.zarr")[3:])
    assert r.exit_code == 2 and "unknown split 'nosuch'" in r.stderr and ds.train_split in r.stderr
    # A split file naming a log that is not there.
    filt = yaml.safe_load((ds.split_dir / "scene_filter" / f"{ds.train_split}.yaml").read_text())
    filt["log_names"] = filt["log_names"] + ["2099.01.01.00.00.00_veh-00_00000_00001"]
    split_file = tmp_path / "f.yaml"
    split_file.write_text(yaml.safe_dump(filt))
    args = build_args(ds, tmp_path / "y.zarr")
    r = run("build", "--split-file", split_file, "--data-split", ds.data_split, *args[3:])
    assert r.exit_code == 2 and "missing" in r.stderr and "2099.01.01.00.00.00_veh-00_00000_00001" in r.stderr
    # Output under a regular file: not writable.
    (tmp_path / "file").write_text("x")
    r = run(*build_args(ds, tmp_path / "file" / "z.zarr"))
    assert r.exit_code == 2 and "file" in r.stderr
    r = run(*build_args(ds, tmp_path / "w.zarr", "--num-shards", "2", "--shard-index", "2"))
    assert r.exit_code == 2 and "--shard-index" in r.stderr
    assert time.perf_counter() - t0 < 20  # none of them got as far as processing
    for name in ("x.zarr", "y.zarr", "w.zarr"):
        assert not (tmp_path / name).exists()
    assert "plan:" not in r.stderr


def test_corrupt_root_metadata_is_an_error_naming_the_file(store, tmp_path):
    import shutil

    bad = tmp_path / "meta.zarr"
    shutil.copytree(store, bad)
    meta = bad / "zarr.json"
    text = meta.read_text()
    meta.write_text(text[:200] + "}" + text[230:])  # a hand edit / a torn write gone wrong
    for command in (("verify", bad), ("inspect", bad)):
        r = run(*command)
        assert r.exit_code == 2, r.output
        line = r.stderr.strip().splitlines()[-1]
        assert str(meta) in line and "not valid JSON" in line and "line 9" in line, line
    with pytest.raises(ValueError, match=rf"{meta}: metadata file is not valid JSON"):
        CacheReader(bad).get_batch([0])


@pytest.mark.parametrize("array", [schema.SAMPLE_TRAJECTORY, schema.EGO_STATUS, schema.FRAME_VALID])
def test_verify_reports_a_damaged_chunk_of_a_small_array_naming_array_and_chunk(store, tmp_path, array):
    import shutil

    bad = tmp_path / "chunk.zarr"
    shutil.copytree(store, bad)
    chunk = next(p for p in sorted((bad / array / "c").rglob("*")) if p.is_file())
    data = bytearray(chunk.read_bytes())
    data[:8] = bytes(b ^ 0xFF for b in data[:8])  # flipped bytes: the codec cannot decode the chunk
    chunk.write_bytes(bytes(data))
    key = chunk.relative_to(bad).as_posix()
    r = run("verify", bad, "--json")
    assert r.exit_code == 1, r.output  # reported, not raised
    problems = json.loads(r.stdout)["problems"]
    assert any(p["check"] == "arrays" and f"array {array}: chunk {key} cannot be read" in p["message"]
               for p in problems), problems
    assert f"chunk {key}" in run("verify", bad).stdout
    with pytest.raises(CacheDamagedError, match=rf"array '{array}': chunk {key} cannot be read"):
        CacheReader(bad).get_batch([0])  # damaged bytes: an OSError (CacheStorageError), not a ValueError
