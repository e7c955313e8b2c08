"""Writing the demo world's logs in OpenScene's on-disk format: per log, the camera images
(``sensor_blobs/demo/<log>/CAM_*/<id>.jpg``), its world record (``world_records/demo/<log>.json``: road,
stop lines and scene labels, the map facts NAVSIM would take from the nuPlan map; ``navsim_io.world_records``)
and the log pickle (``navsim_logs/demo/<log>.pkl``, per-frame dicts with every key of an OpenScene log entry,
written last and atomically), one :class:`LogJob` each, in a process pool when asked (:func:`write_logs`).
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from navsim_io.logs import ALL_CAMERAS
from navsim_io.world_records import StopLine, WorldRecord, world_record_path, write_world_record
from wamcore.progress import Progress

from .ego import SCENE_LABELS, EgoFrame, ego_frame, event_truth, future_event, scene_label
from .errors import DemoDataError
from .render import render_frame_views, sky_background
from .rig import RigCamera, navsim_like_rig
from .world import ASPHALT_HALF_WIDTH_M, ROAD_HALF_WIDTH_M, START_S, World, event_boxes, make_world, traffic_lights

DATA_SPLIT = "demo"
MAP_LOCATION = "demo-synthetic"
_SCENE_FRAMES = 20  # frames per nuPlan-style scene_token


@dataclass(frozen=True)
class LogJob:
    """What writing one log takes (sent to a worker process as it is): the log, its own random stream and the
    dataset's settings."""

    out: str  # the dataset's root folder
    log_name: str
    role: str  # "train" or "test"
    log_index: int
    seed_seq: np.random.SeedSequence  # the log's random stream, spawned from the dataset's seed
    num_frames: int
    image_size: tuple[int, int]  # (W, H) of the rendered images
    image_cameras: tuple[str, ...]  # the cameras that get image files
    jpeg_quality: int
    world_kind: str  # "events" or "cruise"
    image_frames: tuple[int, ...]  # the frames that get image files


@dataclass
class DemoLog:
    """What the generator intended for one log (the ground truth the reader must reproduce)."""

    name: str
    role: str  # "train" or "test"
    tokens: list[str]
    timestamps: np.ndarray  # (N,) int64 µs
    poses: np.ndarray  # (N, 3) float64 global (x, y, heading)
    pitch_roll: np.ndarray  # (N, 2) float64
    velocity: np.ndarray  # (N, 2) float64 ego frame
    acceleration: np.ndarray  # (N, 2) float64 ego frame
    commands: np.ndarray  # (N,) int64 index (left, forward, right, unknown)
    lateral_20m: np.ndarray  # (N,) float64 lateral offset of the route point 20 m ahead
    data_paths: dict[str, list[str]]  # camera -> per-frame data_path
    image_frames: tuple[int, ...] = ()  # the frames whose images were written (all, unless navtrain-style)
    lane_offset: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) lateral offset from the centre line
    future_event: tuple[str, ...] = ()  # (N,) what shapes each frame's next 4 s (one of ego.FUTURE_EVENTS)
    events: tuple[dict, ...] = ()  # gates and obstacles (global position on the ego lane, gate state over time)


@dataclass(frozen=True)
class _LogContext:
    """Per-log constants every frame of a log reads."""

    out: Path
    log_name: str
    log_index: int
    world: World
    rig: dict[str, RigCamera]
    sky: np.ndarray
    origin: np.ndarray  # (3,) global position of the log-local origin
    t0_us: int
    roadblock_ids: list[str]
    log_token: str
    sigma0: float  # ego-lane arc length at the start
    tokens: list[str]  # one per frame
    image_size: tuple[int, int]
    image_cameras: tuple[str, ...]
    jpeg_quality: int
    image_frames: frozenset[int]  # frames that get image files


