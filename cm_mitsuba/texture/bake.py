"""Baking: a colour field on the new region's faces into a UV atlas of their own (xatlas charts).

A colour field is any callable ``field(points (N,3) float64) -> (N,C)`` with C = 3
(sRGB base colour) or 5 (+ roughness, metallic), e.g.
``lambda p: transfer_colors(p, mesh, pbr=True)`` or a harmonisation result's
``evaluate``. :func:`bake_new_region` charts the faces, evaluates the field at the
3D point of every texel the charts cover (and of the texels at their edges) and
fills the gutter between charts, giving a :class:`BakedAtlas`; writing it into a GLB
is :mod:`cm_mitsuba.texture.export`'s.
"""
from __future__ import annotations

import io
import subprocess
import sys
from dataclasses import dataclass

import numpy as np

from .regions import TextureDataError, _mesh_arrays, bilinear_texels

__all__ = ["AtlasTooSmallError", "BakedAtlas", "bake_new_region"]


@dataclass(frozen=True, repr=False)
class BakedAtlas:
    """A colour field baked into a UV atlas of the faces it was given.

    ============  ==============================================================
    uv            (F,3,2) float64 UV of every face corner (v up, like TexturedMesh)
    image         (H,W,C) float32 texels; C as the field returned
    chart_mask    (H,W) bool: texel centre inside a chart triangle
    filled        (H,W) bool: written texels (charts, their edge texels, gutter)
    charts        number of xatlas charts
    ============  ==============================================================
    """
    uv: np.ndarray
    image: np.ndarray
    chart_mask: np.ndarray
    filled: np.ndarray
    charts: int

    def __repr__(self) -> str:
        h, w, c = self.image.shape
        return (f"BakedAtlas(faces={len(self.uv)}, image={w}x{h}x{c}, charts={self.charts}, "
                f"chart_texels={int(self.chart_mask.sum())}, filled={int(self.filled.sum())})")


class AtlasTooSmallError(TextureDataError):
    """The new region's charts do not fit the requested atlas size."""


#: One xatlas run, in a child process that leaves without destroying the atlas. Destroying an
#: atlas joins xatlas' worker threads, and its task scheduler wakes them without holding their
#: lock: a worker that was about to wait misses the wake-up and the join never returns (xatlas
#: 0.0.11; the test suite once hung there, in ``xatlas::Destroy``, on a loaded 2-core machine).
#: The child imports numpy and xatlas only (~0.25 s); arrays go both ways as ``.npz``.
_XATLAS_CHILD = """
import io, os, sys
import numpy as np
import xatlas
args = np.load(io.BytesIO(sys.stdin.buffer.read()))
atlas = xatlas.Atlas()
atlas.add_mesh(args["v"], args["f"])
pack = xatlas.PackOptions()
pack.resolution, pack.padding, pack.bilinear = int(args["resolution"]), int(args["padding"]), True
atlas.generate(pack_options=pack)
out = {"size": np.array([atlas.width, atlas.height, atlas.atlas_count, atlas.chart_count], np.int64)}
if atlas.atlas_count >= 1:
    out["vmapping"], out["indices"], out["uvs"] = atlas[0]
buffer = io.BytesIO()
np.savez(buffer, **out)
sys.stdout.buffer.write(buffer.getvalue())
sys.stdout.flush()
os._exit(0)
"""


def _xatlas_run(v: np.ndarray, f: np.ndarray, resolution: int, padding: int) -> dict:
    """``size`` (width, height, atlas count, chart count) and, with an atlas, its first one's
    ``vmapping`` / ``indices`` / ``uvs``, from one xatlas run in a child process (see above).
    Its time limit is generous (xatlas charts ~3k faces a second on one of these cores)."""
    buffer = io.BytesIO()
    np.savez(buffer, v=np.ascontiguousarray(v, np.float32), f=np.ascontiguousarray(f, np.uint32),
             resolution=np.int64(resolution), padding=np.int64(padding))
    limit = 60.0 + 3e-3 * len(f)
    try:
        run = subprocess.run([sys.executable, "-c", _XATLAS_CHILD], input=buffer.getvalue(), capture_output=True,
                             timeout=limit)
    except subprocess.TimeoutExpired:
        raise TextureDataError(f"xatlas did not chart {len(f)} faces within {limit:.0f} s; bake fewer faces "
                               "(a smaller new region) or report this with the mesh") from None
    if run.returncode != 0:
        last = (run.stderr.decode(errors="replace").strip().splitlines() or ["no message"])[-1]
        raise TextureDataError(f"xatlas failed charting {len(f)} faces (exit {run.returncode}): {last}")
    with np.load(io.BytesIO(run.stdout)) as data:
        return {key: data[key] for key in data.files}


