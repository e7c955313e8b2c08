"""`wam-cache needed-images`: the camera images a split's samples need, and which are absent.

Checked on copies of the synthetic world: against an independent count from the split's scene windows, after
deleting future frames' images, on a navtrain-style world (images only for current and history frames), and
through the documented repair (extract the --out list from an OpenScene-style archive with tar -T).
"""

from __future__ import annotations

import json
import pickle
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner

from cache import sample as contract
from pipeline.cli import main
from demoworld.dataset import DemoDataset, navtrain_style_frames, write_demo_dataset
from pipeline.splits import SPLIT_CONFIG_DIR


def _copy_world(ds: DemoDataset, tmp_path: Path) -> Path:
    """A private copy of the session's demo world (the fixture is shared and read-only)."""
    root = tmp_path / "data"
    shutil.copytree(ds.root, root)
    return root


def _cli(*args: str) -> tuple[int, str, str]:
    result = CliRunner().invoke(main, list(args), catch_exceptions=False)
    return result.exit_code, result.stdout, result.stderr


def _split_args(root: Path, split: str) -> list[str]:
    return ["--split", split, "--data-root", str(root), "--devkit-root", str(root / "navsim_devkit")]


def _expected_by_offset(root: Path, split: str) -> dict[str, set[int]]:
    """Independently of the pipeline: each scene window of the split's scene filter (read from its YAML), its
    frame at every sample offset inside the log, x the sample cameras -> "<data_split>/<data_path>"."""
    split_dir = root / "navsim_devkit" / SPLIT_CONFIG_DIR
    top = yaml.safe_load((split_dir / f"{split}.yaml").read_text())
    sf = yaml.safe_load((split_dir / "scene_filter" / f"{top['defaults'][0]['scene_filter']}.yaml").read_text())
    window = sf["num_history_frames"] + sf["num_future_frames"]
    expected: dict[str, set[int]] = {}
    for log in sf["log_names"]:
        frames = pickle.loads((root / "navsim_logs" / top["data_split"] / f"{log}.pkl").read_bytes())
        for start in range(0, len(frames) - window + 1, sf["frame_interval"]):
            current = start + sf["num_history_frames"] - 1
            for off in contract.FRAME_OFFSETS:
                i = current + off
                if not 0 <= i < len(frames):
                    continue
                for cam in contract.CAMERAS:
                    path = f"{top['data_split']}/{frames[i]['cams'][cam]['data_path']}"
                    expected.setdefault(path, set()).add(off)
    return expected


def _listing(stdout: str) -> dict[str, bool]:
    """stdout's lines -> {path: missing}."""
    out = {}
    for line in stdout.splitlines():
        path, _, mark = line.partition("\t")
        assert mark in ("", "missing"), line
        out[path] = mark == "missing"
    return out


def test_lists_every_needed_image_and_exactly_the_deleted_ones_as_missing(demo_dataset, tmp_path):
    root = _copy_world(demo_dataset, tmp_path)
    expected = _expected_by_offset(root, demo_dataset.train_split)
    assert expected and any(+8 in offs for offs in expected.values())
    # Delete the images of some frames that only +4/+8 use, and one used as +8 by one sample and 0 by another.
    future_only = sorted(p for p, offs in expected.items() if min(offs) > 0)
    mixed = sorted(p for p, offs in expected.items() if 8 in offs and 0 in offs)
    deleted = set(future_only[::3]) | set(mixed[:2])
    assert len(deleted) > 5
    for p in deleted:
        (root / "sensor_blobs" / p).unlink()

    code, stdout, stderr = _cli("needed-images", *_split_args(root, demo_dataset.train_split))
    assert code == 0, stderr
    listing = _listing(stdout)
    assert list(listing) == sorted(expected)  # sorted, each once, the independent count
    assert {p for p, missing in listing.items() if missing} == deleted
    per_offset = {o: sum(1 for p in deleted if o in expected[p]) for o in contract.FRAME_OFFSETS}
    summary = stderr.strip().splitlines()[-1]
    assert f"{len(expected)} images needed" in summary and f"{len(deleted)} missing" in summary
    assert f"-3: {per_offset[-3]}, 0: {per_offset[0]}, +4: {per_offset[4]}, +8: {per_offset[8]}" in summary

    code, stdout, stderr = _cli("needed-images", *_split_args(root, demo_dataset.train_split), "--missing-only")
    assert code == 0, stderr
    assert stdout.splitlines() == [f"{p}\tmissing" for p in sorted(deleted)]


