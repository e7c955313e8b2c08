"""The demo world's visible events and the ego motion they cause (the default ``events`` world).

The events world is built so that the next 4 s of the ego's motion depend on what only the cameras show
(the ego status and the driving command do not give it away):

* **Stop gates**: a portal over the road with a signal panel across it and, while closed (red), a
  red-and-white door across the road at the stop line. A gate is red (closed) or green (open). At a
  red gate the ego cruises on until a smooth braking curve brings its rear axle to rest ``STOP_BACK_M`` before
  the stop line; after a short wait the gate opens (panel green, door gone) and the ego accelerates back to its
  cruise speed. A green gate is driven through at cruise speed. Braking starts 2-4 s after a red gate is
  10-60 m ahead and clearly visible, so at that moment the ego status is still pure cruise.
* **Obstacles**: a bright orange trailer standing in the ego lane behind a taper of orange boards. The ego
  changes to the left lane in good
  time, passes it and changes back; the lateral offset is a minimum-jerk step, so its onset is invisible in
  the current lateral acceleration.
* **Curves** (from the road itself): curvature changes within the planning horizon.

The cruise speed is constant per log, so where no event lies ahead the future is the constant-velocity
extrapolation along the road: what the images add is exactly the events. Everything here is a pure function
of the random generator's draws, in a fixed order.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

# Stop gates
STOP_BACK_M = 6.0  # rear axle stops 6 m before the stop line: the front bumper (~3.9 m ahead) ~2 m short of it
GATE_SHARE = 0.6  # share of events that are stop gates (the rest: obstacles in the ego lane)
RED_SHARE = 0.6  # share of gates that are red when the ego approaches (so both states are common)
# Braking, acceleration and waiting are the same at every gate: what the future holds is then given by what
# the cameras show (the door, its distance) and the ego status, with no hidden random driver behaviour left.
PEAK_DECEL_RANGE = (2.0, 2.0)  # m/s^2, peak of the cosine braking curve (comfortable braking)
PEAK_ACCEL_RANGE = (1.5, 1.5)  # m/s^2, peak of the cosine acceleration back to cruise speed
WAIT_RANGE_S = (2.0, 2.0)  # standstill before a red gate opens
GREEN_RUNOUT_M = 10.0  # a green gate's zone ends this far past its line (nothing happens there)
# Obstacles
LANE_CHANGE_LENGTH_M = 40.0  # centre-line length of one lane change (lateral accel <= 1.3 m/s^2 at 10 m/s)
LANE_CHANGE_CLEARANCE_M = 10.0  # the ego is fully in the other lane this far before the obstacle's centre
PASS_CLEARANCE_M = 6.0  # ... and starts back this far after it (rear bumper clear of the trailer)
OBSTACLE_SIZE_M = (4.0, 2.4, 3.0)  # length, width, height of the trailer
# Event spacing along the centre line: the first zone starts soon after the log's start, and zones follow
# one another with a short gap, so most samples' 4-s future is shaped by an event.
FIRST_EVENT_RANGE_M = (10.0, 40.0)
EVENT_GAP_RANGE_M = (8.0, 30.0)
CRUISE_SPEED_RANGE = (8.0, 9.0)  # m/s, one per log


def event_parameters() -> dict:
    """The events world's generator constants, as ``demo_world.json`` records them."""
    return {
        "gate_share": GATE_SHARE, "red_share": RED_SHARE, "stop_back_m": STOP_BACK_M,
        "peak_decel_range": list(PEAK_DECEL_RANGE), "peak_accel_range": list(PEAK_ACCEL_RANGE),
        "wait_range_s": list(WAIT_RANGE_S), "lane_change_length_m": LANE_CHANGE_LENGTH_M,
        "lane_change_clearance_m": LANE_CHANGE_CLEARANCE_M, "pass_clearance_m": PASS_CLEARANCE_M,
        "obstacle_size_m": list(OBSTACLE_SIZE_M), "first_event_range_m": list(FIRST_EVENT_RANGE_M),
        "event_gap_range_m": list(EVENT_GAP_RANGE_M), "cruise_speed_range": list(CRUISE_SPEED_RANGE),
    }


@dataclass
class Gate:
    gate_id: int  # the traffic light's lane-connector id in the log's traffic_lights
    s_line: float  # centre-line arc length of the stop line
    red: bool  # red (closed) when the ego approaches
    peak_decel: float
    peak_accel: float
    wait_s: float
    t_green: float = -math.inf  # time the gate turns green (set by the schedule for red gates)

    def is_red(self, t: float) -> bool:
        return self.red and t < self.t_green


@dataclass
class Obstacle:
    obstacle_id: int
    s: float  # centre-line arc length of its centre (in the ego lane)
    size: tuple[float, float, float]


