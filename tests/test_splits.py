"""Split resolution, NAVSIM's scene windowing and Latent-WAM sample building."""

from __future__ import annotations

import pickle
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navsim_io.errors import DataRootError
from navsim_io.logs import read_log
from pipeline.errors import SampleError, SplitError
from wamcore.rigid import wrap_angle
from pipeline.splits import (
    SampleConfig,
    SceneFilter,
    build_sample,
    filter_scenes,
    find_data_split,
    load_scene_filter,
    resolve_scenes,
    resolve_split,
    resolve_split_file,
)

# ---------------------------------------------------------------------------------------------------
# Windowing: synthetic logs and an independent statement of NAVSIM's rule


def _write_logs(folder: Path, lengths: dict[str, int], no_route: dict[str, set[int]]) -> dict[str, list[dict]]:
    """Minimal log pickles: frames with token and roadblock_ids (all filter_scenes reads)."""
    folder.mkdir(parents=True, exist_ok=True)
    logs = {}
    for name, n in lengths.items():
        frames = [
            {"token": f"{name}-{i:03d}", "roadblock_ids": [] if i in no_route.get(name, set()) else ["r1", "r2"]}
            for i in range(n)
        ]
        (folder / f"{name}.pkl").write_bytes(pickle.dumps(frames))
        logs[name] = frames
    (folder / "README.txt").write_text("not a log")  # ignored: only *.pkl files are logs
    return logs


def _reference(logs: dict[str, list[dict]], f: SceneFilter) -> list[tuple[str, str, list[int]]]:
    """NAVSIM filter_scenes in words: for each log (name order), windows start at 0, frame_interval, ...;
    a window has num_frames frames or is dropped; its current frame is number num_history_frames; drop it
    without a route (if has_route) or with an unlisted token (if tokens); stop at max_scenes."""
    n = f.num_history_frames + f.num_future_frames
    step = f.frame_interval if f.frame_interval is not None else n
    found: dict[str, tuple[str, str, list[int]]] = {}
    for name in sorted(logs):
        if f.log_names is not None and name not in f.log_names:
            continue
        frames = logs[name]
        start = 0
        while start < len(frames):
            idx = list(range(start, start + n))
            if idx[-1] < len(frames):
                current = frames[start + f.num_history_frames - 1]
                routed = not f.has_route or len(current["roadblock_ids"]) > 0
                listed = f.tokens is None or current["token"] in f.tokens
                if routed and listed:
                    found[current["token"]] = (current["token"], name, idx)
                    if f.max_scenes is not None and len(found) >= f.max_scenes:
                        return list(found.values())
            start += step
    return list(found.values())


def _got(scenes):
    return [(s.token, s.log_name, list(s.frame_indices)) for s in scenes]


_LENGTHS = {"log_a": 31, "log_b": 13, "log_c": 14, "log_d": 0, "log_e": 45, "log_f": 20}
_NO_ROUTE = {"log_a": {3, 4, 10, 17}, "log_e": set(range(20, 30)), "log_f": {3}}


@pytest.fixture
def window_logs(tmp_path):
    return tmp_path, _write_logs(tmp_path / "navsim_logs" / "synthetic", _LENGTHS, _NO_ROUTE)


def test_windowing_known_counts(window_logs):
    root, logs = window_logs
    folder = root / "navsim_logs" / "synthetic"
    # frame_interval 1, 4 + 10 frames: a log of L frames has L - 13 windows; log_a loses the windows whose
    # current frame (window start + 3) is 3, 4, 10 or 17 (no route).
    scenes = filter_scenes(folder, SceneFilter(frame_interval=1), data_split="synthetic")
    per_log = {}
    for s in scenes:
        per_log[s.log_name] = per_log.get(s.log_name, 0) + 1
        assert s.current_index == s.frame_indices[3] and s.data_split == "synthetic"
        assert s.log_path == folder / f"{s.log_name}.pkl"
    assert per_log == {"log_a": 18 - 4, "log_c": 1, "log_e": 32 - 10, "log_f": 7 - 1}
    # Default frame_interval (None -> num_frames = 14): non-overlapping windows at 0, 14, 28, ... ; log_a's
    # windows 0 and 14 have current frames 3 and 17 without a route, log_f's window 0 current frame 3.
    scenes = filter_scenes(folder, SceneFilter())
    assert [(s.log_name, s.frame_indices[0]) for s in scenes] == [("log_c", 0), ("log_e", 0), ("log_e", 14),
                                                                  ("log_e", 28)]
    assert scenes[1].token == "log_e-003" and scenes[1].frame_indices == tuple(range(14))


