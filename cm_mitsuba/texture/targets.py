"""Image-space targets for the texture seam: Γ-blended albedo passes, as the geometry stage's normals.

The geometry stage supervises the SDF with Poisson-blended normal maps rendered from views
around the seam. This is the same for the colour field: from close-up views of the fused mesh,
each pixel's first hit is either on M_o's surface (preserved faces, and new faces that still lie
on M_o: their colours are fixed, M_o's texture) or on new surface off M_o (Ω: where the colour
field is free). Γ (:func:`cm_mitsuba.geometry.poisson.poisson_blend`) clones the generated colours (M_e's,
the source) into M_o's (the target) over Ω, per view and per PBR channel, so that the target
pass meets M_o's colours at the seam and keeps M_e's gradients (its detail) inside. Pixels on
either side of an occluding contour show different surfaces (the part's silhouette over the
surface behind it) and are not neighbours (``links``), so a silhouette is a Neumann boundary:
the part's rim is not pulled towards the colour of what lies behind it.

The albedo pass of a mesh at a pixel is the colour at the pixel's first hit, so the colour
field's albedo render is the field evaluated at those hit points: the harmonisation fits
``C_init(p) + freedom(p) R(p)`` there to the target (:class:`ImageTargets`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..render.cameras import View, camera_rays
from ..geometry.poisson import poisson_blend
from ..render.passes import ray_cast

#: neighbouring pixels show the same surface where their hits lie less than this many pixel
#: footprints apart (a plane seen at 7 degrees from grazing still links; an occluding contour's
#: jump to the surface behind it is many footprints)
SAME_SURFACE = 8.0


@dataclass(frozen=True)
class ImageTargets:
    """Γ-blended colours at the pixels that see new surface off M_o, from all views."""

    points: np.ndarray      # (P, 3) the pixels' first hits on the fused mesh
    colors: np.ndarray      # (P, C) the target passes there (sRGB base colour first, then PBR channels)
    views: tuple            # the views they were rendered from
    pixels: tuple           # per view, how many of the P pixels it gave
    freedom: np.ndarray     # (P,) ``freedom`` at the hits, and the colours that were looked up
    kept: np.ndarray        # (P, C) there for the blend (so the caller need not look them up again)
    generated: np.ndarray   # (P, C)

    def __repr__(self) -> str:
        return f"ImageTargets(pixels={len(self.points)}, channels={self.colors.shape[1]}, views={len(self.views)})"


def surface_links(points: np.ndarray, depth: np.ndarray, hit: np.ndarray, pixel: float,
                  footprints: float = SAME_SURFACE) -> tuple[np.ndarray, np.ndarray]:
    """(right, down) links of :func:`poisson_blend`: 4-neighbours that both hit and lie on the
    same surface: their hits ``points`` (H, W, 3) less than ``footprints`` pixel footprints apart
    (``pixel``: the angle one pixel subtends, so a footprint is ``pixel x depth``)."""
    def same(a, b):
        both = hit[a] & hit[b]
        gap = np.linalg.norm(points[a] - points[b], axis=-1)
        return both & (gap < footprints * pixel * np.minimum(depth[a], depth[b]))
    return (same((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
            same((slice(None, -1), slice(None)), (slice(1, None), slice(None))))


def albedo_targets(vertices: np.ndarray, faces: np.ndarray, new_faces: np.ndarray, views: list[View],
                   freedom: Callable[[np.ndarray], np.ndarray], kept: Callable[[np.ndarray], np.ndarray],
                   generated: Callable[[np.ndarray], np.ndarray]) -> ImageTargets:
    """Γ-blended PBR passes of the fused mesh (``vertices``, ``faces``; ``new_faces``: (F,) bool of
    M_t^new) from ``views``. ``freedom(points)`` is 0 on M_o's surface and > 0 off it,
    ``kept(points)`` M_o's colours (the target), ``generated(points)`` the new colours (the source),
    both (P, C) in [0, 1]."""
    rays = [camera_rays(v) for v in views]
    origins, directions = (np.vstack([r[k] for r in rays]) for k in (0, 1))
    points, hit, face = ray_cast(vertices, faces, origins, directions, return_faces=True)
    depth = np.linalg.norm(points - origins, axis=1)
    out: dict[str, list] = {"points": [], "colors": [], "freedom": [], "kept": [], "generated": []}
    counts = []
    start = 0
    for view in views:
        shape = (view.height, view.width)
        sl = slice(start, start + view.height * view.width)
        start = sl.stop
        h, p, d = hit[sl], points[sl], depth[sl]
        free = np.zeros(len(h))
        is_new = h & new_faces[np.maximum(face[sl], 0)]
        free[is_new] = freedom(p[is_new])
        omega = free > 0
        if not omega.any() or omega.all():      # nothing free, or no M_o to meet
            counts.append(0)
            continue
        seen = np.flatnonzero(h)
        gen, own = generated(p[seen]), kept(p[seen])
        channels = gen.shape[1]
        source, target = np.zeros((len(h), channels)), np.zeros((len(h), channels))
        source[seen], target[seen] = gen, own
        pixel = 2 * np.tan(np.radians(view.fov) / 2) / min(shape)
        links = surface_links(p.reshape(*shape, 3), d.reshape(shape), h.reshape(shape), pixel)
        blended = poisson_blend(target.reshape(*shape, channels), source.reshape(*shape, channels),
                                omega.reshape(shape), links=links)
        for key, value in (("points", p), ("colors", np.clip(blended.reshape(-1, channels), 0.0, 1.0)),
                           ("freedom", free), ("kept", target), ("generated", source)):
            out[key].append(value[omega])
        counts.append(int(omega.sum()))
    if not counts or not sum(counts):
        empty = np.zeros((0, 0))
        return ImageTargets(np.zeros((0, 3)), empty, tuple(views), tuple(counts), np.zeros(0), empty, empty)
    joined = {k: np.concatenate(v) for k, v in out.items()}
    return ImageTargets(views=tuple(views), pixels=tuple(counts), **joined)
