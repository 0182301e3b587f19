"""The mesh pass: geometric AOVs of the first surface seen through each pixel."""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

# Channels an hdrfilm writes before the AOVs: R, G, B and, for rgba films, A.
_COLOR_CHANNELS = (3, 4)


def split_aovs(image: mi.TensorXf, names: list[str]) -> dict[str, mi.TensorXf]:
    """The AOVs of a developed (H, W, C) film image, keyed by AOV name.

    ``names`` are the integrator's ``aov_names()``; channels sharing a prefix
    before a dot (``normal.X``, ``normal.Y``, ``normal.Z``) come back together
    as one (H, W, k) tensor under that prefix. The slices stay on the AD graph.
    """
    if len(image.shape) != 3:
        raise ValueError(f"expected a developed (H, W, C) image, got shape {image.shape}")
    first = image.shape[2] - len(names)
    if first not in _COLOR_CHANNELS:
        raise ValueError(f"image has {image.shape[2]} channels, which does not fit {len(names)} AOVs "
                         "after RGB(A); render it with the integrator these names come from")
    groups: dict[str, list[int]] = {}
    for k, name in enumerate(names):
        groups.setdefault(name.split(".")[0], []).append(first + k)
    return {key: image[:, :, idx[0]:idx[-1] + 1] for key, idx in groups.items()}


class MeshAOVIntegrator(mi.ad.integrators.common.ADIntegrator):
    r"""
    .. _integrator-cm_mesh_aov:

    Mesh pass (:monosp:`cm_mesh_aov`)
    ---------------------------------

    .. pluginparameters::

     * - mask_attribute
       - |string|
       - Name of a per-vertex (``vertex_<name>``) or per-face (``face_<name>``)
         1-channel mesh attribute read into the ``mask`` AOV. Shapes without it
         give 0. Empty: the mask AOV is 0 everywhere. A name that no shape of the
         scene carries raises a ``ValueError`` at render time (``mi.render``
         wraps it in a ``RuntimeError`` whose ``__cause__`` it is), so a typo
         cannot silently give an all-zero mask. (Default: ``""``)

    One primary ray per sample; the RGB channels are black and everything is
    in the AOVs, in this order:

    ============ ======== ====================================================
    AOV          Channels Meaning
    ============ ======== ====================================================
    ``normal``   3        World-space shading normal: interpolated vertex
                          normals where the mesh has them, else the face
                          normal; as stored (not flipped toward the camera).
    ``mask``     1        The ``mask_attribute`` value at the hit.
    ``depth``    1        Distance from the ray origin to the hit along the
                          (unit) ray direction, not camera-space z.
    ``coverage`` 1        1 where the ray hits a surface.
    ============ ======== ====================================================

    Misses give 0 in every AOV. Use a ``box`` reconstruction filter so each
    pixel is the plain mean of its samples (the default Gaussian blurs AOVs).
    Load it through :func:`split_aovs` with ``aov_names()``.

    The AOVs are differentiable w.r.t. vertex positions, vertex normals and
    mesh attributes on pixels whose samples all hit the same surface. There is
    no edge sampling or reparameterisation, so moving silhouettes gets no
    gradient, and neither does ``coverage``. Face normals are constant per
    triangle, so their image jumps across every triangle edge and those moving
    edges get no gradient either: give the mesh vertex normals (which
    ``params.update()`` recomputes differentiably from the positions) for
    normal losses.

    .. tabs::

        .. code-tab:: python

            'integrator': {'type': 'cm_mesh_aov', 'mask_attribute': 'vertex_mask'}

        .. code-tab:: xml

            <integrator type="cm_mesh_aov">
                <string name="mask_attribute" value="vertex_mask"/>
            </integrator>

    A PLY vertex or face property ``mask_x`` (one channel) loads as the
    ``vertex_mask`` / ``face_mask`` attribute.
    """

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        # Checked at render time (check_scene): an exception raised while
        # Mitsuba's parser builds a plugin aborts the process.
        self.mask_attribute = props.get("mask_attribute", "")

    def aov_names(self) -> list[str]:
        return ["normal.X", "normal.Y", "normal.Z", "mask", "depth", "coverage"]

    def check_scene(self, scene: mi.Scene) -> None:
        """Raise ``ValueError`` when ``mask_attribute`` names no attribute of the scene."""
        if not self.mask_attribute:
            return
        if not any(dr.all(shape.has_attribute(self.mask_attribute)) for shape in scene.shapes()):
            found = sorted({key for shape in scene.shapes() for key in mi.traverse(shape).keys()
                            if key.startswith(("vertex_", "face_"))
                            and key not in ("vertex_positions", "vertex_normals", "vertex_texcoords")})
            raise ValueError(f"no shape of the scene has the mask attribute {self.mask_attribute!r} "
                             f"(names start with 'vertex_' or 'face_'); attributes present: {found or 'none'}")

    def sample(self,
               mode: dr.ADMode,
               scene: mi.Scene,
               sampler: mi.Sampler,
               ray: mi.Ray3f,
               depth: mi.UInt32 | None = None,
               δL: mi.Spectrum | None = None,
               δaovs: list[mi.Float] | None = None,
               state_in=None,
               active: mi.Bool = True,
               **kwargs) -> tuple[mi.Spectrum, mi.Bool, list[mi.Float], None]:
        self.check_scene(scene)
        active = mi.Bool(active)

        # --------------------- Primary intersection ---------------------
        # With vertex positions on the AD graph, Mitsuba recomputes t and the
        # barycentrics differentiably, which is what carries the gradients.
        si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True, active=active)
        hit = active & si.is_valid()

        # ------------------------- Read the AOVs -------------------------
        normal = dr.select(hit, si.sh_frame.n, mi.Vector3f(0))
        if self.mask_attribute:
            # Shapes without the attribute return 0 from this virtual call.
            mask = dr.select(hit, si.shape.eval_attribute_1(self.mask_attribute, si, hit), 0.0)
        else:
            mask = mi.Float(0)
        distance = dr.select(hit, si.t, 0.0)
        coverage = dr.select(hit, mi.Float(1), mi.Float(0))

        return mi.Spectrum(0), hit, [normal.x, normal.y, normal.z, mask, distance, coverage], None

    def to_string(self) -> str:
        return f"MeshAOVIntegrator[mask_attribute={self.mask_attribute!r}]"


def register() -> None:
    mi.register_integrator("cm_mesh_aov", lambda props: MeshAOVIntegrator(props))