@pytest.mark.parametrize(
    "scene_filter",
    [
        SceneFilter(),
        SceneFilter(frame_interval=1),
        SceneFilter(frame_interval=3),
        SceneFilter(frame_interval=1, has_route=False),
        SceneFilter(num_history_frames=1, num_future_frames=0, frame_interval=1),
        SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=2),
        SceneFilter(frame_interval=1, log_names=["log_e", "log_c", "not_there"]),
        SceneFilter(frame_interval=1, tokens=["log_a-005", "log_a-006", "log_e-030", "log_f-004", "zzz"]),
        SceneFilter(frame_interval=1, max_scenes=5),
        SceneFilter(frame_interval=2, max_scenes=16, has_route=False),
        SceneFilter(frame_interval=1, tokens=[], log_names=["log_a"]),
    ],
)
def test_windowing_reproduces_navsim(window_logs, scene_filter):
    root, logs = window_logs
    got = _got(filter_scenes(root / "navsim_logs" / "synthetic", scene_filter))
    assert got == _reference(logs, scene_filter)


@settings(max_examples=25, deadline=None)
@given(
    lengths=st.lists(st.integers(0, 40), min_size=1, max_size=4),
    hist=st.integers(1, 5),
    fut=st.integers(0, 12),
    interval=st.one_of(st.none(), st.integers(1, 6)),
    has_route=st.booleans(),
    max_scenes=st.one_of(st.none(), st.integers(1, 12)),
    seed=st.integers(0, 2**16),
)
def test_windowing_property(lengths, hist, fut, interval, has_route, max_scenes, seed):
    rng = np.random.default_rng(seed)
    names = {f"log{i}": n for i, n in enumerate(lengths)}
    no_route = {name: set(np.nonzero(rng.random(n) < 0.2)[0].tolist()) for name, n in names.items()}
    all_tokens = [f"{name}-{i:03d}" for name, n in names.items() for i in range(n)]
    tokens = None if rng.random() < 0.5 else [t for t in all_tokens if rng.random() < 0.5]
    log_names = None if rng.random() < 0.5 else [n for n in names if rng.random() < 0.7]
    f = SceneFilter(num_history_frames=hist, num_future_frames=fut, frame_interval=interval, has_route=has_route,
                    max_scenes=max_scenes, tokens=tokens, log_names=log_names)
    with tempfile.TemporaryDirectory() as tmp:
        logs = _write_logs(Path(tmp), names, no_route)
        assert _got(filter_scenes(Path(tmp), f)) == _reference(logs, f)


def test_filter_scenes_errors(tmp_path):
    with pytest.raises(DataRootError, match="does not exist"):
        filter_scenes(tmp_path / "nope", SceneFilter())
    folder = tmp_path / "logs"
    folder.mkdir()
    (folder / "broken.pkl").write_bytes(pickle.dumps([{"token": "a", "roadblock_ids": ["x"]}] * 20)[:30])
    from navsim_io.errors import LogReadError

    with pytest.raises(LogReadError, match="broken.pkl"):
        filter_scenes(folder, SceneFilter())


# ---------------------------------------------------------------------------------------------------
# Scene filter YAML and split resolution

_NAVSIM_STYLE = """_target_: navsim.common.dataclasses.SceneFilter
_convert_: 'all'

num_history_frames: 4 # number of past frames to be extracted, frames are at 2Hz
num_future_frames: 10
frame_interval: null # if null, extracted scenes are non-overlapping

has_route: true

max_scenes: Null
log_names:

tokens:
  - 'aaaa000011112222'
  - 'bbbb000011112222'
"""


def test_scene_filter_yaml_in_navsim_style(tmp_path):
    path = tmp_path / "f.yaml"
    path.write_text(_NAVSIM_STYLE)
    f = load_scene_filter(path)
    assert (f.num_history_frames, f.num_future_frames, f.frame_interval, f.has_route) == (4, 10, 14, True)
    assert f.max_scenes is None and f.log_names is None and f.tokens == ["aaaa000011112222", "bbbb000011112222"]
    assert f.num_frames == 14
    # NAVSIM v2 keys are known.
    path.write_text(_NAVSIM_STYLE + "include_synthetic_scenes: true\nreactive_synthetic_initial_tokens:\n  - 'x'\n")
    assert load_scene_filter(path).include_synthetic_scenes is True