def _xatlas_charts(v: np.ndarray, f: np.ndarray, size: int, padding: int) -> tuple[np.ndarray, int]:
    """Per-corner texel coordinates (F,3,2) (x right, y = image row) of an xatlas atlas within size²."""
    # xatlas treats the resolution as a target and overshoots it (by 30-40% on the suite's parts,
    # measured), and each try repeats the chart computation (~2 s for 13k faces). So the charts
    # are packed with 1.5x the gutter and the atlas is scaled down to fit when it overshoots by
    # at most that much: the gutters stay at least ``padding`` texels wide.
    wide = int(np.ceil(1.5 * padding))
    request = int(size)
    for _ in range(4):
        atlas = _xatlas_run(v, f, request, wide)
        width, height, atlas_count, chart_count = (int(x) for x in atlas["size"])
        extent = max(width, height)
        if extent == 0:
            raise TextureDataError("xatlas made no charts: every face to bake has zero area")
        if atlas_count == 1 and extent * padding <= size * wide:
            break
        request = max(8, int(request * size / extent) - 1)
    else:
        raise AtlasTooSmallError(f"xatlas could not fit the charts into {size}² texels with padding {padding}; "
                                 "raise texture_size or lower padding")
    vmapping, indices, uvs = atlas["vmapping"], atlas["indices"], atlas["uvs"]
    indices = np.asarray(indices, np.int64).reshape(-1, 3)
    if not np.array_equal(np.asarray(vmapping, np.int64)[indices], f):
        raise TextureDataError("xatlas reordered or dropped faces; remove degenerate faces first")
    # The binding normalises by the atlas' own size, which may differ from the one requested.
    texel = np.asarray(uvs, np.float64) * np.array([width, height], np.float64)
    if extent > size:   # scaled about the texel centres: the half-texel margin at the border stays
        texel = 0.5 + (texel - 0.5) * ((size - 1) / (extent - 1))
    return texel[indices], chart_count


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _rasterise(tri: np.ndarray, size: int, margin: float = 0.75, chunk: int = 1 << 21):
    """Texels covered by 2D triangles ``tri`` (F,3,2): ``(texel ids, face, barycentrics, inside)``.

    Besides texels whose centre is inside a triangle, texels within ``margin`` of one take the
    nearest point of the triangle (clipped barycentrics), so bilinear lookups at chart edges
    read field values, not background. A texel claimed by several faces keeps the closest one.
    """
    lo = np.clip(np.ceil(tri.min(1) - margin - 0.5), 0, size - 1).astype(np.int64)
    hi = np.clip(np.floor(tri.max(1) + margin - 0.5), 0, size - 1).astype(np.int64)
    n = np.maximum(hi - lo + 1, 0)
    area = _cross2(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    counts = np.where(np.abs(area) > 1e-12, n[:, 0] * n[:, 1], 0)
    ends = np.cumsum(counts)
    out = []
    start = 0
    while start < len(tri):
        # Chunks bound the candidate arrays' memory.
        stop = max(int(np.searchsorted(ends, (ends[start - 1] if start else 0) + chunk, side="right")), start + 1)
        faces = np.arange(start, min(stop, len(tri)))
        c = counts[faces]
        face = np.repeat(faces, c)
        local = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
        x = lo[face, 0] + local % n[face, 0]
        y = lo[face, 1] + local // n[face, 0]
        p = np.stack([x + 0.5, y + 0.5], axis=1)
        a, b, cc = tri[face, 0], tri[face, 1], tri[face, 2]
        lb = _cross2(p - a, cc - a) / area[face]
        lc = _cross2(b - a, p - a) / area[face]
        bary = np.stack([1.0 - lb - lc, lb, lc], axis=1)
        inside = bary.min(1) >= -1e-9
        bary = np.clip(bary, 0.0, None)
        bary /= bary.sum(1, keepdims=True)
        dist = np.linalg.norm((bary[:, :, None] * tri[face]).sum(1) - p, axis=1)
        keep = inside | (dist <= margin)
        out.append((y[keep] * size + x[keep], face[keep], bary[keep], np.where(inside[keep], 0.0, dist[keep])))
        start = min(stop, len(tri))
    tid, face, bary, dist = (np.concatenate(parts) for parts in zip(*out))
    order = np.lexsort((dist, tid))
    first = order[np.r_[True, tid[order][1:] != tid[order][:-1]]]
    return tid[first], face[first], bary[first], dist[first] == 0.0


def _dilate(image: np.ndarray, filled: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Grow filled texels ``steps`` rings outward (mean of filled 8-neighbours) into the gutter."""
    image, filled = image.copy(), filled.copy()
    h, w = filled.shape
    for _ in range(int(steps)):
        pad_img = np.pad(image * filled[..., None], ((1, 1), (1, 1), (0, 0)))
        pad_mask = np.pad(filled.astype(np.float32), 1)
        acc = np.zeros_like(image)
        cnt = np.zeros((h, w), np.float32)
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                if dy == dx == 1:
                    continue
                acc += pad_img[dy:dy + h, dx:dx + w]
                cnt += pad_mask[dy:dy + h, dx:dx + w]
        grow = ~filled & (cnt > 0)
        if not grow.any():
            break
        image[grow] = acc[grow] / cnt[grow, None]
        filled |= grow
    return image, filled


def _field_values(field, points: np.ndarray) -> np.ndarray:
    if not callable(field):
        raise TypeError(f"field must be a callable points (N,3) -> (N,C), got {type(field).__name__}")
    values = np.asarray(field(points.copy()), np.float32)
    if values.ndim != 2 or len(values) != len(points) or not 1 <= values.shape[1] <= 5:
        raise TextureDataError(f"field returned shape {values.shape} for {len(points)} points; "
                               "it must return (N, C) with C = 3 (RGB) or 5 (RGB + roughness + metallic)")
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        raise TextureDataError(f"field returned NaN/inf for {int(bad.sum())} of {len(points)} points "
                               f"(first at {points[np.flatnonzero(bad)[0]].tolist()}); fix the colour field")
    return values


def _fill_footprints(image: np.ndarray, filled: np.ndarray, tri: np.ndarray, corners: np.ndarray, field
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The field written into every empty texel a face's corner or centroid reads bilinearly.

    The rasteriser's nearest points (clipped barycentrics) are poor on needle triangles, whose
    far corners then lay on empty texels, beyond the gutter when the needle is a chart of its
    own: such faces read background (0: black, roughness 0). Each such texel takes the field at
    the 3D point of a corner or centroid that reads it.
    """
    size = filled.shape[0]
    points = np.concatenate([tri.reshape(-1, 2), tri.mean(axis=1)])
    where = np.concatenate([corners.reshape(-1, 3), corners.mean(axis=1)])
    xs, ys, _, _ = bilinear_texels(points[:, 0], points[:, 1], size, size)
    texel = np.concatenate([row * size + col for row in ys for col in xs])
    source = np.tile(np.arange(len(points)), 4)
    empty = ~filled.reshape(-1)[texel]
    if not empty.any():
        return image, filled
    texel, first = np.unique(texel[empty], return_index=True)
    image, filled = image.copy(), filled.copy()
    image.reshape(size * size, -1)[texel] = _field_values(field, where[source[empty][first]])
    filled.reshape(-1)[texel] = True
    return image, filled


def _slivers_on_their_neighbours(tri: np.ndarray, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Texel corners (F,3,2) where faces xatlas left without a chart take a point of their nearest
    charted face.

    xatlas gives (near-)zero-area faces all three corners at the atlas' first texel, which no
    chart covers: they sampled black base colour, and the empty texel made a constant roughness
    read as a texture (factor 1.0 with a map, against the issue's rule). A sliver's corners move
    to the texel centroid of the charted face whose centroid is nearest in 3D: it samples a
    written texel of the colour next to it.
    """
    area = np.abs(_cross2(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    sliver = area < 1e-6          # texels²
    if not sliver.any() or sliver.all():
        return tri
    from scipy.spatial import cKDTree

    centroid = v[f].mean(axis=1)
    charted = np.flatnonzero(~sliver)
    nearest = charted[cKDTree(centroid[charted]).query(centroid[sliver])[1]]
    out = tri.copy()
    out[sliver] = tri[nearest].mean(axis=1, keepdims=True)
    return out


def bake_new_region(vertices, faces_new, field, texture_size: int = 1024, padding: int = 4,
                    max_size: int | None = None) -> BakedAtlas:
    """UV charts for the faces ``faces_new`` (xatlas) and ``field`` baked into a texture_size² atlas.

    ============  ================================================================
    vertices      (V,3) positions (e.g. the fused mesh's)
    faces_new     (F,3) indices into ``vertices``: the faces to texture (M_t^new)
    field         callable (N,3) float64 -> (N,C), C = 3 or 5, finite values
    texture_size  side of the square atlas in texels
    padding       gutter texels between charts; also the rings the bake is dilated by
    max_size      if the charts do not fit, the atlas doubles up to this side before
                  :class:`AtlasTooSmallError` (default: ``texture_size``, no growth)
    ============  ================================================================

    Every texel whose centre lies in a chart triangle holds ``field`` at that texel's 3D
    point; texels within 0.75 texel of a triangle hold it at the nearest triangle point;
    the gutter is filled ``padding`` rings deep. Texels farther out stay 0.
    """
    v, f = _mesh_arrays(vertices, faces_new, "bake")
    if len(f) == 0:
        raise TextureDataError("bake_new_region needs at least one face")
    if not (isinstance(texture_size, (int, np.integer)) and 8 <= texture_size <= 16384):
        raise TextureDataError(f"texture_size must be an integer in [8, 16384], got {texture_size!r}")
    if not (isinstance(padding, (int, np.integer)) and 0 <= padding < texture_size // 4):
        raise TextureDataError(f"padding must be an integer in [0, {texture_size // 4}), got {padding!r}")
    used, compact = np.unique(f, return_inverse=True)
    sub_v, sub_f = v[used], compact.reshape(-1, 3)
    while True:  # a dense region can need more texels than asked for: grow the atlas rather than fail
        try:
            tri, charts = _xatlas_charts(sub_v, sub_f, texture_size, padding)
            break
        except AtlasTooSmallError:
            if 2 * texture_size > (max_size or texture_size):
                raise
            texture_size *= 2

    tri = _slivers_on_their_neighbours(tri, sub_v, sub_f)

    # ---------------- rasterise the charts and evaluate the field ----------------
    tid, face, bary, inside = _rasterise(tri, texture_size)
    points = (bary[:, :, None] * sub_v[sub_f[face]]).sum(1)
    values = _field_values(field, points)
    image = np.zeros((texture_size * texture_size, values.shape[1]), np.float32)
    image[tid] = values
    filled = np.zeros(texture_size * texture_size, bool)
    filled[tid] = True
    chart_mask = np.zeros_like(filled)
    chart_mask[tid[inside]] = True
    shape = (texture_size, texture_size)
    image, filled = _dilate(image.reshape(*shape, -1), filled.reshape(shape), padding)
    image, filled = _fill_footprints(image, filled, tri, sub_v[sub_f], field)

    uv = np.stack([tri[..., 0] / texture_size, 1.0 - tri[..., 1] / texture_size], axis=-1)
    return BakedAtlas(uv, image, chart_mask.reshape(shape), filled, int(charts))
