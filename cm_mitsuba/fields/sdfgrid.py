"""Dense signed-distance grids as Dr.Jit tensors over an axis-aligned world box.

Layout (the same as Mitsuba's ``sdfgrid`` shape and ``.vol`` files): the values
tensor has shape ``(Rz, Ry, Rx)``, x varies fastest, and the grid is
*node-centred*: sample ``[k, j, i]`` sits exactly at
``bbox_min + (i, j, k) * voxel_size`` with ``voxel_size = (bbox_max - bbox_min)
/ (resolution - 1)``, so the first and last nodes lie on the box faces.
Values are world-space signed distances, negative inside.

``f(p)`` is the trilinear interpolant of the nodes (differentiable w.r.t. the
values); its gradient is taken by central differences of that interpolant with
a one-voxel step (one-sided at the box faces). The analytic gradient of a
trilinear field jumps between cells, and AD through it disagreed with finite
differences by about 2x (design notes); the one-voxel central difference is
continuous, and our render AD-vs-FD checks agree within 1%.

Optimising a grid on its own::

    grid = SDFGrid.from_mesh(v, f, 64, bbox=(lo, hi))
    opt = dr.opt.Adam(lr=1e-3)
    opt["grid"] = grid.values
    for it in range(steps):
        grid.values = opt["grid"]          # the optimiser's grad-enabled copy
        loss = render_loss(...) + w * grid.eikonal_loss()
        dr.backward(loss)
        opt.step()

Inside a scene rendered by ``cm_sdf_normal`` use ``params = mi.traverse(scene)``,
``opt = dr.opt.Adam(lr, params=params)``, ``params.update(opt)`` each step, and
``scene.integrator().sdf`` for the grid itself.
"""
from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import drjit as dr
import mitsuba as mi

from ..mesh.core import Surface

#: Header of Mitsuba's ``.vol`` grid files: magic, version, encoding (1: float32), size, channels, bbox.
_VOL_HEADER = np.dtype([("magic", "S3"), ("version", "u1"), ("encoding", "<i4"), ("size", "<i4", 3),
                        ("channels", "<i4"), ("bbox", "<f4", 6)])


def _box_array(value, name: str) -> np.ndarray:
    """``value`` as a finite float64 3-vector, or a ValueError naming ``name``."""
    try:
        a = np.array([float(x) for x in value], dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be three numbers (x, y, z), got {value!r}") from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be three finite numbers (x, y, z), got {value!r}")
    return a


def _values_tensor(values) -> mi.TensorXf:
    """A (Rz, Ry, Rx) float tensor from a numpy array or a Mitsuba tensor, validated."""
    if isinstance(values, mi.TensorXf):
        shape = tuple(values.shape)
        tensor = values
    else:
        a = np.asarray(values)
        if not np.issubdtype(a.dtype, np.floating):
            raise TypeError(f"SDF grid values must be floating point, got dtype {a.dtype}; "
                            "pass e.g. values.astype(np.float32)")
        shape = a.shape
        tensor = None
    if len(shape) == 4 and shape[3] == 1:  # Mitsuba's sdfgrid layout (Rz, Ry, Rx, 1)
        shape = shape[:3]
    if len(shape) != 3 or min(shape) < 2:
        raise ValueError(f"SDF grid values must have shape (Rz, Ry, Rx) with every size >= 2, got {shape}")
    if tensor is None:
        a = np.ascontiguousarray(np.asarray(values, dtype=np.float32).reshape(shape))
        if not np.all(np.isfinite(a)):
            raise ValueError("SDF grid values contain NaN or infinity; fill them with distances first")
        return mi.TensorXf(a)
    if dr.any(~dr.isfinite(tensor.array)):
        raise ValueError("SDF grid values contain NaN or infinity; fill them with distances first")
    # A new wrapper of the same variable: later in-place assignments leave the caller's tensor alone.
    return mi.TensorXf(tensor.array, shape)


