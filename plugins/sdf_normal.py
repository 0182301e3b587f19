"""Normals, coverage and depth of a dense SDF grid by differentiable sphere tracing."""
from __future__ import annotations

import os

import numpy as np
import drjit as dr
import mitsuba as mi

from cm_mitsuba.fields.sdfgrid import SDFGrid
from cm_mitsuba.plugins.mesh_aov import split_aovs

#: Film channels this integrator adds after R, G, B (and A if the film has alpha).
# named as the mesh pass names its normal, so that split_aovs groups the three channels
AOV_NAMES = ("normal.X", "normal.Y", "normal.Z", "coverage", "depth")


class SDFNormalIntegrator(mi.ad.integrators.common.ADIntegrator):
    r"""
    .. _integrator-cm_sdf_normal:

    SDF normal integrator (:monosp:`cm_sdf_normal`)
    -----------------------------------------------

    .. pluginparameters::

     * - grid
       - |tensor| or VolumeGrid
       - Node values, shape (Rz, Ry, Rx) (or Mitsuba's (Rz, Ry, Rx, 1)), world
         signed distances, negative inside; dict form only (wrap numpy arrays
         in ``mi.TensorXf``: Properties cannot hold them). See
         :mod:`cm_mitsuba.fields.sdfgrid` for the layout; :func:`integrator_dict`.
       - |exposed|, |differentiable|
     * - filename
       - |string|
       - A ``.vol`` grid (its header box is used unless ``bbox_min``/``bbox_max``
         are given) or a ``.npy`` array (unit cube unless given). Used when
         ``grid`` is absent, e.g. from XML.
     * - bbox_min, bbox_max
       - |point|
       - World box of the grid; the first and last nodes lie on its faces.
         (Default: the file's box, else [0, 1]^3)
     * - max_steps
       - |int|
       - Sphere-tracing iterations per ray. (Default: 256)
     * - eps
       - |float|
       - Hit threshold on f, world units. (Default: 1e-3 x the smallest voxel size)
     * - normals
       - |string|
       - ``central``: normalised central differences (one-voxel step) of the
         trilinear field. (Default: ``central``)

    The SDF is this integrator's own geometry: scene shapes are ignored and a
    scene holding only a sensor suffices. Rays are clipped to the grid box and
    sphere traced there with the detached field; the hit distance is then
    attached by implicit differentiation, ``t = t0 - f(p)/(grad f . d)`` with a
    detached denominator (moving the level set by ``df`` moves the hit by
    ``-df / (grad f . d)``), and the normal is the attached gradient at the
    attached hit point. Silhouettes get no gradient (no reparameterisation).

    AOVs, in this order after the colour channels: world-space unit normal
    ``normal.X, normal.Y, normal.Z``, ``coverage`` (1 on hits) and ``depth`` (ray distance);
    all are 0 where the ray misses. ``L`` is the normal remapped to colour,
    ``0.5 n + 0.5``, on hits and 0 elsewhere. :func:`sdf_channels` splits an image.

    .. tabs::

        .. code-tab:: python

            integrator_dict(SDFGrid.from_mesh(v, f, 64), max_steps=128)

        .. code-tab:: xml

            <integrator type="cm_sdf_normal">
                <string name="filename" value="grid.vol"/>
            </integrator>
    """

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        self.max_steps = int(props.get("max_steps", 256))
        if self.max_steps < 1:
            raise ValueError(f"cm_sdf_normal: max_steps must be >= 1, got {self.max_steps}")
        self.normals = str(props.get("normals", "central"))
        if self.normals != "central":
            raise ValueError(f"cm_sdf_normal: normals must be 'central', got {self.normals!r}")
        self._eps = props.get("eps", None)
        if self._eps is not None and not float(self._eps) > 0:
            raise ValueError(f"cm_sdf_normal: eps must be > 0, got {self._eps}")
        self.sdf = _grid_from_props(props)

    @property
    def eps(self) -> float:
        return float(self._eps) if self._eps is not None else 1e-3 * float(self.sdf.voxel_size.min())

    def aov_names(self) -> list[str]:
        return list(AOV_NAMES)

    def traverse(self, cb: mi.TraversalCallback) -> None:
        cb.put("grid", self.sdf.values, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys: list[str] = []) -> None:
        # SceneParameters assigns into the tensor in place; re-check its shape (the resolution may change).
        self.sdf.values = self.sdf.values

    def to_string(self) -> str:
        return f"SDFNormalIntegrator[sdf={self.sdf!r}, max_steps={self.max_steps}, eps={self.eps:g}]"

    def sample(self,
               mode: dr.ADMode,
               scene: mi.Scene,
               sampler: mi.Sampler,
               ray: mi.Ray3f,
               depth: mi.UInt32 = None,
               δL: mi.Spectrum | None = None,
               δaovs: mi.Spectrum | None = None,
               state_in=None,
               active: mi.Bool = True,
               **kwargs) -> tuple[mi.Spectrum, mi.Bool, list[mi.Float], None]:
        sdf, eps = self.sdf, self.eps
        ray = mi.Ray3f(ray)

        # --------------------- Sphere tracing (detached) ---------------------
        with dr.suspend_grad():
            box = mi.BoundingBox3f(mi.Point3f(sdf.bbox_min), mi.Point3f(sdf.bbox_max))
            in_box, t_near, t_far = box.ray_intersect(ray)
            t = dr.maximum(t_near, 0.0)
            alive = mi.Bool(active) & in_box & (t_far >= t)

            def cond(t, alive, hit, step):
                return alive

            def body(t, alive, hit, step):
                f = sdf.eval(ray(t))
                now = alive & (f < eps)
                hit |= now
                alive &= ~now
                t = dr.select(alive, t + f, t)
                step += 1
                alive &= (t <= t_far) & (step < self.max_steps)
                return t, alive, hit, step

            t, _, hit, _ = dr.while_loop((t, alive, mi.Bool(False), mi.UInt32(0)), cond, body,
                                         labels=("t", "alive", "hit", "step"), label="cm_sdf_normal")

            # df/dt of the interpolated field itself along the ray (a tiny central difference):
            # the smoothed one-voxel gradient misses it by O(h) inside a cell (1% worse AD vs FD).
            # Rays meet the surface from outside (slope < 0); the clamp bounds grazing-hit gradients.
            delta = 1e-2 * float(sdf.voxel_size.min())
            slope = (sdf.eval(ray(t + delta)) - sdf.eval(ray(t - delta))) / (2 * delta)
            slope = dr.minimum(slope, -1e-3)
            # Two chord (fixed-slope Newton) steps put the hit on f = 0 rather than
            # anywhere below eps, so it moves smoothly with the grid values.
            for _ in range(2):
                t = dr.select(hit, t - sdf.eval(ray(t)) / slope, t)

        # ------------- Attach the hit to the grid (implicit function) ---------
        t = dr.replace_grad(t, t - sdf.eval(dr.detach(ray(t))) / slope)
        n = sdf.normal(ray(t))

        # --------------------------- Outputs ---------------------------------
        n = dr.select(hit, n, 0.0)
        coverage = dr.select(hit, mi.Float(1.0), 0.0)
        depth_t = dr.select(hit, t, 0.0)
        L = dr.select(hit, mi.Spectrum(0.5 * n + 0.5), 0.0)
        return L, hit, [n.x, n.y, n.z, coverage, depth_t], None


