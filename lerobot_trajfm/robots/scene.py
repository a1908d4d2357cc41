"""Analytic ray casting of simple scenes (plane, oriented boxes, cylinders) into RGB-D frames.

Plain numpy. A camera is a pinhole (intrinsics K, OpenCV pixel convention) with a
camera-to-world pose in OpenCV axes; the ray of pixel (u, v) is
``R @ ((u - cx) / fx, (v - cy) / fy, 1)``, so the ray parameter of a hit *is* its depth
(z in the camera frame), which is what a RealSense reports. Back-projecting the rendered
depth with :func:`lerobot_trajfm.geometry.pointcloud.backproject` therefore lands exactly
on the surfaces that were hit; :func:`surface_distance` checks that.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PRIMITIVES = ("plane", "box", "cylinder")
LIGHT = np.array([0.35, 0.25, 1.0]) / np.linalg.norm([0.35, 0.25, 1.0])
EPS = 1e-6


@dataclass
class Primitive:
    """One solid. ``pose`` maps the local frame to the world; ``size`` is, by kind:
    plane: unused (the plane is local z = 0, normal +z); box: half extents (3,);
    cylinder: (radius, half height) with the axis along local z."""

    kind: str
    pose: np.ndarray
    size: tuple[float, ...] = ()
    colour: tuple[float, float, float] = (0.7, 0.7, 0.7)
    name: str = ""
    checker: float = 0.0  # checker square size (m) on planes; 0 = plain
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.kind not in PRIMITIVES:
            raise ValueError(f"unknown primitive {self.kind!r}; choose one of {PRIMITIVES}")
        self.pose = np.asarray(self.pose, dtype=np.float64)

    def _local(self, points: np.ndarray, directions: np.ndarray | None = None):
        rot, centre = self.pose[:3, :3], self.pose[:3, 3]
        local_points = (points - centre) @ rot
        return local_points, None if directions is None else directions @ rot

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(t, local normal) of the first hit along each ray; t = inf where the ray misses."""
        o, d = self._local(origins, directions)
        d = np.where(np.abs(d) < 1e-12, 1e-12, d)
        n = len(o)
        normal = np.zeros((n, 3))
        if self.kind == "plane":
            t = -o[:, 2] / d[:, 2]
            t = np.where(t > EPS, t, np.inf)
            normal[:, 2] = 1.0
            return t, normal
        if self.kind == "box":
            half = np.asarray(self.size, dtype=np.float64)
            t1, t2 = (-half - o) / d, (half - o) / d
            near, far = np.minimum(t1, t2), np.maximum(t1, t2)
            t_near, t_far = near.max(axis=1), far.min(axis=1)
            hit = (t_far >= t_near) & (t_near > EPS)
            t = np.where(hit, t_near, np.inf)
            axis = near.argmax(axis=1)
            normal[np.arange(n), axis] = -np.sign(d[np.arange(n), axis])
            return t, normal
        radius, half_height = self.size
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2.0 * (o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1])
        c = o[:, 0] ** 2 + o[:, 1] ** 2 - radius**2
        disc = b * b - 4 * a * c
        root = np.sqrt(np.maximum(disc, 0.0))
        t_side = (-b - root) / (2 * a)
        z_side = o[:, 2] + t_side * d[:, 2]
        side_ok = (disc >= 0) & (t_side > EPS) & (np.abs(z_side) <= half_height)
        t_side = np.where(side_ok, t_side, np.inf)
        t_caps = np.full(n, np.inf)
        cap_sign = np.zeros(n)
        for sign in (1.0, -1.0):
            t_cap = (sign * half_height - o[:, 2]) / d[:, 2]
            px, py = o[:, 0] + t_cap * d[:, 0], o[:, 1] + t_cap * d[:, 1]
            ok = (t_cap > EPS) & (px * px + py * py <= radius**2) & (t_cap < t_caps)
            t_caps = np.where(ok, t_cap, t_caps)
            cap_sign = np.where(ok, sign, cap_sign)
        use_side = t_side <= t_caps
        t = np.where(use_side, t_side, t_caps)
        hit_side = o + np.where(np.isfinite(t_side), t_side, 0.0)[:, None] * d
        normal[:, :2] = np.where(use_side[:, None], hit_side[:, :2] / radius, 0.0)
        normal[:, 2] = np.where(use_side, 0.0, cap_sign)
        return t, normal

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        p, _ = self._local(points)
        if self.kind == "plane":
            return p[:, 2]
        if self.kind == "box":
            q = np.abs(p) - np.asarray(self.size)
            return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
        radius, half_height = self.size
        q = np.stack([np.linalg.norm(p[:, :2], axis=1) - radius, np.abs(p[:, 2]) - half_height], axis=1)
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)

    def albedo(self, points: np.ndarray) -> np.ndarray:
        colour = np.broadcast_to(np.asarray(self.colour, dtype=np.float64), points.shape).copy()
        if self.checker > 0:
            p, _ = self._local(points)
            parity = (np.floor(p[:, 0] / self.checker) + np.floor(p[:, 1] / self.checker)) % 2
            colour *= np.where(parity[:, None] > 0, 0.82, 1.0)
        return colour


