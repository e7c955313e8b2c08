"""The split's scan and the build's planning in several worker processes (issue 26 item 2): the scenes, the plan
and the cache's bytes are one process's; a bad log gives the same error, naming the same file, and a scene
filter's ``max_scenes`` stops at the same scene, an error of a log past it not raised; a killed planning worker
stops the command in one line that says a re-run plans again.

The world: the demo dataset's first log cloned into 33 logs (new log names and tokens, the same images), enough
for two worker processes of ``pipeline.log_pool.MIN_LOGS_PER_WORKER`` logs each; the scan and the planning
share one pool."""

from __future__ import annotations

import dataclasses
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from navsim_io.errors import DuplicateTokenError, FrameError
from pipeline.build import run_build
from pipeline.build_config import BuildConfig
from pipeline.build_plan import plan_samples
from pipeline.log_pool import MIN_LOGS_PER_WORKER, LogPool
from pipeline.splits import filter_scenes
from wamcore import faults
from wamcore.scene_filter import SceneFilter

NUM_LOGS = 2 * MIN_LOGS_PER_WORKER + 1
WAM = str(Path(sys.executable).with_name("wam-cache"))
SPLIT_FILTER = {"num_history_frames": 4, "num_future_frames": 10, "frame_interval": 10, "has_route": True,
                "max_scenes": None, "log_names": None, "tokens": None}


def cloned_world(ds, root: Path) -> tuple[Path, Path]:
    """(data root, split YAML): ``NUM_LOGS`` clones of the demo dataset's first log, its images shared."""
    logs = root / "navsim_logs" / ds.data_split
    logs.mkdir(parents=True)
    (root / "sensor_blobs").mkdir()
    (root / "sensor_blobs" / ds.data_split).symlink_to(ds.sensor_root)
    source = sorted(ds.logs_dir.glob("*.pkl"))[0]
    frames = pickle.loads(source.read_bytes())
    for k in range(NUM_LOGS):
        name = f"clone{k:03d}"
        clone = [{**f, "token": f"{f['token']}{k:03d}", "log_name": name} for f in frames]
        (logs / f"{name}.pkl").write_bytes(pickle.dumps(clone))
    split = root / "split.yaml"
    split.write_text(yaml.safe_dump({**SPLIT_FILTER, "log_names": [f"clone{k:03d}" for k in range(NUM_LOGS)]}))
    return root, split


@pytest.fixture(scope="module")
def world(demo_dataset, tmp_path_factory):
    return cloned_world(demo_dataset, tmp_path_factory.mktemp("clones"))


def same(a, b) -> bool:
    """Equal values, field by field (dataclasses, containers), arrays element by element (NaN equal to NaN)."""
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(same(getattr(a, f.name), getattr(b, f.name))
                                          for f in dataclasses.fields(a))
    if isinstance(a, dict):
        return isinstance(b, dict) and list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    return type(a) is type(b) and a == b


def scan(logs: Path, scene_filter: SceneFilter, workers: int):
    with LogPool(workers) as pool:
        return filter_scenes(logs, scene_filter, pool=pool)


def _config(world, out: Path, workers: int, **kw) -> BuildConfig:
    root, split = world
    return BuildConfig(out=str(out), split_file=str(split), data_root=str(root), teacher="none", frames_per_shard=8,
                       workers=workers, progress=False, **kw)


@pytest.mark.slow
def test_scan_and_plan_in_worker_processes_are_one_process_s(world, demo_dataset, tmp_path):
    root, _ = world
    logs = root / "navsim_logs" / demo_dataset.data_split
    f = SceneFilter(**SPLIT_FILTER)
    one, three = (scan(logs, f, w) for w in (1, 3))
    assert one == three and len({s.log_name for s in one}) == NUM_LOGS
    cfg = _config(world, tmp_path / "x", 1, preprocess=demo_dataset.preprocess_config())
    plan1 = plan_samples(cfg, one)
    with LogPool(3) as pool:
        plan3 = plan_samples(cfg, one, pool)
    assert list(plan1.frames) == list(plan3.frames)  # the same frames, in the same order
    # everything the plan holds: samples with their poses, frames with their records, exclusions
    assert same(plan1, plan3)


@pytest.mark.slow
def test_a_build_planned_by_several_workers_has_one_worker_s_bytes(world, demo_dataset, tmp_path):
    stores = {}
    for workers in (1, 3):
        out = tmp_path / f"w{workers}.zarr"
        run_build(_config(world, out, workers, preprocess=demo_dataset.preprocess_config()))
        stores[workers] = {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
                           if p.is_file() and p.name not in ("manifest.json", "build_report.json")
                           and p.parent.name != "_done"}  # provenance records: times, who wrote a shard
    assert stores[1] == stores[3] and len(stores[1]) > 20


def _broken_copy(world, tmp_path: Path, k: int, break_log) -> Path:
    """The cloned world's logs folder with log ``k`` changed by ``break_log(frames)``."""
    root, _ = world
    logs = tmp_path / "logs"
    logs.mkdir(parents=True)
    for p in sorted((root / "navsim_logs").glob("*/*.pkl")):
        (logs / p.name).write_bytes(p.read_bytes())
    bad = sorted(logs.glob("*.pkl"))[k]
    frames = pickle.loads(bad.read_bytes())
    break_log(frames)
    bad.write_bytes(pickle.dumps(frames))
    return logs


@pytest.mark.slow
def test_a_bad_log_gives_the_same_error_with_workers_and_max_scenes_stops_before_it(world, tmp_path):
    # a duplicate token: log 12 reuses log 3's first token; both entries named, as in one process
    first_of_3 = pickle.loads(sorted((world[0] / "navsim_logs").glob("*/*.pkl"))[3].read_bytes())[0]["token"]
    logs = _broken_copy(world, tmp_path, 12, lambda frames: frames[0].update(token=first_of_3))
    f = SceneFilter(**SPLIT_FILTER)
    messages = []
    for workers in (1, 3):
        with pytest.raises(DuplicateTokenError) as exc:
            scan(logs, f, workers)
        messages.append(str(exc.value))
        assert exc.value.other_path.endswith("clone012.pkl") and exc.value.other_index == 0
    assert messages[0] == messages[1]
    # a frame without its route: the error names the log and the frame; with max_scenes reached before that
    # log, neither count reads it
    logs2 = _broken_copy(world, tmp_path / "b", 14, lambda frames: frames[3].pop("roadblock_ids"))
    for workers in (1, 3):
        with pytest.raises(FrameError, match=r"clone014\.pkl.*frame 3 has no 'roadblock_ids'"):
            scan(logs2, f, workers)
    per_log = len(filter_scenes(logs2, SceneFilter(**{**SPLIT_FILTER, "log_names": ["clone000"]})))
    capped = SceneFilter(**{**SPLIT_FILTER, "max_scenes": 14 * per_log})
    got = [scan(logs2, capped, w) for w in (1, 3)]
    assert got[0] == got[1] and len(got[0]) == 14 * per_log


@pytest.mark.slow
def test_a_killed_planning_worker_stops_the_command_in_one_line(world):
    root, split = world
    r = subprocess.run([WAM, "needed-images", "--split-file", str(split), "--data-root", str(root), "--workers", "2"],
                       env={**os.environ, faults.ENV_VAR: "plan_log:*"}, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    last = r.stderr.strip().splitlines()[-1]
    assert "planning worker process died" in last and "re-run the same command" in last, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