def _grid_from_props(props: mi.Properties) -> SDFGrid:
    """The SDFGrid named by ``grid`` (tensor / VolumeGrid) or ``filename``, over the given box."""
    box = {k: _point(props.get(k), k) for k in ("bbox_min", "bbox_max") if k in props}
    if "grid" in props:
        grid = props.get("grid")
        if isinstance(grid, mi.VolumeGrid):
            if grid.channel_count() != 1:
                raise ValueError(f"cm_sdf_normal: grid has {grid.channel_count()} channels, expected 1")
            grid = np.array(grid, dtype=np.float32).reshape(tuple(grid.size())[::-1])
        elif not isinstance(grid, mi.TensorXf):
            raise TypeError(f"cm_sdf_normal: grid must be an mi.TensorXf or mi.VolumeGrid, "
                            f"got {type(grid).__name__}")
        return SDFGrid(grid, box.get("bbox_min", (0, 0, 0)), box.get("bbox_max", (1, 1, 1)))
    if "filename" in props:
        path = str(mi.file_resolver().resolve(str(props.get("filename"))))
        if not os.path.isfile(path):
            raise ValueError(f"cm_sdf_normal: grid file {path!r} does not exist")
        return SDFGrid.load(path, box.get("bbox_min"), box.get("bbox_max"))
    raise ValueError("cm_sdf_normal: give the SDF as 'grid' (tensor, dict form) or 'filename' (.vol/.npy)")


def _point(value, name: str) -> tuple[float, float, float]:
    try:
        return tuple(float(value[i]) for i in range(3))
    except (TypeError, IndexError, ValueError):
        raise TypeError(f"cm_sdf_normal: {name} must be a 3D point, got {value!r}") from None


def integrator_dict(grid: SDFGrid, **options) -> dict:
    """A ``cm_sdf_normal`` scene-dict entry rendering ``grid`` (options: max_steps, eps, normals)."""
    return {"type": "cm_sdf_normal", "grid": grid.values,
            "bbox_min": grid.bbox_min.tolist(), "bbox_max": grid.bbox_max.tolist(), **options}


def outputs(image: mi.TensorXf) -> dict[str, mi.TensorXf]:
    """Split a rendered (H, W, C) image, numpy or ``mi.TensorXf`` (slices of a tensor stay on the AD
    graph), into ``normal`` (H,W,3), ``coverage`` and ``depth`` (H,W,1): :func:`split_aovs`."""
    return split_aovs(image, list(AOV_NAMES))


def register() -> None:
    mi.register_integrator("cm_sdf_normal", lambda props: SDFNormalIntegrator(props))