def write_log(job: LogJob) -> DemoLog:
    """Write one log (its images, then its pickle) and return what the generator intended for it."""
    cv2.setNumThreads(1)
    rng = np.random.default_rng(job.seed_seq)
    ctx = _log_context(rng, job)
    frames, egos = [], []
    data_paths: dict[str, list[str]] = {name: [] for name in ALL_CAMERAS}
    for i in range(job.num_frames):  # draws from rng in frame order: image file names, then annotation tokens
        ego = ego_frame(ctx.world, i, sigma0=ctx.sigma0, origin=ctx.origin, t0_us=ctx.t0_us)
        cams = _write_frame_images(ctx, rng, ego, data_paths, write=i in ctx.image_frames)
        anns = _annotations(ctx, rng, ego)
        frames.append(_frame_record(ctx, i, ego, cams, anns))
        egos.append(ego)
    log = _demo_log(ctx, job.role, egos, data_paths)
    write_world_record(world_record_path(ctx.out, DATA_SPLIT, ctx.log_name), _world_record(ctx, log, egos))
    _save_log_pickle(ctx, frames)
    return log


_CENTERLINE_STEP = 4  # every 4th point of the road's 0.25 m grid: a 1 m polyline (deviation < 1 mm on its curves)


def _world_record(ctx: _LogContext, log: DemoLog, egos: list[EgoFrame]) -> WorldRecord:
    """The log's road (centre line and the asphalt's half width: the edge lines and their shoulders), each
    gate's stop line across the road between the edge lines, and each frame's scene label
    (``ego.SCENE_LABELS``), in global coordinates."""
    road, origin = ctx.world.road, ctx.origin[:2]
    stops = []
    for gate in ctx.world.events.gates:
        (a, b), _ = road.at(np.array([gate.s_line, gate.s_line]), np.array([-ROAD_HALF_WIDTH_M, ROAD_HALF_WIDTH_M]))
        stops.append(StopLine(gate.gate_id, origin + a, origin + b))
    return WorldRecord(log_name=ctx.log_name, centerline=origin + road.xy[::_CENTERLINE_STEP],
                       half_width_m=ASPHALT_HALF_WIDTH_M, stop_lines=tuple(stops),
                       scene_labels={token: scene_label(ctx.world, ctx.sigma0, ego, event)
                                     for token, ego, event in zip(ctx.tokens, egos, log.future_event)},
                       labels=SCENE_LABELS)


