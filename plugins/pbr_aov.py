"""The PBR pass: material AOVs and a principled-BSDF shaded image."""
from __future__ import annotations

from typing import Callable

import drjit as dr
import mitsuba as mi
from mitsuba.ad.integrators.common import mis_weight  # the power heuristic, detached

#: ``field(p) -> (base_color, roughness, metallic)`` evaluated at world-space hit points.
Field = Callable[[mi.Point3f], tuple]


class _FieldChannel(mi.Texture):
    """One output of a Python field, as a texture of the integrator's own principled BSDF.

    Private to :class:`PBRAOVIntegrator` (not a registered plugin): Mitsuba's
    ``principled`` reads its parameters from textures, so this is how a field
    feeds the very same BSDF model that scene materials use.
    """

    def __init__(self, field: Field, channel: int):
        super().__init__(mi.Properties())
        self.field, self.channel = field, channel

    def eval(self, si: mi.SurfaceInteraction3f, active: mi.Bool = True) -> mi.Color3f:
        return mi.Color3f(self.field(si.p)[self.channel])

    # principled's eval_attribute_3 calls eval_3; the default one aborts.
    eval_3 = eval

    def eval_1(self, si: mi.SurfaceInteraction3f, active: mi.Bool = True) -> mi.Float:
        return mi.Float(self.field(si.p)[self.channel])

    def is_spatially_varying(self) -> bool:
        return True

    def to_string(self) -> str:
        return f"_FieldChannel[channel={self.channel}]"


