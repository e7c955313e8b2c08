"""The demo world's renderer: pinhole camera images of the 3-D scene (sky, ground, patches, road and markings,
then boxes), near-plane/frustum-clipped polygons filled with cv2 in painter's order, in the corner pixel
convention of ``wamcore.rigid``."""

from __future__ import annotations

import math
from typing import Sequence

import cv2
import numpy as np

from wamcore.rigid import cam2ego_matrix, rigid_inverse

from .rig import RigCamera
from .world import ASPHALT_HALF_WIDTH_M, ROAD_HALF_WIDTH_M, Box, Road, World, event_boxes, to_rgb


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

    def box(self, box: Box, sun: np.ndarray) -> None:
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
                self.fill(quad, to_rgb(v * shade for v in box.colour))


def sky_background(size: tuple[int, int], world: World) -> np.ndarray:
    """The (H, W, 3) BGR image every view is painted on: the world's sky, top colour to horizon colour."""
    w, h = size
    a = np.linspace(0.0, 1.0, h)[:, None]
    top, hor = np.array(world.sky_top_rgb[::-1], float), np.array(world.sky_horizon_rgb[::-1], float)
    col = (top * (1 - a) + hor * a).astype(np.uint8)  # (H, 3) BGR
    return np.ascontiguousarray(np.broadcast_to(col[:, None, :], (h, w, 3)))


def _strip(road: Road, s: np.ndarray, off_a: float, off_b: float, z: float) -> np.ndarray:
    """Ground polygon between lateral offsets a and b along centre-line arc lengths s."""
    pa, _ = road.at(s, off_a)
    pb, _ = road.at(s[::-1], off_b)
    xy = np.concatenate([pa, pb])
    return np.concatenate([xy, np.full((len(xy), 1), z)], axis=1)


def render_frame_views(world: World, ego_s: float, ego_to_world: np.ndarray, t: float, ego_sigma: float,
                       rig: dict[str, RigCamera], cameras: Sequence[str], size: tuple[int, int],
                       sky: np.ndarray) -> dict[str, np.ndarray]:
    """The BGR images of ``cameras`` with the ego at centre-line arc length ``ego_s`` (pose ``ego_to_world``,
    path length ``ego_sigma``) at time ``t``, painted on ``sky``."""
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
    flat.append((_strip(road, s_road, ASPHALT_HALF_WIDTH_M, -ASPHALT_HALF_WIDTH_M, 0.01), (78, 78, 82)))  # asphalt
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
            boxes.append(Box(centre, yaw, veh.size, veh.colour))
    boxes += [box for box, _, _ in event_boxes(world, t) if np.linalg.norm(box.centre[:2] - ego_xy) < 250.0]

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
