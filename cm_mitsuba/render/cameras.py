"""Camera rigs: N views that look at a region of a mesh and frame it.

Supervision for geometry blending and texture harmonisation is rendered from
such a rig around the seam; the reference render uses a single view.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import mitsuba as mi


@dataclass(frozen=True)
class View:
    """One pinhole camera: where it sits, what it looks at, and its film."""

    origin: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov: float  # degrees, along the film's smaller side
    width: int = 64
    height: int = 64
    crop: tuple[int, int, int, int] | None = None  # (x, y, w, h) in pixels
    near_clip: float = 1e-3
    far_clip: float = 1e4

    def to_dict(self, spp: int = 1, pixel_format: str = "rgb") -> dict:
        """A Mitsuba ``perspective`` sensor dict (box filter, so pixels do not blur)."""
        film = {"type": "hdrfilm", "width": self.width, "height": self.height,
                "rfilter": {"type": "box"}, "pixel_format": pixel_format, "sample_border": False}
        if self.crop is not None:
            x, y, w, h = self.crop
            film.update(crop_offset_x=x, crop_offset_y=y, crop_width=w, crop_height=h)
        return {
            "type": "perspective",
            "fov": float(self.fov),
            "fov_axis": "smaller",
            "near_clip": float(self.near_clip),
            "far_clip": float(self.far_clip),
            "to_world": mi.ScalarTransform4f().look_at(origin=list(self.origin), target=list(self.target),
                                                       up=list(self.up)),
            "sampler": {"type": "independent", "sample_count": spp},
            "film": film,
        }

    def sensor(self, spp: int = 1) -> mi.Sensor:
        """The view as a Mitsuba sensor object."""
        return mi.load_dict(self.to_dict(spp))

    @property
    def direction(self) -> np.ndarray:
        """Unit viewing direction (from the camera towards its target)."""
        d = np.subtract(self.target, self.origin)
        return d / np.linalg.norm(d)

    def __repr__(self) -> str:
        o = ", ".join(f"{x:.3g}" for x in self.origin)
        return f"View(origin=[{o}], fov={self.fov:.1f}, {self.width}x{self.height})"


@dataclass(frozen=True)
class Sphere:
    center: np.ndarray = field(repr=False)
    radius: float


def bounding_sphere(points: np.ndarray) -> Sphere:
    """A sphere enclosing ``points`` (Ritter's approximation, within ~5% of the minimum)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) == 0 or not np.isfinite(p).all():
        raise ValueError("bounding_sphere needs a non-empty set of finite 3D points")
    a = p[np.argmax(np.linalg.norm(p - p[0], axis=1))]
    b = p[np.argmax(np.linalg.norm(p - a, axis=1))]
    c, r = (a + b) / 2, np.linalg.norm(b - a) / 2
    for q in p[np.linalg.norm(p - c, axis=1) > r]:
        d = np.linalg.norm(q - c)
        if d > r:  # grow just enough to take q in
            r_new = (r + d) / 2
            c = c + (q - c) * (r_new - r) / d
            r = r_new
    return Sphere(c, float(max(r, 1e-9)))


def _orthonormal_frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return x, np.cross(z, x), z


def rig(points: np.ndarray, n_views: int = 8, elevations: tuple[float, ...] = (15.0, 45.0),
        axis: tuple[float, float, float] = (0.0, 1.0, 0.0), fov: float = 40.0, fill: float = 0.9,
        resolution: int | tuple[int, int] = 64, crop: tuple[int, int, int, int] | None = None,
        azimuth_offset: float = 0.0) -> list[View]:
    """``n_views`` cameras on elevation bands around ``axis`` that frame ``points``.

    The region's bounding sphere fills ``fill`` of the (smaller) film side: the
    distance is chosen for the given ``fov``. Elevation is measured from the plane
    normal to ``axis`` (90° looks straight down ``-axis``), so passing a seam normal
    as ``axis`` with high elevations gives views from outside the surface. Views
    are split evenly over the bands; alternate bands are staggered in azimuth.
    """
    if n_views < 1:
        raise ValueError("rig needs n_views >= 1")
    if not (0 < fov < 180) or not (0 < fill <= 1):
        raise ValueError("rig needs 0 < fov < 180 degrees and 0 < fill <= 1")
    w, h = (resolution, resolution) if np.isscalar(resolution) else resolution
    sphere = bounding_sphere(points)
    half = math.radians(fov) / 2
    distance = sphere.radius / (math.sin(half) * fill)
    ex, ey, ez = _orthonormal_frame(np.asarray(axis, np.float64))
    bands = np.array_split(np.arange(n_views), len(elevations))
    views = []
    for b, (elev, idx) in enumerate(zip(elevations, bands)):
        for k in range(len(idx)):
            az = math.radians(azimuth_offset) + 2 * math.pi * (k + 0.5 * (b % 2)) / max(len(idx), 1)
            el = math.radians(elev)
            d = math.cos(el) * (math.cos(az) * ex + math.sin(az) * ey) + math.sin(el) * ez
            origin = sphere.center + distance * d
            # up = the axis projected off the viewing direction (any perpendicular near the pole)
            up = ez - np.dot(ez, d) * d
            if np.linalg.norm(up) < 1e-6:
                up = ex
            views.append(View(tuple(origin), tuple(sphere.center), tuple(up / np.linalg.norm(up)), fov,
                              int(w), int(h), crop, near_clip=max(1e-4 * distance, 0.01 * (distance - sphere.radius)),
                              far_clip=10 * (distance + sphere.radius)))
    return views


def look_from(points: np.ndarray, direction, fov: float = 40.0, fill: float = 0.9,
              resolution: int | tuple[int, int] = 512, up=(0.0, 1.0, 0.0)) -> View:
    """One camera on the side ``direction`` of ``points`` (from their centre) that frames them all:
    their bounding sphere fills ``fill`` of the smaller film side. ``up`` is kept unless it is
    nearly parallel to the view, then the nearest axis that is not."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    up = np.asarray(up, np.float64)
    if abs(up @ d) > 0.95 * np.linalg.norm(up):
        up = np.eye(3)[int(np.argmin(np.abs(d)))]
    # rig() measures elevation from the plane normal to its axis: 90 degrees looks down -axis
    view = rig(points, n_views=1, elevations=(90.0,), axis=tuple(d), fov=fov, fill=fill, resolution=resolution)[0]
    return View(view.origin, view.target, tuple(up / np.linalg.norm(up)), view.fov, view.width, view.height,
                view.crop, view.near_clip, view.far_clip)


def camera_rays(view: View, pixels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World ray origins and unit directions (N,3) through pixel positions (x right, y down;
    pixel (i, j) is centred at (i + 0.5, j + 0.5)); ``None``: every pixel's centre, row by row."""
    if pixels is None:
        y, x = np.mgrid[:view.height, :view.width]
        pixels = np.stack([x.ravel(), y.ravel()], axis=1)
    px = np.asarray(pixels, np.float64).reshape(-1, 2)
    film = mi.Point2f(((px[:, 0] + 0.5) / view.width).astype(np.float32),
                      ((px[:, 1] + 0.5) / view.height).astype(np.float32))
    ray, _ = view.sensor().sample_ray(0.0, 0.5, film, mi.Point2f(0.5, 0.5))
    return np.array(ray.o, np.float64).reshape(3, -1).T, np.array(ray.d, np.float64).reshape(3, -1).T


def sensors(views: list[View], spp: int = 1) -> list[mi.Sensor]:
    """Mitsuba sensors for a list of views."""
    return [v.sensor(spp) for v in views]
