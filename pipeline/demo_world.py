"""A synthetic world written in NAVSIM/OpenScene's exact on-disk format (the project's embedded demo data).

``write_demo_dataset(out)`` writes

* ``navsim_logs/demo/<log>.pkl``: per-frame dicts with every key of an OpenScene log
  entry (all that navsim's loaders read) at 2 Hz: tokens (16 hex), µs timestamps, ego2global pose with the quaternion as
  [qw, qx, qy, qz] (small pitch and roll), ego_dynamic_state consistent with the poses, the driving
  command from the route as OpenScene derives it (lateral offset of the route point 20 m ahead, +-2 m),
  non-empty roadblock_ids, calibration for all 8 cameras, vehicle annotations;
* ``sensor_blobs/demo/<log>/CAM_*/<id>.jpg``: images rendered by pinhole projection of a 3-D scene
  (sky, ground with patches, a two-lane road along a smooth random curve with solid edge lines and a
  dashed centre line, roadside posts, buildings, other vehicles, stop gates and obstacles as 3-D boxes);
* ``navsim_devkit/navsim/planning/script/config/common/train_test_split/{demo_train,demo_test}.yaml`` and
  ``.../scene_filter/{demo_train,demo_test}.yaml``: split files in NAVSIM's YAML format, the test split
  held out by log, each scene filter listing its log_names (as navtrain does);
* ``demo_world.json``: the generator's parameters (``world``, and the events' constants under ``events``) and
  the split assignment (written first with ``complete: false`` and last with ``complete: true``).

With ``navtrain_style_images`` the train logs get image files only for the frames that are the current or a
history frame of some train scene, as NAVSIM's navtrain sensor download ships them (the test logs keep every
image: navtest is a filter over the test split, whose full sensor data NAVSIM's test download holds). The
logs still list every frame's camera paths, so the +4/+8 frames a Latent-WAM sample needs are missing files,
as with a real navtrain download. ``demo_world.json`` then records ``"navtrain_style_images": true``; the
key is absent for a world with every image, so such worlds keep the bytes they always had.

So ``OPENSCENE_DATA_ROOT=<out>`` and ``NAVSIM_DEVKIT_ROOT=<out>/navsim_devkit`` work as with real data.

Two worlds share the road, the rig and the renderer. In the default **events** world (``demo_events``) the
ego cruises at a constant speed per log and its next 4 s are shaped by what only the cameras show: stop gates
(red: brake to a stop before the barrier, wait, go on once green; green: drive through) and obstacles in the
ego lane (change to the left lane and back), besides the road's own curves; other vehicles are parked on
the shoulders. In the **cruise** world (``world="cruise"``, the first demo world) the ego drives in the right
lane with a smoothly varying speed, behind a lead vehicle in most logs, with oncoming traffic. In both the
road runs through alternating left and right curves, so every command except "unknown" occurs. Its pose is the rear axle
on the ground; the quaternion is composed as R_x(roll) R_y(pitch) R_z(yaw), which pyquaternion's yaw
inverts exactly, so the NAVSIM heading of every frame is the generator's intended heading. The ego moves
without side slip, so ego_dynamic_state = [v, 0, dv/dt, v^2 * kappa] in its own frame.

Deliberate differences from real data, all documented: images are ideal pinhole renders, so
``distortion`` is all zeros; there is no LiDAR (``lidar_path`` is None, as in NAVSIM's private test
data); ``map_location`` is "demo-synthetic" (no nuPlan map exists for it); ``traffic_lights`` lists the
events world's gates from 10 m behind to 100 m ahead as (gate id, is red), empty in the cruise world.
Everything is deterministic from ``seed`` (per-log generators are spawned from it, so the number of
worker processes does not matter).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import pickle
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np
import yaml

from cache import sample as contract
from wamcore.progress import Progress

from . import demo_events
from .demo_events import EgoPath, Events, LaneOffset, StopGo
from .errors import PipelineError
from .geometry import (
    PreprocessConfig,
    cam2ego_matrix,
    quaternion_from_yaw_pitch_roll,
    quaternion_to_rotation,
    rigid_inverse,
)
from .navsim_logs import ALL_CAMERAS
from .splits import SPLIT_CONFIG_DIR

DEMO_FORMAT_VERSION = 2  # 2: the events world (stop gates, obstacles) and the "world" key
WORLDS = ("events", "cruise")  # events: the default; cruise: the first demo world (no events, speed waves)
DATA_SPLIT = "demo"
TRAIN_SPLIT = "demo_train"
TEST_SPLIT = "demo_test"
DEVKIT_DIRNAME = "navsim_devkit"
MAP_LOCATION = "demo-synthetic"

LANE_WIDTH_M = 3.6
ROAD_HALF_WIDTH_M = LANE_WIDTH_M  # two lanes
EGO_LANE_OFFSET_M = -LANE_WIDTH_M / 2  # right lane (y is left)
COMMAND_LOOKAHEAD_M = 20.0  # OpenScene driving_command: route point 20 m ahead
COMMAND_THRESHOLD_M = 2.0  # ... with a +-2 m lateral threshold
_START_S = 80.0  # centre-line arc length where the ego starts (road behind it for the rear cameras)
_DS = 0.25  # centre-line sampling [m]
_SCENE_FRAMES = 20  # frames per nuPlan-style scene_token
# The demo split files' scene filter (NAVSIM's navtrain / navtest windows: 4 history frames incl. the current
# one, 10 future frames, a scene starting at every frame).
_NUM_HISTORY_FRAMES = 4
_NUM_FUTURE_FRAMES = 10
_SCENE_FRAME_INTERVAL = 1


class DemoDataError(PipelineError):
    """The demo dataset cannot be written (bad arguments or a non-empty foreign output folder)."""


# ---------------------------------------------------------------------------------------------------
# Camera rig


@dataclass(frozen=True)
class RigCamera:
    name: str
    intrinsic: np.ndarray  # (3, 3) for the rendered image size
    sensor2lidar_rotation: np.ndarray  # (3, 3) camera (OpenCV axes) -> ego
    sensor2lidar_translation: np.ndarray  # (3,) [m]
    distortion: np.ndarray  # (5,), zeros: the renders are ideal pinhole images


# (yaw deg CCW from forward, x, y, z [m] in the rear-axle ego frame, principal-point shift px at 1920x1080)
_RIG = {
    "CAM_F0": (0.0, 1.75, 0.00, 1.55, (2.0, -4.0)),
    "CAM_L0": (55.0, 1.60, 0.45, 1.55, (-3.0, 2.5)),
    "CAM_R0": (-55.0, 1.60, -0.45, 1.55, (1.5, 3.0)),
    "CAM_L1": (90.0, 1.00, 0.90, 1.60, (0.0, 0.0)),
    "CAM_R1": (-90.0, 1.00, -0.90, 1.60, (0.0, 0.0)),
    "CAM_L2": (140.0, 0.00, 0.85, 1.60, (0.0, 0.0)),
    "CAM_R2": (-140.0, 0.00, -0.85, 1.60, (0.0, 0.0)),
    "CAM_B0": (180.0, -0.80, 0.00, 1.60, (0.0, 0.0)),
}
_FOCAL_PX_1920 = 1545.0  # nuPlan-like focal length for 1920x1080 (about 64 deg horizontal field of view)
_CAM_PITCH_DOWN_RAD = math.radians(2.0)


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


# OpenCV camera axes (x right, y down, z forward) expressed in the ego frame of a forward camera.
_CV_TO_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def navsim_like_rig(image_size: tuple[int, int] = (1920, 1080)) -> dict[str, RigCamera]:
    """The 8-camera rig: front camera forward, L0/R0 yawed +-55 deg, L1/R1 +-90, L2/R2 +-140, B0 back."""
    w, h = image_size
    sx, sy = w / 1920.0, h / 1080.0
    rig = {}
    for i, name in enumerate(ALL_CAMERAS):
        yaw_deg, x, y, z, (dcx, dcy) = _RIG[name]
        roll = math.radians(0.3 * ((i % 3) - 1))  # a slightly imperfect mount, as real rigs are
        rot = _rot_z(math.radians(yaw_deg)) @ _rot_y(_CAM_PITCH_DOWN_RAD) @ _rot_x(roll) @ _CV_TO_FORWARD
        k = np.array(
            [
                [_FOCAL_PX_1920 * sx, 0.0, w / 2 + dcx * sx],
                [0.0, _FOCAL_PX_1920 * sy, h / 2 + dcy * sy],
                [0.0, 0.0, 1.0],
            ]
        )
        rig[name] = RigCamera(name, k, rot, np.array([x, y, z], dtype=np.float64), np.zeros(5))
    return rig


# ---------------------------------------------------------------------------------------------------
# World generation


@dataclass
class _Road:
    s: np.ndarray  # (S,) centre-line arc length
    xy: np.ndarray  # (S, 2) centre line, log-local coordinates
    theta: np.ndarray  # (S,) heading
    kappa: np.ndarray  # (S,) curvature
    lane_sigma: np.ndarray  # (S,) arc length along the ego lane (offset EGO_LANE_OFFSET_M)

    def at(self, s_query, offset=0.0):
        """(position (..., 2), heading (...)) at centre-line arc length s and lateral offset (left +)."""
        s_query = np.asarray(s_query, dtype=np.float64)
        th = np.interp(s_query, self.s, self.theta)
        x = np.interp(s_query, self.s, self.xy[:, 0]) - offset * np.sin(th)
        y = np.interp(s_query, self.s, self.xy[:, 1]) + offset * np.cos(th)
        return np.stack([x, y], axis=-1), th

    def s_of_lane_sigma(self, sigma):
        return np.interp(sigma, self.lane_sigma, self.s)


def _make_road(rng: np.random.Generator, length: float, first_sign: float) -> _Road:
    s = np.arange(0.0, length + _DS, _DS)
    kappa = np.zeros_like(s)
    sign = first_sign
    half = rng.uniform(15.0, 28.0)
    centre = _START_S + half + rng.uniform(5.0, 20.0)
    while centre - half < length:
        amp = rng.uniform(0.02, 0.04)
        u = (s - centre) / half
        kappa += np.where(np.abs(u) < 1, sign * amp * 0.5 * (1 + np.cos(np.pi * np.clip(u, -1, 1))), 0.0)
        sign = -sign
        next_half = rng.uniform(15.0, 28.0)
        centre += half + next_half + rng.uniform(25.0, 50.0)  # straight gap -> "forward" commands
        half = next_half
    theta0 = rng.uniform(-np.pi, np.pi)
    theta = theta0 + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * _DS)])
    c, sn = np.cos(theta), np.sin(theta)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * _DS)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (sn[1:] + sn[:-1]) * _DS)])
    stretch = 1.0 - kappa * EGO_LANE_OFFSET_M  # |d p_lane / ds| for an offset curve
    lane_sigma = np.concatenate([[0.0], np.cumsum(0.5 * (stretch[1:] + stretch[:-1]) * _DS)])
    return _Road(s=s, xy=np.stack([x, y], axis=1), theta=theta, kappa=kappa, lane_sigma=lane_sigma)


@dataclass
class _Speed:
    """v(t) = v0 + a sin(2 pi t / p + phi), with its exact integral and derivative."""

    v0: float
    a: float
    p: float
    phi: float

    def v(self, t):
        return self.v0 + self.a * np.sin(2 * np.pi * t / self.p + self.phi)

    def dv(self, t):
        return self.a * 2 * np.pi / self.p * np.cos(2 * np.pi * t / self.p + self.phi)

    def dist(self, t):
        w = 2 * np.pi / self.p
        return self.v0 * t - self.a / w * (np.cos(w * t + self.phi) - np.cos(self.phi))


@dataclass
class _Box:
    centre: np.ndarray  # (3,) log-local
    yaw: float
    size: np.ndarray  # (3,) length, width, height
    colour: tuple[int, int, int]  # RGB


@dataclass
class _Vehicle:
    kind: str  # "lead", "oncoming", "parked"
    offset: float
    s0: float
    speed: float
    size: np.ndarray
    colour: tuple[int, int, int]
    track_token: str
    gap: tuple[float, float, float] = (0.0, 0.0, 0.0)  # lead: gap0, amplitude, period

    def s_at(self, t: float, road: _Road, ego_sigma: float) -> float:
        if self.kind == "lead":
            g0, ga, gp = self.gap
            return float(road.s_of_lane_sigma(ego_sigma + g0 + ga * math.sin(2 * math.pi * t / gp)))
        if self.kind == "oncoming":
            return self.s0 - self.speed * t
        return self.s0

    def on_road(self, t: float, road: _Road, ego_sigma: float) -> bool:
        """False once an oncoming vehicle has driven off the generated stretch of road."""
        return 0.0 <= self.s_at(t, road, ego_sigma) <= road.s[-1]

    def pose_at(self, t: float, road: _Road, ego_sigma: float) -> tuple[np.ndarray, float]:
        s = self.s_at(t, road, ego_sigma)
        xy, th = road.at(s, self.offset)
        yaw = float(th) + (math.pi if self.kind == "oncoming" else 0.0)
        return np.array([xy[0], xy[1], self.size[2] / 2]), yaw


_VEHICLE_COLOURS = [
    (180, 30, 30), (30, 60, 150), (220, 220, 215), (35, 35, 38), (150, 150, 155), (200, 160, 40), (40, 110, 60)
]
_BUILDING_COLOURS = [(190, 170, 140), (160, 95, 70), (200, 195, 185), (120, 120, 130), (175, 150, 115)]


def _distance_to_road(points_xy: np.ndarray, road: _Road) -> np.ndarray:
    pts = road.xy[::8]  # 2 m spacing is plenty for a keep-out test
    d = np.linalg.norm(points_xy[:, None, :] - pts[None, :, :], axis=-1)
    return d.min(axis=1)


def _box_corners_xy(centre_xy: np.ndarray, yaw: float, length: float, width: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
    return centre_xy + local @ np.array([[c, s], [-s, c]])


@dataclass
class _World:
    road: _Road
    speed: _Speed | StopGo
    path: EgoPath  # the ego's path over the road (lane changes included)
    route_lanes: tuple[EgoPath, EgoPath]  # the route's right and left lane centre lines (the command's reference)
    events: Events  # stop gates and obstacles (none in the cruise world)
    pitch: tuple[float, float, float]  # mean, amplitude, period
    roll: tuple[float, float, float]
    static_boxes: list[_Box]
    patches: list[tuple[np.ndarray, tuple[int, int, int]]]  # ground patches (polygon (N, 2), RGB)
    vehicles: list[_Vehicle]
    dash_s: np.ndarray  # start arc lengths of the centre-line dashes
    ground_rgb: tuple[int, int, int]
    sky_top_rgb: tuple[int, int, int]
    sky_horizon_rgb: tuple[int, int, int]
    sun: np.ndarray  # (3,) unit vector towards the sun


def _make_world(rng: np.random.Generator, num_frames: int, first_sign: float, kind: str) -> _World:
    # Every helper draws from ``rng`` in a fixed order: the order of the calls below is part of the output.
    duration = (num_frames - 1) * contract.FRAME_INTERVAL_S
    if kind == "cruise":
        speed: _Speed | StopGo = _Speed(v0=rng.uniform(6.0, 9.0), a=rng.uniform(1.0, 2.5), p=rng.uniform(8.0, 16.0),
                                        phi=rng.uniform(0, 2 * np.pi))
        travel = float(speed.dist(duration))
    else:
        cruise_speed = rng.uniform(*demo_events.CRUISE_SPEED_RANGE)
        travel = cruise_speed * duration  # an upper bound: stops only shorten it
    length = _START_S + travel + 260.0  # lookahead, lead vehicle and visible road ahead
    road = _make_road(rng, length, first_sign)
    static = _roadside_posts(rng, road, length) + _buildings(rng, road, length)
    patches = _ground_patches(rng, road, length)
    vehicles = _vehicles(rng, length) if kind == "cruise" else _parked_vehicles(rng, length)
    if kind == "cruise":
        events = Events()
        path = EgoPath.build(road.s, road.theta, road.kappa, LaneOffset(EGO_LANE_OFFSET_M))
    else:
        # Events up to 60 m before the road's end: those beyond the ego's reach are still seen ahead.
        events = demo_events.plan_events(rng, _START_S, length - 60.0, cruise_speed)
        offset = demo_events.obstacle_lane_offset(EGO_LANE_OFFSET_M, LANE_WIDTH_M, events.obstacles)
        path = EgoPath.build(road.s, road.theta, road.kappa, offset)
        speed = demo_events.schedule_stops(events.gates, path, _START_S, cruise_speed)
    right, left = (EgoPath.build(road.s, road.theta, road.kappa, LaneOffset(lane))
                   for lane in (EGO_LANE_OFFSET_M, -EGO_LANE_OFFSET_M))
    tone = rng.uniform(-12, 12)
    sun = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0])
    return _World(
        road=road,
        speed=speed,
        path=path,
        route_lanes=(right, left),
        events=events,
        pitch=(rng.uniform(-0.01, 0.01), rng.uniform(0.003, 0.012), rng.uniform(3.0, 7.0)),
        roll=(rng.uniform(-0.005, 0.005), rng.uniform(0.002, 0.008), rng.uniform(4.0, 9.0)),
        static_boxes=static,
        patches=patches,
        vehicles=vehicles,
        dash_s=np.arange(rng.uniform(0, 9), length, 9.0),  # 3 m dash, 6 m gap
        ground_rgb=_rgb(c + tone for c in (112, 122, 78)),
        sky_top_rgb=(70, 120, 200),
        sky_horizon_rgb=(190, 210, 230),
        sun=sun / np.linalg.norm(sun),
    )


def _roadside_posts(rng: np.random.Generator, road: _Road, length: float) -> list[_Box]:
    """Roadside posts every ~25 m on both sides."""
    posts = []
    for side in (-1.0, 1.0):
        for s in np.arange(rng.uniform(0, 25), length, 25.0):
            xy, th = road.at(s + rng.uniform(-3, 3), side * (ROAD_HALF_WIDTH_M + 3.0))
            posts.append(_Box(np.array([xy[0], xy[1], 1.25]), float(th), np.array([0.25, 0.25, 2.5]), (120, 120, 118)))
    return posts


def _buildings(rng: np.random.Generator, road: _Road, length: float) -> list[_Box]:
    """Buildings set back from the road, kept clear of it on curves."""
    hw = ROAD_HALF_WIDTH_M
    buildings = []
    for s in np.arange(rng.uniform(0, 30), length, 38.0):
        side = rng.choice([-1.0, 1.0])
        lgt, dep, hgt = rng.uniform(10, 24), rng.uniform(8, 16), rng.uniform(5, 16)
        xy, th = road.at(s, side * (hw + rng.uniform(12, 28) + dep / 2))
        corners = _box_corners_xy(xy, float(th), lgt, dep)
        if _distance_to_road(corners, road).min() < hw + 6.0:
            continue
        colour = _BUILDING_COLOURS[int(rng.integers(len(_BUILDING_COLOURS)))]
        buildings.append(_Box(np.array([xy[0], xy[1], hgt / 2]), float(th), np.array([lgt, dep, hgt]), colour))
    return buildings


def _ground_patches(rng: np.random.Generator, road: _Road, length: float) -> list:
    """Ground patches (dirt / dry grass) off the road: texture and parallax for a geometry teacher."""
    hw = ROAD_HALF_WIDTH_M
    patches = []
    for s in np.arange(0.0, length, 9.0):
        side = rng.choice([-1.0, 1.0])
        xy, _ = road.at(s, side * (hw + rng.uniform(2.0, 25.0)))
        n = int(rng.integers(5, 9))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = rng.uniform(1.5, 5.0, n)
        poly = xy + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
        if _distance_to_road(poly, road).min() < hw + 0.5:
            continue
        tint = rng.uniform(-25, 25)
        patches.append((poly, tuple(int(np.clip(c + tint, 0, 255)) for c in (130, 120, 80))))
    return patches


def _vehicle_size(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(4.2, 5.0), rng.uniform(1.8, 2.0), rng.uniform(1.45, 1.8)])


def _vehicle_colour(rng: np.random.Generator) -> tuple[int, int, int]:
    return _VEHICLE_COLOURS[int(rng.integers(len(_VEHICLE_COLOURS)))]


def _vehicles(rng: np.random.Generator, length: float) -> list[_Vehicle]:
    """A lead vehicle (70% of logs), a column of oncoming vehicles and a few parked ones."""
    vehicles: list[_Vehicle] = []
    if rng.random() < 0.7:
        vehicles.append(
            _Vehicle("lead", EGO_LANE_OFFSET_M, 0.0, 0.0, _vehicle_size(rng), _vehicle_colour(rng), rng.bytes(8).hex(),
                     gap=(rng.uniform(22.0, 35.0), rng.uniform(2.0, 5.0), rng.uniform(8.0, 14.0)))
        )
    oncoming_speed = rng.uniform(5.0, 12.0)  # one speed per log: oncoming vehicles never drive through each other
    s_oncoming = _START_S + 30.0 + np.cumsum(rng.uniform(25.0, 80.0, int(rng.integers(3, 7))))
    for s0 in s_oncoming[s_oncoming < length]:
        vehicles.append(
            _Vehicle("oncoming", -EGO_LANE_OFFSET_M, float(s0), oncoming_speed, _vehicle_size(rng), _vehicle_colour(rng),
                     rng.bytes(8).hex())
        )
    return vehicles + _parked_vehicles(rng, length)


def _parked_vehicles(rng: np.random.Generator, length: float) -> list[_Vehicle]:
    """A few vehicles parked on the shoulders (the events world's only other vehicles: moving traffic would
    have to take part in its stops and lane changes)."""
    parked = []
    for _ in range(int(rng.integers(2, 5))):
        side = rng.choice([-1.0, 1.0])
        parked.append(
            _Vehicle("parked", side * (ROAD_HALF_WIDTH_M + 1.4), rng.uniform(_START_S + 10, length - 40), 0.0,
                     _vehicle_size(rng), _vehicle_colour(rng), rng.bytes(8).hex())
        )
    return parked


# ---------------------------------------------------------------------------------------------------
# The events world's objects


_GATE_POST_OFFSET_M = ROAD_HALF_WIDTH_M + 2.0  # portal posts well clear of the road edge
_SIGNAL_RED = (230, 30, 25)
_SIGNAL_GREEN = (30, 205, 70)
_SIGNAL_HEIGHT_M = 5.6  # centre of the signal panel above the road (under the crossbar)
_DOOR_BANDS_M = ((0.2, 1.8), (1.8, 2.6), (2.6, 4.4))  # a closed gate's door: red, white, red bands (height)
_DOOR_COLOURS = ((225, 35, 30), (245, 245, 240))
_OBSTACLE_COLOUR = (250, 125, 15)  # construction orange
_TAPER_BOARDS = 6
_TAPER_LENGTH_M = 24.0


def _event_boxes(world: _World, t: float) -> list[tuple[_Box, str | None, int]]:
    """The gates' and obstacles' boxes at time ``t``, each with its NAVSIM annotation class (None: not an
    annotated object) and a number that stays the box's own over time (its track).

    A gate: two posts and a crossbar, a signal panel across the road (red or green) and, while red, a closed
    red-white-red door across the road at the stop line. An obstacle: an orange trailer in the ego lane behind
    a taper of orange boards that closes the lane. The cues are large on purpose: a few patches of the crop
    from 40 m, most of the front view up close."""
    road = world.road
    out: list[tuple[_Box, str | None, int]] = []
    grey = (90, 90, 95)
    for gate in world.events.gates:
        _, th = road.at(gate.s_line)
        th = float(th)
        for side in (-1.0, 1.0):
            xy, _ = road.at(gate.s_line, side * _GATE_POST_OFFSET_M)
            out.append((_Box(np.array([xy[0], xy[1], 3.3]), th, np.array([0.35, 0.35, 6.6]), grey), None, -1))
        xy, _ = road.at(gate.s_line)
        span = 2 * _GATE_POST_OFFSET_M
        out.append((_Box(np.array([xy[0], xy[1], 6.5]), th, np.array([0.4, span, 0.3]), grey), None, -1))
        red = gate.is_red(t)
        out.append((_Box(np.array([xy[0], xy[1], _SIGNAL_HEIGHT_M]), th, np.array([0.3, span - 0.6, 1.2]),
                         _SIGNAL_RED if red else _SIGNAL_GREEN), None, -1))
        if red:
            for k, (z0, z1) in enumerate(_DOOR_BANDS_M):
                out.append((_Box(np.array([xy[0], xy[1], (z0 + z1) / 2]), th, np.array([0.3, 2 * ROAD_HALF_WIDTH_M, z1 - z0]),
                                 _DOOR_COLOURS[k % 2]), "barrier", gate.gate_id * 16 + k))
    for ob in world.events.obstacles:
        xy, th = road.at(ob.s, EGO_LANE_OFFSET_M)
        out.append((_Box(np.array([xy[0], xy[1], ob.size[2] / 2]), float(th), np.array(ob.size), _OBSTACLE_COLOUR),
                    "generic_object", ob.obstacle_id * 16))
        for k in range(_TAPER_BOARDS):  # from the road edge to the centre line, ending 4 m before the trailer
            u = k / (_TAPER_BOARDS - 1)
            s_board = ob.s - _TAPER_LENGTH_M - 4.0 + u * _TAPER_LENGTH_M
            bxy, bth = road.at(s_board, -(ROAD_HALF_WIDTH_M - 0.4) * (1 - u) - 0.5 * u)
            out.append((_Box(np.array([bxy[0], bxy[1], 0.85]), float(bth), np.array([0.15, 1.3, 1.1]),
                             _OBSTACLE_COLOUR), "barrier", ob.obstacle_id * 16 + 1 + k))
    return out


def _traffic_lights(world: _World, s_e: float, t: float) -> list[tuple[int, bool]]:
    """OpenScene's traffic_lights for the gates from 10 m behind to 100 m ahead: (lane connector id, is red)."""
    return [(gate.gate_id, gate.is_red(t)) for gate in world.events.gates if -10.0 <= gate.s_line - s_e <= 100.0]


