"""The whole edit, stage by stage: spec → render → edit → lift → align → extract → fuse → export.

Every stage writes its results into the output folder as soon as it has them
(atomically), so a run that fails or is interrupted keeps what it computed;
the report says which stage stopped it.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..config import GeometryConfig, TextureConfig
from ..errors import InvalidResult
from ..spec import EditSpec
from ..mesh import objects
from ..mesh.checks import clean_mesh
from ..io.color import to_srgb
from ..io.files import load_object, protected, write_image, write_json, write_mesh
from ..render import cameras
from ..render.passes import camera_from_scene, mitsuba_mesh, render_mesh_pass, render_pbr
from ..edit.align import align_similarity, check_overlap
from ..edit.backends import make_editor, make_lifter, reference_view
from ..edit.extract import extract_region
from ..geometry.blend import fuse_geometry
from ..geometry.boolean import orient_outward
from ..geometry.outputs import rejection_message, save_geometry_outputs
from ..texture.fuse import fuse_texture
from ..texture.regions import transfer_colors
from .pictures import edit_pictures, write_summary


@dataclass
class EditResult:
    """What a run produced: the report and where its files are."""

    out: Path
    report: dict
    fused: list[objects.TexturedMesh] = field(default_factory=list)
    files: list[str] = field(default_factory=list)
    spec: EditSpec | None = None   # the spec as run: its camera resolved

    def __repr__(self) -> str:
        return f"EditResult(out={str(self.out)!r}, stages={list(self.report.get('stages', {}))})"


def load_original(spec: EditSpec) -> objects.TexturedMesh:
    """M_o from the spec's mesh path or ``builtin:NAME``, or the spec's object in its scene."""
    if spec.object:
        from ..render.scene import scene_object

        return scene_object(spec.scene, spec.object, spec.scene_params).mesh
    return load_object(spec.mesh)


#: Where an unframed reference camera looks from, when nothing says where the edit sits.
DEFAULT_VIEW_DIRECTION = (2.2, 1.6, 2.6)


def resolve_camera(spec: EditSpec, original: objects.TexturedMesh, editor=None) -> EditSpec:
    """A copy of ``spec`` with a concrete reference camera (the spec itself is not changed).

    The scene's first sensor when the spec names a scene; the spec's camera when it has an
    origin; else one framed here: the whole object, seen from the side where the edit sits
    (``editor.focus(spec, original)``, e.g. the procedural backend's spot) or from
    :data:`DEFAULT_VIEW_DIRECTION`; if the object hides that spot from there, the part
    around the spot, seen along its normal.
    """
    if spec.scene:
        return replace(spec, camera=camera_from_scene(spec.scene, spec.scene_params))
    cam = spec.camera
    if cam.origin is not None:
        return spec
    focus = editor.focus(spec, original) if hasattr(editor, "focus") else None
    v = original.vertices
    size = (cam.width, cam.height)
    centre = cameras.bounding_sphere(v).center
    if focus is None:
        view = cameras.look_from(v, DEFAULT_VIEW_DIRECTION, cam.fov, 0.85, size, cam.up)
    else:
        side = focus.point - centre
        side = side / max(np.linalg.norm(side), 1e-12)
        view = cameras.look_from(v, focus.normal + 0.6 * side, cam.fov, 0.85, size, cam.up)
        if not _sees(view, focus.point, original):
            diag = float(np.linalg.norm(v.max(0) - v.min(0)))
            near = v[np.linalg.norm(v - focus.point, axis=1) < 0.3 * diag]
            view = cameras.look_from(near if len(near) else v, focus.normal, cam.fov, 0.85, size, cam.up)
    return replace(spec, camera=replace(cam, origin=tuple(map(float, view.origin)),
                                        target=tuple(map(float, view.target)), up=tuple(map(float, view.up))))


def _sees(view: cameras.View, point: np.ndarray, mesh: objects.TexturedMesh) -> bool:
    """Whether the first surface hit on the ray from the camera through ``point`` is that point."""
    from ..render.passes import ray_cast

    o = np.asarray(view.origin, np.float64)
    d = (point - o) / np.linalg.norm(point - o)
    hit, ok = ray_cast(mesh.vertices, mesh.faces, o[None], d[None])
    diag = float(np.linalg.norm(mesh.vertices.max(0) - mesh.vertices.min(0)))
    return bool(ok[0]) and float(np.linalg.norm(hit[0] - point)) < 0.02 * diag


#: What run_edit may write in its output folder (fnmatch patterns): inputs there are refused.
OUTPUTS = ("report.json", "reference.png", "mask.png", "edited.png", "scene_edited.xml", "scene_edited/*",
           "generated.ply", "aligned.ply", "region_*.ply",
           "geometry/*", "texture/*", "fused.glb", "fused_*", "before_*.png", "after_*.png", "normals_*.png",
           "seam_heatmap_*.png", "texture_heatmap_*.png", "summary.png", "case.json", "fidelity_row.png", "worker.log")
FUSION_KEYS = ("geometry", "texture", "colors")


@dataclass(frozen=True)
class Plan:
    """What :func:`check_spec` made of a spec: every stage's settings, checked, and its backends."""

    geometry: GeometryConfig
    texture: TextureConfig
    editor: object
    lifter: object
    inputs: tuple[Path, ...]

    def __repr__(self) -> str:
        return f"Plan(editor={type(self.editor).__name__}, lifter={type(self.lifter).__name__}, inputs={len(self.inputs)})"


def check_spec(spec: EditSpec, out: str | Path | None = None, fast: bool = False, progress: bool = False) -> Plan:
    """Everything about ``spec`` that can be checked before a stage runs, checked: the mesh and
    scene files, the backends and their options, every fusion setting (names, types, ranges)
    and, with ``out``, that the output folder can be written and holds no input it would
    overwrite. Raises :class:`~cm_mitsuba.spec.SpecError` / InputError with one line naming
    the problem and the fix; costs no rendering, and no paid API call is made before it."""
    from ..edit.backends.procedural import PARAMETERS, ProceduralConfig
    from ..io.files import check_output_folder, existing_file, mesh_inputs, MESH_SUFFIXES
    from ..spec import SpecError

    inputs: list[Path] = []
    if spec.scene:
        inputs.append(existing_file(spec.scene, "scene file", "scene", (".xml",)))
    if spec.object:
        from ..render.scene import scene_files, scene_object

        # an unknown id, or a shape the edit cannot start from, is named here
        scene_object(spec.scene, spec.object, spec.scene_params)
        inputs += scene_files(spec.scene)
    elif not spec.mesh.startswith("builtin:"):
        inputs += mesh_inputs(existing_file(spec.mesh, "mesh file", "mesh", MESH_SUFFIXES))
    else:
        load_object(spec.mesh)      # an unknown built-in name is named here
    editor, lifter = make_editor(spec.editor), make_lifter(spec.lifter)
    for backend in (spec.editor, spec.lifter):
        for key in ("image", "mesh"):
            if isinstance(backend.options.get(key), str):
                inputs.append(Path(backend.options[key]))
    unknown = sorted(set(spec.fusion.procedural) - set(PARAMETERS))
    if unknown:
        raise SpecError(f"unknown fusion option(s) {unknown}; allowed: {', '.join(sorted({*FUSION_KEYS, *PARAMETERS}))}")
    if "procedural" in (spec.editor.name, spec.lifter.name):
        ProceduralConfig.of(spec)   # its parameters checked before anything runs
    fusion = spec.fusion.with_defaults("geometry", _FAST_GEOMETRY).with_defaults("texture", _FAST_TEXTURE) \
        if fast else spec.fusion    # --fast lowers the settings the spec leaves at their defaults
    geometry = replace(fusion.geometry, progress=progress, seed=spec.seed)
    texture = replace(fusion.texture, progress=progress, seed=spec.seed)
    if out is not None:
        check_output_folder(out, inputs, OUTPUTS)
    return Plan(geometry, texture, editor, lifter, tuple(inputs))


_FAST_GEOMETRY = {"iterations": 150, "image_size": 64, "grid_resolution": 48, "views": 6}
_FAST_TEXTURE = {"iterations": 300}


def run_edit(spec: EditSpec, out: str | Path, progress: bool = True, fast: bool = False) -> EditResult:
    """Run every stage of ``spec``; outputs land in ``out`` (created if needed).

    The spec is checked whole first (:func:`check_spec`); ``fast`` lowers iterations and
    resolutions for previews and tests. The inputs are never written to.
    """
    out = Path(out)
    plan = check_spec(spec, out, fast, progress)
    report: dict = {"spec": spec.to_dict(), "stages": {}}
    result = EditResult(out, report)

    def stage(name: str, t0: float, **info) -> None:
        report["stages"][name] = {"seconds": round(time.perf_counter() - t0, 3), **info}
        write_json(out / "report.json", report)

    try:
        with protected(plan.inputs):
            _run(spec, plan, out, fast, result, stage)
    except KeyboardInterrupt:
        report.setdefault("interrupted", next(reversed(report["stages"]), "render") if report["stages"] else "render")
        report["status"] = "interrupted"
        write_json(out / "report.json", report)
        raise
    except BaseException as exc:
        report["failed"] = {"error": f"{type(exc).__name__}: {exc}"}
        report["status"] = "failed"
        write_json(out / "report.json", report)
        raise
    report["status"] = "ok"
    write_json(out / "report.json", report)
    return result


def _run(spec: EditSpec, plan: Plan, out: Path, fast: bool, result: EditResult, stage) -> None:
    """The stages in order, each writing its files and its report entry as soon as it has them."""
    spp = 16 if fast else 64
    spec, original, before, mask = _render_stage(spec, plan, out, spp if fast else None, result, stage)
    t0 = time.perf_counter()
    edited = plan.editor.edit(before, spec, original, mask=mask)
    result.files.append(str(write_image(out / "edited.png", edited)))
    stage("edit", t0, backend=spec.editor.name)

    t0 = time.perf_counter()
    generated = plan.lifter.lift(edited, spec, original)
    result.files.append(str(write_mesh(out / "generated.ply", generated.vertices, generated.faces,
                                       vertex_colors=generated.vertex_colors)))
    stage("lift", t0, backend=spec.lifter.name, vertices=len(generated.vertices))

    original_mesh, reference, colors_e = _align_stage(spec, original, generated, out, result, stage)
    region = _extract_stage(original_mesh, reference, spec, out, result, stage)
    boolean, blend, geometry = _geometry_stage(original_mesh, region, reference, spec, plan, out, fast, stage)
    if blend.interrupted:              # Ctrl-C in the loop: the best mesh so far is written; stop here
        result.report["interrupted"] = "geometry"
        raise KeyboardInterrupt
    projection = (edited, reference_view(spec.camera)) if spec.fusion.colors == "image" else None
    fused = _texture_stage(original, boolean, blend, (*reference, colors_e), projection, spec, plan, out, fast,
                           result, stage)

    t0 = time.perf_counter()
    result.files.extend(edit_pictures(out, original, fused, boolean, blend, spec, spp))
    result.files.append(str(write_summary(out)))
    stage("pictures", t0)
    if blend.rejected:
        raise InvalidResult(rejection_message(geometry))


def _render_stage(spec: EditSpec, plan: Plan, out: Path, spp: int | None, result: EditResult, stage):
    """M_o loaded, the camera resolved, the reference render and the object's mask written:
    ``(spec as run, M_o, reference image, mask)``."""
    t0 = time.perf_counter()
    original = load_original(spec)
    spec = resolve_camera(spec, original, plan.editor)
    result.spec = spec
    before, mask = reference_render(spec, original, reference_view(spec.camera), spp)
    result.files.append(str(write_image(out / "reference.png", before)))
    result.files.append(str(write_image(out / "mask.png", mask)))
    stage("render", t0, vertices=len(original.vertices), faces=len(original.faces), camera=asdict(spec.camera),
          **({"scene": spec.scene, "object": spec.object} if spec.object else {}))
    return spec, original, before, mask


def _align_stage(spec: EditSpec, original: objects.TexturedMesh, generated: objects.TexturedMesh, out: Path,
                 result: EditResult, stage):
    """M_o and M_e cleaned, M_e wound outward and aligned to M_o: ``((v_o, f_o), (aligned, f_e), M_e's colours)``."""
    t0 = time.perf_counter()
    v_o, f_o = clean_mesh(original.vertices, original.faces)
    v_e, f_e = clean_mesh(generated.vertices, generated.faces)
    f_e, flipped = orient_outward(v_e, f_e)
    notes = [f"reference: re-oriented {flipped} of {len(f_e)} faces that were wound inward"] if flipped else []
    colors_e = _colors_on(generated, v_e)
    # colours break the ties of symmetric bodies (a cube fits itself 24 ways)
    alignment = align_similarity(v_e, f_e, v_o, f_o, seed=spec.seed, source_colors=colors_e,
                                 target_colors=transfer_colors(v_o, original))
    aligned = alignment.apply(v_e)
    overlap = check_overlap(aligned, f_e, v_o, f_o, "the generated mesh, once aligned,")
    result.files.append(str(write_mesh(out / "aligned.ply", aligned, f_e, vertex_colors=colors_e)))
    stage("align", t0, scale=alignment.scale, rms=alignment.rms, inliers=alignment.inlier_fraction,
          matrix=alignment.matrix.tolist(), overlap=overlap, notes=notes)
    return (v_o, f_o), (aligned, f_e), colors_e


def _extract_stage(original_mesh, reference, spec: EditSpec, out: Path, result: EditResult, stage):
    """The edited region M_r (or the cut and new parts of a replace or drag), written as region_*.ply."""
    t0 = time.perf_counter()
    extract_ops = spec.operation.extractions
    parts = [extract_region(*reference, *original_mesh, operation=op) for op in extract_ops]
    for op, part in zip(extract_ops, parts):
        result.files.append(str(write_mesh(out / f"region_{op}.ply", part.vertices, part.faces)))
    notes = [f"extraction: the edited mesh has {p.extra_genus} more handle(s) than the reference (a handle of the "
             "original that the generated mesh lacks, or a tunnel M_r leaves over a thin part of the original); "
             "the blend keeps the Boolean's crease where its band folds there" for p in parts if p.extra_genus]
    stage("extract", t0, pieces=[p.pieces for p in parts], volumes=[p.volume for p in parts],
          extra_genus=[p.extra_genus for p in parts], notes=notes)
    return ((parts[0].vertices, parts[0].faces) if len(parts) == 1
            else tuple((p.vertices, p.faces) for p in parts))


def _geometry_stage(original_mesh, region, reference, spec: EditSpec, plan: Plan, out: Path, fast: bool, stage):
    """Boolean and Poisson geometry blending, guarded; its files under geometry/: ``(boolean, blend, figures)``."""
    t0 = time.perf_counter()
    boolean, blend = fuse_geometry(original_mesh, region, reference, spec.operation, plan.geometry,
                                   check_region=False)
    geometry = save_geometry_outputs(out / "geometry", boolean, blend, reference, original_mesh,
                                     views=2 if fast else 4)
    stage("geometry", t0, **{k: geometry["fused"][k] for k in ("dihedral_seam_max", "step_max_rel", "watertight",
                                                             "self_intersecting_pairs", "original_faces",
                                                             "original_faces_verbatim")},
          boolean_dihedral_seam_max=geometry["boolean"]["dihedral_seam_max"], interrupted=blend.interrupted,
          **{k: geometry[k] for k in ("output", "rejected", "attempts", "notes")})
    return boolean, blend, geometry


def _texture_stage(original, boolean, blend, reference, projection, spec: EditSpec, plan: Plan, out: Path,
                   fast: bool, result: EditResult, stage) -> list[objects.TexturedMesh]:
    """Poisson texture harmonisation and the GLB (and, for a scene object, the edited scene);
    ``reference`` is ``(aligned M_e, faces, colours)``, ``projection`` the edited image and its
    view when ``fusion.colors = "image"`` takes the new colours from it."""
    t0 = time.perf_counter()
    colors = objects.TexturedMesh(reference[0], reference[1], vertex_colors=reference[2])
    fused, texture_report = fuse_texture(blend.vertices, blend.faces, original, colors, out, plan.texture,
                                         texture_size=512 if fast else 1024, seed=spec.seed,
                                         image_projection=projection)
    result.fused = fused
    texture_report.update(rendered_seam(out / "fused.glb", original, boolean.seam_points, blend, fast))
    if spec.object:
        from ..io.files import load_glb_parts
        from ..render.scene import scene_object
        from ..render.scene_export import write_edited_scene

        obj = scene_object(spec.scene, spec.object, spec.scene_params)
        edited_scene = write_edited_scene(out, obj, load_glb_parts(out / "fused.glb"))
        result.files.append(str(edited_scene))
        result.report["scene_edited"] = str(edited_scene)
    stage("texture", t0, **texture_report)
    if texture_report["interrupted"]:  # the GLB with the colours so far is written; stop before the pictures
        result.report["interrupted"] = "texture"
        raise KeyboardInterrupt
    return fused


def reference_render(spec: EditSpec, original: objects.TexturedMesh, view: cameras.View,
                     spp: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The reference image (sRGB) and the edited object's mask in it: for a scene object the
    scene's own render (``spp`` None: the scene's sampler's), else M_o under the studio lights."""
    if spec.object:
        from ..render.scene import load_scene, object_mask, render_scene

        scene = load_scene(spec.scene, spec.scene_params)
        return to_srgb(render_scene(scene, spp)), object_mask(scene, spec.object)
    image = to_srgb(render_pbr(mitsuba_mesh(original), view, spp=spp or 64)["rgb"])
    return image, render_mesh_pass(original.vertices, original.faces, view)["coverage"][..., 0]


def _colors_on(generated: objects.TexturedMesh, welded: np.ndarray) -> np.ndarray:
    """The generated mesh's vertex colours carried onto its welded vertices (grey when it has none)."""
    if generated.vertex_colors is None:
        return np.full((len(welded), 3), 0.6, np.float32)
    from scipy.spatial import cKDTree

    _, idx = cKDTree(generated.vertices).query(welded)
    return generated.vertex_colors[idx]


def rendered_seam(glb: Path, original, seam_points: np.ndarray, blend, fast: bool = False) -> dict:
    """The texture seam as it is seen (:mod:`cm_mitsuba.texture.seam`) in renders of the GLB written,
    read back by glTF's rules: the texture stage's headline figures."""
    from ..io.files import load_glb_parts
    from ..texture.seam import closeup_views, render_closeups, seam_figures

    views = closeup_views(seam_points, blend.vertices, blend.faces, views=2 if fast else 3, size=128 if fast else 256)
    figures = seam_figures(render_closeups(load_glb_parts(glb), original, views, spp=32 if fast else 256))
    return {f"rendered_{k}": v for k, v in figures.items()}
