"""A NAVSIM-style driving score of planned trajectories against a metric cache (``cache.metric_cache``).

NAVSIM's PDM score judges a plan by what would happen if the ego drove it: no at-fault collision (NC),
drivable-area compliance (DAC), traffic-light compliance (TLC, NAVSIM v2), ego progress (EP), time to
collision within bound (TTC) and comfort (C). This module computes those sub-scores with NAVSIM's names and,
as far as a metric cache holds what they need, NAVSIM's definitions, and aggregates them with NAVSIM's
weights: ``score = NC * DAC * TLC * (5 EP + 5 TTC + 2 C) / 12`` (PDMS v1's weights, with v2's TLC as a
third multiplier). As in NAVSIM, the plan is not scored as drawn: the current pose and the 8 planned poses,
interpolated to 41 reference poses (every 0.1 s over 4 s), are tracked by NAVSIM's LQR controller on a
kinematic bicycle model (``latentwam.ego_tracking``), and every sub-score reads the 41 simulated states. It is
**not** NAVSIM's PDMS and must not be called that; what differs (``DIFFERENCES``, docs/driving_score.md):

* the map is the metric cache's: a road (centre line and half width) and stop lines instead of nuPlan's
  roadblock, lane and lane-connector polygons. DAC asks every corner of the ego box to lie inside the road;
  TLC fails when the ego box touches the stop line of a light that is red at that step (NAVSIM: the red lane
  connector's polygon); a lateral collision counts at fault when the ego is off the road (NAVSIM also when
  it straddles two lanes, which a road without lane polygons cannot tell), and TTC's "in multiple lanes or an
  intersection" condition is "off the road";
* EP is normalised by the larger of the plan's and the logged (human) trajectory's progress, each zeroed
  when its multiplicative sub-scores are (NAVSIM: PDM-Closed's proposal instead of the human one);
* comfort is NAVSIM's "comfort" over the 41 states (the Savitzky-Golay windows of NAVSIM's comfort metrics)
  without v2's history comfort, extended comfort, lane keeping or driving-direction compliance;
* non-reactive: the other objects move as logged (NAVSIM's log-replay policy; v2.1's default is reactive).

Like NAVSIM's human-penalty filter (``human_penalty_filter``), a sub-score the logged trajectory itself fails
(exactly 0) is set to 1 for the plan. Without a map (a metric cache of real NAVSIM logs: ``has_map`` False),
DAC, TLC, EP and the aggregate are unavailable (NaN, reported as such); NC, TTC and comfort are not.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from cache.metric_cache import NUM_STEPS, MetricCache
from cache.sample import NUM_TRAJECTORY_POSES, POSE_INTERVAL_S
from wamcore.rigid import wrap_angle

from latentwam.ego_tracking import AX, AY, DEFAULT_TRACKER, VX, VY, YAW_ACCEL, YAW_RATE, TrackerConfig, track
from latentwam.errors import LatentWAMError

DIFFERENCES: tuple[str, ...] = (
    "the map is the metric cache's road (centre line and half width) and stop lines, not nuPlan's roadblock, lane "
    "and lane-connector polygons: TLC fails when the ego box touches a red light's stop line; 'in multiple lanes "
    "or an intersection' (NC's lateral rule, TTC) is read as 'off the road'",
    "EP is normalised by the larger of the plan's and the logged trajectory's progress (NAVSIM: PDM-Closed's)",
    "comfort is NAVSIM's comfort over the 41 states; no history or extended comfort, lane keeping or driving "
    "direction compliance",
    "non-reactive: the other objects move as logged (NAVSIM's log-replay policy)",
)
"""What this score does differently from NAVSIM's scorer (the report's header repeats them)."""

SCORE_NAME = "NAVSIM-style score (not NAVSIM's PDMS: the metric cache's road and stop lines instead of a nuPlan map, "\
             "EP against the logged trajectory)"

MULTIPLIERS = ("no_at_fault_collisions", "drivable_area_compliance", "traffic_light_compliance")
WEIGHTED = ("ego_progress", "time_to_collision_within_bound", "comfort")
SUB_SCORES = (*MULTIPLIERS, *WEIGHTED)
NEEDS_MAP = ("drivable_area_compliance", "traffic_light_compliance", "ego_progress")
ABBREVIATIONS = {"no_at_fault_collisions": "NC", "drivable_area_compliance": "DAC", "traffic_light_compliance": "TLC",
                 "ego_progress": "EP", "time_to_collision_within_bound": "TTC", "comfort": "C", "score": "score"}
"""Short names of the sub-scores and the aggregate, in ``SUB_SCORES`` order (NAVSIM's own abbreviations)."""

# nuPlan's object classes (cache.metric_cache's box_classes) that NAVSIM counts as agents: an at-fault
# collision with one scores 0; with anything else (static objects: cones, barriers, signs, generic objects) 0.5.
AGENT_CLASSES = ("vehicle", "pedestrian", "bicycle")


class DrivingScoreError(LatentWAMError):
    """Plans that do not fit the metric cache (shape, or samples it lacks)."""


@dataclass(frozen=True)
class DrivingScoreConfig:
    """The score's constants; each is NAVSIM's (or nuPlan's) value unless its comment says otherwise."""

    ego_length_m: float = 5.176  # nuPlan's Pacifica (NAVSIM's ego): length, width, box centre ahead of the rear axle
    ego_width_m: float = 2.297
    rear_axle_to_center_m: float = 1.461
    stopped_speed_mps: float = 0.05  # NC: an ego (or agent) at most this fast is stopped
    ttc_stopped_speed_mps: float = 5e-3  # TTC is not checked while the ego is slower than this
    ttc_offsets: tuple[int, ...] = (0, 3, 6, 9)  # TTC: the ego box moved ahead by 0, 0.3, 0.6, 0.9 s ...
    ttc_last_state: int = 31  # ... from each of the states 0..31 (NAVSIM v2)
    ahead_deg: float = 30.0  # an object within 30 deg of the ego's heading (from its rear axle) is ahead
    behind_deg: float = 150.0  # ... beyond 150 deg it is behind
    progress_threshold_m: float = 5.0  # EP is 1 when the best progress is at most this
    min_lon_accel: float = -4.05  # comfort bounds (nuPlan's), all strict
    max_lon_accel: float = 2.40
    max_abs_lat_accel: float = 4.89
    max_abs_mag_jerk: float = 8.37
    max_abs_lon_jerk: float = 4.13
    max_abs_yaw_accel: float = 1.93
    max_abs_yaw_rate: float = 0.95
    accel_window: int = 8  # Savitzky-Golay windows of NAVSIM's comfort metrics (polyorder 2; yaw accel 3)
    jerk_window: int = 15
    yaw_window: int = 5
    weights: tuple[float, float, float] = (5.0, 5.0, 2.0)  # EP, TTC, comfort (NAVSIM's PDMS weights)
    human_penalty_filter: bool = True  # NAVSIM's: a sub-score the logged trajectory fails is 1 for the plan
    tracker: TrackerConfig = DEFAULT_TRACKER  # how a plan becomes the scored states

    @property
    def step_s(self) -> float:
        """The time between scored states (the tracker's step: NAVSIM's 0.1 s)."""
        return self.tracker.step_s

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


DEFAULT_CONFIG = DrivingScoreConfig()


# ---------------------------------------------------------------------------------------------- ego box


def box_corners(x, y, yaw, length, width) -> np.ndarray:
    """(...) centres, yaws and sizes -> (..., 4, 2) corners in NAVSIM's order: front left, rear left, rear
    right, front right."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = np.asarray(length) / 2, np.asarray(width) / 2
    signs = ((1, 1), (-1, 1), (-1, -1), (1, -1))
    return np.stack([np.stack([x + a * hl * c - b * hw * s, y + a * hl * s + b * hw * c], -1) for a, b in signs], -2)


def ego_centre(states: np.ndarray, cfg: DrivingScoreConfig = DEFAULT_CONFIG) -> np.ndarray:
    """(..., 3) rear-axle states -> (..., 2) centres of the ego box (``rear_axle_to_center_m`` ahead)."""
    d = cfg.rear_axle_to_center_m
    return states[..., :2] + d * np.stack([np.cos(states[..., 2]), np.sin(states[..., 2])], -1)


def ego_corners(states: np.ndarray, cfg: DrivingScoreConfig = DEFAULT_CONFIG) -> np.ndarray:
    """(..., 3) rear-axle states -> (..., 4, 2) corners of the ego box."""
    c = ego_centre(states, cfg)
    return box_corners(c[..., 0], c[..., 1], states[..., 2], cfg.ego_length_m, cfg.ego_width_m)


# ---------------------------------------------------------------------------------------------- geometry


def _axes(poly: np.ndarray) -> np.ndarray:
    """(..., P, 2) convex polygon (P >= 2 vertices in order) -> (..., E, 2) edge normals (a segment: 1)."""
    if poly.shape[-2] == 2:
        edges = poly[..., 1:2, :] - poly[..., 0:1, :]
    else:
        edges = poly[..., [1, 2], :] - poly[..., [0, 1], :]  # a rectangle: two edge directions suffice
    return np.stack([-edges[..., 1], edges[..., 0]], -1)


def convex_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether rectangles / segments ``a`` (..., P, 2) and ``b`` (..., Q, 2) intersect (broadcast over ...):
    the separating-axis test on both shapes' edge normals (touching counts as intersecting)."""
    axes = _concat_axes(_axes(a), _axes(b))  # (..., E, 2)
    pa = np.einsum("...pd,...ed->...ep", a, axes)  # (..., E, P) projections
    pb = np.einsum("...qd,...ed->...eq", b, axes)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))  # (..., E)
    return ~separated.any(-1)


