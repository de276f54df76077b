"""Renders for fidelity evaluation: cameras, tracers (original triangles through Embree, a bundle through the
runtime, or a hybrid scene of both, closest hit wins) and one simple shading shared by all of them."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from nbvh.client.query import NeuralBVH
from nbvh.worker.fidelity.metrics import Channels
from nbvh.worker.oracle import EmbreeOracle

BACKGROUND = np.array([0.08, 0.08, 0.09], np.float32)


@dataclass
class Light:
    """Directional light plus ambient term: shaded = albedo * (ambient + intensity * max(0, n . l))."""

    direction: np.ndarray = field(default_factory=lambda: np.array([0.45, 0.7, 0.55]))
    """Towards the light (normalised on use)."""
    ambient: float = 0.25
    """Ambient term."""
    intensity: float = 0.75
    """Directional term."""


@dataclass
class Camera:
    """A pinhole camera."""

    eye: np.ndarray
    target: np.ndarray
    up: np.ndarray
    fov_deg: float = 40.0
    """Vertical field of view."""
    width: int = 320
    height: int = 240

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """(H*W, 3) origins and unit directions, row-major from the top-left pixel."""
        forward = np.asarray(self.target, float) - np.asarray(self.eye, float)
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, self.up)
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        half_h = np.tan(np.radians(self.fov_deg) / 2)
        half_w = half_h * self.width / self.height
        xs = ((np.arange(self.width) + 0.5) / self.width * 2 - 1) * half_w
        ys = (1 - (np.arange(self.height) + 0.5) / self.height * 2) * half_h
        gx, gy = np.meshgrid(xs, ys)
        d = forward + gx[..., None] * right + gy[..., None] * up
        d = (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)
        return np.broadcast_to(np.asarray(self.eye, float), d.shape).copy(), d

    def to_dict(self) -> dict:
        return {
            "eye": list(map(float, self.eye)),
            "target": list(map(float, self.target)),
            "up": list(map(float, self.up)),
            "fov_deg": self.fov_deg,
            "width": self.width,
            "height": self.height,
        }


def up_vector(up_axis: str) -> np.ndarray:
    return np.array([0.0, 0.0, 1.0]) if up_axis.upper() == "Z" else np.array([0.0, 1.0, 0.0])


def orbit_cameras(
    bounds: tuple[np.ndarray, np.ndarray],
    up_axis: str = "Y",
    views: int = 4,
    width: int = 320,
    height: int = 240,
    elevation_deg: float = 25.0,
    fov_deg: float = 40.0,
) -> list[Camera]:
    """``views`` cameras evenly around the asset, each framing its bounding sphere."""
    lo, hi = (np.asarray(b, float) for b in bounds)
    centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-9)
    up = up_vector(up_axis)
    # Two horizontal axes orthogonal to up.
    a = np.array([1.0, 0.0, 0.0])
    b = np.cross(up, a)
    distance = radius / np.sin(np.radians(fov_deg) / 2)
    el = np.radians(elevation_deg)
    cams = []
    for i in range(views):
        az = np.radians(35.0) + 2 * np.pi * i / views
        offset = np.cos(el) * (np.sin(az) * a + np.cos(az) * b) + np.sin(el) * up
        cams.append(Camera(centre + offset * distance, centre, up, fov_deg, width, height))
    return cams


def framing_points(positions: np.ndarray, limit: int = 65536) -> np.ndarray:
    """Up to ``limit`` of ``positions`` (a deterministic stride, finite ones only), for :func:`framed_cameras`;
    pass ``TriangleScene.referenced_positions()``."""
    pts = np.asarray(positions, float).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    stride = max(1, int(np.ceil(len(pts) / limit)))
    return pts[::stride]


def framed_cameras(
    points: np.ndarray,
    up_axis: str = "Y",
    views: int = 4,
    width: int = 1920,
    height: int = 1080,
    fill: float = 0.95,
    elevation_deg: float = 25.0,
    fov_deg: float = 40.0,
    azimuth0_deg: float = 35.0,
) -> list[Camera]:
    """``views`` cameras evenly around the asset, each placed so the asset fills the frame (the paper's views).

    For each direction the camera looks along, the tightest perspective frustum around ``points`` is solved in
    closed form: per image axis, every point p (camera-frame coordinates u across, w along the view) must satisfy
    |u - s| <= a (w + D) with a = fill * tan(half fov of that axis); the smallest D and its shift s are
    D = (R - L) / 2a, s = (R + L) / 2 with L = min(u + a w), R = max(u - a w). The larger D of the two axes wins,
    so the asset touches ``fill`` of the limiting axis on both sides; the other axis is then centred in the image."""
    pts = np.asarray(points, float).reshape(-1, 3)
    if len(pts) == 0 or not np.isfinite(pts).all():
        raise ValueError("framing needs at least one finite point")
    if not 0 < fill <= 1:
        raise ValueError(f"fill must be in (0, 1], got {fill}")
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
    up = up_vector(up_axis)
    a_axis = np.array([1.0, 0.0, 0.0])
    b_axis = np.cross(up, a_axis)
    el = np.radians(elevation_deg)
    tan_v = np.tan(np.radians(fov_deg) / 2)
    tan_h = tan_v * width / height
    cams = []
    for i in range(views):
        az = np.radians(azimuth0_deg) + 2 * np.pi * i / views
        offset = np.cos(el) * (np.sin(az) * a_axis + np.cos(az) * b_axis) + np.sin(el) * up
        forward = -offset / np.linalg.norm(offset)
        right = np.cross(forward, up)
        right /= np.linalg.norm(right)
        cam_up = np.cross(right, forward)
        rel = pts - centre
        w = rel @ forward
        shift, distance = [], []
        for axis, tan in ((right, tan_h), (cam_up, tan_v)):
            u = rel @ axis
            a = fill * tan
            lo_edge, hi_edge = float(np.min(u + a * w)), float(np.max(u - a * w))
            distance.append((hi_edge - lo_edge) / (2 * a))
            shift.append((hi_edge + lo_edge) / 2)
        # A single point (or a flat set seen edge-on) has no extent: keep a small positive distance.
        d = max(max(distance), 1e-6 * (1.0 + float(np.abs(rel).max())))
        # The limiting axis touches both edges; the other has slack, and its plane-space midpoint is off-centre
        # under perspective, so centre it in the image instead (the NDC extent is monotone in the shift).
        other = 1 if distance[0] >= distance[1] else 0
        u = rel @ (cam_up if other else right)
        depth = np.maximum(w + d, 1e-12)
        lo_s, hi_s = float(u.min()), float(u.max())
        for _ in range(60):
            mid = 0.5 * (lo_s + hi_s)
            ndc = (u - mid) / depth
            lo_s, hi_s = (mid, hi_s) if ndc.max() + ndc.min() > 0 else (lo_s, mid)
        shift[other] = 0.5 * (lo_s + hi_s)
        target = centre + shift[0] * right + shift[1] * cam_up
        cams.append(Camera(target - forward * d, target, up, fov_deg, width, height))
    return cams


def load_cameras(path: str | Path) -> list[Camera]:
    """A JSON list of cameras: {"eye": [x,y,z], "target": [...], "up": [...], "fov_deg", "width", "height"}."""
    data = json.loads(Path(path).read_text())
    if not isinstance(data, list) or not data:
        raise ValueError(f"{path}: expected a non-empty JSON list of cameras")
    cams = []
    for i, c in enumerate(data):
        try:
            cams.append(
                Camera(
                    np.array(c["eye"], float),
                    np.array(c["target"], float),
                    np.array(c.get("up", [0, 1, 0]), float),
                    float(c.get("fov_deg", 40.0)),
                    int(c.get("width", 320)),
                    int(c.get("height", 240)),
                )
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: camera {i} is invalid ({exc})") from exc
    return cams


@dataclass
class Hits:
    hit: np.ndarray
    t: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray


class Tracer(Protocol):
    def trace(self, origins: np.ndarray, directions: np.ndarray) -> Hits: ...


class TriangleTracer:
    """The original triangles, through Embree."""

    def __init__(self, oracle: EmbreeOracle) -> None:
        self.oracle = oracle

    def trace(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        r = self.oracle.closest_hit(origins.astype(np.float32), directions.astype(np.float32))
        return Hits(r.hit, r.t.astype(np.float64), r.normal, r.albedo)


class NeuralTracer:
    """A bundle, through the runtime."""

    def __init__(self, runtime: NeuralBVH, lod: int | None = None) -> None:
        self.runtime, self.lod = runtime, lod

    def trace(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        r = self.runtime.closest_hit(origins, directions, lod=self.lod)
        return Hits(r.hit, r.t.astype(np.float64), r.normal, r.albedo)


class Placed:
    """A tracer under an object-to-world transform. Rays go to object space unnormalised, so t is shared."""

    def __init__(self, tracer: Tracer, transform: np.ndarray) -> None:
        self.tracer = tracer
        self.matrix = np.asarray(transform, float)
        self.inverse = np.linalg.inv(self.matrix)

    def trace(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        o = origins @ self.inverse[:3, :3].T + self.inverse[:3, 3]
        d = directions @ self.inverse[:3, :3].T
        h = self.tracer.trace(o, d)
        n = h.normal @ self.inverse[:3, :3]  # normals transform by the inverse transpose
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return Hits(h.hit, h.t, np.where(h.hit[:, None], n, 0).astype(np.float32), h.albedo)


class ClosestOf:
    """Several tracers in one scene: the closest hit wins (what a top-level BVH does)."""

    def __init__(self, tracers: Sequence[Tracer]) -> None:
        self.tracers = list(tracers)

    def trace(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        n = len(origins)
        best = Hits(np.zeros(n, bool), np.full(n, np.inf), np.zeros((n, 3), np.float32), np.zeros((n, 3), np.float32))
        for tracer in self.tracers:
            h = tracer.trace(origins, directions)
            closer = h.hit & (h.t < best.t)
            best.hit |= closer
            best.t = np.where(closer, h.t, best.t)
            best.normal[closer] = h.normal[closer]
            best.albedo[closer] = h.albedo[closer]
        return best


def shade(hits: Hits, directions: np.ndarray, light: Light) -> np.ndarray:
    """Two-sided diffuse shading (normals of open meshes may face away from the camera)."""
    towards_light = np.asarray(light.direction, float)
    towards_light = towards_light / np.linalg.norm(towards_light)
    facing = np.sum(hits.normal * directions, axis=1) > 0
    n = np.where(facing[:, None], -hits.normal, hits.normal)
    lit = hits.albedo * (light.ambient + light.intensity * np.clip(n @ towards_light, 0, 1))[:, None]
    return np.where(hits.hit[:, None], lit, BACKGROUND).astype(np.float32)


def render(tracer: Tracer, camera: Camera, light: Light | None = None) -> Channels:
    light = light or Light()
    origins, dirs = camera.rays()
    h = tracer.trace(origins, dirs)
    shape = (camera.height, camera.width)
    return Channels(
        hit=h.hit.reshape(shape),
        depth=np.where(h.hit, h.t, np.inf).astype(np.float32).reshape(shape),
        normal=np.asarray(h.normal, np.float32).reshape(*shape, 3),
        albedo=np.asarray(h.albedo, np.float32).reshape(*shape, 3),
        shaded=shade(h, dirs, light).reshape(*shape, 3),
    )
