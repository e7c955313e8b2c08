"""The failure pictures (`wam-train eval --render-worst N --out DIR`, latentwam.failure_pictures): real PNGs of a
real cache of the demo world, checked pixel by pixel: the worst samples per group under the documented names,
the current frame's crops exactly, each planner's colour in the bird's-eye view only when it is drawn, and the
metric cache's road edges and boxes."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
import yaml

from cache.metric_cache import read_metric_cache
from cache.reader import CacheReader
from latentwam import failure_pictures as fp
from pipeline.metric_cache import build_metric_cache

NUM = 6  # the first samples of the cache are the "evaluated" ones


@pytest.fixture(scope="module")
def evaluated(trainer_cache):
    """(cache path, inputs of render_worst for the cache's first NUM samples, the crops' height)."""
    path = trainer_cache[0]
    reader = CacheReader(path, images=False, features=False)
    gt = np.stack([np.asarray(reader[i]["trajectory"], np.float64) for i in range(NUM)])  # (N, 8, 3)
    model = gt.copy()
    model[:, :, 1] += 3.0  # 3 m to the left of the truth: visible next to it
    cv = np.zeros_like(gt)
    cv[:, :, 0] = np.linspace(1.0, 8.0, 8)  # 2 m/s straight ahead
    inputs = {
        "sample_index": np.arange(NUM), "tokens": reader.tokens[:NUM], "gt": gt,
        "plans": {"model": model, "constant_velocity": cv, "ego_mlp": gt * 0.7, "images_grey": gt * 0.5},
        "groups": {"stopping": np.array([1, 1, 1, 1, 0, 0], bool),
                   "world stop/gate": np.array([0, 0, 1, 0, 1, 1], bool), "steady": np.zeros(NUM, bool),
                   "single": np.array([0, 0, 0, 0, 1, 0], bool)},
        "badness": np.array([0.1, 0.9, 0.5, 0.9, 0.3, 0.7]), "badness_name": "1 - NAVSIM-style score",
        "sub_scores": {"no_at_fault_collisions": np.ones(NUM), "ego_progress": np.linspace(0, 1, NUM),
                       "traffic_light_compliance": np.full(NUM, np.nan), "score": np.linspace(0.9, 0.1, NUM)},
    }
    return path, inputs, reader.layout.crop_hw[0]


@pytest.fixture(scope="module")
def metric_cache(trainer_cache, tmp_path_factory, demo_dataset):
    """The metric cache of every log of the trainer cache (the demo world writes world records: a map)."""
    out = tmp_path_factory.mktemp("failure_pictures_metric_cache")
    split_file = out / "all_logs.yaml"
    split_file.write_text(yaml.safe_dump({
        "_target_": "navsim.common.dataclasses.SceneFilter", "num_history_frames": 4, "num_future_frames": 10,
        "frame_interval": 1, "has_route": True, "max_scenes": None,
        "log_names": sorted(trainer_cache[1]) + sorted(trainer_cache[2]), "tokens": None}))
    build_metric_cache(out / "mc", split_file=split_file, data_split="demo", data_root=demo_dataset.root)
    return read_metric_cache(out / "mc")


def _count(img: np.ndarray, bgr) -> int:
    return int(np.all(img == np.array(bgr, np.uint8), axis=-1).sum())


def _bev(png: np.ndarray, crops_h: int) -> np.ndarray:
    top, left = fp.bev_origin_px(crops_h)
    return png[top:top + fp.BEV_HEIGHT_PX, left:left + fp.BEV_WIDTH_PX]


def test_worst_samples_per_group_with_their_crops_and_colours(evaluated, tmp_path):
    path, inputs, crops_h = evaluated
    tokens = inputs["tokens"]
    records = fp.render_worst(tmp_path, 2, cache=path, **inputs)

    # min(n, count) per non-empty group, worst first (ties: lower position first), documented names.
    expect = {"stopping": [1, 3], "world stop/gate": [5, 2], "single": [4]}
    assert [(r["group"], r["rank"], r["sample_index"]) for r in records] == [
        (g, k + 1, j) for g, js in expect.items() for k, j in enumerate(js)]
    for r in records:
        folder = r["group"].replace(" ", "_").replace("/", "_")
        assert r["path"] == str(tmp_path / folder / f"{r['rank']:02d}_{r['token']}.png")
        assert r["token"] == tokens[r["sample_index"]] and r["badness"] == inputs["badness"][r["sample_index"]]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["single", "stopping", "world_stop_gate"]
    for group, js in expect.items():
        written = sorted(p.name for p in (tmp_path / fp.safe_name(group)).iterdir())
        assert written == [f"{k + 1:02d}_{tokens[j]}.png" for k, j in enumerate(js)]
    assert not (tmp_path / "steady").exists()  # an empty group writes nothing

    images = CacheReader(path, images=True, features=False)
    for r in records:
        png = cv2.imread(r["path"], cv2.IMREAD_COLOR)
        s = images[r["sample_index"]]
        first = cv2.cvtColor(s["images"][int(s["current_index"]), 0], cv2.COLOR_RGB2BGR)  # (H, W, 3)
        assert np.array_equal(png[:first.shape[0], :first.shape[1]], first)
        bev = _bev(png, crops_h)
        for colour in (fp.GT_BGR, fp.MODEL_BGR, fp.EGO_MLP_BGR, fp.CONSTANT_VELOCITY_BGR):
            assert _count(bev, colour) > 0, colour
        assert _count(bev, fp.ROAD_EDGE_BGR) == 0  # no metric cache, no map


def test_a_planner_not_given_is_not_drawn(evaluated, tmp_path):
    path, inputs, crops_h = evaluated
    plans = {k: v for k, v in inputs["plans"].items() if k != "model"}
    records = fp.render_worst(tmp_path, 1, cache=path, **{**inputs, "plans": plans, "sub_scores": None})
    assert len(records) == 3
    for r in records:
        png = cv2.imread(r["path"], cv2.IMREAD_COLOR)
        assert _count(png, fp.MODEL_BGR) == 0
        assert _count(_bev(png, crops_h), fp.CONSTANT_VELOCITY_BGR) > 0


def test_the_metric_cache_draws_road_edges_and_boxes(trainer_cache, metric_cache, tmp_path):
    """Every sample of the cache, grouped by the world's label: the road edges in every picture, and each box
    class's colour where (and only where) the current frame has such a box."""
    path = trainer_cache[0]
    reader = CacheReader(path, images=False, features=False)
    N = len(reader)
    rows = metric_cache.positions(reader.tokens)
    assert np.all(rows >= 0) and np.all(metric_cache.arrays["has_map"][rows])
    labels = metric_cache.arrays["scene_label"][rows]
    gt = np.stack([np.asarray(reader[i]["trajectory"], np.float64) for i in range(N)])
    records = fp.render_worst(tmp_path, N, cache=path, sample_index=np.arange(N), tokens=reader.tokens,
                              plans={"model": gt + [0.0, 2.0, 0.0]}, gt=gt,
                              groups={f"world {g}": labels == g for g in sorted(set(labels))},
                              badness=np.linspace(0, 1, N), badness_name="L2@4s [m]",
                              metric_cache=metric_cache, rows=rows)
    assert len(records) == N
    a, classes = metric_cache.arrays, metric_cache.box_classes
    seen = set()
    for r in records:
        bev = _bev(cv2.imread(r["path"], cv2.IMREAD_COLOR), reader.layout.crop_hw[0])
        assert _count(bev, fp.ROAD_EDGE_BGR) > 0 and _count(bev, fp.EGO_BOX_BGR) > 0
        sl = metric_cache.rows("box", int(rows[r["sample_index"]]))
        now = a["box_step"][sl] == 0
        for name, colour in fp.BOX_STYLE.items():
            pose = a["box_pose"][sl][now & (a["box_class"][sl] == classes.index(name))]
            inside = (pose[:, 0] > -8) & (pose[:, 0] < 58) & (np.abs(pose[:, 1]) < 23)
            if not len(pose):
                assert _count(bev, colour) == 0, (r["path"], name)
            elif inside.any():
                assert _count(bev, colour) > 0, (r["path"], name)
                seen.add(name)
    assert seen == {"vehicle", "generic_object", "barrier"}  # the check above ran for every class