class SDFGrid:
    """A node-centred signed-distance grid ``values`` (Rz, Ry, Rx) over the box [bbox_min, bbox_max].

    ``values`` is a plain attribute: assign a new tensor of the same or another
    resolution (e.g. after an optimiser step); it is re-validated on assignment
    for shape only, so that optimisation loops need no host synchronisation.
    """

    def __init__(self, values, bbox_min: Sequence[float] = (0.0, 0.0, 0.0),
                 bbox_max: Sequence[float] = (1.0, 1.0, 1.0)):
        lo, hi = _box_array(bbox_min, "bbox_min"), _box_array(bbox_max, "bbox_max")
        if not np.all(lo < hi):
            raise ValueError(f"bbox_min {lo.tolist()} must be < bbox_max {hi.tolist()} on every axis")
        self.bbox_min, self.bbox_max = lo, hi
        self._values = _values_tensor(values)

    # ------------------------------------------------------------------ data

    @property
    def values(self) -> mi.TensorXf:
        """The node values, shape (Rz, Ry, Rx), world distance units."""
        return self._values

    @values.setter
    def values(self, tensor: mi.TensorXf) -> None:
        if not isinstance(tensor, mi.TensorXf):
            raise TypeError(f"SDF grid values must be an mi.TensorXf, got {type(tensor).__name__}")
        shape = tuple(tensor.shape)
        if len(shape) != 3 or min(shape) < 2:
            raise ValueError(f"SDF grid values must have shape (Rz, Ry, Rx) with every size >= 2, got {shape}")
        self._values = tensor

    @property
    def shape(self) -> tuple[int, int, int]:
        """Storage shape (Rz, Ry, Rx)."""
        return tuple(int(s) for s in self._values.shape)

    @property
    def resolution(self) -> tuple[int, int, int]:
        """Node counts along (x, y, z)."""
        return self.shape[::-1]

    @property
    def voxel_size(self) -> np.ndarray:
        """World spacing of the nodes along (x, y, z)."""
        return (self.bbox_max - self.bbox_min) / (np.array(self.resolution, np.float64) - 1)

    def to_numpy(self) -> np.ndarray:
        """A float32 copy of the values, shape (Rz, Ry, Rx)."""
        return np.array(self._values.numpy(), dtype=np.float32).reshape(self.shape)

    def node_positions(self) -> mi.Point3f:
        """World positions of all nodes, in storage order (x fastest)."""
        rx, ry, rz = self.resolution
        idx = dr.arange(mi.UInt32, rx * ry * rz)
        ijk = mi.Vector3f(idx % rx, (idx // rx) % ry, idx // (rx * ry))
        return mi.Point3f(mi.ScalarVector3f(self.bbox_min) + ijk * mi.ScalarVector3f(self.voxel_size))

    def sample_points(self, count: int, seed: int = 0) -> mi.Point3f:
        """``count`` uniformly random points in the box."""
        rng = np.random.default_rng(seed)
        p = self.bbox_min + rng.random((int(count), 3)) * (self.bbox_max - self.bbox_min)
        return mi.Point3f(p.T.astype(np.float32))

    def __repr__(self) -> str:
        rx, ry, rz = self.resolution
        return (f"SDFGrid(resolution=({rx}, {ry}, {rz}), bbox_min={self.bbox_min.tolist()}, "
                f"bbox_max={self.bbox_max.tolist()})")

    # ---------------------------------------------------------- evaluation

    def eval(self, p: mi.Point3f) -> mi.Float:
        """Trilinear f(p); points outside the box read the nearest box point."""
        rx, ry, rz = self.resolution
        scale = mi.ScalarVector3f((np.array(self.resolution) - 1) / (self.bbox_max - self.bbox_min))
        u = dr.clip((mi.Vector3f(p) - mi.ScalarVector3f(self.bbox_min)) * scale,
                    0.0, mi.ScalarVector3f(rx - 1, ry - 1, rz - 1))
        # Lower corner clamped to the last cell so that u == R-1 interpolates inside it.
        i0 = dr.minimum(mi.Vector3u(mi.Vector3i(dr.floor(u))), mi.ScalarVector3u(rx - 2, ry - 2, rz - 2))
        w = u - mi.Vector3f(i0)
        base = (i0.z * ry + i0.y) * rx + i0.x
        data = self._values.array

        def at(dx: int, dy: int, dz: int) -> mi.Float:
            return dr.gather(mi.Float, data, base + (dz * ry + dy) * rx + dx)

        c00 = dr.lerp(at(0, 0, 0), at(1, 0, 0), w.x)
        c10 = dr.lerp(at(0, 1, 0), at(1, 1, 0), w.x)
        c01 = dr.lerp(at(0, 0, 1), at(1, 0, 1), w.x)
        c11 = dr.lerp(at(0, 1, 1), at(1, 1, 1), w.x)
        return dr.lerp(dr.lerp(c00, c10, w.y), dr.lerp(c01, c11, w.y), w.z)

    def gradient(self, p: mi.Point3f) -> mi.Vector3f:
        """Central differences of f with a one-voxel step (one-sided at the box faces)."""
        lo, hi = mi.ScalarPoint3f(self.bbox_min), mi.ScalarPoint3f(self.bbox_max)
        p = dr.clip(mi.Point3f(p), lo, hi)
        h = self.voxel_size
        g = []
        for axis in range(3):
            step = mi.ScalarVector3f([h[axis] if k == axis else 0.0 for k in range(3)])
            a, b = dr.minimum(p + step, hi), dr.maximum(p - step, lo)
            g.append((self.eval(a) - self.eval(b)) / (a[axis] - b[axis]))
        return mi.Vector3f(g)

    def normal(self, p: mi.Point3f) -> mi.Vector3f:
        """Unit outward normal, the normalised gradient."""
        return dr.normalize(self.gradient(p))

    def eikonal_loss(self, points: mi.Point3f | np.ndarray | None = None) -> mi.Float:
        """Mean (|grad f| - 1)^2 at ``points`` (mi.Point3f or (N,3) array), or at every node when None."""
        return eikonal_loss(self, points)

    # -------------------------------------------------------- construction

    def resample(self, resolution: int | Sequence[int]) -> SDFGrid:
        """A grid over the same box at ``resolution`` (x, y, z), by trilinear lookup (coarse-to-fine)."""
        res = _resolution(resolution)
        target = SDFGrid(np.zeros(res[::-1], np.float32), self.bbox_min, self.bbox_max)
        with dr.suspend_grad():
            target.values = mi.TensorXf(self.eval(target.node_positions()), target.shape)
        return target

    @classmethod
    def from_function(cls, fn, resolution: int | Sequence[int], bbox_min: Sequence[float] = (0, 0, 0),
                      bbox_max: Sequence[float] = (1, 1, 1)) -> SDFGrid:
        """Sample ``fn((N,3) float64 array) -> (N,) distances`` at the nodes."""
        grid = cls(np.zeros(_resolution(resolution)[::-1], np.float32), bbox_min, bbox_max)
        p = np.array(grid.node_positions().numpy(), np.float64).T
        return cls(np.asarray(fn(p), np.float64).reshape(grid.shape), bbox_min, bbox_max)

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, faces: np.ndarray, resolution: int | Sequence[int],
                  bbox: tuple[Sequence[float], Sequence[float]] | None = None, margin: float = 0.1,
                  band: float = 4.0, distance: MeshDistance | None = None) -> SDFGrid:
        """Signed distances (negative inside) of a triangle mesh: exact distances, the sign from the
        fast winding number (:class:`MeshDistance`).

        ``bbox`` is ``(bbox_min, bbox_max)``; when None it is the mesh's bounds
        grown on every side by ``margin`` times their largest extent. The mesh
        may extend past an explicit box (a local band around a seam).

        Distances are exact within ``band`` voxels of the surface. Farther nodes
        take a coarse grid's trilinear estimate shrunk toward zero by its worst
        error, so they never overstate the distance (sphere tracing stays safe)
        and keep their sign; this cuts the libigl queries by about 10x. ``distance``: this mesh's
        :class:`MeshDistance` (winding sign), where the caller keeps one for other queries too.
        """
        v = np.array(vertices, dtype=np.float64)
        f = np.array(faces)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or not np.all(np.isfinite(v)):
            raise ValueError(f"vertices must be a finite (V, 3) array, got shape {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"faces must be an integer (F, 3) array, got shape {f.shape} dtype {f.dtype}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"faces index vertices outside [0, {len(v)})")
        if bbox is None:
            if margin < 0:
                raise ValueError(f"margin must be >= 0, got {margin}")
            lo, hi = v.min(axis=0), v.max(axis=0)
            pad = margin * float(np.max(hi - lo))
            lo, hi = lo - pad, hi + pad
        else:
            lo, hi = bbox
        grid = cls(np.zeros(_resolution(resolution)[::-1], np.float32), lo, hi)
        res = grid.resolution
        axes = [grid.bbox_min[a] + grid.voxel_size[a] * np.arange(res[a]) for a in range(3)]
        values = narrow_band_distance(v, f.astype(np.int64), axes, grid.voxel_size, band * float(grid.voxel_size.max()),
                                      distance=distance)
        # (x, y, z) "ij" order -> storage (z, y, x)
        return cls(values.transpose(2, 1, 0).astype(np.float32), grid.bbox_min, grid.bbox_max)

    # ----------------------------------------------------------------- files

    def save(self, path: str | os.PathLike) -> None:
        """Write a ``.vol`` (Mitsuba grid volume, with the box) or ``.npy`` (values only) file."""
        path = os.fspath(path)
        if path.endswith(".npy"):
            np.save(path, self.to_numpy())
        elif path.endswith(".vol"):
            header = np.zeros((), _VOL_HEADER)
            header["magic"], header["version"], header["encoding"] = b"VOL", 3, 1
            header["size"], header["channels"] = self.resolution, 1
            header["bbox"] = np.concatenate([self.bbox_min, self.bbox_max])
            with open(path, "wb") as fh:
                fh.write(header.tobytes())
                fh.write(self.to_numpy().astype("<f4").tobytes())
        else:
            raise ValueError(f"unknown SDF grid file type {path!r}: use a .vol or .npy name")

    @classmethod
    def load(cls, path: str | os.PathLike, bbox_min: Sequence[float] | None = None,
             bbox_max: Sequence[float] | None = None) -> SDFGrid:
        """Read a ``.vol`` or ``.npy`` file; explicit boxes override the file's (``.npy``: unit cube)."""
        path = os.fspath(path)
        lo, hi = np.zeros(3), np.ones(3)
        if path.endswith(".npy"):
            values = np.load(path, allow_pickle=False)
        elif path.endswith(".vol"):
            raw = np.fromfile(path, dtype=np.uint8)
            if raw.size < _VOL_HEADER.itemsize:
                raise ValueError(f"{path!r} is too short to be a .vol file")
            header = raw[:_VOL_HEADER.itemsize].view(_VOL_HEADER)[0]
            if header["magic"] != b"VOL" or header["version"] != 3 or header["encoding"] != 1:
                raise ValueError(f"{path!r} is not a float32 .vol (version 3) file")
            if header["channels"] != 1:
                raise ValueError(f"{path!r} has {header['channels']} channels; an SDF grid needs 1")
            rx, ry, rz = (int(s) for s in header["size"])
            data = raw[_VOL_HEADER.itemsize:].view("<f4")
            if data.size != rx * ry * rz:
                raise ValueError(f"{path!r} holds {data.size} values, its header says {rx}x{ry}x{rz}")
            values = data.reshape(rz, ry, rx)
            lo, hi = header["bbox"][:3].astype(np.float64), header["bbox"][3:].astype(np.float64)
        else:
            raise ValueError(f"unknown SDF grid file type {path!r}: use a .vol or .npy file")
        return cls(values, lo if bbox_min is None else bbox_min, hi if bbox_max is None else bbox_max)


def narrow_band_distance(v: np.ndarray, f: np.ndarray, axes: Sequence[np.ndarray], spacing, band: float,
                         coarse: int = 4, sign: str = "winding", conservative: bool = True,
                         distance: MeshDistance | None = None) -> np.ndarray:
    """Signed distances (negative inside) of a mesh at the lattice ``axes`` (three node-coordinate
    arrays, ``spacing`` apart: a number or one per axis), shape (len x, len y, len z): exact within
    ``band`` of the surface.

    A grid ``coarse`` times sparser is evaluated first and interpolated trilinearly; only the
    nodes whose estimate comes within ``band`` plus the interpolation's worst error (half a coarse
    cell's diagonal, the field being 1-Lipschitz) are evaluated exactly, which cuts the libigl
    queries by about 10x. Beyond, the estimate is kept, shrunk toward zero by that error when
    ``conservative`` (it never overstates the distance: sphere tracing stays safe).
    ``sign``: ``"winding"`` (fast winding number, robust to small defects) or ``"pseudonormal"``;
    ``distance``: the mesh's :class:`MeshDistance` with that sign, if the caller has it (its trees
    cost 0.2-0.4 s at 100k faces).
    """
    from scipy.interpolate import RegularGridInterpolator

    res = [len(a) for a in axes]
    picks = [np.unique(np.r_[np.arange(0, n, coarse), n - 1]) for n in res]
    coarse_axes = [np.asarray(axes[a])[picks[a]] for a in range(3)]
    cpts = np.stack(np.meshgrid(*coarse_axes, indexing="ij"), -1).reshape(-1, 3)
    if distance is None:
        distance = MeshDistance(v, f, sign)
    elif distance.sign != sign:
        raise ValueError(f"narrow_band_distance: distance has sign {distance.sign!r}, asked for {sign!r}")
    cvals = distance(cpts).reshape([len(p) for p in picks])
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    estimate = RegularGridInterpolator(coarse_axes, cvals)(pts)
    err = 0.5 * coarse * float(np.linalg.norm(np.broadcast_to(np.asarray(spacing, np.float64), (3,))))
    near = np.abs(estimate) < band + err
    values = estimate - np.sign(estimate) * err if conservative else estimate
    values[near] = distance(pts[near])
    return values.reshape(res)


class MeshDistance(Surface):
    """Signed distance (negative inside) from points to one triangle mesh, for many queries.

    libigl's AABB tree is built once (a :class:`~cm_mitsuba.mesh.core.Surface`), and so is what
    the sign needs: for ``sign="winding"`` the fast winding number's BVH (robust to small
    defects), for ``sign="pseudonormal"`` the angle-weighted pseudonormals of faces, edges and
    vertices (exact for a closed, clean mesh). libigl's own ``signed_distance`` rebuilds both per call: 0.3 s at
    100k faces, and ~30 ms on the few thousand faces round a band, where the binding asks for
    eight points at a time, hundreds of times. With the winding sign its distances are not the
    point-mesh distance either (~0.1 % off on a closed 100k-face mesh, the signs the same; ~0
    instead of 1 at the centre of an open hemisphere, libigl 2.6.3); with the pseudonormal
    sign it returns what :meth:`signed` does, to the last bit (a test).
    """

    #: a barycentric coordinate at most this is on the face's edge (libigl's pseudonormal_test)
    ON_EDGE = 1e-12

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, sign: str = "winding"):
        import igl

        if sign not in ("winding", "pseudonormal"):
            raise ValueError(f"sign must be 'winding' or 'pseudonormal', got {sign!r}")
        super().__init__(vertices, faces)
        self.sign = sign
        if sign == "winding":
            self._winding = igl.FastWindingNumberBVH()
            self._winding.init(self.vertices, self.faces)
        else:
            v, f = self.vertices, self.faces
            self._face_normals = igl.per_face_normals(v, f, np.zeros(3))
            self._vertex_normals = igl.per_vertex_normals(v, f, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_ANGLE)
            self._edge_normals, _, self._edge_of_corner = igl.per_edge_normals(
                v, f, igl.PER_EDGE_NORMALS_WEIGHTING_TYPE_UNIFORM)

    def __repr__(self) -> str:
        return f"MeshDistance(faces={len(self.faces)}, sign={self.sign!r})"

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return self.signed(points)[0]

    def signed(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(N,) signed distances, (N, 3) closest points and, with the pseudonormal sign, the (N, 3)
        pseudonormal at each closest point (the face's, an edge's or a vertex's, as the closest
        point lies inside a face, on an edge or at a corner); None with the winding sign."""
        p = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        if len(p) == 0:
            return np.zeros(0), np.zeros((0, 3)), None if self.sign == "winding" else np.zeros((0, 3))
        squared, face, closest = self.closest(p)
        distance = np.sqrt(np.maximum(squared, 0.0))
        if self.sign == "winding":
            # |w|, as libigl's own: inside an inside-out mesh is negative too
            return np.where(np.abs(self._winding.winding_number(p)) < 0.5, distance, -distance), closest, None
        normal = self._pseudonormals(face, closest)
        outside = np.einsum("ij,ij->i", p - closest, normal) >= 0
        return np.where(outside, distance, -distance), closest, normal

    def _pseudonormals(self, face: np.ndarray, closest: np.ndarray) -> np.ndarray:
        import igl

        corners = self.faces[face]
        v = self.vertices
        bary = igl.barycentric_coordinates(closest, v[corners[:, 0]], v[corners[:, 1]], v[corners[:, 2]])
        zero = bary <= self.ON_EDGE
        count = zero.sum(axis=1)
        normal = self._face_normals[face]
        on_edge = count == 1    # the edge opposite the zero coordinate's corner
        edge = self._edge_of_corner[len(self.faces) * np.argmax(zero[on_edge], axis=1) + face[on_edge]]
        normal[on_edge] = self._edge_normals[edge]
        at_corner = count >= 2  # the corner whose coordinate is not zero
        normal[at_corner] = self._vertex_normals[corners[at_corner, np.argmax(~zero[at_corner], axis=1)]]
        return normal


def signed_distance(v: np.ndarray, f: np.ndarray, points: np.ndarray, sign: str = "winding") -> np.ndarray:
    """(N,) signed distance (negative inside) from ``points`` to a triangle mesh: one
    :class:`MeshDistance` query (sign from the fast winding number, ``"winding"``, or the
    pseudonormal, ``"pseudonormal"``)."""
    return MeshDistance(v, f, sign)(points)


def _resolution(resolution: int | Sequence[int]) -> tuple[int, int, int]:
    """(rx, ry, rz) node counts from an int or a 3-sequence, each >= 2."""
    res = (resolution,) * 3 if np.isscalar(resolution) else tuple(resolution)
    if len(res) != 3 or any(int(r) != r or r < 2 for r in res):
        raise ValueError(f"resolution must be an int or three ints (x, y, z), each >= 2, got {resolution!r}")
    return tuple(int(r) for r in res)


def eikonal_loss(grid: SDFGrid, points: mi.Point3f | np.ndarray | None = None) -> mi.Float:
    """Mean (|grad f| - 1)^2 of ``grid`` at ``points``, or at every node when None (differentiable)."""
    if points is None:
        points = grid.node_positions()
    elif not isinstance(points, mi.Point3f):
        a = np.asarray(points, dtype=np.float32)
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"points must be an (N, 3) array or mi.Point3f, got shape {a.shape}")
        points = mi.Point3f(np.ascontiguousarray(a.T))
    return dr.mean(dr.square(dr.norm(grid.gradient(points)) - 1.0))