def pixel_rays(intrinsics: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H * W, 3) camera-frame ray directions with z = 1, row-major from the top-left pixel."""
    v, u = np.indices((height, width), dtype=np.float64)
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    return np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)


def render(
    primitives: list[Primitive],
    intrinsics: np.ndarray,
    camera_pose: np.ndarray,
    height: int,
    width: int,
    *,
    min_depth: float = 0.0,
    max_depth: float = np.inf,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast one frame.

    Returns (rgb uint8 (H, W, 3), depth float32 metres (H, W) with 0 where nothing was hit
    within [min_depth, max_depth], index int (H, W) of the primitive hit or -1).
    """
    rays = pixel_rays(np.asarray(intrinsics, dtype=np.float64), height, width)
    directions = rays @ camera_pose[:3, :3].T
    origins = np.broadcast_to(camera_pose[:3, 3], directions.shape)
    n = len(rays)
    best_t = np.full(n, np.inf)
    best_index = np.full(n, -1)
    best_normal = np.zeros((n, 3))
    for index, primitive in enumerate(primitives):
        t, normal = primitive.intersect(origins, directions)
        closer = t < best_t
        best_t = np.where(closer, t, best_t)
        best_index = np.where(closer, index, best_index)
        world_normal = normal @ primitive.pose[:3, :3].T
        best_normal = np.where(closer[:, None], world_normal, best_normal)
    valid = np.isfinite(best_t) & (best_t >= min_depth) & (best_t <= max_depth)
    best_index = np.where(valid, best_index, -1)
    points = origins + np.where(valid, best_t, 0.0)[:, None] * directions
    rgb = np.zeros((n, 3))
    # Face the normal towards the camera, then Lambert + ambient shading.
    facing = np.where((np.sum(best_normal * directions, axis=1) > 0)[:, None], -best_normal, best_normal)
    shade = 0.35 + 0.65 * np.clip(facing @ LIGHT, 0.0, 1.0)
    for index, primitive in enumerate(primitives):
        mask = best_index == index
        if mask.any():
            rgb[mask] = primitive.albedo(points[mask]) * shade[mask, None]
    rgb_u8 = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8).reshape(height, width, 3)
    depth = np.where(valid, best_t, 0.0).astype(np.float32).reshape(height, width)
    return rgb_u8, depth, best_index.reshape(height, width)


def surface_distance(primitives: list[Primitive], points: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest primitive surface (0 on a surface)."""
    points = np.asarray(points, dtype=np.float64)
    return np.min(np.stack([np.abs(p.signed_distance(points)) for p in primitives]), axis=0)