def test_bad_inputs_are_named(evaluated, tmp_path):
    path, inputs, _ = evaluated
    short = {**inputs["plans"], "model": inputs["plans"]["model"][:4]}
    with pytest.raises(ValueError, match=r"plans\['model'\] has shape \(4, 8, 3\); expected \(6, 8, 3\)"):
        fp.render_worst(tmp_path, 1, cache=path, **{**inputs, "plans": short})
    with pytest.raises(ValueError, match=r"badness has shape \(5,\)"):
        fp.render_worst(tmp_path, 1, cache=path, **{**inputs, "badness": inputs["badness"][:5]})
    with pytest.raises(ValueError, match="n must be a non-negative int"):
        fp.render_worst(tmp_path, -1, cache=path, **inputs)
    blocked = tmp_path / "a_file"
    blocked.write_text("not a folder")
    with pytest.raises(ValueError, match=re.escape(str(blocked))):
        fp.render_worst(blocked, 1, cache=path, **inputs)
    assert fp.render_worst(tmp_path / "none", 0, cache=path, **inputs) == []
    assert not (tmp_path / "none").exists()


def test_worst_positions_orders_by_badness_then_position():
    bad = np.array([0.2, np.nan, 0.8, 0.8, 0.1])
    assert fp.worst_positions(np.ones(5, bool), bad, 10).tolist() == [2, 3, 0, 4, 1]
    assert fp.worst_positions(np.array([1, 1, 0, 1, 0], bool), bad, 2).tolist() == [3, 0]
    assert fp.safe_name("world stop/gate") == "world_stop_gate"