@dataclass
class Events:
    gates: list[Gate] = field(default_factory=list)
    obstacles: list[Obstacle] = field(default_factory=list)


def braking_distance(speed: float, peak_decel: float) -> float:
    """Distance of the cosine braking curve v(τ) = v0 (1 + cos(π τ / T)) / 2 with the given peak deceleration
    v0 π / (2 T): it covers v0 T / 2."""
    return speed * speed * math.pi / (4.0 * peak_decel)


def plan_events(rng: np.random.Generator, s_start: float, s_end: float, cruise_speed: float) -> Events:
    """Stop gates and obstacles along the centre line from ``s_start`` (the ego's start) to ``s_end``.

    Each event owns a zone (where it changes the ego's motion, plus its lead-in); zones never overlap, and a
    zone that would run past ``s_end`` ends the plan."""
    events = Events()
    s = s_start + rng.uniform(*FIRST_EVENT_RANGE_M)  # where the next zone starts
    while True:
        event_id = 100 + len(events.gates) + len(events.obstacles)
        if rng.random() < GATE_SHARE:
            red = bool(rng.random() < RED_SHARE)
            decel, accel, wait = (rng.uniform(*PEAK_DECEL_RANGE), rng.uniform(*PEAK_ACCEL_RANGE),
                                  rng.uniform(*WAIT_RANGE_S))
            s_line = s + braking_distance(cruise_speed, decel) + STOP_BACK_M
            zone_end = s_line + (acceleration_distance(cruise_speed, accel) if red else GREEN_RUNOUT_M)
            if zone_end > s_end:
                return events
            events.gates.append(Gate(event_id, s_line, red, decel, accel, wait))
        else:
            s_obstacle = s + LANE_CHANGE_LENGTH_M + LANE_CHANGE_CLEARANCE_M
            zone_end = s_obstacle + PASS_CLEARANCE_M + LANE_CHANGE_LENGTH_M
            if zone_end > s_end:
                return events
            events.obstacles.append(Obstacle(event_id, s_obstacle, OBSTACLE_SIZE_M))
        s = zone_end + rng.uniform(*EVENT_GAP_RANGE_M)


def acceleration_distance(speed: float, peak_accel: float) -> float:
    """Distance of the cosine acceleration from rest to ``speed`` with the given peak (as braking_distance)."""
    return speed * speed * math.pi / (4.0 * peak_accel)


# ---------------------------------------------------------------------------------------------------
# Lateral: the ego's offset from the centre line


@dataclass(frozen=True)
class LaneOffset:
    """Lateral offset o(s) from the centre line (left +): ``base`` plus smooth steps (s0, s1, delta), each
    o += delta q(u) with u = (s - s0) / (s1 - s0) clipped to [0, 1] and q the minimum-jerk step
    10u^3 - 15u^4 + 6u^5: slope and curvature are zero at both ends, so the path's curvature stays continuous
    (a driver turns the wheel gradually, and the lane change's onset is invisible in the current ego status)."""

    base: float
    steps: tuple[tuple[float, float, float], ...] = ()

    def value(self, s) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        out = np.full_like(s, self.base)
        for s0, s1, delta in self.steps:
            u = np.clip((s - s0) / (s1 - s0), 0.0, 1.0)
            out = out + delta * u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u)
        return out

    def slope(self, s) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        out = np.zeros_like(s)
        for s0, s1, delta in self.steps:
            u = np.clip((s - s0) / (s1 - s0), 0.0, 1.0)
            out = out + delta / (s1 - s0) * 30.0 * u * u * (1.0 - u) ** 2
        return out


def obstacle_lane_offset(base: float, lane_width: float, obstacles: list[Obstacle]) -> LaneOffset:
    """Out to the neighbouring (left) lane before each obstacle, back after it."""
    steps = []
    for ob in obstacles:
        out_end = ob.s - LANE_CHANGE_CLEARANCE_M
        back_start = ob.s + PASS_CLEARANCE_M
        steps.append((out_end - LANE_CHANGE_LENGTH_M, out_end, lane_width))
        steps.append((back_start, back_start + LANE_CHANGE_LENGTH_M, -lane_width))
    return LaneOffset(base, tuple(steps))


