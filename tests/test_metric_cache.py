"""The metric cache (`wam-cache metric-cache`, cache.metric_cache) made from the demo world's real logs and world
records, checked against the generator's own ground truth; its file format's refusals; and `wam-train eval
--metric-cache`: the NAVSIM-style score for every planner, the breakdown by the world's own scene labels, and
what is unavailable without world records."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from cache.errors import CacheNotFoundError, CacheValueError, CacheVersionError
from cache.metric_cache import MANIFEST_FILE, ARRAYS_FILE, NUM_STEPS, read_metric_cache, write_metric_cache
from cache.reader import CacheReader
from demoworld.ego import SCENE_LABELS
from latentwam import driving_score
from latentwam.evaluate import evaluate, format_report, metrics_by_scene_kind, world_truth
from navsim_io.annotations import frame_boxes
from navsim_io.errors import FrameError
from navsim_io.world_records import WorldRecordError, read_world_record, world_record_path
from pipeline.cli import main as wam_cache
from pipeline.metric_cache import build_metric_cache
from wamcore.rigid import absolute_to_relative_se2


def _split_file(path, logs) -> str:
    path.write_text(yaml.safe_dump({
        "_target_": "navsim.common.dataclasses.SceneFilter", "num_history_frames": 4, "num_future_frames": 10,
        "frame_interval": 1, "has_route": True, "max_scenes": None, "log_names": sorted(logs), "tokens": None}))
    return str(path)


@pytest.fixture(scope="module")
def metric_cache_dir(demo_dataset, tmp_path_factory):
    """The metric cache of every log of the session's demo world, written through the real CLI."""
    base = tmp_path_factory.mktemp("metric_cache")
    split = _split_file(base / "all_logs.yaml", demo_dataset.train_logs + demo_dataset.test_logs)
    out = base / "mc"
    r = CliRunner().invoke(wam_cache, ["metric-cache", "--split-file", split, "--data-split", "demo",
                                       "--data-root", str(demo_dataset.root), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert f"wrote {out}" in r.output and "with a world record" in r.output
    return out


def test_metric_cache_holds_the_generator_s_ground_truth(metric_cache_dir, demo_dataset, trainer_cache):
    mc = read_metric_cache(metric_cache_dir)
    a = mc.arrays
    reader = CacheReader(trainer_cache[0], images=False, features=False)
    assert sorted(a["token"]) == sorted(reader.tokens)  # the split's samples, keyed as the feature cache keys them
    assert a["has_map"].all() and mc.labels == SCENE_LABELS
    refines = {"stop_gate": {"red_gate_ahead", "moving_off"}, "lane_change": {"trailer_ahead", "passing_trailer"},
               "green_gate": {"green_gate"}, "curve": {"curve"}, "none": {"nothing"}}
    checked_obstacles = checked_lights = 0
    for i, token in enumerate(a["token"]):
        log = demo_dataset.logs[str(a["log_name"][i])]
        cur = log.tokens.index(token)
        # the logged future equals the cache's target (the score's EP and human filter read it)
        target = reader[reader.tokens.index(token)]["trajectory"]
        np.testing.assert_allclose(a["human_trajectory"][i], target, atol=1e-4)
        assert a["scene_label"][i] in refines[log.future_event[cur]]  # the generator's label, refined
        rows = mc.rows("box", i)
        for event in log.events:
            rel = absolute_to_relative_se2(np.array([*event["xy"], 0.0]), log.poses[cur])
            if event["kind"] == "obstacle" and np.hypot(*rel[:2]) < 70:
                # the trailer's box at step 0, moved from the (pitched, rolled) frame into the 2-D current frame
                trailer = rows.start + np.flatnonzero((a["box_step"][rows] == 0) &
                                                      (a["box_class"][rows] == mc.box_classes.index("generic_object")))
                assert np.min(np.linalg.norm(a["box_pose"][trailer, :2] - rel[:2], axis=1)) < 0.1
                checked_obstacles += 1
        stops = mc.rows("stop", i)
        gates = [e for e in log.events if e["kind"] == "gate"]
        for line, red in zip(a["stop_line"][stops], a["stop_red"][stops]):
            mid = (line[:2] + line[2:]) / 2
            if not -5.0 <= mid[0] <= 90.0:
                continue  # the logs list a light from 10 m behind to 100 m ahead only (as OpenScene's range)
            gate = min(gates, key=lambda g: np.hypot(*(absolute_to_relative_se2(
                np.array([*g["xy"], 0.0]), log.poses[cur])[:2] - mid)))
            for k in range(NUM_STEPS):
                if cur + k < len(log.tokens):
                    ts = log.timestamps[cur + k]
                    truly_red = gate["red"] and (gate["green_from_us"] is None or ts < gate["green_from_us"])
                    assert red[k] == truly_red
                    checked_lights += 1
    assert checked_obstacles and checked_lights  # the world of this session has both


def test_metric_cache_format_round_trip_and_refusals(metric_cache_dir, tmp_path):
    mc = read_metric_cache(metric_cache_dir)
    copy = tmp_path / "copy"
    write_metric_cache(copy, mc.arrays, {"box_classes": list(mc.box_classes), "labels": list(mc.labels)})
    again = read_metric_cache(copy)
    for name, arr in mc.arrays.items():
        np.testing.assert_array_equal(again.arrays[name], arr)
    data = bytearray((copy / ARRAYS_FILE).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copy / ARRAYS_FILE).write_bytes(bytes(data))
    with pytest.raises(CacheValueError, match="SHA-256"):
        read_metric_cache(copy)
    manifest = json.loads((metric_cache_dir / MANIFEST_FILE).read_text())
    other = tmp_path / "other"
    other.mkdir()
    (other / ARRAYS_FILE).write_bytes((metric_cache_dir / ARRAYS_FILE).read_bytes())
    with pytest.raises(CacheNotFoundError, match="not a metric cache"):
        read_metric_cache(other)
    (other / MANIFEST_FILE).write_text(json.dumps({**manifest, "format_version": 99}))
    with pytest.raises(CacheVersionError):
        read_metric_cache(other)
    broken = dict(mc.arrays, box_pose=mc.arrays["box_pose"][:-1])
    with pytest.raises(CacheValueError, match="box_pose"):
        write_metric_cache(tmp_path / "never", broken, {})
    assert not (tmp_path / "never").exists()  # nothing written for arrays that do not fit together


def test_bad_annotations_and_world_records_name_the_file_and_token(demo_dataset, tmp_path):
    with pytest.raises(FrameError, match="token abc.*shape"):
        frame_boxes({"token": "abc", "anns": {"gt_boxes": np.zeros((2, 5)), "gt_names": ["vehicle"] * 2,
                                              "track_tokens": ["a", "b"]}}, path="log.pkl")
    with pytest.raises(FrameError, match="unknown classes \\['dragon'\\]"):
        frame_boxes({"token": "abc", "anns": {"gt_boxes": np.zeros((1, 7)), "gt_names": ["dragon"],
                                              "track_tokens": ["a"]}}, path="log.pkl")
    src = world_record_path(demo_dataset.root, "demo", demo_dataset.test_logs[0])
    body = json.loads(src.read_text())
    body["road"]["half_width_m"] = -1
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(body))
    with pytest.raises(WorldRecordError, match=f"{bad}.*half_width_m"):
        read_world_record(bad)


@pytest.fixture(scope="module")
def metric_cache_without_world(demo_dataset, tmp_path_factory):
    """The same logs under a data root without world records (as a real NAVSIM download is)."""
    base = tmp_path_factory.mktemp("no_world")
    (base / "root").mkdir()
    (base / "root" / "navsim_logs").symlink_to(demo_dataset.root / "navsim_logs")
    split = _split_file(base / "all_logs.yaml", demo_dataset.train_logs + demo_dataset.test_logs)
    build_metric_cache(base / "mc", split_file=split, data_split="demo", data_root=base / "root")
    return base / "mc"


@pytest.mark.slow
def test_eval_scores_every_planner_and_splits_by_the_world_s_labels(trained_run, trainer_cache, metric_cache_dir,
                                                                    tmp_path):
    r = evaluate(str(trained_run), str(trainer_cache[0]), metric_cache=str(metric_cache_dir), render_worst=2,
                 render_out=str(tmp_path / "worst"))
    ns = r["navsim_style"]
    assert ns["available"] and ns["name"] == driving_score.SCORE_NAME and ns["samples_with_map"] == r["num_samples"]
    for planner in ("model", "constant_velocity", "ego_mlp", "images_grey", "images_shuffled", "human"):
        assert ns[planner]["unavailable"] == [] and ns[planner]["num_samples"] == r["num_samples"]
        assert all(0.0 <= ns[planner][m] <= 1.0 for m in (*driving_score.SUB_SCORES, "score"))
    assert ns["human"]["ego_progress"] == 1.0  # the logged trajectory is its own progress reference
    world = r["by_scene_kind"]["world_events"]
    assert sum(g["num_samples"] for g in world.values()) == r["num_samples"]  # every sample has one label
    groups = [g for section in ("kinds", "world_events") for g in r["by_scene_kind"][section].values()]
    for g in (g for g in groups if not g["too_few_samples"]):
        assert g["model"]["navsim_style"]["num_samples"] == g["num_samples"]
    # --render-worst: the worst samples of every scene kind and world event present, drawn
    present = {name for name, g in r["by_scene_kind"]["kinds"].items() if g["num_samples"]} | \
        {f"world {name}" for name, g in world.items() if g["num_samples"]}
    drawn = {p["group"] for p in r["render_worst"]}
    assert drawn == present
    for p in r["render_worst"]:
        assert (tmp_path / "worst").joinpath(p["group"].replace(" ", "_")).is_dir()
        assert p["rank"] <= 2 and cv2.imread(p["path"]) is not None
    text = format_report(r)
    assert driving_score.SCORE_NAME in text and "differs from NAVSIM's scorer" in text
    assert "world lane_change" in text or "world green_gate" in text


def test_without_world_records_the_map_parts_say_they_are_unavailable(trainer_cache, metric_cache_without_world):
    reader = CacheReader(trainer_cache[0], images=False, features=False)
    samples = [reader[i] for i in range(len(reader.tokens))]
    gt = np.stack([s["trajectory"] for s in samples]).astype(np.float64)
    status = np.stack([s["ego_status"][s["current_index"]] for s in samples])
    cmd = np.array([int(s["command"]) for s in samples])
    plans = {"model": gt.copy()}
    truth, report = world_truth(str(metric_cache_without_world), list(reader.tokens), plans, gt,
                                driving_score.DEFAULT_CONFIG)
    assert report["samples_with_map"] == 0
    assert set(report["model"]["unavailable"]) == {*driving_score.NEEDS_MAP, "score"}
    assert report["model"]["no_at_fault_collisions"] is not None  # the logs' boxes still score collisions
    sk = metrics_by_scene_kind(plans, gt, cmd, status, truth=truth)
    assert sk["world_events"] is None and "no world records" in sk["world_events_unavailable"]
    assert sum(g["num_samples"] for g in sk["kinds"].values()) == len(gt)  # the targets' kinds still work
    with pytest.raises(ValueError, match="no metric-cache entry"):
        world_truth(str(metric_cache_without_world), ["not-a-token"], {"model": gt[:1]}, gt[:1],
                    driving_score.DEFAULT_CONFIG)