@pytest.mark.parametrize(
    "text, match",
    [
        ("num_history_frames: 4\nhas_rout: true\n", r"unknown scene filter key\(s\) \['has_rout'\]"),
        ("num_history_frames: [4\n", "invalid YAML"),
        ("- 1\n- 2\n", "mapping"),
        ("_target_: navsim.agents.Foo\n", "not a scene filter"),
        ("num_history_frames: 0\n", "num_history_frames must be >= 1"),
        ("frame_interval: 0\n", "frame_interval must be >= 1"),
        ("tokens:\n  - 1234567812345678\n", "quote it"),
        ("log_names: some_log\n", "log_names must be a list"),
        ("max_scenes: 0\n", "max_scenes"),
    ],
)
def test_bad_scene_filter_yaml(tmp_path, text, match):
    path = tmp_path / "bad_filter.yaml"
    path.write_text(text)
    with pytest.raises(SplitError, match=match) as info:
        load_scene_filter(path)
    assert "bad_filter.yaml" in str(info.value)


def test_resolve_demo_splits(demo_env):
    ds = demo_env
    data_split, f = resolve_split(ds.train_split)  # via $NAVSIM_DEVKIT_ROOT
    assert data_split == ds.data_split == "demo"
    assert f.log_names == ds.train_logs and f.frame_interval == 1 and f.num_frames == 14
    data_split, f = resolve_split(ds.test_split, ds.devkit_root)
    assert f.log_names == ds.test_logs
    assert not set(ds.train_logs) & set(ds.test_logs)
    # Every window of a 20-frame log with stride 1: 7 scenes per log, current frames 3 .. 9.
    _, _, scenes = resolve_scenes(ds.root, split=ds.train_split)
    assert len(scenes) == 7 * len(ds.train_logs)
    expected = [ds.logs[name].tokens[i] for name in sorted(ds.train_logs) for i in range(3, 10)]
    assert [s.token for s in scenes] == expected
    # --split-file without --data-split: the listed logs are found in navsim_logs/demo.
    split_file = ds.split_dir / "scene_filter" / f"{ds.test_split}.yaml"
    assert resolve_split_file(split_file, ds.root) == ("demo", load_scene_filter(split_file))
    _, _, scenes = resolve_scenes(ds.root, split_file=split_file, data_split="demo")
    assert {s.log_name for s in scenes} == set(ds.test_logs)


def test_split_errors(demo_env, monkeypatch, tmp_path):
    ds = demo_env
    with pytest.raises(SplitError, match=r"unknown split 'navtrain'; available: \['demo_test', 'demo_train'\]"):
        resolve_split("navtrain")
    monkeypatch.delenv("NAVSIM_DEVKIT_ROOT")
    with pytest.raises(SplitError, match="NAVSIM_DEVKIT_ROOT"):
        resolve_split("navtrain")
    with pytest.raises(SplitError, match=f"{tmp_path / 'nodevkit'}.*does not exist"):
        resolve_split("navtrain", tmp_path / "nodevkit")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SplitError, match="not a NAVSIM devkit checkout"):
        resolve_split("navtrain", tmp_path / "empty")
    with pytest.raises(SplitError, match="exactly one"):
        resolve_scenes(ds.root)
    no_logs = tmp_path / "f.yaml"
    no_logs.write_text("num_history_frames: 4\nlog_names: null\n")
    with pytest.raises(SplitError, match="--data-split"):
        resolve_split_file(no_logs, ds.root)
    missing = tmp_path / "g.yaml"
    missing.write_text("log_names: ['nope_log']\n")
    with pytest.raises(SplitError, match="nope_log"):
        find_data_split(ds.root, ["nope_log"])
    with pytest.raises(DataRootError, match="trainval"):
        resolve_scenes(ds.root, split_file=missing, data_split="trainval")