def test_split_file_gives_the_same_list_and_the_out_file_holds_plain_prefixed_paths(demo_dataset, tmp_path):
    root = _copy_world(demo_dataset, tmp_path)
    expected = _expected_by_offset(root, demo_dataset.test_split)
    scene_filter = root / "navsim_devkit" / SPLIT_CONFIG_DIR / "scene_filter" / f"{demo_dataset.test_split}.yaml"
    out = tmp_path / "list.txt"
    code, stdout, stderr = _cli("needed-images", "--split-file", str(scene_filter), "--data-root", str(root),
                                "--out", str(out), "--archive-prefix", "")
    assert code == 0, stderr
    assert out.read_text().splitlines() == sorted(expected)
    assert "0 missing" in stdout and f"wrote {len(expected)} paths" in stdout
    code, _, stderr = _cli("needed-images", "--split-file", str(scene_filter), "--data-root", str(root),
                           "--out", str(out))
    assert code == 0, stderr
    assert out.read_text().splitlines() == [f"openscene-v1.1/sensor_blobs/{p}" for p in sorted(expected)]


def test_out_list_extracts_the_missing_images_from_an_openscene_style_archive(demo_dataset, tmp_path):
    """The documented repair: tar -x -T list.txt --strip-components=1 into the data root fills every gap."""
    root = _copy_world(demo_dataset, tmp_path)
    # An archive laid out as OpenScene's camera archives: openscene-v1.1/sensor_blobs/<data_split>/<log>/...
    archive = tmp_path / "openscene_sensor_demo_camera_0.tgz"
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(root / "sensor_blobs", arcname="openscene-v1.1/sensor_blobs")
    expected = _expected_by_offset(root, demo_dataset.train_split)
    deleted = sorted(p for p, offs in expected.items() if min(offs) > 0)
    originals = {p: (root / "sensor_blobs" / p).read_bytes() for p in deleted}
    for p in deleted:
        (root / "sensor_blobs" / p).unlink()

    listing = tmp_path / "list.txt"
    code, _, stderr = _cli("needed-images", *_split_args(root, demo_dataset.train_split), "--missing-only",
                           "--out", str(listing))
    assert code == 0, stderr
    subprocess.run(["tar", "-xzf", str(archive), "-C", str(root), "--strip-components=1", "-T", str(listing)],
                   check=True)
    assert {p: (root / "sensor_blobs" / p).read_bytes() for p in deleted} == originals
    code, stdout, stderr = _cli("needed-images", *_split_args(root, demo_dataset.train_split), "--missing-only")
    assert code == 0 and stdout == "" and " 0 missing" in stderr


@pytest.mark.slow
def test_navtrain_style_world_misses_exactly_the_images_it_did_not_write(tmp_path):
    root = tmp_path / "navtrain_style"
    code, stdout, stderr = _cli("demo-data", str(root), "--logs", "3", "--frames-per-log", "20",
                                "--image-size", "64x36", "--workers", "1", "--navtrain-style-images")
    assert code == 0, stderr
    params = json.loads((root / "demo_world.json").read_text())
    assert params["navtrain_style_images"] is True and params["complete"] is True
    # Written: the train logs' frames 0 .. 20 - 14 + 3 (the current/history frames of the 4+10 windows), all 8
    # cameras; the test log keeps every frame.
    history = set(range(0, 20 - 14 + 4))
    assert set(navtrain_style_frames(20)) == history
    not_written, written = set(), set()
    for log in params["train_logs"] + params["test_logs"]:
        frames = pickle.loads((root / "navsim_logs" / "demo" / f"{log}.pkl").read_bytes())
        for i, frame in enumerate(frames):
            for entry in frame["cams"].values():
                path = f"demo/{entry['data_path']}"
                has_image = log in params["test_logs"] or i in history
                assert (root / "sensor_blobs" / path).is_file() == has_image, path
                (written if has_image else not_written).add(path)
    assert f"{len(written)} images" in stdout

    expected = _expected_by_offset(root, params["train_split"])
    code, stdout, stderr = _cli("needed-images", *_split_args(root, params["train_split"]), "--missing-only")
    assert code == 0, stderr
    missing = [line.split("\t")[0] for line in stdout.splitlines()]
    assert missing == sorted(set(expected) & not_written)
    assert missing and all(min(expected[p]) > 0 for p in missing)  # only future frames are missing
    code, stdout, _ = _cli("needed-images", *_split_args(root, params["test_split"]), "--missing-only")
    assert code == 0 and stdout == ""
    # Rewriting that folder as a world with every image is refused: the old world's files would be kept.
    code, _, stderr = _cli("demo-data", str(root), "--logs", "3", "--frames-per-log", "20", "--image-size", "64x36")
    assert code == 2 and "navtrain-style" in stderr


