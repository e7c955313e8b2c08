"""What kind of driving a sample's ground-truth future is: stopping, starting, turning, lateral (lane change /
swerve) or steady, from the cache's own targets and current ego status only (so it works on any NAVSIM cache).
``wam-train eval`` splits its metrics by these kinds (``latentwam.evaluate.metrics_by_scene_kind``).

The inputs follow the sample contract (cache/sample.py): the target is 8 poses (x forward, y left, heading)
at 0.5 s steps local to the current ego pose, the ego status ``[command one-hot (4), vx, vy, ax, ay]``.

* current speed ``v0`` = |(vx, vy)| of the current frame's ego status;
* future speeds: the 8 finite differences of the poses' (x, y) at ``POSE_INTERVAL_S``, the first from the
  current pose (the origin): the mean speed over each 0.5 s step;
* ``stopping``: ``v0`` > ``stop_speed_mps`` and some future speed < ``stop_speed_mps``;
* ``starting``: ``v0`` <= ``stop_speed_mps`` (at rest) and some future speed >= ``move_off_speed_mps``;
* ``turning``: the heading at 4 s (the last pose's, wrapped) differs from the current one by more than
  ``turn_heading_deg``;
* ``lateral``: the heading at 4 s is within ``settled_heading_deg`` of the current one and the lateral offset
  at 4 s, measured from the circular arc that this heading change alone would give (y - x tan(heading / 2):
  0 on any steady curve, y itself when the heading is back to 0), exceeds ``lateral_offset_m``;
* ``steady``: none of the above (cruising, following a gentle curve, or standing still throughout).

Precedence (one kind per sample, so the counts add up to the evaluated samples): stopping, starting, turning,
lateral, steady (``KINDS``' order). Stopping and starting exclude each other (``v0`` above or at/below the rest
speed), and so do turning and lateral (heading change above 15 degrees or within 5), so a sample qualifies for
two kinds only when it changes speed and direction together; it then counts as stopping / starting, because
a speed change is what the current ego status cannot foresee and what dominates the displacement (a stop from
10 m/s leaves constant velocity 20 m behind at 4 s, a 15 degree turn at that speed about 5 m aside).
A sample whose current speed is unknown (NaN) is neither stopping nor starting.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from cache.sample import NUM_EGO_STATUS, NUM_TRAJECTORY_POSES, POSE_INTERVAL_S, VELOCITY_SLICE
from wamcore.rigid import wrap_angle

from latentwam.errors import LatentWAMError

KINDS: tuple[str, ...] = ("stopping", "starting", "turning", "lateral", "steady")
"""The scene kinds in their order of precedence (a sample is the first kind it qualifies for)."""

STOPPING, STARTING, TURNING, LATERAL, STEADY = range(len(KINDS))


class SceneKindError(LatentWAMError):
    """Trajectories or ego status of the wrong shape, or a threshold that cannot classify anything."""

    def __init__(self, message: str, *, expected=None, actual=None):
        super().__init__(message)
        self.expected, self.actual = expected, actual


@dataclass(frozen=True)
class SceneKindThresholds:
    """The classifier's thresholds (the module docstring says how each is used)."""

    stop_speed_mps: float = 0.5
    """At or below this the ego is at rest: a walking pace, above the few cm/s that pose jitter at standstill
    reads as, below any deliberate creeping in traffic."""
    move_off_speed_mps: float = 1.0
    """A start from rest must reach this speed within 4 s: twice the rest speed, so a sample that only
    jitters or rolls a few centimetres at a stop line is not a start."""
    turn_heading_deg: float = 15.0
    """Heading change over 4 s that makes a turn: an intersection turn is 45-90 degrees, while lane keeping on
    an urban curve or a lane change stays within a few degrees."""
    settled_heading_deg: float = 5.0
    """A lateral move ends with its heading back within this of the start (a lane change's heading peaks at
    5-10 degrees mid-way and returns to ~0): a larger lasting heading change is a curve, not a lane change."""
    lateral_offset_m: float = 1.0
    """Lateral offset at 4 s off the arc the heading change explains that makes a lane change or swerve:
    about a third of a 3.5 m lane; lane-keeping wander (a few tens of cm) stays below it."""
    min_samples: int = 5
    """Fewer samples than this in a kind report their count only: a mean L2 over one to four samples is that
    handful's luck, not the kind's."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise SceneKindError(f"scene-kind threshold {f.name} must be a finite number >= 0, got {value!r}",
                                     expected=">= 0", actual=value)
        if not (isinstance(self.min_samples, int) and self.min_samples >= 1):
            raise SceneKindError(f"min_samples must be an integer >= 1 (a kind without samples has no metrics), "
                                 f"got {self.min_samples!r}", expected=">= 1", actual=self.min_samples)
        if self.move_off_speed_mps < self.stop_speed_mps:
            raise SceneKindError(f"move_off_speed_mps ({self.move_off_speed_mps}) must be at least stop_speed_mps "
                                 f"({self.stop_speed_mps}): a start must leave the rest speed",
                                 expected=f">= {self.stop_speed_mps}", actual=self.move_off_speed_mps)
        if self.settled_heading_deg > self.turn_heading_deg:
            raise SceneKindError(f"settled_heading_deg ({self.settled_heading_deg}) must not exceed "
                                 f"turn_heading_deg ({self.turn_heading_deg})",
                                 expected=f"<= {self.turn_heading_deg}", actual=self.settled_heading_deg)

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


DEFAULT_THRESHOLDS = SceneKindThresholds()


def _check(trajectory: np.ndarray, ego_status: np.ndarray) -> None:
    n = len(trajectory)
    if trajectory.shape != (n, NUM_TRAJECTORY_POSES, 3) or ego_status.shape != (n, NUM_EGO_STATUS):
        raise SceneKindError(f"trajectory must be (N, {NUM_TRAJECTORY_POSES}, 3) and ego status (N, "
                             f"{NUM_EGO_STATUS}) of the same N, got {trajectory.shape} and {ego_status.shape}",
                             expected=(n, NUM_TRAJECTORY_POSES, 3), actual=(trajectory.shape, ego_status.shape))


def future_speeds(trajectory: np.ndarray, interval_s: float = POSE_INTERVAL_S) -> np.ndarray:
    """(N, P, 3) poses -> (N, P) mean speed over each pose step, the first from the current pose (the origin)."""
    xy = np.asarray(trajectory, np.float64)[..., :2]  # (N, P, 2)
    steps = np.diff(xy, axis=1, prepend=np.zeros_like(xy[:, :1]))  # (N, P, 2)
    return np.linalg.norm(steps, axis=-1) / interval_s


def arc_free_lateral_offset(trajectory: np.ndarray) -> np.ndarray:
    """(N, P, 3) poses -> (N,) lateral offset of the last pose from the circular arc through the origin that
    ends with the last pose's heading: y - x tan(heading / 2) (0 on a steady curve, y when heading is 0)."""
    last = np.asarray(trajectory, np.float64)[:, -1]  # (N, 3)
    return last[:, 1] - last[:, 0] * np.tan(wrap_angle(last[:, 2]) / 2)


