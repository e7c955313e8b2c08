"""The ego states a plan would produce when driven: NAVSIM's LQR tracker on a kinematic bicycle model.

NAVSIM does not score a plan's poses directly. It interpolates the current pose and the 8 planned poses
linearly to 41 reference poses (every 0.1 s over 4 s), lets an LQR controller track them with a kinematic
bicycle model (nuPlan's tracker, batched), and scores the 41 simulated states. A plan that zig-zags is
therefore smoothed by the vehicle's dynamics before comfort is judged, and a plan that asks for more than the
vehicle can do is scored on what the vehicle does. This module is an independent implementation of that
simulation from its published definition; ``tests/test_ego_tracking.py`` checks it against states computed by
NAVSIM's own simulator.

Per step (0.1 s, 40 steps) the tracker computes a command (acceleration, steering rate) from the current
simulated state, then the bicycle model moves the state:

* **reference profiles**, fitted once per plan from the reference poses alone: the speed (an initial speed
  and 39 accelerations, least squares on the displacements along each pose's heading, accelerations
  penalised) and the curvature (an initial curvature and 39 curvature rates, least squares on the heading
  changes, rates penalised);
* **longitudinal LQR**: acceleration = -(B q (v - v_ref)) / (B^2 q + r), B = horizon * dt, v_ref the fitted
  speed one horizon (1 s) ahead; below ``stopping_velocity_mps`` (both v and v_ref) a proportional stopping
  law instead, with no steering;
* **lateral LQR**: the error (lateral offset, heading error, steering angle) propagated over the horizon with
  the linearised bicycle model (speeds ramped by the acceleration just chosen, the fitted curvatures), the
  steering rate held constant; the rate minimising the horizon-end error's ``q_lateral`` cost plus
  ``r_lateral`` u^2;
* **bicycle model**: first-order lags on the acceleration (``accel_time_constant_s``) and on the steering
  (``steering_time_constant_s``), then a forward-Euler step of x, y, heading (old speed and steering), speed
  (lagged acceleration) and steering angle (clipped to ``max_steering_angle_rad``).

The state layout (one row per time, rear-axle reference point, velocity and acceleration in the ego's own
frame) is NAVSIM's: the column constants below name it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cache.sample import NUM_TRAJECTORY_POSES, POSE_INTERVAL_S
from wamcore.rigid import wrap_angle

# Columns of a simulated state (NAVSIM's StateIndex order).
X, Y, HEADING, VX, VY, AX, AY, STEERING, STEERING_RATE, YAW_RATE, YAW_ACCEL = range(11)
NUM_STATE = 11


@dataclass(frozen=True)
class TrackerConfig:
    """The tracker's and the vehicle model's constants: NAVSIM's (nuPlan's lqr_tracker and Pacifica) values."""

    step_s: float = 0.1  # the simulation step and the reference's sampling (NAVSIM's proposal sampling)
    horizon_s: float = 4.0  # 40 steps: 41 states from 0 to 4 s
    q_longitudinal: float = 10.0  # weight of the speed error at the horizon's end
    r_longitudinal: float = 1.0  # weight of the acceleration
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)  # lateral error, heading error, steering angle
    r_lateral: float = 1.0  # weight of the steering rate
    tracking_horizon: int = 10  # steps (1 s) over which the LQR looks ahead
    jerk_penalty: float = 1e-4  # regularisation of the speed fit
    curvature_rate_penalty: float = 1e-2  # regularisation of the curvature fit
    initial_curvature_penalty: float = 1e-10
    # NAVSIM's speed fit penalises the accelerations themselves (its banded difference matrix keeps only the
    # last row's +1 entry); nuPlan's single-trajectory tracker penalises their differences. Default: NAVSIM's,
    # whose scores this one follows.
    penalise_acceleration_differences: bool = False
    stopping_gain: float = 0.5  # 1/s: the stopping law's acceleration per m/s of speed error
    stopping_velocity_mps: float = 0.2  # below this (current and reference speed) the stopping law applies
    wheel_base_m: float = 3.089  # nuPlan's Pacifica
    max_steering_angle_rad: float = math.pi / 3
    accel_time_constant_s: float = 0.2
    steering_time_constant_s: float = 0.05

    @property
    def num_steps(self) -> int:
        return round(self.horizon_s / self.step_s)


DEFAULT_TRACKER = TrackerConfig()


def reference_poses(poses: np.ndarray, cfg: TrackerConfig = DEFAULT_TRACKER) -> np.ndarray:
    """(N, 8, 3) planned poses (x, y, heading at 0.5..4 s in the current rear-axle frame) -> (N, S, 3) the
    reference every ``cfg.step_s`` from 0 to 4 s (S = 41): the current pose (the origin) and the poses
    interpolated linearly in time, the heading unwrapped before and wrapped after (as NAVSIM's interpolated
    trajectory)."""
    n = len(poses)
    knots = np.concatenate([np.zeros((n, 1, 3)), poses.astype(np.float64)], axis=1)  # (N, 9, 3)
    knots[..., 2] = np.unwrap(knots[..., 2], axis=1)
    knot_t = POSE_INTERVAL_S * np.arange(NUM_TRAJECTORY_POSES + 1)  # (9,)
    t = cfg.step_s * np.arange(cfg.num_steps + 1)  # (S,)
    seg = np.clip(np.floor(t / POSE_INTERVAL_S + 1e-9).astype(int), 0, NUM_TRAJECTORY_POSES - 1)
    w = ((t - knot_t[seg]) / POSE_INTERVAL_S)[None, :, None]  # (1, S, 1)
    out = knots[:, seg] * (1.0 - w) + knots[:, seg + 1] * w
    out[..., 2] = wrap_angle(out[..., 2])
    return out


def _integrator(m: int, dt: float) -> np.ndarray:
    """(m, m) T with T @ [z0, r_0, ..., r_{m-2}] = dt * (z0 + dt * cumulative sum of r): a profile value at
    each of the m steps from its initial value and rates, times dt (the displacement it causes per step)."""
    t = np.tril(np.full((m, m), dt * dt))
    t[:, 0] = dt
    return t


def _rate_penalty(m: int, cfg: TrackerConfig) -> np.ndarray:
    """(m - 2, m) regulariser R of the speed fit's unknowns [v0, a_0..a_{m-2}] (see
    ``penalise_acceleration_differences``)."""
    r = np.zeros((m - 2, m))
    rows = np.arange(m - 2)
    r[rows, rows + 1] = -1.0
    if cfg.penalise_acceleration_differences:
        r[rows, rows + 2] = 1.0
    else:
        r[-1, -1] = 1.0
    return r


def fit_profiles(ref: np.ndarray, cfg: TrackerConfig = DEFAULT_TRACKER) -> tuple[np.ndarray, np.ndarray]:
    """(N, S, 3) reference poses -> speed and curvature profiles, (N, S - 1) each, at the first S - 1 poses.

    Speed: pose j moves to pose j + 1 along its heading at v_j, so the projected displacement is dt * v_j;
    v_j = v0 + dt * (a_0 + ... + a_{j-1}); least squares with the penalty ``jerk_penalty`` |R z|^2. (The
    displacement's x and y rows share the heading's cos and sin, whose squares sum to 1, so the normal matrix
    is the same for every plan.) Curvature: the heading change j -> j + 1 is dt * v_j * kappa_j with kappa_j
    from an initial curvature and rates, least squares with the penalties ``initial_curvature_penalty`` and
    ``curvature_rate_penalty``."""
    m, dt = ref.shape[1] - 1, cfg.step_s
    d = np.diff(ref, axis=1)  # (N, M, 3)
    heading = ref[:, :-1, 2]
    along = np.cos(heading) * d[..., 0] + np.sin(heading) * d[..., 1]  # (N, M)
    t = _integrator(m, dt)
    r = _rate_penalty(m, cfg)
    z = np.linalg.solve(t.T @ t + cfg.jerk_penalty * r.T @ r, (along @ t).T).T  # (N, M)
    speed = z @ t.T / dt  # (N, M)
    c = speed[..., None] * t  # (N, M, M): row j is v_j * T[j]
    penalty = np.diag(np.r_[cfg.initial_curvature_penalty, np.full(m - 1, cfg.curvature_rate_penalty)])
    dtheta = wrap_angle(d[..., 2])
    w = np.linalg.solve(np.swapaxes(c, 1, 2) @ c + penalty, np.einsum("nji,nj->ni", c, dtheta)[..., None])[..., 0]
    return speed, w @ t.T / dt


def initial_states(velocity: np.ndarray, acceleration: np.ndarray) -> np.ndarray:
    """(N, 2) current velocity and acceleration (ego frame) -> (N, 11) the state at t = 0, at the origin of the
    current rear-axle frame; steering angle and yaw rate 0, as NAVSIM starts the simulation."""
    s = np.zeros((len(velocity), NUM_STATE))
    s[:, [VX, VY]] = velocity
    s[:, [AX, AY]] = acceleration
    return s


def _command(state: np.ndarray, ref: np.ndarray, speed: np.ndarray, curvature: np.ndarray, i: int,
             cfg: TrackerConfig) -> tuple[np.ndarray, np.ndarray]:
    """The tracker's (acceleration, steering rate), (N,) each, at step ``i`` from the (N, 11) ``state`` and the
    (N, S, 3) reference; ``speed`` / ``curvature`` (N, S - 1) its fitted profiles."""
    dt, h = cfg.step_s, cfg.tracking_horizon
    last = min(i + h, speed.shape[1] - 1)
    v0, v_ref = state[:, VX], speed[:, last]
    stopping = (v_ref <= cfg.stopping_velocity_mps) & (v0 <= cfg.stopping_velocity_mps)
    b = h * dt  # the acceleration held over the horizon changes the speed by b * a
    accel = -(b * cfg.q_longitudinal * (v0 - v_ref)) / (b * b * cfg.q_longitudinal + cfg.r_longitudinal)
    r = ref[:, i]
    ex, ey = state[:, X] - r[:, 0], state[:, Y] - r[:, 1]
    err = np.stack([-ex * np.sin(r[:, 2]) + ey * np.cos(r[:, 2]), wrap_angle(state[:, HEADING] - r[:, 2]),
                    state[:, STEERING]], -1)  # (N, 3): lateral error, heading error, steering angle
    # The linearised model over the horizon: x_{k+1} = A_k x_k + B u + g_k, composed into x_h = A x_0 + B u + g.
    n = len(state)
    a_h, b_h, g_h = np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.zeros((n, 3)), np.zeros((n, 3))
    b_in = np.array([0.0, 0.0, dt])
    for k in range(h):
        v_k = v0 + k * dt * accel
        a_k = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        a_k[:, 0, 1] = v_k * dt
        a_k[:, 1, 2] = v_k * dt / cfg.wheel_base_m
        g_k = np.zeros((n, 3))
        g_k[:, 1] = -v_k * curvature[:, min(i + k, last)] * dt
        a_h = a_k @ a_h
        b_h = np.einsum("nij,nj->ni", a_k, b_h) + b_in
        g_h = np.einsum("nij,nj->ni", a_k, g_h) + g_k
    free = np.einsum("nij,nj->ni", a_h, err) + g_h  # the horizon-end error without steering
    free[:, 1:] = wrap_angle(free[:, 1:])
    q = np.asarray(cfg.q_lateral)
    steer_rate = -np.einsum("ni,ni->n", b_h * q, free) / (np.einsum("ni,ni->n", b_h * q, b_h) + cfg.r_lateral)
    accel = np.where(stopping, -cfg.stopping_gain * (v0 - v_ref), accel)
    return accel, np.where(stopping, 0.0, steer_rate)


def _propagate(state: np.ndarray, accel_cmd: np.ndarray, steer_rate_cmd: np.ndarray, cfg: TrackerConfig
               ) -> np.ndarray:
    """(N, 11) state and commands -> the state one step later (the kinematic bicycle model)."""
    dt = cfg.step_s
    accel = state[:, AX] + dt / (dt + cfg.accel_time_constant_s) * (accel_cmd - state[:, AX])
    steer_rate = dt / (dt + cfg.steering_time_constant_s) * steer_rate_cmd
    v, steer, heading = state[:, VX], state[:, STEERING], state[:, HEADING]
    out = np.zeros_like(state)
    out[:, X] = state[:, X] + dt * v * np.cos(heading)
    out[:, Y] = state[:, Y] + dt * v * np.sin(heading)
    out[:, HEADING] = wrap_angle(heading + dt * v * np.tan(steer) / cfg.wheel_base_m)
    out[:, VX] = v + dt * accel
    out[:, AX] = accel
    out[:, STEERING] = np.clip(steer + dt * steer_rate, -cfg.max_steering_angle_rad, cfg.max_steering_angle_rad)
    out[:, STEERING_RATE] = steer_rate
    out[:, YAW_RATE] = out[:, VX] * np.tan(out[:, STEERING]) / cfg.wheel_base_m
    out[:, YAW_ACCEL] = (out[:, YAW_RATE] - state[:, YAW_RATE]) / dt
    return out


def track(poses: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray,
          cfg: TrackerConfig = DEFAULT_TRACKER) -> np.ndarray:
    """(N, 8, 3) planned poses, (N, 2) current velocity and acceleration -> (N, S, 11) the simulated states
    every ``cfg.step_s`` from 0 to 4 s (S = 41), in the current rear-axle frame; state 0 is the current one."""
    ref = reference_poses(poses, cfg)
    speed, curvature = fit_profiles(ref, cfg)
    states = np.empty((len(poses), cfg.num_steps + 1, NUM_STATE))
    states[:, 0] = initial_states(velocity, acceleration)
    for i in range(cfg.num_steps):
        accel, steer_rate = _command(states[:, i], ref, speed, curvature, i, cfg)
        states[:, i + 1] = _propagate(states[:, i], accel, steer_rate, cfg)
    return states