def _concat_axes(xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    shape = np.broadcast_shapes(xa.shape[:-2], xb.shape[:-2])
    return np.concatenate([np.broadcast_to(xa, shape + xa.shape[-2:]), np.broadcast_to(xb, shape + xb.shape[-2:])],
                          axis=-2)


def polyline_distance(points: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 2) points and an (R, 2) polyline -> (distance to the polyline, arc length of the nearest point
    along it), each (...)."""
    a, b = line[:-1], line[1:]  # (R-1, 2)
    seg = b - a
    seg_len = np.linalg.norm(seg, axis=-1)
    arc0 = np.concatenate([[0.0], np.cumsum(seg_len)])[:-1]
    rel = points[..., None, :] - a  # (..., R-1, 2)
    u = np.clip((rel * seg).sum(-1) / np.maximum(seg_len ** 2, 1e-12), 0.0, 1.0)
    d = np.linalg.norm(rel - u[..., None] * seg, axis=-1)  # (..., R-1)
    j = d.argmin(-1)
    dist = np.take_along_axis(d, j[..., None], -1)[..., 0]
    arc = arc0[j] + np.take_along_axis(u, j[..., None], -1)[..., 0] * seg_len[j]
    return dist, arc


# ---------------------------------------------------------------------------------------------- objects


@dataclass(frozen=True)
class Objects:
    """One sample's objects over the S states: poses (J, S, 3), sizes (J, 2), classes (J,), exists (J, S)."""

    pose: np.ndarray
    size: np.ndarray
    agent: np.ndarray  # (J,) bool: vehicle / pedestrian / bicycle
    exists: np.ndarray
    moving: np.ndarray  # (J, S) bool: faster than the stopped speed
    corners: np.ndarray  # (J, S, 4, 2) the boxes' corners, made once for NC and TTC (box_corners of pose, size)


def sample_objects(mc: MetricCache, row: int, num_states: int, cfg: DrivingScoreConfig = DEFAULT_CONFIG) -> Objects:
    """The logged boxes of metric-cache sample ``row`` interpolated linearly (heading unwrapped) from the
    0.5-s steps to the states, each existing from its first to its last annotation (NAVSIM's observation)."""
    r = mc.rows("box", row)
    step, pose, size = mc.arrays["box_step"][r].astype(int), mc.arrays["box_pose"][r], mc.arrays["box_size"][r]
    track, cls = mc.arrays["box_track"][r], mc.arrays["box_class"][r]
    tracks = np.unique(track)
    agents = np.array([mc.box_classes.index(c) for c in AGENT_CLASSES if c in mc.box_classes])
    t = np.arange(num_states) * cfg.step_s / POSE_INTERVAL_S  # (S,) in steps
    out_pose = np.zeros((len(tracks), num_states, 3))
    exists = np.zeros((len(tracks), num_states), bool)
    sizes, agent = np.zeros((len(tracks), 2)), np.zeros(len(tracks), bool)
    for j, tr in enumerate(tracks):
        sel = np.flatnonzero(track == tr)
        order = sel[np.argsort(step[sel], kind="stable")]
        ks = step[order].astype(np.float64)
        p = pose[order].copy()
        p[:, 2] = np.unwrap(p[:, 2])
        exists[j] = (t >= ks[0] - 1e-9) & (t <= ks[-1] + 1e-9)
        for c in range(3):
            out_pose[j, :, c] = np.interp(t, ks, p[:, c])
        sizes[j] = size[order[0]]
        agent[j] = bool(np.isin(cls[order[0]], agents))
    speed = np.linalg.norm(np.gradient(out_pose[..., :2], cfg.step_s, axis=1), axis=-1) if num_states > 1 else \
        np.zeros_like(exists, float)
    corners = box_corners(out_pose[..., 0], out_pose[..., 1], out_pose[..., 2], sizes[:, None, 0], sizes[:, None, 1])
    return Objects(out_pose, sizes, agent, exists, speed > cfg.stopped_speed_mps, corners)


# ---------------------------------------------------------------------------------------------- comfort


def savgol_matrix(n: int, window: int, order: int, deriv: int, delta: float) -> np.ndarray:
    """(n, n) matrix D with ``D @ x`` the Savitzky-Golay estimate of the ``deriv``-th derivative of ``x``
    (n samples ``delta`` apart): a least-squares polynomial of ``order`` over ``window`` samples around each
    point (for an even window one more after it than before), the window shifted inside at both ends (the
    polynomial of the first / last window evaluated there, as scipy's ``mode='interp'``)."""
    w = min(window, n)
    d = np.zeros((n, n))
    for i in range(n):
        start = int(np.clip(i - (w - 1) // 2, 0, n - w))
        x = np.arange(start, start + w) - i
        v = np.vander(x.astype(np.float64), min(order, w - 1) + 1, increasing=True)  # (w, order + 1)
        if deriv < v.shape[1]:
            d[i, start:start + w] = np.linalg.pinv(v)[deriv] * math.factorial(deriv) / delta ** deriv
    return d


def comfort(states: np.ndarray, cfg: DrivingScoreConfig = DEFAULT_CONFIG) -> np.ndarray:
    """(N, S, 11) simulated states -> (N,) 1.0 where every state is within all six of nuPlan's comfort bounds,
    else 0.0. The signals are NAVSIM's: the bicycle model's acceleration moved from the rear axle to the box
    centre (with the states' yaw rate and yaw acceleration) and smoothed over ``accel_window``; jerks its
    derivative over ``jerk_window``; yaw rate and yaw acceleration derivatives of the heading over
    ``yaw_window`` (Savitzky-Golay filters throughout)."""
    n_states, dt = states.shape[1], cfg.step_s
    heading = np.unwrap(states[..., 2], axis=1)
    smooth = savgol_matrix(n_states, cfg.accel_window, 2, 0, dt)
    d1 = savgol_matrix(n_states, cfg.jerk_window, 2, 1, dt)
    yaw_rate = heading @ savgol_matrix(n_states, cfg.yaw_window, 2, 1, dt).T
    yaw_accel = heading @ savgol_matrix(n_states, cfg.yaw_window, 3, 2, dt).T
    # NAVSIM moves the longitudinal acceleration to the box centre this way (and leaves the lateral one).
    d = cfg.rear_axle_to_center_m
    lon = (states[..., AX] + d * (states[..., YAW_RATE] ** 2 + states[..., YAW_ACCEL])) @ smooth.T
    lat = states[..., AY] @ smooth.T
    lon_jerk = lon @ d1.T
    mag_jerk = (np.hypot(states[..., AX], states[..., AY]) @ smooth.T) @ d1.T
    ok = ((lon > cfg.min_lon_accel) & (lon < cfg.max_lon_accel) & (np.abs(lat) < cfg.max_abs_lat_accel)
          & (np.abs(mag_jerk) < cfg.max_abs_mag_jerk) & (np.abs(lon_jerk) < cfg.max_abs_lon_jerk)
          & (np.abs(yaw_accel) < cfg.max_abs_yaw_accel) & (np.abs(yaw_rate) < cfg.max_abs_yaw_rate))
    return ok.all(axis=1).astype(np.float64)


# ---------------------------------------------------------------------------------------------- one sample


def _bearing_deg(states: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(..., 3) rear-axle states, (..., 2) points -> (...) angle in degrees between the ego's heading and the
    direction from its rear axle to the point."""
    d = points - states[..., :2]
    return np.degrees(np.abs(wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - states[..., 2])))


@dataclass(frozen=True)
class SampleWorld:
    """What one sample is scored against: its objects and (None without a map) its road and stop lines."""

    objects: Objects
    centerline: np.ndarray | None  # (R, 2)
    half_width: float
    stop_lines: np.ndarray  # (L, 2, 2)
    stop_red: np.ndarray  # (L, 9) bool


def sample_world(mc: MetricCache, row: int, num_states: int, cfg: DrivingScoreConfig = DEFAULT_CONFIG) -> SampleWorld:
    objects = sample_objects(mc, row, num_states, cfg)
    a = mc.arrays
    if not a["has_map"][row]:
        return SampleWorld(objects, None, math.nan, np.zeros((0, 2, 2)), np.zeros((0, NUM_STEPS), bool))
    line = a["road_centerline"][mc.rows("road", row)]
    stops = mc.rows("stop", row)
    return SampleWorld(objects, line if len(line) >= 2 else None, float(a["road_half_width"][row]),
                       a["stop_line"][stops].reshape(-1, 2, 2), a["stop_red"][stops])


def score_states(states: np.ndarray, world: SampleWorld, cfg: DrivingScoreConfig = DEFAULT_CONFIG
                 ) -> dict[str, float]:
    """(S, 11) simulated ego states of one sample -> its raw sub-scores (no EP normalisation, no human filter)
    and ``progress`` (m along the centre line, >= 0); the map's sub-scores NaN without a map."""
    corners = ego_corners(states[:, :3], cfg)  # (S, 4, 2)
    speed = np.hypot(states[:, VX], states[:, VY])  # (S,) as NAVSIM: the state's speed
    out: dict[str, float] = {}
    if world.centerline is not None:
        dist, _ = polyline_distance(corners, world.centerline)  # (S, 4)
        offroad = (dist >= world.half_width).any(-1)  # strictly inside, as NAVSIM's contains
        out["drivable_area_compliance"] = float(not offroad.any())
        out["traffic_light_compliance"] = _traffic_light_compliance(corners, world, cfg)
        _, arc = polyline_distance(ego_centre(states[[0, -1], :3], cfg), world.centerline)  # box centre at 0 and 4 s
        out["progress"] = float(max(arc[1] - arc[0], 0.0))
    else:
        offroad = np.zeros(len(states), bool)
        for key in ("drivable_area_compliance", "traffic_light_compliance", "progress"):
            out[key] = math.nan
    nc, ignore = _no_at_fault_collisions(states, corners, speed, offroad, world.objects, cfg)
    out["no_at_fault_collisions"] = nc
    out["time_to_collision_within_bound"] = _time_to_collision(states, corners, speed, offroad, world.objects,
                                                               ignore, cfg)
    return out


def _traffic_light_compliance(corners: np.ndarray, world: SampleWorld, cfg: DrivingScoreConfig) -> float:
    """0 when the ego box touches a stop line while its light is red (the light's state of each 0.5-s step
    held over the step's states, as NAVSIM repeats them), else 1."""
    if not len(world.stop_lines):
        return 1.0
    step = np.minimum((np.arange(len(corners)) * cfg.step_s / POSE_INTERVAL_S + 1e-9).astype(int), NUM_STEPS - 1)
    touch = convex_overlap(corners[:, None], world.stop_lines[None])  # (S, L)
    return float(not (touch & world.stop_red[:, step].T).any())


def _no_at_fault_collisions(states, corners, speed, offroad, objects: Objects, cfg: DrivingScoreConfig
                            ) -> tuple[float, set[int]]:
    """NAVSIM's NC (1, 0.5 or 0) and the objects it leaves out of TTC. Objects the ego box overlaps at t = 0
    are dropped (log replay); a collision is not at fault while the ego is stopped or when the object is behind
    it; it is at fault with a stopped object (every static one), with its front bumper, or from the side while
    the ego is off the road. At fault: 0 for an agent, 0.5 for a static object."""
    if not len(objects.size):
        return 1.0, set()
    hit = convex_overlap(corners[None], objects.corners) & objects.exists  # (J, S)
    ignore = set(np.flatnonzero(hit[:, 0]).tolist())
    score = 1.0
    for s, j in zip(*np.nonzero(hit.T)):
        if j in ignore:
            continue
        ignore.add(int(j))
        if speed[s] <= cfg.stopped_speed_mps:
            continue
        stopped = not objects.agent[j] or not objects.moving[j, s]
        front = convex_overlap(corners[s, [0, 3]], objects.corners[j, s])
        behind = _bearing_deg(states[s], objects.pose[j, s, :2]) > cfg.behind_deg
        if stopped or (not behind and (front or offroad[s])):
            score = min(score, 0.0 if objects.agent[j] else 0.5)
    return score, ignore


def _time_to_collision(states, corners, speed, offroad, objects: Objects, ignore: set[int],
                       cfg: DrivingScoreConfig) -> float:
    """NAVSIM's TTC: 0 when the ego box, moved ahead at its current speed and heading by each of
    ``ttc_offsets`` steps, meets an object (at that later step) that is ahead of it, or one not behind it
    while the ego is off the road; else 1."""
    if not len(objects.size):
        return 1.0
    ignore = set(ignore)
    boxes = objects.corners  # (J, S, 4, 2)
    n = len(states)
    for s in range(min(cfg.ttc_last_state, n - 1) + 1):
        if speed[s] < cfg.ttc_stopped_speed_mps:
            continue
        direction = np.array([math.cos(states[s, 2]), math.sin(states[s, 2])])
        for off in (o for o in cfg.ttc_offsets if s + o < n):
            moved = corners[s] + speed[s] * off * cfg.step_s * direction
            for j in np.flatnonzero(convex_overlap(moved[None], boxes[:, s + off]) & objects.exists[:, s + off]):
                if int(j) in ignore:
                    continue
                bearing = _bearing_deg(states[s], objects.pose[j, s + off, :2])
                if bearing < cfg.ahead_deg or (offroad[s] and bearing <= cfg.behind_deg):
                    return 0.0
                ignore.add(int(j))
    return 1.0


# ---------------------------------------------------------------------------------------------- all samples


def score_plans(plans: dict[str, np.ndarray], mc: MetricCache, rows: np.ndarray,
                cfg: DrivingScoreConfig = DEFAULT_CONFIG) -> dict[str, dict[str, np.ndarray]]:
    """Score each planner's (N, 8, 3) plans of the samples at metric-cache ``rows`` (N,) -> planner -> the
    (N,) arrays of ``SUB_SCORES``, ``score`` and ``progress`` (NaN where unavailable). ``"human"`` is added: the
    logged trajectory scored the same way (it normalises EP and drives the human-penalty filter)."""
    rows = np.asarray(rows, np.int64)
    if len(rows) and (rows.min() < 0 or rows.max() >= mc.num_samples):
        raise DrivingScoreError(f"{int((rows < 0).sum())} samples have no metric-cache entry; score only samples "
                                "the metric cache holds (make it from the same split)")
    for name, p in plans.items():
        if p.shape != (len(rows), NUM_TRAJECTORY_POSES, 3):
            raise DrivingScoreError(f"plans {name!r} have shape {p.shape}, expected ({len(rows)}, "
                                    f"{NUM_TRAJECTORY_POSES}, 3)")
    a = mc.arrays
    human_ok = a["human_valid"][rows]
    human = np.where(human_ok[:, None, None], np.nan_to_num(a["human_trajectory"][rows]), 0.0)
    every = {"human": human, **plans}
    vel, acc = a["ego_velocity"][rows], a["ego_acceleration"][rows]
    states = {k: track(p, vel, acc, cfg.tracker) for k, p in every.items()}  # (N, S, 11) each
    num_states = next(iter(states.values())).shape[1]
    raw = {k: {m: np.full(len(rows), np.nan) for m in (*MULTIPLIERS, "time_to_collision_within_bound",
                                                       "progress")} for k in every}
    for i, row in enumerate(rows):
        world = sample_world(mc, int(row), num_states, cfg)
        for k in every:
            for m, v in score_states(states[k][i], world, cfg).items():
                raw[k][m][i] = v
    for k in every:
        raw[k]["comfort"] = comfort(states[k], cfg)
    out = {"human": _final(raw["human"], raw["human"], np.zeros(len(rows), bool), cfg)}
    for k in plans:
        out[k] = _final(raw[k], raw["human"], human_ok, cfg)
    return out


def _final(plan: dict[str, np.ndarray], human: dict[str, np.ndarray], human_ok: np.ndarray,
           cfg: DrivingScoreConfig) -> dict[str, np.ndarray]:
    """EP normalised, the human-penalty filter applied (where ``human_ok``), the aggregate computed. Scoring
    the human trajectory itself (``human_ok`` all False) normalises its EP by its own progress."""
    mult = plan["no_at_fault_collisions"] * plan["drivable_area_compliance"] * plan["traffic_light_compliance"]
    h_mult = human["no_at_fault_collisions"] * human["drivable_area_compliance"] * human["traffic_light_compliance"]
    norm = np.fmax(plan["progress"] * mult, np.where(human_ok, human["progress"] * h_mult, -np.inf))
    with np.errstate(invalid="ignore", divide="ignore"):
        ep = np.where(norm > cfg.progress_threshold_m, np.clip(plan["progress"] / norm, 0.0, 1.0), 1.0)
    ep = np.where(np.isnan(plan["progress"]), np.nan, ep)
    out = {**{m: plan[m].copy() for m in SUB_SCORES if m != "ego_progress"}, "ego_progress": ep,
           "progress": plan["progress"].copy()}
    if cfg.human_penalty_filter:
        for m in (*MULTIPLIERS, "time_to_collision_within_bound", "comfort"):
            out[m] = np.where(human_ok & (human[m] == 0.0), 1.0, out[m])
    weighted = sum(w * out[m] for w, m in zip(cfg.weights, WEIGHTED)) / sum(cfg.weights)
    out["score"] = out["no_at_fault_collisions"] * out["drivable_area_compliance"] * \
        out["traffic_light_compliance"] * weighted
    return out


def summarize(scores: dict[str, np.ndarray], mask: np.ndarray | None = None) -> dict[str, Any]:
    """Means over the samples (``mask``: a subset) of one planner's ``score_plans`` arrays: each sub-score and
    ``score`` (None where unavailable), with ``num_samples`` and the names of the ``unavailable`` ones."""
    sel = np.ones(len(scores["score"]), bool) if mask is None else np.asarray(mask, bool)
    out: dict[str, Any] = {"num_samples": int(sel.sum())}
    unavailable = []
    for m in (*SUB_SCORES, "score"):
        v = scores[m][sel]
        if not len(v) or np.isnan(v).all():
            out[m] = None
            unavailable.append(m)
        else:
            out[m] = float(np.nanmean(v))
    out["unavailable"] = unavailable
    return out