@pytest.mark.slow
def test_navtrain_style_keeps_the_logs_and_default_world_keeps_its_record(tmp_path):
    """The option changes only which image files exist: the log pickles are the same bytes, and a default
    world's demo_world.json has no trace of the option."""
    full = write_demo_dataset(tmp_path / "full", num_logs=2, frames_per_log=14, seed=3, image_size=(32, 18))
    part = write_demo_dataset(tmp_path / "part", num_logs=2, frames_per_log=14, seed=3, image_size=(32, 18),
                              navtrain_style_images=True)
    for log in full.train_logs + full.test_logs:
        assert (full.logs_dir / f"{log}.pkl").read_bytes() == (part.logs_dir / f"{log}.pkl").read_bytes()
    assert "navtrain_style_images" not in json.loads((full.root / "demo_world.json").read_text())
    assert part.num_images == (4 * 1 + 14 * 1) * 8 and full.num_images == 14 * 2 * 8


@pytest.mark.slow
@pytest.mark.parametrize("args, message", [
    (["--split", "no_such_split"], "no_such_split"),
    (["--split", "demo_train", "--data-split", "trainval"], "--data-split"),
])
def test_errors_are_one_line(demo_dataset, args, message):
    out = subprocess.run(
        [sys.executable, "-c", "from pipeline.cli import main; main(prog_name='wam-cache')", "needed-images",
         "--data-root", str(demo_dataset.root), "--devkit-root", str(demo_dataset.devkit_root), *args],
        capture_output=True, text=True)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("wam-cache: error: ") and message in lines[0], out.stderr


def test_without_any_sensor_folder_every_image_is_missing(demo_dataset, tmp_path):
    """A data root with the logs but no images yet (the trainval logs before any sensor download) is not an
    error: the list is the whole download to make."""
    root = tmp_path / "logs_only"
    shutil.copytree(demo_dataset.root / "navsim_logs", root / "navsim_logs")
    shutil.copytree(demo_dataset.devkit_root, root / "navsim_devkit")
    expected = _expected_by_offset(root, demo_dataset.train_split)
    code, stdout, stderr = _cli("needed-images", *_split_args(root, demo_dataset.train_split), "--missing-only")
    assert code == 0, stderr
    assert stdout.splitlines() == [f"{p}\tmissing" for p in sorted(expected)]
    assert f"{len(expected)} images needed" in stderr and f"{len(expected)} missing" in stderr


@pytest.mark.slow
def test_cache_of_a_navtrain_style_world_reports_the_coverage_its_windows_give(tmp_path):
    """What a user who downloads only navtrain's sensor data gets: the cache built from such a world reports,
    per frame offset, the share of samples whose frame exists and has images; counted here independently
    from the split's windows and the frames the world wrote images for (current and history frames only)."""
    root = tmp_path / "navtrain_style"
    code, _, stderr = _cli("demo-data", str(root), "--logs", "3", "--frames-per-log", "20", "--image-size", "64x36",
                           "--workers", "1", "--navtrain-style-images")
    assert code == 0, stderr
    params = json.loads((root / "demo_world.json").read_text())
    out = tmp_path / "train.zarr"
    code, _, stderr = _cli("build", *_split_args(root, params["train_split"]), "--out", str(out), "--teacher", "tiny",
                           "--teacher-option", "feature_dim=16", "--source-size", "64x36", "--workers", "0",
                           "--device", "cpu")
    assert code == 0, stderr
    assert "WARNING" in stderr and "needed-images" in stderr  # the build says what is missing and what to do
    code, stdout, stderr = _cli("inspect", str(out), "--json")
    assert code == 0, stderr
    report = json.loads(stdout)

    split_dir = root / "navsim_devkit" / SPLIT_CONFIG_DIR
    top = yaml.safe_load((split_dir / f"{params['train_split']}.yaml").read_text())
    sf = yaml.safe_load((split_dir / "scene_filter" / f"{top['defaults'][0]['scene_filter']}.yaml").read_text())
    window, history = sf["num_history_frames"] + sf["num_future_frames"], set(navtrain_style_frames(20))
    exists = {off: 0 for off in contract.FRAME_OFFSETS}
    images = dict(exists)
    samples = 0
    for log in sf["log_names"]:
        n = len(pickle.loads((root / "navsim_logs" / top["data_split"] / f"{log}.pkl").read_bytes()))
        for start in range(0, n - window + 1, sf["frame_interval"]):
            samples += 1
            current = start + sf["num_history_frames"] - 1
            for off in contract.FRAME_OFFSETS:
                i = current + off
                exists[off] += 0 <= i < n
                images[off] += 0 <= i < n and i in history
    assert report["num_samples"] == samples
    got = report["frame_offset_coverage"]
    assert set(got) == {str(off) for off in contract.FRAME_OFFSETS}
    for off in contract.FRAME_OFFSETS:
        assert got[str(off)]["exists"] == pytest.approx(exists[off] / samples), off
        assert got[str(off)]["images"] == pytest.approx(images[off] / samples), off
        assert got[str(off)]["features"] == pytest.approx(images[off] / samples), off  # the teacher ran on each
    assert got["8"]["images"] == 0 and got["0"]["images"] == 1  # navtrain's download: no +4 s frame at all