# ---------------------------------------------------------------------------------------------------
# Rendering: near-plane/frustum-clipped polygons filled with cv2, painter's order.


def _frustum_planes(k: np.ndarray, size: tuple[int, int], margin: float = 0.5, near: float = 0.2) -> np.ndarray:
    """(5, 4) planes (n, d) with n.p + d >= 0 inside, in camera coordinates: near plane and the image
    bounds widened by ``margin`` (keeps projected coordinates small for cv2's fixed-point fill)."""
    w, h = size
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    u0, u1, v0, v1 = -margin * w, (1 + margin) * w, -margin * h, (1 + margin) * h
    return np.array(
        [
            [0.0, 0.0, 1.0, -near],
            [fx, 0.0, cx - u0, 0.0],
            [-fx, 0.0, u1 - cx, 0.0],
            [0.0, fy, cy - v0, 0.0],
            [0.0, -fy, v1 - cy, 0.0],
        ]
    )


def _clip(poly: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clipping of a planar polygon (N, 3) against half-spaces, vectorised per plane."""
    for plane in planes:
        if len(poly) == 0:
            break
        dist = poly @ plane[:3] + plane[3]
        inside = dist >= 0
        if inside.all():
            continue
        if not inside.any():
            return poly[:0]
        nxt = np.roll(poly, -1, axis=0)
        dist_n = np.roll(dist, -1)
        cross = inside != np.roll(inside, -1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(cross, dist / (dist - dist_n), 0.0)
        pts = np.stack([poly, poly + t[:, None] * (nxt - poly)], axis=1)  # (N, 2, 3)
        keep = np.stack([inside, cross], axis=1)  # (N, 2)
        poly = pts[keep]
    return poly



def _rgb(values: Iterable[float]) -> tuple[int, int, int]:
    """An RGB colour from three values, clipped to 0..255 and truncated to integers."""
    r, g, b = (int(np.clip(v, 0, 255)) for v in values)
    return (r, g, b)

class _Canvas:
    _SHIFT = 4  # cv2 fixed-point fraction bits (1/16 px)

    def __init__(self, k: np.ndarray, size: tuple[int, int], world_to_cam: np.ndarray, background: np.ndarray):
        self.k = k
        self.size = size
        self.r = world_to_cam[:3, :3]
        self.t = world_to_cam[:3, 3]
        self.planes = _frustum_planes(k, size)
        self.unit_planes = self.planes / np.linalg.norm(self.planes[:, :3], axis=1, keepdims=True)
        self.img = background.copy()  # (H, W, 3) BGR
        self.cam_pos = -self.r.T @ self.t  # camera centre in world coordinates

    def fill(self, poly_world: np.ndarray, rgb: tuple[int, int, int]) -> None:
        p = poly_world @ self.r.T + self.t  # (N, 3) camera coordinates
        dist = p @ self.planes[:, :3].T + self.planes[:, 3]  # (N, 5) signed plane distances
        outside = dist < 0
        if outside.all(axis=0).any():
            return  # entirely outside one plane of the view frustum
        crossed = outside.any(axis=0)
        if crossed.any():
            p = _clip(p, self.planes[crossed])
            if len(p) < 3:
                return
        uv = p[:, :2] / p[:, 2:3] * [self.k[0, 0], self.k[1, 1]] + [self.k[0, 2], self.k[1, 2]]
        # Corner convention -> cv2's drawing coordinates (pixel centres on integers), in 1/16 px.
        pts = np.round((uv - 0.5) * (1 << self._SHIFT)).astype(np.int32)
        cv2.fillPoly(self.img, [pts], rgb[::-1], lineType=cv2.LINE_AA, shift=self._SHIFT)

    def box(self, box: _Box, sun: np.ndarray) -> None:
        centre_cam = self.r @ box.centre + self.t
        radius = 0.5 * float(np.linalg.norm(box.size))
        if (self.unit_planes[:, :3] @ centre_cam + self.unit_planes[:, 3] < -radius).any():
            return  # bounding sphere outside the (widened) view frustum
        c, s = math.cos(box.yaw), math.sin(box.yaw)
        axes = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # rows: box x, y, z in world
        half = box.size / 2
        for axis in range(3):
            for sign in (-1.0, 1.0):
                normal = sign * axes[axis]
                face_centre = box.centre + normal * half[axis]
                if np.dot(normal, self.cam_pos - face_centre) <= 0:
                    continue  # back face
                a, b = [i for i in range(3) if i != axis]
                ua, ub = axes[a] * half[a], axes[b] * half[b]
                quad = np.stack(
                    [face_centre + ua + ub, face_centre - ua + ub, face_centre - ua - ub, face_centre + ua - ub]
                )
                shade = 0.6 + 0.4 * max(0.0, float(np.dot(normal, sun)))
                self.fill(quad, _rgb(v * shade for v in box.colour))


def _sky(size: tuple[int, int], world: _World) -> np.ndarray:
    w, h = size
    a = np.linspace(0.0, 1.0, h)[:, None]
    top, hor = np.array(world.sky_top_rgb[::-1], float), np.array(world.sky_horizon_rgb[::-1], float)
    col = (top * (1 - a) + hor * a).astype(np.uint8)  # (H, 3) BGR
    return np.ascontiguousarray(np.broadcast_to(col[:, None, :], (h, w, 3)))


def _strip(road: _Road, s: np.ndarray, off_a: float, off_b: float, z: float) -> np.ndarray:
    """Ground polygon between lateral offsets a and b along centre-line arc lengths s."""
    pa, _ = road.at(s, off_a)
    pb, _ = road.at(s[::-1], off_b)
    xy = np.concatenate([pa, pb])
    return np.concatenate([xy, np.full((len(xy), 1), z)], axis=1)


def _render_frame_views(world: _World, ego_s: float, ego_to_world: np.ndarray, t: float, ego_sigma: float,
                        rig: dict[str, RigCamera], cameras: Sequence[str], size: tuple[int, int],
                        sky: np.ndarray) -> dict[str, np.ndarray]:
    road = world.road
    hw = ROAD_HALF_WIDTH_M
    s_lo, s_hi = max(0.0, ego_s - 70.0), min(road.s[-1], ego_s + 240.0)
    s_road = np.arange(s_lo, s_hi, 2.0)
    ego_xy = ego_to_world[:2, 3]
    # Scene polygons, back to front: ground, patches, road, markings; then boxes sorted per camera.
    flat: list[tuple[np.ndarray, tuple[int, int, int]]] = []
    g = 800.0
    flat.append((np.array([[ego_xy[0] - g, ego_xy[1] - g, 0], [ego_xy[0] + g, ego_xy[1] - g, 0],
                           [ego_xy[0] + g, ego_xy[1] + g, 0], [ego_xy[0] - g, ego_xy[1] + g, 0]]), world.ground_rgb))
    for poly, rgb in world.patches:
        if np.linalg.norm(poly[0] - ego_xy) < 120.0:
            flat.append((np.concatenate([poly, np.full((len(poly), 1), 0.005)], axis=1), rgb))
    flat.append((_strip(road, s_road, hw + 0.3, -(hw + 0.3), 0.01), (78, 78, 82)))  # asphalt incl. shoulders
    for side in (-1.0, 1.0):  # solid edge lines
        flat.append((_strip(road, s_road, side * (hw - 0.1), side * (hw - 0.25), 0.02), (235, 235, 230)))
    for s0 in world.dash_s[(world.dash_s > s_lo) & (world.dash_s < s_hi - 3.0)]:
        flat.append((_strip(road, np.array([s0, s0 + 1.5, s0 + 3.0]), 0.075, -0.075, 0.02), (240, 240, 235)))

    boxes = [b for b in world.static_boxes if np.linalg.norm(b.centre[:2] - ego_xy) < 250.0]
    for veh in world.vehicles:
        if not veh.on_road(t, road, ego_sigma):
            continue
        centre, yaw = veh.pose_at(t, road, ego_sigma)
        if np.linalg.norm(centre[:2] - ego_xy) < 200.0:
            boxes.append(_Box(centre, yaw, veh.size, veh.colour))
    boxes += [box for box, _, _ in _event_boxes(world, t) if np.linalg.norm(box.centre[:2] - ego_xy) < 250.0]

    views = {}
    for name in cameras:
        cam = rig[name]
        cam_to_world = ego_to_world @ cam2ego_matrix(cam.sensor2lidar_rotation, cam.sensor2lidar_translation)
        canvas = _Canvas(cam.intrinsic, size, rigid_inverse(cam_to_world), sky)
        for poly, rgb in flat:
            canvas.fill(poly, rgb)
        for box in sorted(boxes, key=lambda b: -float(np.linalg.norm(b.centre - canvas.cam_pos))):
            canvas.box(box, world.sun)
        views[name] = canvas.img
    return views


# ---------------------------------------------------------------------------------------------------
# Log writing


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
    future_event: tuple[str, ...] = ()  # (N,) what shapes each frame's next 4 s (one of FUTURE_EVENTS)
    events: tuple[dict, ...] = ()  # gates and obstacles (global position on the ego lane, gate state over time)


@dataclass
class DemoDataset:
    """Where the demo dataset is and what it holds."""

    root: Path
    devkit_root: Path
    split_dir: Path  # <devkit>/navsim/planning/script/config/common/train_test_split
    data_split: str
    train_split: str
    test_split: str
    train_logs: list[str]
    test_logs: list[str]
    image_size: tuple[int, int]
    image_cameras: tuple[str, ...]
    rig: dict[str, RigCamera]
    logs: dict[str, DemoLog] = field(default_factory=dict)
    navtrain_style_images: bool = False  # train logs have images only for scenes' current and history frames

    @property
    def num_images(self) -> int:
        """Image files written (frames with images x image cameras, over all logs)."""
        return sum(len(log.image_frames) for log in self.logs.values()) * len(self.image_cameras)

    @property
    def logs_dir(self) -> Path:
        return self.root / "navsim_logs" / self.data_split

    @property
    def sensor_root(self) -> Path:
        return self.root / "sensor_blobs" / self.data_split

    def preprocess_config(self, **overrides) -> PreprocessConfig:
        """The paper's resize + crop for this dataset's images (``image_size`` is (W, H))."""
        w, h = self.image_size
        return PreprocessConfig(source_hw=(h, w), **overrides)


def _command_index(lateral: float) -> int:
    if lateral >= COMMAND_THRESHOLD_M:
        return 0  # left
    if lateral <= -COMMAND_THRESHOLD_M:
        return 2  # right
    return 1  # forward


@dataclass(frozen=True)
class _LogContext:
    """Per-log constants every frame of a log reads."""

    out: Path
    log_name: str
    log_index: int
    world: _World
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


@dataclass(frozen=True)
class _EgoFrame:
    """The ego's intended state at one frame (also the ground truth returned in DemoLog)."""

    t: float
    ts: int
    sigma: float  # path length driven (log-local origin at the road's start)
    s_e: float  # centre-line arc length
    offset: float  # lateral offset from the centre line (left +)
    xy: np.ndarray
    heading: float
    kappa_lane: float
    v: float
    vel: np.ndarray
    acc: np.ndarray
    pitch: float
    roll: float
    quat: np.ndarray
    rot: np.ndarray
    ego_to_world: np.ndarray  # log-local
    translation: np.ndarray  # global
    ego2global: np.ndarray
    lateral: float
    cmd: int


def _write_log(args) -> DemoLog:
    (out, log_name, role, log_index, seed_seq, num_frames, image_size, image_cameras, jpeg_quality, kind,
     image_frames) = args
    cv2.setNumThreads(1)
    rng = np.random.default_rng(seed_seq)
    ctx = _log_context(rng, Path(out), log_name, log_index, num_frames, image_size, image_cameras, jpeg_quality,
                       kind, frozenset(image_frames))
    frames, egos = [], []
    data_paths: dict[str, list[str]] = {name: [] for name in ALL_CAMERAS}
    for i in range(num_frames):  # draws from rng in frame order: image file names, then annotation tokens
        ego = _ego_frame(ctx, i)
        cams = _write_frame_images(ctx, rng, ego, data_paths, write=i in ctx.image_frames)
        anns = _annotations(ctx, rng, ego)
        frames.append(_frame_record(ctx, i, ego, cams, anns))
        egos.append(ego)
    _save_log_pickle(ctx, frames)
    return _demo_log(ctx, role, egos, data_paths)


def _log_context(rng: np.random.Generator, out: Path, log_name: str, log_index: int, num_frames: int,
                 image_size: tuple[int, int], image_cameras: tuple[str, ...], jpeg_quality: int, kind: str,
                 image_frames: frozenset[int]) -> _LogContext:
    first_sign = 1.0 if log_index % 2 == 0 else -1.0  # alternate so both curve directions occur early
    world = _make_world(rng, num_frames, first_sign, kind)
    road = world.road
    rig = navsim_like_rig(image_size)
    sky = _sky(image_size, world)
    origin = np.array([rng.uniform(3.0e5, 7.0e5), rng.uniform(3.9e6, 4.6e6), rng.uniform(0.0, 600.0)])
    t0_us = int(1.62e15) + log_index * 3_600_000_000 + int(rng.integers(0, 1_000_000))
    roadblock_ids = [str(int(rng.integers(10_000, 99_999))) for _ in range(int(road.s[-1] // 60) + 1)]
    log_token = rng.bytes(8).hex()
    sigma0 = float(world.path.lam_of(_START_S))
    sensor_dir = out / "sensor_blobs" / DATA_SPLIT / log_name
    for name in image_cameras:
        (sensor_dir / name).mkdir(parents=True, exist_ok=True)
    tokens = [rng.bytes(8).hex() for _ in range(num_frames)]
    return _LogContext(out=out, log_name=log_name, log_index=log_index, world=world, rig=rig, sky=sky, origin=origin,
                       t0_us=t0_us, roadblock_ids=roadblock_ids, log_token=log_token, sigma0=sigma0, tokens=tokens,
                       image_size=image_size, image_cameras=image_cameras, jpeg_quality=jpeg_quality,
                       image_frames=image_frames)


def _ego_frame(ctx: _LogContext, i: int) -> _EgoFrame:
    world, road = ctx.world, ctx.world.road
    t = i * contract.FRAME_INTERVAL_S
    path = world.path
    sigma = ctx.sigma0 + float(world.speed.dist(t))  # the ego's path length
    s_e = float(path.s_of(sigma))
    offset = float(path.offset.value(s_e))
    xy, _ = road.at(s_e, offset)
    heading = path.heading_at(s_e)
    kappa_lane = path.curvature_at(s_e)
    v, dv = float(world.speed.v(t)), float(world.speed.dv(t))
    vel = np.array([v, 0.0])  # rear axle: no side slip
    acc = np.array([dv, v * v * kappa_lane])  # tangential, centripetal
    pitch = world.pitch[0] + world.pitch[1] * math.sin(2 * math.pi * t / world.pitch[2])
    roll = world.roll[0] + world.roll[1] * math.sin(2 * math.pi * t / world.roll[2]) - 0.004 * acc[1]
    quat = quaternion_from_yaw_pitch_roll(heading, pitch, roll)
    rot = quaternion_to_rotation(quat)
    ego_to_world = np.eye(4)
    ego_to_world[:3, :3] = rot
    ego_to_world[:2, 3] = xy
    lateral = _route_lateral_20m(world, s_e, offset)
    translation = ctx.origin + np.array([xy[0], xy[1], 0.0])
    ego2global = np.eye(4)
    ego2global[:3, :3] = rot
    ego2global[:3, 3] = translation
    return _EgoFrame(t=t, ts=ctx.t0_us + i * 500_000, sigma=sigma, s_e=s_e, offset=offset, xy=xy, heading=heading,
                     kappa_lane=kappa_lane, v=v, vel=vel, acc=acc, pitch=pitch, roll=roll, quat=quat, rot=rot,
                     ego_to_world=ego_to_world, translation=translation, ego2global=ego2global, lateral=lateral,
                     cmd=_command_index(lateral))


def _route_lateral_20m(world: _World, s_e: float, offset: float) -> float:
    """OpenScene's driving command input: the route's lane centre line 20 m ahead, expressed in the frame of the
    current centre-line pose. The route is the road; its lane is the one the ego is in (a lane change around an
    obstacle does not change the route, so it does not show in the command)."""
    road = world.road
    lane = world.route_lanes[0 if offset < 0 else 1]
    s20 = float(lane.s_of(lane.lam_of(s_e) + COMMAND_LOOKAHEAD_M))
    here, theta = road.at(s_e, lane.offset.base)
    ahead, _ = road.at(s20, lane.offset.base)
    d = ahead - here
    return float(-math.sin(theta) * d[0] + math.cos(theta) * d[1])


def _write_frame_images(ctx: _LogContext, rng: np.random.Generator, ego: _EgoFrame,
                        data_paths: dict[str, list[str]], *, write: bool = True) -> dict[str, dict]:
    """Render and write this frame's images (when ``write``); return the frame's ``cams`` entry (all 8
    cameras). The file names are drawn either way, so the logs do not depend on which images are written."""
    views = _render_frame_views(ctx.world, ego.s_e, ego.ego_to_world, ego.t, ego.sigma, ctx.rig, ctx.image_cameras,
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


def _annotations(ctx: _LogContext, rng: np.random.Generator, ego: _EgoFrame) -> dict:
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
    for box, name, track in _event_boxes(world, t):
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


def _frame_record(ctx: _LogContext, i: int, ego: _EgoFrame, cams: dict, anns: dict) -> dict:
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
        "traffic_lights": _traffic_lights(ctx.world, ego.s_e, ego.t),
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


def _demo_log(ctx: _LogContext, role: str, egos: list[_EgoFrame], data_paths: dict[str, list[str]]) -> DemoLog:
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
        future_event=tuple(_future_event(ctx, e) for e in egos),
        events=_event_truth(ctx),
    )


def _event_truth(ctx: _LogContext) -> tuple[dict, ...]:
    """The log's gates and obstacles in global coordinates: where they are and, for gates, when they are red."""
    road, out = ctx.world.road, []
    for gate in ctx.world.events.gates:
        xy, th = road.at(gate.s_line, EGO_LANE_OFFSET_M)
        green_from = ctx.t0_us + round(gate.t_green * 1e6) if gate.red and math.isfinite(gate.t_green) else None
        out.append({"kind": "gate", "id": gate.gate_id, "xy": ctx.origin[:2] + xy, "heading": float(th),
                    "red": gate.red, "green_from_us": green_from, "signal_height_m": _SIGNAL_HEIGHT_M})
    for ob in ctx.world.events.obstacles:
        xy, th = road.at(ob.s, EGO_LANE_OFFSET_M)
        out.append({"kind": "obstacle", "id": ob.obstacle_id, "xy": ctx.origin[:2] + xy, "heading": float(th),
                    "size": ob.size})
    return tuple(out)


FUTURE_EVENTS = ("stop_gate", "lane_change", "green_gate", "curve", "none")
_HORIZON_S = 4.0  # the planning horizon: 8 poses at 2 Hz


def _future_event(ctx: _LogContext, ego: _EgoFrame) -> str:
    """What shapes the ego's next 4 s (the first that applies, in FUTURE_EVENTS order): a speed change for a red
    gate, a lane change, a green gate driven through, a change of road curvature, or nothing."""
    world, path = ctx.world, ctx.world.path
    taus = ego.t + np.arange(0.0, _HORIZON_S + 1e-9, 0.1)
    s = path.s_of(np.array([ctx.sigma0 + world.speed.dist(tau) for tau in taus]))
    if max(abs(world.speed.v(tau) - ego.v) for tau in taus) > 0.1:
        return "stop_gate"
    if np.abs(path.offset.value(s) - ego.offset).max() > 0.05:
        return "lane_change"
    if any(not g.red and s[0] <= g.s_line <= s[-1] + 20.0 for g in world.events.gates):
        return "green_gate"
    if np.abs(np.interp(s, path.s, path.curvature) - ego.kappa_lane).max() > 0.01:
        return "curve"
    return "none"


def _split_yaml(scene_filter_name: str, data_split: str) -> str:
    body = {"defaults": [{"scene_filter": scene_filter_name}], "data_split": data_split}
    return yaml.safe_dump(body, sort_keys=False)


def _scene_filter_yaml(log_names: list[str]) -> str:
    body = {
        "_target_": "navsim.common.dataclasses.SceneFilter",
        "_convert_": "all",
        "num_history_frames": _NUM_HISTORY_FRAMES,
        "num_future_frames": _NUM_FUTURE_FRAMES,
        "frame_interval": _SCENE_FRAME_INTERVAL,
        "has_route": True,
        "max_scenes": None,
        "log_names": list(log_names),
        "tokens": None,
    }
    return yaml.safe_dump(body, sort_keys=False)


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def navtrain_style_frames(num_frames: int) -> tuple[int, ...]:
    """The frames of a demo log that are the current or a history frame of some scene of the demo split files
    (every frame has a route, so every full window is a scene): those NAVSIM's navtrain download has images of."""
    window = _NUM_HISTORY_FRAMES + _NUM_FUTURE_FRAMES
    starts = range(0, num_frames - window + 1, _SCENE_FRAME_INTERVAL)
    return tuple(sorted({s + k for s in starts for k in range(_NUM_HISTORY_FRAMES)}))


def log_names_for(num_logs: int, seed: int) -> list[str]:
    return [f"demo-{seed:04d}_log{i:03d}" for i in range(num_logs)]


def write_demo_dataset(
    out: str | Path,
    *,
    num_logs: int = 4,
    frames_per_log: int = 40,
    seed: int = 0,
    image_size: tuple[int, int] = (1920, 1080),
    image_cameras: Sequence[str] | None = None,
    jpeg_quality: int = 90,
    workers: int = 1,
    progress: bool = False,
    navtrain_style_images: bool = False,
    world: str = "events",
) -> DemoDataset:
    """Write the synthetic NAVSIM-format dataset to ``out`` and return what it holds (with ground truth).

    ``image_cameras`` limits which cameras get image files (default: all 8; the pickles always carry all
    8 calibrations). ``workers`` > 1 writes logs in parallel processes; the output does not depend on it.
    ``navtrain_style_images`` writes the train logs' images only for the current and history frames of their
    scenes (:func:`navtrain_style_frames`), as NAVSIM's navtrain sensor download holds them.
    ``world`` is ``"events"`` (stop gates and obstacles that only the cameras show; see ``demo_events``) or
    ``"cruise"`` (the first demo world: no events, the speed varies in slow waves).
    Refuses to write into a non-empty folder that is not a demo dataset, or one written with the other
    ``navtrain_style_images`` (its images would be left there).
    """
    out = Path(out)
    cameras = _check_demo_arguments(out, num_logs, frames_per_log, image_size, image_cameras, world)
    _check_image_style(out, navtrain_style_images)
    w, h = image_size
    names = log_names_for(num_logs, seed)
    num_test = max(1, round(num_logs / 4))
    roles = ["train"] * (num_logs - num_test) + ["test"] * num_test
    params = _world_params(seed, frames_per_log, (w, h), cameras, jpeg_quality, names, roles, world)
    if navtrain_style_images:  # only then: a world with every image keeps its demo_world.json bytes
        params["navtrain_style_images"] = True
    marker = out / "demo_world.json"
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write_text(marker, json.dumps({**params, "complete": False}, indent=2))
    (out / "navsim_logs" / DATA_SPLIT).mkdir(parents=True, exist_ok=True)
    (out / "sensor_blobs" / DATA_SPLIT).mkdir(parents=True, exist_ok=True)

    jobs = _log_jobs(out, names, roles, seed, frames_per_log, (w, h), cameras, jpeg_quality, world,
                     navtrain_style_images)
    logs = _run_log_jobs(jobs, workers, len(cameras), progress)

    devkit = out / DEVKIT_DIRNAME
    split_dir = devkit / SPLIT_CONFIG_DIR
    for split, role in ((TRAIN_SPLIT, "train"), (TEST_SPLIT, "test")):
        _atomic_write_text(split_dir / f"{split}.yaml", _split_yaml(split, DATA_SPLIT))
        _atomic_write_text(split_dir / "scene_filter" / f"{split}.yaml", _scene_filter_yaml(params[f"{role}_logs"]))
    _atomic_write_text(marker, json.dumps({**params, "complete": True}, indent=2))
    return DemoDataset(
        root=out,
        devkit_root=devkit,
        split_dir=split_dir,
        data_split=DATA_SPLIT,
        train_split=TRAIN_SPLIT,
        test_split=TEST_SPLIT,
        train_logs=params["train_logs"],
        test_logs=params["test_logs"],
        image_size=(w, h),
        image_cameras=cameras,
        rig=navsim_like_rig((w, h)),
        logs=logs,
        navtrain_style_images=navtrain_style_images,
    )


def _log_jobs(out: Path, names: list[str], roles: list[str], seed: int, frames_per_log: int,
              image_size: tuple[int, int], cameras: tuple[str, ...], jpeg_quality: int, world: str,
              navtrain_style_images: bool) -> list[tuple]:
    """One ``_write_log`` argument tuple per log; the last item is the frames that get image files."""
    seeds = np.random.SeedSequence(seed).spawn(len(names))
    navtrain_frames = navtrain_style_frames(frames_per_log)
    every_frame = tuple(range(frames_per_log))
    return [(str(out), name, role, i, seeds[i], frames_per_log, image_size, cameras, jpeg_quality, world,
             navtrain_frames if navtrain_style_images and role == "train" else every_frame)
            for i, (name, role) in enumerate(zip(names, roles))]


def _world_params(seed: int, frames_per_log: int, image_size: tuple[int, int], cameras: tuple[str, ...],
                  jpeg_quality: int, names: list[str], roles: list[str], world: str) -> dict:
    """The generator's parameters and the split assignment, as ``demo_world.json`` records them."""
    w, h = image_size
    events = {"events": demo_events.event_parameters()} if world == "events" else {}
    return {
        "format_version": DEMO_FORMAT_VERSION, "world": world, **events, "seed": seed, "num_logs": len(names), "frames_per_log": frames_per_log,
        "image_size": [w, h], "image_cameras": list(cameras), "jpeg_quality": jpeg_quality,
        "data_split": DATA_SPLIT, "train_split": TRAIN_SPLIT, "test_split": TEST_SPLIT,
        "train_logs": [n for n, r in zip(names, roles) if r == "train"],
        "test_logs": [n for n, r in zip(names, roles) if r == "test"],
    }


def _check_demo_arguments(out: Path, num_logs: int, frames_per_log: int, image_size: tuple[int, int],
                          image_cameras: Sequence[str] | None, world: str) -> tuple[str, ...]:
    """DemoDataError for arguments no demo dataset can be written with; returns the cameras to render."""
    if world not in WORLDS:
        raise DemoDataError(f"unknown world {world!r}; choose one of {list(WORLDS)}")
    if num_logs < 2:
        raise DemoDataError(f"num_logs must be >= 2 (one train and one held-out test log), got {num_logs}")
    if frames_per_log < 14:
        raise DemoDataError(f"frames_per_log must be >= 14 (a NAVSIM scene is 4 + 10 frames), got {frames_per_log}")
    w, h = image_size
    if w < 16 or h < 16:
        raise DemoDataError(f"image_size must be at least 16x16, got {image_size}")
    cameras = tuple(ALL_CAMERAS if image_cameras is None else image_cameras)
    unknown = [c for c in cameras if c not in ALL_CAMERAS]
    if unknown:
        raise DemoDataError(f"unknown camera(s) {unknown}; known: {list(ALL_CAMERAS)}")
    if out.exists() and any(out.iterdir()) and not (out / "demo_world.json").is_file():
        raise DemoDataError("output folder is not empty and holds no demo dataset; choose a new folder", path=out)
    return cameras


def _check_image_style(out: Path, navtrain_style_images: bool) -> None:
    """DemoDataError when ``out`` holds a demo world written with the other ``navtrain_style_images``."""
    marker = out / "demo_world.json"
    if not marker.is_file():
        return
    try:
        existing = bool(json.loads(marker.read_text()).get("navtrain_style_images", False))
    except (OSError, ValueError, AttributeError) as exc:
        raise DemoDataError(f"cannot read the existing demo_world.json ({exc}); choose a new folder",
                            path=marker) from exc
    if existing != navtrain_style_images:
        have = "navtrain-style" if existing else "all"
        raise DemoDataError(f"the folder holds a demo world with {have} images; write the other kind to a new folder",
                            path=out)


def _run_log_jobs(jobs: list[tuple], workers: int, cameras_per_frame: int, progress: bool) -> dict[str, DemoLog]:
    """``_write_log`` over ``jobs``, in ``workers`` processes when > 1; the logs by name, in job order."""
    logs: dict[str, DemoLog] = {}
    total = sum(len(job[-1]) for job in jobs) * cameras_per_frame  # job[-1]: the frames that get images
    bar = Progress(total, "demo-data", unit="images") if progress else None
    try:
        if workers > 1:
            # fork: works from any caller (stdin, notebooks); the workers only run numpy/cv2 code.
            methods = multiprocessing.get_all_start_methods()
            ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
            with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
                written = pool.map(_write_log, jobs)
                for log in written:
                    logs[log.name] = log
                    if bar is not None:
                        bar.update(len(log.image_frames) * cameras_per_frame)
        else:
            for job in jobs:
                log = _write_log(job)
                logs[log.name] = log
                if bar is not None:
                    bar.update(len(log.image_frames) * cameras_per_frame)
    finally:
        if bar is not None:
            bar.close()
    return logs
