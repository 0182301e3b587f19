"""Built-in test objects as plain arrays: spheres, capsules, rounded boxes, a textured cube.

Every function returns a :class:`TexturedMesh` whose geometry is closed, manifold and
oriented outward (positive volume), with float64 vertices and int64 faces.  Only numpy and
trimesh are used, so the module needs no Mitsuba variant; trimesh (0.4 s, networkx and all) is
imported by the two functions that use it, not by every command that imports this module.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .core import unique_rows

#: The display grey (sRGB) of a mesh without colours: renders, bakes and exports agree on it.
GREY = 0.6


@dataclass(repr=False)
class TexturedMesh:
    """A triangle mesh with optional UVs, texture image and vertex colours.

    ===================  ================================================================
    ``vertices``         (V,3) float64 positions.
    ``faces``            (F,3) int64 indices into ``vertices``.
    ``uv``               (T,2) float64 texture coordinates, or ``None``.
    ``texture``          (H,W,3) float32 RGB image in [0,1], or ``None``.
    ``vertex_colors``    (V,3) float32 RGB in [0,1], or ``None``.
    ``uv_faces``         (F,3) int64 indices into ``uv`` (OBJ-style, so UV seams do not
                         split the geometry), or ``None`` when ``uv`` is per vertex (T = V).
    ``roughness``        scalar roughness factor (glTF ``roughnessFactor``), default 0.6.
    ``metallic``         scalar metallic factor (glTF ``metallicFactor``), default 0.
    ``metallic_roughness`` (H,W,3) float32 glTF metallic-roughness image (G = roughness,
                         B = metallic, multiplied by the factors), or ``None``.
    ``normals``          (V,3) float64 shading normals as stored in the file (glTF
                         ``NORMAL``), or ``None``: renders use smooth normals of the mesh.
                         A part of a GLB carries them so that the shading is continuous
                         where it meets the other parts, as in a glTF viewer.
    ===================  ================================================================

    Arrays are copied on construction, so the caller's arrays are never aliased.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    uv_faces: np.ndarray | None = None
    roughness: float = 0.6
    metallic: float = 0.0
    metallic_roughness: np.ndarray | None = None
    normals: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.vertices = np.array(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.array(self.faces, dtype=np.int64).reshape(-1, 3)
        if self.uv is not None:
            self.uv = np.array(self.uv, dtype=np.float64).reshape(-1, 2)
        if self.uv_faces is not None:
            self.uv_faces = np.array(self.uv_faces, dtype=np.int64).reshape(-1, 3)
            if self.uv is None or len(self.uv_faces) != len(self.faces):
                raise ValueError("uv_faces needs uv and one UV triangle per face")
        elif self.uv is not None and len(self.uv) != len(self.vertices):
            raise ValueError(f"per-vertex uv has {len(self.uv)} rows for {len(self.vertices)} vertices; "
                             "pass uv_faces for OBJ-style UV indexing")
        if self.texture is not None:
            self.texture = np.array(self.texture, dtype=np.float32)
            if self.texture.ndim != 3 or self.texture.shape[2] != 3:
                raise ValueError(f"texture must be (H,W,3), got {self.texture.shape}")
        if self.vertex_colors is not None:
            self.vertex_colors = np.array(self.vertex_colors, dtype=np.float32).reshape(len(self.vertices), 3)
        if self.metallic_roughness is not None:
            self.metallic_roughness = np.array(self.metallic_roughness, dtype=np.float32)
            if self.metallic_roughness.ndim != 3 or self.metallic_roughness.shape[2] != 3:
                raise ValueError(f"metallic_roughness must be (H,W,3), got {self.metallic_roughness.shape}")
        if self.normals is not None:
            self.normals = np.array(self.normals, dtype=np.float64).reshape(-1, 3)
            if len(self.normals) != len(self.vertices) or not np.isfinite(self.normals).all():
                raise ValueError(f"normals must be ({len(self.vertices)}, 3) finite values, one per vertex")
        self.roughness, self.metallic = float(self.roughness), float(self.metallic)

    def per_vertex_uv(self, with_index: bool = False) -> tuple[np.ndarray, ...]:
        """``(vertices, faces, uv)`` with one UV per vertex, duplicating vertices on UV seams
        (and, with ``with_index``, the index of the vertex of this mesh each one copies).

        This is the layout :func:`cm_mitsuba.mesh.core.to_mitsuba` expects; the result is no
        longer watertight by index wherever a seam was split.
        """
        if self.uv is None:
            raise ValueError("this mesh has no UVs")
        if self.uv_faces is None:
            out = (self.vertices.copy(), self.faces.copy(), self.uv.copy())
            return out + (np.arange(len(self.vertices)),) if with_index else out
        corners = np.stack([self.faces.ravel(), self.uv_faces.ravel()], axis=1)
        pairs, inverse = unique_rows(corners, return_inverse=True)
        out = (self.vertices[pairs[:, 0]], inverse.reshape(-1, 3).astype(np.int64), self.uv[pairs[:, 1]])
        return out + (pairs[:, 0],) if with_index else out

    def __repr__(self) -> str:
        tex = "x".join(map(str, self.texture.shape[:2])) if self.texture is not None else "none"
        uv = "none" if self.uv is None else ("indexed" if self.uv_faces is not None else "per-vertex")
        return (f"TexturedMesh(vertices={len(self.vertices)}, faces={len(self.faces)}, uv={uv}, "
                f"texture={tex}, vertex_colors={'yes' if self.vertex_colors is not None else 'no'})")


def _outward(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Faces flipped if needed so the signed volume is positive."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return f[:, ::-1].copy() if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0 else f


def sphere(subdivisions: int = 3, radius: float = 1.0, center=(0.0, 0.0, 0.0)) -> TexturedMesh:
    """An icosphere (20 * 4**subdivisions faces)."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=int(subdivisions), radius=float(radius))
    v = np.asarray(m.vertices, np.float64) + np.asarray(center, np.float64)
    return TexturedMesh(v, _outward(v, np.asarray(m.faces, np.int64)))


def capsule(radius: float = 0.5, height: float = 1.0, sections: int = 32) -> TexturedMesh:
    """A capsule along z: a cylinder of ``height`` between hemispheres of ``radius``."""
    import trimesh

    m = trimesh.creation.capsule(height=float(height), radius=float(radius), count=[int(sections), int(sections)])
    m.merge_vertices()
    v = np.asarray(m.vertices, np.float64)
    return TexturedMesh(v, _outward(v, np.asarray(m.faces, np.int64)))


def _cube_grid(resolution: int):
    """The six face grids of a cube, welded through integer lattice keys.

    Returns lattice coordinates (V,3) in [0, n], welded faces (F,3), the per-face-grid
    (unwelded) corner ids (F,3) and each face grid's (i, j) parameters with its cube face id.
    """
    n = int(resolution)
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    lattice, params, tris = [], [], []
    q = np.stack([i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()], 1) * (n + 1) \
        + np.stack([j[:-1, :-1].ravel(), j[1:, :-1].ravel(), j[1:, 1:].ravel(), j[:-1, 1:].ravel()], 1)
    for axis in range(3):
        for side in (0, 1):
            # (u, v) = (axis+1, axis+2) gives u x v = +e_axis; the negative side swaps them.
            u_ax, v_ax = (axis + 1) % 3, (axis + 2) % 3
            if side == 0:
                u_ax, v_ax = v_ax, u_ax
            lat = np.zeros(((n + 1) ** 2, 3), np.int64)
            lat[:, axis] = side * n
            lat[:, u_ax], lat[:, v_ax] = i.ravel(), j.ravel()
            base = len(lattice) * (n + 1) ** 2
            tris.append(np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]) + base)
            lattice.append(lat)
            params.append(np.stack([i.ravel(), j.ravel(), np.full(i.size, 2 * axis + side)], 1))
    lattice, params, corners = np.concatenate(lattice), np.concatenate(params), np.concatenate(tris)
    keys = (lattice[:, 0] * (n + 1) + lattice[:, 1]) * (n + 1) + lattice[:, 2]
    uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return lattice[first], inverse[corners], corners, params


def _round_box(lattice: np.ndarray, n: int, half: np.ndarray, radius: float) -> np.ndarray:
    """Cube-lattice points pushed onto a box with rounded edges and corners."""
    q = (lattice / n * 2.0 - 1.0) * half
    inner = np.clip(q, -(half - radius), half - radius)
    d = q - inner
    return inner + radius * d / np.linalg.norm(d, axis=1, keepdims=True)


def rounded_box(extents=(1.0, 1.0, 1.0), radius: float = 0.15, resolution: int = 24) -> TexturedMesh:
    """A box of ``extents`` centred at the origin, edges rounded with ``radius``.

    ``resolution`` is the number of grid cells along each cube face.
    """
    half = np.asarray(extents, np.float64) / 2.0
    if not 0.0 < radius < half.min():
        raise ValueError(f"radius must lie in (0, {half.min()}) for extents {tuple(extents)}, got {radius}")
    lattice, faces, _, _ = _cube_grid(resolution)
    v = _round_box(lattice, int(resolution), half, float(radius))
    return TexturedMesh(v, _outward(v, faces))


def checker_texture(size: int = 256, squares: int = 8, seed: int = 0) -> np.ndarray:
    """A 3x2 atlas of checkerboards (one tile per cube face), each tile its own hue, with grain.

    Returned as (2*size, 3*size, 3) float32 RGB in [0,1].
    """
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / size
    check = ((np.floor(x * squares) + np.floor(y * squares)) % 2)[..., None]
    rows = []
    for r in range(2):
        tiles = []
        for c in range(3):
            hue = (r * 3 + c) / 6.0
            base = 0.5 + 0.35 * np.cos(2 * np.pi * (hue + np.array([0.0, 1 / 3, 2 / 3])))
            tiles.append(check * base + (1 - check) * (0.25 + 0.5 * base[::-1]))
        rows.append(np.concatenate(tiles, axis=1))
    image = np.concatenate(rows, axis=0) + rng.normal(0.0, 0.02, (2 * size, 3 * size, 1))
    return np.clip(image, 0.0, 1.0).astype(np.float32)


def textured_rounded_cube(resolution: int = 24, radius: float = 0.25, texture_size: int = 128,
                          squares: int = 8, seed: int = 0) -> TexturedMesh:
    """A rounded unit-half-extent cube with a cube-map UV atlas and a checker texture.

    Geometry is welded (watertight); UVs are OBJ-style (``uv_faces``), one tile of the
    3x2 atlas per cube face with a half-pixel-plus gutter so bilinear lookups stay in the tile.
    Use :meth:`TexturedMesh.per_vertex_uv` for a Mitsuba mesh.  The atlas layout is symmetric
    under v -> 1 - v, so either image-row convention maps whole tiles onto whole tiles.
    """
    n = int(resolution)
    lattice, faces, corners, params = _cube_grid(n)
    v = _round_box(lattice, n, np.ones(3), float(radius))
    gutter = 2.0 / texture_size
    tile = params[:, 2]
    local = params[:, :2] / n * (1 - 2 * gutter) + gutter
    uv = np.stack([(tile % 3 + local[:, 0]) / 3.0, (tile // 3 + local[:, 1]) / 2.0], axis=1)
    oriented = _outward(v, faces)
    uv_faces = corners if oriented is faces else corners[:, ::-1].copy()
    return TexturedMesh(v, oriented, uv=uv, texture=checker_texture(texture_size, squares, seed), uv_faces=uv_faces)
