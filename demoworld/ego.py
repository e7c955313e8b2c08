"""The ego of a demo log, frame by frame: its intended state (pose on its path, speed, dynamics, pitch and roll,
the driving command from the route as OpenScene derives it) and the ground-truth labels the generator keeps of
each log (what shapes each frame's next 4 s, where the events are). The log writer records the state in the
OpenScene log entries; tests check the reader and the cache against the labels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cache import sample as contract
from wamcore.rigid import quaternion_from_yaw_pitch_roll, quaternion_to_rotation

from .world import EGO_LANE_OFFSET_M, SIGNAL_HEIGHT_M, World

COMMAND_LOOKAHEAD_M = 20.0  # OpenScene driving_command: route point 20 m ahead
COMMAND_THRESHOLD_M = 2.0  # ... with a +-2 m lateral threshold


@dataclass(frozen=True)
class EgoFrame:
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


def ego_frame(world: World, i: int, *, sigma0: float, origin: np.ndarray, t0_us: int) -> EgoFrame:
    """The ego's intended state at frame ``i`` of a log whose ego starts at path length ``sigma0`` (log-local), whose
    log-local origin is at ``origin`` (global) and whose first frame is at ``t0_us``."""
    road = world.road
    t = i * contract.FRAME_INTERVAL_S
    path = world.path
    sigma = sigma0 + float(world.speed.dist(t))  # the ego's path length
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
    translation = origin + np.array([xy[0], xy[1], 0.0])
    ego2global = np.eye(4)
    ego2global[:3, :3] = rot
    ego2global[:3, 3] = translation
    return EgoFrame(t=t, ts=t0_us + i * 500_000, sigma=sigma, s_e=s_e, offset=offset, xy=xy, heading=heading,
                    kappa_lane=kappa_lane, v=v, vel=vel, acc=acc, pitch=pitch, roll=roll, quat=quat, rot=rot,
                    ego_to_world=ego_to_world, translation=translation, ego2global=ego2global, lateral=lateral,
                    cmd=_command_index(lateral))


def _route_lateral_20m(world: World, s_e: float, offset: float) -> float:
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


def _command_index(lateral: float) -> int:
    if lateral >= COMMAND_THRESHOLD_M:
        return 0  # left
    if lateral <= -COMMAND_THRESHOLD_M:
        return 2  # right
    return 1  # forward


def event_truth(world: World, origin: np.ndarray, t0_us: int) -> tuple[dict, ...]:
    """The log's gates and obstacles in global coordinates (log-local origin at ``origin``, first frame at
    ``t0_us``): where they are and, for gates, when they are red."""
    road, out = world.road, []
    for gate in world.events.gates:
        xy, th = road.at(gate.s_line, EGO_LANE_OFFSET_M)
        green_from = t0_us + round(gate.t_green * 1e6) if gate.red and math.isfinite(gate.t_green) else None
        out.append({"kind": "gate", "id": gate.gate_id, "xy": origin[:2] + xy, "heading": float(th),
                    "red": gate.red, "green_from_us": green_from, "signal_height_m": SIGNAL_HEIGHT_M})
    for ob in world.events.obstacles:
        xy, th = road.at(ob.s, EGO_LANE_OFFSET_M)
        out.append({"kind": "obstacle", "id": ob.obstacle_id, "xy": origin[:2] + xy, "heading": float(th),
                    "size": ob.size})
    return tuple(out)


FUTURE_EVENTS = ("stop_gate", "lane_change", "green_gate", "curve", "none")
_HORIZON_S = 4.0  # the planning horizon: 8 poses at 2 Hz


def future_event(world: World, sigma0: float, ego: EgoFrame) -> str:
    """What shapes the ego's next 4 s (the first that applies, in FUTURE_EVENTS order): a speed change for a red
    gate, a lane change, a green gate driven through, a change of road curvature, or nothing."""
    path = world.path
    taus = ego.t + np.arange(0.0, _HORIZON_S + 1e-9, 0.1)
    s = path.s_of(np.array([sigma0 + world.speed.dist(tau) for tau in taus]))
    if max(abs(world.speed.v(tau) - ego.v) for tau in taus) > 0.1:
        return "stop_gate"
    if np.abs(path.offset.value(s) - ego.offset).max() > 0.05:
        return "lane_change"
    if any(not g.red and s[0] <= g.s_line <= s[-1] + 20.0 for g in world.events.gates):
        return "green_gate"
    if np.abs(np.interp(s, path.s, path.curvature) - ego.kappa_lane).max() > 0.01:
        return "curve"
    return "none"


SCENE_LABELS = ("red_gate_ahead", "moving_off", "trailer_ahead", "passing_trailer", "green_gate", "curve",
                "nothing")
"""The world records' scene labels (what ``wam-train eval`` groups by as ``world_events``): ``future_event``'s,
with a red gate's speed change split into slowing for it (``red_gate_ahead``) and moving off once it opened, and
a lane change into the one out to pass a trailer ahead and the one back after passing it."""

EVENT_LABEL = {"green_gate": "green_gate", "curve": "curve", "none": "nothing"}


def scene_label(world: World, sigma0: float, ego: EgoFrame, event: str) -> str:
    """The frame's scene label (SCENE_LABELS) given its ``future_event``."""
    if event == "stop_gate":
        taus = ego.t + np.arange(0.0, _HORIZON_S + 1e-9, 0.1)
        slows = min(world.speed.v(tau) for tau in taus) < ego.v - 0.1
        return "red_gate_ahead" if slows else "moving_off"
    if event == "lane_change":
        s_end = world.path.s_of(sigma0 + world.speed.dist(ego.t + _HORIZON_S))
        return "trailer_ahead" if float(world.path.offset.value(s_end)) > ego.offset else "passing_trailer"
    return EVENT_LABEL[event]