def _log_context(rng: np.random.Generator, job: LogJob) -> _LogContext:
    """The log's world and per-log constants, drawn from ``rng`` (the world first); makes its image folders."""
    out, log_name, log_index, num_frames = Path(job.out), job.log_name, job.log_index, job.num_frames
    image_size, image_cameras = job.image_size, job.image_cameras
    first_sign = 1.0 if log_index % 2 == 0 else -1.0  # alternate so both curve directions occur early
    world = make_world(rng, num_frames, first_sign, job.world_kind)
    road = world.road
    rig = navsim_like_rig(image_size)
    sky = sky_background(image_size, world)
    origin = np.array([rng.uniform(3.0e5, 7.0e5), rng.uniform(3.9e6, 4.6e6), rng.uniform(0.0, 600.0)])
    t0_us = int(1.62e15) + log_index * 3_600_000_000 + int(rng.integers(0, 1_000_000))
    roadblock_ids = [str(int(rng.integers(10_000, 99_999))) for _ in range(int(road.s[-1] // 60) + 1)]
    log_token = rng.bytes(8).hex()
    sigma0 = float(world.path.lam_of(START_S))
    sensor_dir = out / "sensor_blobs" / DATA_SPLIT / log_name
    for name in image_cameras:
        (sensor_dir / name).mkdir(parents=True, exist_ok=True)
    tokens = [rng.bytes(8).hex() for _ in range(num_frames)]
    return _LogContext(out=out, log_name=log_name, log_index=log_index, world=world, rig=rig, sky=sky, origin=origin,
                       t0_us=t0_us, roadblock_ids=roadblock_ids, log_token=log_token, sigma0=sigma0, tokens=tokens,
                       image_size=image_size, image_cameras=image_cameras, jpeg_quality=job.jpeg_quality,
                       image_frames=frozenset(job.image_frames))


def _write_frame_images(ctx: _LogContext, rng: np.random.Generator, ego: EgoFrame,
                        data_paths: dict[str, list[str]], *, write: bool = True) -> dict[str, dict]:
    """Render and write this frame's images (when ``write``); return the frame's ``cams`` entry (all 8
    cameras). The file names are drawn either way, so the logs do not depend on which images are written."""
    views = render_frame_views(ctx.world, ego.s_e, ego.ego_to_world, ego.t, ego.sigma, ctx.rig, ctx.image_cameras,
                               ctx.image_size, ctx.sky) if write else {}
    cams = {}
    for name in ALL_CAMERAS:
        cam = ctx.rig[name]
        data_path = f"{ctx.log_name}/{name}/{rng.bytes(8).hex()}.jpg"
        data_paths[name].append(data_path)
        if name in views:
            ok, buf = cv2.imencode(".jpg", views[name], [cv2.IMWRITE_JPEG_QUALITY, ctx.jpeg_quality])
            if not ok:
                raise DemoDataError("JPEG encoding failed", path=data_path)
            (ctx.out / "sensor_blobs" / DATA_SPLIT / data_path).write_bytes(buf.tobytes())
        cams[name] = {
            "data_path": data_path,
            "sensor2lidar_rotation": cam.sensor2lidar_rotation.copy(),
            "sensor2lidar_translation": cam.sensor2lidar_translation.copy(),
            "cam_intrinsic": cam.intrinsic.copy(),
            "distortion": cam.distortion.copy(),
        }
    return cams


def _annotations(ctx: _LogContext, rng: np.random.Generator, ego: EgoFrame) -> dict:
    """Annotations in the ego frame (OpenScene anns), within 80 m: vehicles, and the events world's obstacles
    (generic_object), closed gate doors and taper boards (barrier)."""
    world, road = ctx.world, ctx.world.road
    t, sigma, xy, rot = ego.t, ego.sigma, ego.xy, ego.rot
    boxes, velocities, track_tokens, names = [], [], [], []
    for veh in world.vehicles:
        if not veh.on_road(t, road, sigma):
            continue
        centre, yaw = veh.pose_at(t, road, sigma)
        if np.linalg.norm(centre[:2] - xy) > 80.0:
            continue
        c_next, _ = veh.pose_at(t + 0.05, road, sigma + float(world.speed.dist(t + 0.05) - world.speed.dist(t)))
        c_prev, _ = veh.pose_at(t - 0.05, road, sigma - float(world.speed.dist(t) - world.speed.dist(t - 0.05)))
        vel_world = (c_next - c_prev) / 0.1
        local = rot.T @ (centre - np.array([xy[0], xy[1], 0.0]))
        boxes.append([local[0], local[1], local[2], veh.size[0], veh.size[1], veh.size[2], yaw - ego.heading])
        velocities.append(rot.T @ vel_world)
        track_tokens.append(veh.track_token)
        names.append("vehicle")
    for box, name, track in event_boxes(world, t):
        if name is None or np.linalg.norm(box.centre[:2] - xy) > 80.0:
            continue
        local = rot.T @ (box.centre - np.array([xy[0], xy[1], 0.0]))
        boxes.append([local[0], local[1], local[2], box.size[0], box.size[1], box.size[2], box.yaw - ego.heading])
        velocities.append(np.zeros(3))
        track_tokens.append(f"{ctx.log_token[:8]}{track:08x}")
        names.append(name)
    return {
        "gt_boxes": np.array(boxes, dtype=np.float64).reshape(-1, 7),
        "gt_names": np.array(names),
        "gt_velocity_3d": np.array(velocities, dtype=np.float64).reshape(-1, 3),
        "instance_tokens": [rng.bytes(8).hex() for _ in boxes],
        "track_tokens": track_tokens,
    }


def _frame_record(ctx: _LogContext, i: int, ego: EgoFrame, cams: dict, anns: dict) -> dict:
    """One OpenScene log entry (its keys in OpenScene's order)."""
    tokens, num_frames = ctx.tokens, len(ctx.tokens)
    can_bus = np.zeros(18)
    can_bus[:3] = ego.translation
    can_bus[3:7] = ego.quat
    can_bus[7:9] = ego.acc
    can_bus[10:12] = ego.vel
    can_bus[15] = ego.v * ego.kappa_lane  # yaw rate
    command = np.zeros(4, dtype=np.int64)
    command[ego.cmd] = 1
    scene_index = i // _SCENE_FRAMES
    return {
        "token": tokens[i],
        "frame_idx": i % _SCENE_FRAMES,
        "timestamp": ego.ts,
        "log_name": ctx.log_name,
        "log_token": ctx.log_token,
        "scene_name": f"log-{ctx.log_index:04d}-scene-{scene_index:04d}",
        "scene_token": f"{ctx.log_token[:8]}{scene_index:08x}",
        "map_location": MAP_LOCATION,
        "roadblock_ids": list(ctx.roadblock_ids),
        "vehicle_name": "veh-demo",
        "can_bus": can_bus,
        "lidar_path": None,
        "lidar2ego_translation": np.zeros(3),
        "lidar2ego_rotation": [1.0, 0.0, 0.0, 0.0],
        "ego2global_translation": ego.translation,
        "ego2global_rotation": ego.quat,
        "ego_dynamic_state": [float(ego.vel[0]), float(ego.vel[1]), float(ego.acc[0]), float(ego.acc[1])],
        "traffic_lights": traffic_lights(ctx.world, ego.s_e, ego.t),
        "driving_command": command,
        "cams": cams,
        "sample_prev": tokens[i - 1] if i > 0 else None,
        "sample_next": tokens[i + 1] if i + 1 < num_frames else None,
        "ego2global": ego.ego2global,
        "lidar2ego": np.eye(4),
        "lidar2global": ego.ego2global.copy(),
        "anns": anns,
    }


def _save_log_pickle(ctx: _LogContext, frames: list[dict]) -> None:
    """The pickle is written last (atomically): its presence means the log's images are complete."""
    logs_folder = ctx.out / "navsim_logs" / DATA_SPLIT
    tmp = logs_folder / f".{ctx.log_name}.pkl.tmp"
    with open(tmp, "wb") as f:
        pickle.dump(frames, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, logs_folder / f"{ctx.log_name}.pkl")


def _demo_log(ctx: _LogContext, role: str, egos: list[EgoFrame], data_paths: dict[str, list[str]]) -> DemoLog:
    return DemoLog(
        name=ctx.log_name,
        role=role,
        tokens=ctx.tokens,
        timestamps=np.array([e.ts for e in egos], dtype=np.int64),
        poses=np.array([[e.translation[0], e.translation[1], e.heading] for e in egos], dtype=np.float64),
        pitch_roll=np.array([[e.pitch, e.roll] for e in egos], dtype=np.float64),
        velocity=np.array([e.vel for e in egos], dtype=np.float64),
        acceleration=np.array([e.acc for e in egos], dtype=np.float64),
        commands=np.array([e.cmd for e in egos], dtype=np.int64),
        lateral_20m=np.array([e.lateral for e in egos], dtype=np.float64),
        data_paths=data_paths,
        image_frames=tuple(sorted(ctx.image_frames)),
        lane_offset=np.array([e.offset for e in egos], dtype=np.float64),
        future_event=tuple(future_event(ctx.world, ctx.sigma0, e) for e in egos),
        events=event_truth(ctx.world, ctx.origin, ctx.t0_us),
    )


def write_logs(jobs: list[LogJob], workers: int, cameras_per_frame: int, progress: bool) -> dict[str, DemoLog]:
    """``write_log`` over ``jobs``, in ``workers`` processes when > 1; the logs by name, in job order. The output
    does not depend on ``workers``: each job carries its own random stream."""
    logs: dict[str, DemoLog] = {}
    total = sum(len(job.image_frames) for job in jobs) * cameras_per_frame
    bar = Progress(total, "demo-data", unit="images") if progress else None
    try:
        if workers > 1:
            # fork: works from any caller (stdin, notebooks); the workers only run numpy/cv2 code.
            methods = multiprocessing.get_all_start_methods()
            ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
            with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
                written = pool.map(write_log, jobs)
                for log in written:
                    logs[log.name] = log
                    if bar is not None:
                        bar.update(len(log.image_frames) * cameras_per_frame)
        else:
            for job in jobs:
                log = write_log(job)
                logs[log.name] = log
                if bar is not None:
                    bar.update(len(log.image_frames) * cameras_per_frame)
    finally:
        if bar is not None:
            bar.close()
    return logs
