"""The demo world of one log: the road (a two-lane road along a smooth random curve), the ego's speed profile and
path over it, the scene around it (roadside posts, buildings, ground patches, other vehicles) and, in the events
world, its stop gates and obstacles as boxes. Coordinates are log-local (x, y on the ground, z up).

:func:`make_world` draws everything from one random generator in a fixed order: the order of its calls is part
of the output (the demo data is a pure function of the seed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from cache import sample as contract

from .events import (CRUISE_SPEED_RANGE, EgoPath, Events, LaneOffset, StopGo, obstacle_lane_offset, plan_events,
                     schedule_stops)

LANE_WIDTH_M = 3.6
ROAD_HALF_WIDTH_M = LANE_WIDTH_M  # two lanes
SHOULDER_M = 0.3  # asphalt beyond each edge line
ASPHALT_HALF_WIDTH_M = ROAD_HALF_WIDTH_M + SHOULDER_M  # the drivable surface (the world record's road width)
EGO_LANE_OFFSET_M = -LANE_WIDTH_M / 2  # right lane (y is left)
START_S = 80.0  # centre-line arc length where the ego starts (road behind it for the rear cameras)
_DS = 0.25  # centre-line sampling [m]


# ---------------------------------------------------------------------------------------------------
# The road, the ego's speed and the scene


@dataclass
class Road:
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


def _make_road(rng: np.random.Generator, length: float, first_sign: float) -> Road:
    s = np.arange(0.0, length + _DS, _DS)
    kappa = np.zeros_like(s)
    sign = first_sign
    half = rng.uniform(15.0, 28.0)
    centre = START_S + half + rng.uniform(5.0, 20.0)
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
    return Road(s=s, xy=np.stack([x, y], axis=1), theta=theta, kappa=kappa, lane_sigma=lane_sigma)


@dataclass
class Speed:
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
class Box:
    centre: np.ndarray  # (3,) log-local
    yaw: float
    size: np.ndarray  # (3,) length, width, height
    colour: tuple[int, int, int]  # RGB


@dataclass
class Vehicle:
    kind: str  # "lead", "oncoming", "parked"
    offset: float
    s0: float
    speed: float
    size: np.ndarray
    colour: tuple[int, int, int]
    track_token: str
    gap: tuple[float, float, float] = (0.0, 0.0, 0.0)  # lead: gap0, amplitude, period

    def s_at(self, t: float, road: Road, ego_sigma: float) -> float:
        if self.kind == "lead":
            g0, ga, gp = self.gap
            return float(road.s_of_lane_sigma(ego_sigma + g0 + ga * math.sin(2 * math.pi * t / gp)))
        if self.kind == "oncoming":
            return self.s0 - self.speed * t
        return self.s0

    def on_road(self, t: float, road: Road, ego_sigma: float) -> bool:
        """False once an oncoming vehicle has driven off the generated stretch of road."""
        return 0.0 <= self.s_at(t, road, ego_sigma) <= road.s[-1]

    def pose_at(self, t: float, road: Road, ego_sigma: float) -> tuple[np.ndarray, float]:
        s = self.s_at(t, road, ego_sigma)
        xy, th = road.at(s, self.offset)
        yaw = float(th) + (math.pi if self.kind == "oncoming" else 0.0)
        return np.array([xy[0], xy[1], self.size[2] / 2]), yaw


_VEHICLE_COLOURS = [
    (180, 30, 30), (30, 60, 150), (220, 220, 215), (35, 35, 38), (150, 150, 155), (200, 160, 40), (40, 110, 60)
]
_BUILDING_COLOURS = [(190, 170, 140), (160, 95, 70), (200, 195, 185), (120, 120, 130), (175, 150, 115)]


def _distance_to_road(points_xy: np.ndarray, road: Road) -> np.ndarray:
    pts = road.xy[::8]  # 2 m spacing is plenty for a keep-out test
    d = np.linalg.norm(points_xy[:, None, :] - pts[None, :, :], axis=-1)
    return d.min(axis=1)


def _box_corners_xy(centre_xy: np.ndarray, yaw: float, length: float, width: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
    return centre_xy + local @ np.array([[c, s], [-s, c]])


@dataclass
class World:
    road: Road
    speed: Speed | StopGo
    path: EgoPath  # the ego's path over the road (lane changes included)
    route_lanes: tuple[EgoPath, EgoPath]  # the route's right and left lane centre lines (the command's reference)
    events: Events  # stop gates and obstacles (none in the cruise world)
    pitch: tuple[float, float, float]  # mean, amplitude, period
    roll: tuple[float, float, float]
    static_boxes: list[Box]
    patches: list[tuple[np.ndarray, tuple[int, int, int]]]  # ground patches (polygon (N, 2), RGB)
    vehicles: list[Vehicle]
    dash_s: np.ndarray  # start arc lengths of the centre-line dashes
    ground_rgb: tuple[int, int, int]
    sky_top_rgb: tuple[int, int, int]
    sky_horizon_rgb: tuple[int, int, int]
    sun: np.ndarray  # (3,) unit vector towards the sun


def make_world(rng: np.random.Generator, num_frames: int, first_sign: float, kind: str) -> World:
    # Every helper draws from ``rng`` in a fixed order: the order of the calls below is part of the output.
    duration = (num_frames - 1) * contract.FRAME_INTERVAL_S
    if kind == "cruise":
        speed: Speed | StopGo = Speed(v0=rng.uniform(6.0, 9.0), a=rng.uniform(1.0, 2.5), p=rng.uniform(8.0, 16.0),
                                      phi=rng.uniform(0, 2 * np.pi))
        travel = float(speed.dist(duration))
    else:
        cruise_speed = rng.uniform(*CRUISE_SPEED_RANGE)
        travel = cruise_speed * duration  # an upper bound: stops only shorten it
    length = START_S + travel + 260.0  # lookahead, lead vehicle and visible road ahead
    road = _make_road(rng, length, first_sign)
    static = _roadside_posts(rng, road, length) + _buildings(rng, road, length)
    patches = _ground_patches(rng, road, length)
    vehicles = _vehicles(rng, length) if kind == "cruise" else _parked_vehicles(rng, length)
    if kind == "cruise":
        events = Events()
        path = EgoPath.build(road.s, road.theta, road.kappa, LaneOffset(EGO_LANE_OFFSET_M))
    else:
        # Events up to 60 m before the road's end: those beyond the ego's reach are still seen ahead.
        events = plan_events(rng, START_S, length - 60.0, cruise_speed)
        offset = obstacle_lane_offset(EGO_LANE_OFFSET_M, LANE_WIDTH_M, events.obstacles)
        path = EgoPath.build(road.s, road.theta, road.kappa, offset)
        speed = schedule_stops(events.gates, path, START_S, cruise_speed)
    right, left = (EgoPath.build(road.s, road.theta, road.kappa, LaneOffset(lane))
                   for lane in (EGO_LANE_OFFSET_M, -EGO_LANE_OFFSET_M))
    tone = rng.uniform(-12, 12)
    sun = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0])
    return World(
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
        ground_rgb=to_rgb(c + tone for c in (112, 122, 78)),
        sky_top_rgb=(70, 120, 200),
        sky_horizon_rgb=(190, 210, 230),
        sun=sun / np.linalg.norm(sun),
    )


def _roadside_posts(rng: np.random.Generator, road: Road, length: float) -> list[Box]:
    """Roadside posts every ~25 m on both sides."""
    posts = []
    for side in (-1.0, 1.0):
        for s in np.arange(rng.uniform(0, 25), length, 25.0):
            xy, th = road.at(s + rng.uniform(-3, 3), side * (ROAD_HALF_WIDTH_M + 3.0))
            posts.append(Box(np.array([xy[0], xy[1], 1.25]), float(th), np.array([0.25, 0.25, 2.5]), (120, 120, 118)))
    return posts


def _buildings(rng: np.random.Generator, road: Road, length: float) -> list[Box]:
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
        buildings.append(Box(np.array([xy[0], xy[1], hgt / 2]), float(th), np.array([lgt, dep, hgt]), colour))
    return buildings


def _ground_patches(rng: np.random.Generator, road: Road, length: float) -> list:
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


def _vehicles(rng: np.random.Generator, length: float) -> list[Vehicle]:
    """A lead vehicle (70% of logs), a column of oncoming vehicles and a few parked ones."""
    vehicles: list[Vehicle] = []
    if rng.random() < 0.7:
        vehicles.append(
            Vehicle("lead", EGO_LANE_OFFSET_M, 0.0, 0.0, _vehicle_size(rng), _vehicle_colour(rng), rng.bytes(8).hex(),
                    gap=(rng.uniform(22.0, 35.0), rng.uniform(2.0, 5.0), rng.uniform(8.0, 14.0)))
        )
    oncoming_speed = rng.uniform(5.0, 12.0)  # one speed per log: oncoming vehicles never drive through each other
    s_oncoming = START_S + 30.0 + np.cumsum(rng.uniform(25.0, 80.0, int(rng.integers(3, 7))))
    for s0 in s_oncoming[s_oncoming < length]:
        vehicles.append(
            Vehicle("oncoming", -EGO_LANE_OFFSET_M, float(s0), oncoming_speed, _vehicle_size(rng), _vehicle_colour(rng),
                    rng.bytes(8).hex())
        )
    return vehicles + _parked_vehicles(rng, length)


def _parked_vehicles(rng: np.random.Generator, length: float) -> list[Vehicle]:
    """A few vehicles parked on the shoulders (the events world's only other vehicles: moving traffic would
    have to take part in its stops and lane changes)."""
    parked = []
    for _ in range(int(rng.integers(2, 5))):
        side = rng.choice([-1.0, 1.0])
        parked.append(
            Vehicle("parked", side * (ROAD_HALF_WIDTH_M + 1.4), rng.uniform(START_S + 10, length - 40), 0.0,
                    _vehicle_size(rng), _vehicle_colour(rng), rng.bytes(8).hex())
        )
    return parked


# ---------------------------------------------------------------------------------------------------
# The events world's objects


_GATE_POST_OFFSET_M = ROAD_HALF_WIDTH_M + 2.0  # portal posts well clear of the road edge
_SIGNAL_RED = (230, 30, 25)
_SIGNAL_GREEN = (30, 205, 70)
SIGNAL_HEIGHT_M = 5.6  # centre of the signal panel above the road (under the crossbar)
_DOOR_BANDS_M = ((0.2, 1.8), (1.8, 2.6), (2.6, 4.4))  # a closed gate's door: red, white, red bands (height)
_DOOR_COLOURS = ((225, 35, 30), (245, 245, 240))
_OBSTACLE_COLOUR = (250, 125, 15)  # construction orange
_TAPER_BOARDS = 6
_TAPER_LENGTH_M = 24.0


def event_boxes(world: World, t: float) -> list[tuple[Box, str | None, int]]:
    """The gates' and obstacles' boxes at time ``t``, each with its NAVSIM annotation class (None: not an
    annotated object) and a number that stays the box's own over time (its track).

    A gate: two posts and a crossbar, a signal panel across the road (red or green) and, while red, a closed
    red-white-red door across the road at the stop line. An obstacle: an orange trailer in the ego lane behind
    a taper of orange boards that closes the lane. The cues are large on purpose: a few patches of the crop
    from 40 m, most of the front view up close."""
    road = world.road
    out: list[tuple[Box, str | None, int]] = []
    grey = (90, 90, 95)
    for gate in world.events.gates:
        _, th = road.at(gate.s_line)
        th = float(th)
        for side in (-1.0, 1.0):
            xy, _ = road.at(gate.s_line, side * _GATE_POST_OFFSET_M)
            out.append((Box(np.array([xy[0], xy[1], 3.3]), th, np.array([0.35, 0.35, 6.6]), grey), None, -1))
        xy, _ = road.at(gate.s_line)
        span = 2 * _GATE_POST_OFFSET_M
        out.append((Box(np.array([xy[0], xy[1], 6.5]), th, np.array([0.4, span, 0.3]), grey), None, -1))
        red = gate.is_red(t)
        out.append((Box(np.array([xy[0], xy[1], SIGNAL_HEIGHT_M]), th, np.array([0.3, span - 0.6, 1.2]),
                        _SIGNAL_RED if red else _SIGNAL_GREEN), None, -1))
        if red:
            for k, (z0, z1) in enumerate(_DOOR_BANDS_M):
                out.append((Box(np.array([xy[0], xy[1], (z0 + z1) / 2]), th,
                                np.array([0.3, 2 * ROAD_HALF_WIDTH_M, z1 - z0]),
                                _DOOR_COLOURS[k % 2]), "barrier", gate.gate_id * 16 + k))
    for ob in world.events.obstacles:
        xy, th = road.at(ob.s, EGO_LANE_OFFSET_M)
        out.append((Box(np.array([xy[0], xy[1], ob.size[2] / 2]), float(th), np.array(ob.size), _OBSTACLE_COLOUR),
                    "generic_object", ob.obstacle_id * 16))
        for k in range(_TAPER_BOARDS):  # from the road edge to the centre line, ending 4 m before the trailer
            u = k / (_TAPER_BOARDS - 1)
            s_board = ob.s - _TAPER_LENGTH_M - 4.0 + u * _TAPER_LENGTH_M
            bxy, bth = road.at(s_board, -(ROAD_HALF_WIDTH_M - 0.4) * (1 - u) - 0.5 * u)
            out.append((Box(np.array([bxy[0], bxy[1], 0.85]), float(bth), np.array([0.15, 1.3, 1.1]),
                            _OBSTACLE_COLOUR), "barrier", ob.obstacle_id * 16 + 1 + k))
    return out


def traffic_lights(world: World, s_e: float, t: float) -> list[tuple[int, bool]]:
    """OpenScene's traffic_lights for the gates from 10 m behind to 100 m ahead: (lane connector id, is red)."""
    return [(gate.gate_id, gate.is_red(t)) for gate in world.events.gates if -10.0 <= gate.s_line - s_e <= 100.0]


def to_rgb(values: Iterable[float]) -> tuple[int, int, int]:
    """An RGB colour from three values, clipped to 0..255 and truncated to integers."""
    r, g, b = (int(np.clip(v, 0, 255)) for v in values)
    return (r, g, b)