@dataclass
class EgoPath:
    """The ego's path p(s) = c(s) + o(s) n(s) over the road's centre-line grid ``s``, with its path length
    λ(s), heading ψ(s) = θ(s) + atan2(o', 1 - κ o) and curvature dψ/dλ (the ego drives without side slip, so
    its heading is the path's tangent)."""

    s: np.ndarray  # (S,) centre-line arc length grid
    offset: LaneOffset
    lam: np.ndarray  # (S,) path length
    heading: np.ndarray  # (S,)
    curvature: np.ndarray  # (S,)

    @classmethod
    def build(cls, s: np.ndarray, theta: np.ndarray, kappa: np.ndarray, offset: LaneOffset) -> "EgoPath":
        o, o1 = offset.value(s), offset.slope(s)
        along = 1.0 - kappa * o  # |d(c + o n)/ds| along the tangent for an offset curve
        stretch = np.hypot(along, o1)
        lam = np.concatenate([[0.0], np.cumsum(0.5 * (stretch[1:] + stretch[:-1]) * np.diff(s))])
        heading = theta + np.arctan2(o1, along)
        curvature = np.gradient(heading, s) / stretch
        return cls(s=s, offset=offset, lam=lam, heading=heading, curvature=curvature)

    def s_of(self, lam):
        return np.interp(lam, self.lam, self.s)

    def lam_of(self, s):
        return np.interp(s, self.s, self.lam)

    def heading_at(self, s) -> float:
        return float(np.interp(s, self.s, self.heading))

    def curvature_at(self, s) -> float:
        return float(np.interp(s, self.s, self.curvature))


# ---------------------------------------------------------------------------------------------------
# Longitudinal: the ego's speed over time


@dataclass(frozen=True)
class _Segment:
    t0: float
    duration: float  # inf for the final cruise
    dist0: float  # distance driven at t0
    v_from: float
    v_to: float  # a cosine transition from v_from to v_to over ``duration`` (equal: constant speed)


class StopGo:
    """Piecewise speed profile over time: cruise, cosine braking to rest, standstill, cosine acceleration.
    The acceleration is continuous (zero at every joint), as a real driver's is. Same interface as the cruise
    world's speed profile: ``v(t)``, ``dv(t)``, ``dist(t)`` (distance driven since t = 0)."""

    def __init__(self, segments: list[_Segment]):
        self.segments = segments
        self._starts = [seg.t0 for seg in segments]

    def _at(self, t: float) -> tuple[_Segment, float]:
        seg = self.segments[max(0, bisect.bisect_right(self._starts, float(t)) - 1)]
        return seg, float(t) - seg.t0

    def v(self, t) -> float:
        seg, tau = self._at(t)
        if seg.v_from == seg.v_to:
            return seg.v_from
        return seg.v_from + (seg.v_to - seg.v_from) * 0.5 * (1.0 - math.cos(math.pi * tau / seg.duration))

    def dv(self, t) -> float:
        seg, tau = self._at(t)
        if seg.v_from == seg.v_to:
            return 0.0
        return (seg.v_to - seg.v_from) * 0.5 * math.pi / seg.duration * math.sin(math.pi * tau / seg.duration)

    def dist(self, t) -> float:
        seg, tau = self._at(t)
        dv = seg.v_to - seg.v_from
        if dv == 0.0:
            return seg.dist0 + seg.v_from * tau
        T = seg.duration
        return seg.dist0 + seg.v_from * tau + dv * (0.5 * tau - T / (2.0 * math.pi) * math.sin(math.pi * tau / T))


def schedule_stops(gates: list[Gate], path: EgoPath, s_start: float, cruise_speed: float) -> StopGo:
    """The speed profile for cruising from ``s_start`` through ``gates``: it stops at each red one, which turns
    green ``wait_s`` after the ego came to rest (sets ``Gate.t_green``)."""
    v = cruise_speed
    lam_start = float(path.lam_of(s_start))
    segments: list[_Segment] = []
    t, dist = 0.0, 0.0
    for gate in sorted(gates, key=lambda g: g.s_line):
        if not gate.red:
            continue
        stop_dist = float(path.lam_of(gate.s_line)) - STOP_BACK_M - lam_start
        # plan_events spaces the zones along the centre line; the ego's path length differs from it by the
        # lane's stretch on curves (a few %), so a lead-in may come out a little short: then the ego brakes
        # from where the previous zone ended, a little harder.
        assert stop_dist > dist, (gate, dist)  # our own invariant: zones are at least 8 m apart
        brake_dist = min(braking_distance(v, gate.peak_decel), stop_dist - dist)
        t_brake = t + (stop_dist - brake_dist - dist) / v
        segments.append(_Segment(t, t_brake - t, dist, v, v))
        brake_time = 2.0 * brake_dist / v
        segments.append(_Segment(t_brake, brake_time, stop_dist - brake_dist, v, 0.0))
        t_rest = t_brake + brake_time
        segments.append(_Segment(t_rest, gate.wait_s, stop_dist, 0.0, 0.0))
        gate.t_green = t_rest + gate.wait_s
        accel_time = 2.0 * acceleration_distance(v, gate.peak_accel) / v
        segments.append(_Segment(gate.t_green, accel_time, stop_dist, 0.0, v))
        t, dist = gate.t_green + accel_time, stop_dist + acceleration_distance(v, gate.peak_accel)
    segments.append(_Segment(t, math.inf, dist, v, v))
    return StopGo(segments)