class PBRAOVIntegrator(mi.ad.integrators.common.ADIntegrator):
    r"""
    .. _integrator-cm_pbr:

    PBR pass (:monosp:`cm_pbr`)
    ---------------------------

    .. pluginparameters::

     * - max_depth
       - |int|
       - Longest path, Mitsuba's convention: 1 shows emitters only, 2 is direct
         illumination, 3 adds one indirect bounce. The bounce loop is unrolled
         in Python (one kernel), so it must lie in 1..8. (Default: 2)

    Outputs the shaded image ``L`` (RGB) and the AOVs of the first hit:

    ============= ======== ==================================================
    AOV           Channels Meaning
    ============= ======== ==================================================
    ``albedo``    3        ``principled`` base colour at the hit (linear RGB)
    ``roughness`` 1        ``principled`` roughness
    ``metallic``  1        ``principled`` metallic
    ============= ======== ==================================================

    The AOVs are read through the BSDF's attribute interface
    (``BSDF.eval_attribute_3('base_color', si)`` and ``eval_attribute_1`` for
    the others), so they come from whatever texture feeds the principled BSDF:
    a constant, a ``bitmap``, a ``mesh_attribute`` (``vertex_color``, ...).
    Other BSDF types are shaded normally but give 0 in these AOVs.

    ``L`` is emission seen directly plus, per bounce, emitter sampling and
    BSDF sampling combined by multiple importance sampling (power heuristic).
    BSDF samples are re-evaluated on the AD graph and divided by their
    detached pdf, so gradients reach texture data (``bitmap`` ``data``, mesh
    attributes) and emitter radiance. Geometry is not differentiated here
    (use ``cm_mesh_aov``), nor are the AOVs' silhouettes.

    **Field feed (dict/Python only).** Assigning ``integrator.field = f``, with
    ``f(p: mi.Point3f) -> (base_color, roughness, metallic)`` written in Dr.Jit
    (``mi.Color3f``/``mi.Float``-compatible values), makes every surface use a
    principled BSDF whose three parameters are ``f`` at the hit point; the
    AOVs are then ``f`` itself. Differentiable w.r.t. whatever ``f`` reads.
    ``integrator.field = None`` restores the scene's materials.

    .. tabs::

        .. code-tab:: python

            'integrator': {'type': 'cm_pbr', 'max_depth': 2}

        .. code-tab:: xml

            <integrator type="cm_pbr"><integer name="max_depth" value="2"/></integrator>
    """

    MAX_UNROLLED_DEPTH = 8

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        # Validated at render time: an exception raised while Mitsuba's parser
        # builds a plugin aborts the process.
        self.max_depth = props.get("max_depth", 2)
        self._field: Field | None = None
        self._field_bsdf: mi.BSDF | None = None

    @property
    def field(self) -> Field | None:
        return self._field

    @field.setter
    def field(self, field: Field | None) -> None:
        if field is not None and not callable(field):
            raise TypeError(f"field must be a callable p -> (base_color, roughness, metallic), got {type(field)}")
        self._field = field
        self._field_bsdf = None if field is None else mi.load_dict({
            "type": "principled",
            "base_color": _FieldChannel(field, 0),
            "roughness": _FieldChannel(field, 1),
            "metallic": _FieldChannel(field, 2)})

    def aov_names(self) -> list[str]:
        return ["albedo.R", "albedo.G", "albedo.B", "roughness", "metallic"]

    def bsdf_at(self, si: mi.SurfaceInteraction3f, ray: mi.Ray3f):
        """The BSDF shading ``si``: the scene's, or the field's principled BSDF."""
        return si.bsdf(ray) if self._field_bsdf is None else self._field_bsdf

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
        if not 1 <= self.max_depth <= self.MAX_UNROLLED_DEPTH:
            raise ValueError(f"cm_pbr: max_depth must lie in 1..{self.MAX_UNROLLED_DEPTH} "
                             f"(the bounce loop is unrolled), got {self.max_depth}")
        active = mi.Bool(active)
        ctx = mi.BSDFContext()
        ray = mi.Ray3f(dr.detach(ray))

        # ------------------ Primary hit and material AOVs ------------------
        si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True, active=active)
        hit = active & si.is_valid()
        bsdf = self.bsdf_at(si, ray)
        if self._field is None:
            albedo = bsdf.eval_attribute_3("base_color", si, hit)
            roughness = bsdf.eval_attribute_1("roughness", si, hit)
            metallic = bsdf.eval_attribute_1("metallic", si, hit)
        else:
            base, rough, metal = self._field(si.p)
            albedo, roughness, metallic = mi.Color3f(base), mi.Float(rough), mi.Float(metal)
        albedo = dr.select(hit, albedo, mi.Color3f(0))
        aovs = [albedo.x, albedo.y, albedo.z, dr.select(hit, roughness, 0.0), dr.select(hit, metallic, 0.0)]

        # ------------------ Emission seen from the camera ------------------
        L = mi.Spectrum(dr.select(active, si.emitter(scene, active).eval(si, active), 0.0))
        throughput = mi.Spectrum(1)
        alive = hit

        # ---------- Bounces: emitter sampling + BSDF sampling, MIS ----------
        for _ in range(self.max_depth - 1):
            smooth = alive & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            ds, emitter_weight = scene.sample_emitter_direction(si, sampler.next_2d(alive), True, smooth)
            smooth &= ds.pdf != 0
            value, pdf = bsdf.eval_pdf(ctx, si, si.to_local(ds.d), smooth)
            weight = dr.select(ds.delta, 1.0, mis_weight(ds.pdf, pdf))
            L += throughput * dr.select(smooth, weight * value * emitter_weight, 0.0)

            # The direction is chosen off the AD graph, then the BSDF is
            # re-evaluated on it: f / detach(pdf) has the right derivative.
            with dr.suspend_grad():
                bs, delta_weight = bsdf.sample(ctx, si, sampler.next_1d(alive), sampler.next_2d(alive), alive)
            value, pdf = bsdf.eval_pdf(ctx, si, bs.wo, alive)
            delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
            alive &= (dr.detach(pdf) > 0) | delta
            bsdf_weight = dr.select(delta, delta_weight, value / dr.select(alive, dr.detach(pdf), 1.0))
            bsdf_weight = dr.select(alive, bsdf_weight, 0.0)

            next_ray = si.spawn_ray(si.to_world(bs.wo))
            si_next = scene.ray_intersect(next_ray, ray_flags=mi.RayFlags.All, coherent=False, active=alive)
            ds_next = mi.DirectionSample3f(scene, si_next, si)
            emitter_pdf = scene.pdf_emitter_direction(si, ds_next, alive & ~delta)
            weight = dr.select(delta, 1.0, mis_weight(pdf, emitter_pdf))
            emitted = si_next.emitter(scene, alive).eval(si_next, alive)
            throughput *= bsdf_weight
            L += throughput * dr.select(alive, weight * emitted, 0.0)

            si, alive = si_next, alive & si_next.is_valid()
            bsdf = self.bsdf_at(si, next_ray)

        return L, hit, aovs, None

    def to_string(self) -> str:
        return f"PBRAOVIntegrator[max_depth={self.max_depth}, field={self._field is not None}]"


def register() -> None:
    mi.register_integrator("cm_pbr", lambda props: PBRAOVIntegrator(props))