def test_split_names_its_scene_filter(tmp_path):
    """NAVSIM's mini.yaml uses `defaults: - scene_filter: all_scenes`: the filter name is read, not assumed."""
    split_dir = tmp_path / "navsim/planning/script/config/common/train_test_split"
    (split_dir / "scene_filter").mkdir(parents=True)
    (split_dir / "mini.yaml").write_text("defaults:\n  - scene_filter: all_scenes\n\ndata_split: mini\n")
    (split_dir / "scene_filter" / "all_scenes.yaml").write_text(
        "_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\nnum_history_frames: 4\n"
        "num_future_frames: 10\nframe_interval: null\nhas_route: true\nmax_scenes: null\n"
        "log_names: null\ntokens: null\n"
    )
    (split_dir / "broken.yaml").write_text("data_split: mini\n")
    (split_dir / "dangling.yaml").write_text("defaults:\n- scene_filter: gone\ndata_split: mini\n")
    data_split, f = resolve_split("mini", tmp_path)
    assert data_split == "mini" and f.frame_interval == 14 and f.log_names is None
    with pytest.raises(SplitError, match="broken.yaml.*scene_filter"):
        resolve_split("broken", tmp_path)
    with pytest.raises(SplitError, match="gone"):
        resolve_split("dangling", tmp_path)


# ---------------------------------------------------------------------------------------------------
# Latent-WAM samples


def _se2_local(pose, origin):
    """Independent SE(2): homogeneous matrices."""
    def mat(x, y, t):
        return np.array([[np.cos(t), -np.sin(t), x], [np.sin(t), np.cos(t), y], [0, 0, 1]])

    m = np.linalg.inv(mat(*origin)) @ mat(*pose)
    return np.array([m[0, 2], m[1, 2], np.arctan2(m[1, 0], m[0, 0])])


def test_build_sample_on_the_demo_world(demo_dataset):
    name = demo_dataset.train_logs[0]
    truth = demo_dataset.logs[name]
    frames = read_log(demo_dataset.logs_dir / f"{name}.pkl")
    cfg = SampleConfig()
    spec = build_sample(frames, 3, cfg)
    assert spec.token == truth.tokens[3] and spec.log_name == name
    assert spec.frame_log_indices == (0, 3, 7, 11)
    assert spec.command == truth.commands[3]
    assert spec.trajectory.shape == (8, 3) and spec.trajectory.dtype == np.float64
    for k in range(8):
        expected = _se2_local(truth.poses[4 + k], truth.poses[3])
        np.testing.assert_allclose(spec.trajectory[k, :2], expected[:2], atol=1e-6)
        assert abs(wrap_angle(spec.trajectory[k, 2] - expected[2])) < 1e-9
    # Driving forward: x grows, and 4 s at >= 4 m/s is more than 16 m.
    assert np.all(np.diff(spec.trajectory[:, 0]) > 0) and spec.trajectory[-1, 0] > 16
    # Near the log ends: offsets outside the log are -1; a trajectory past the end is an error.
    assert build_sample(frames, 1, cfg).frame_log_indices == (-1, 1, 5, 9)
    assert build_sample(frames, 11, cfg).frame_log_indices == (8, 11, 15, 19)
    with pytest.raises(SampleError, match=rf"{truth.tokens[12]}.*needs 8"):
        build_sample(frames, 12, cfg)
    # A 1 s trajectory spacing uses every second frame.
    spec2 = build_sample(frames, 3, SampleConfig(num_trajectory_poses=4, trajectory_interval_s=1.0))
    np.testing.assert_allclose(spec2.trajectory, spec.trajectory[1::2])


def test_demo_scenes_give_usable_samples(demo_dataset):
    ds = demo_dataset
    _, f = resolve_split(ds.train_split, ds.devkit_root)
    scenes = filter_scenes(ds.logs_dir, f, data_split=ds.data_split)
    by_log = {}
    for s in scenes:
        frames = by_log.setdefault(s.log_name, read_log(s.log_path))
        spec = build_sample(frames, s.current_index)
        assert spec.token == s.token and min(spec.frame_log_indices) >= 0


def test_sample_config_validation():
    with pytest.raises(SplitError, match="frame_offsets"):
        SampleConfig(frame_offsets=(-3, 4, 8))
    with pytest.raises(SplitError, match="frame_offsets"):
        SampleConfig(frame_offsets=(0, -3, 4))
    with pytest.raises(SplitError, match="multiple"):
        SampleConfig(trajectory_interval_s=0.3)
    with pytest.raises(SplitError, match="cameras"):
        SampleConfig(cameras=("CAM_F0", "CAM_X9"))
    cfg = SampleConfig(frame_offsets=[-2, 0, 2], frame_interval_s=1.0)
    assert cfg.frame_offsets == (-2, 0, 2) and cfg.frame_step == 2 and cfg.current_position == 1