def classify(trajectory: np.ndarray, ego_status: np.ndarray,
             thresholds: SceneKindThresholds = DEFAULT_THRESHOLDS) -> np.ndarray:
    """(N, 8, 3) ground-truth poses and (N, 8) current-frame ego status -> (N,) int64 index into ``KINDS``:
    the first kind of the precedence order the sample qualifies for (module docstring)."""
    trajectory = np.asarray(trajectory)
    ego_status = np.asarray(ego_status)
    _check(trajectory, ego_status)
    t = thresholds
    v0 = np.linalg.norm(ego_status[:, VELOCITY_SLICE].astype(np.float64), axis=-1)  # (N,)
    speeds = future_speeds(trajectory)  # (N, 8)
    heading = np.abs(wrap_angle(trajectory[:, -1, 2].astype(np.float64)))  # (N,) change over 4 s
    rules = [  # in KINDS' order
        (v0 > t.stop_speed_mps) & (speeds.min(axis=1, initial=np.inf) < t.stop_speed_mps),
        (v0 <= t.stop_speed_mps) & (speeds.max(axis=1, initial=-np.inf) >= t.move_off_speed_mps),
        heading > math.radians(t.turn_heading_deg),
        (heading <= math.radians(t.settled_heading_deg))
        & (np.abs(arc_free_lateral_offset(trajectory)) > t.lateral_offset_m),
    ]
    kind = np.full(len(trajectory), STEADY, np.int64)
    for k in reversed(range(len(rules))):  # the earliest kind in the order wins: written last
        kind[rules[k]] = k
    return kind


__all__ = ["DEFAULT_THRESHOLDS", "KINDS", "SceneKindError", "SceneKindThresholds", "arc_free_lateral_offset",
           "classify", "future_speeds"]
