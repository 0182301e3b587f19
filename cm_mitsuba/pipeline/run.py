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

from ..render import cameras
from ..mesh import objects
from ..edit.align import align_similarity, check_overlap
from ..edit.backends import make_editor, make_lifter, reference_view
from ..geometry.boolean import orient_outward
from ..mesh.checks import clean_mesh
from ..errors import InvalidResult
from ..edit.extract import extract_region
from ..geometry.blend import fuse_geometry
from ..geometry.outputs import rejection_message, save_geometry_outputs
from ..io.files import load_object, protected, read_image, write_image, write_json, write_mesh
from ..io.color import to_srgb
from ..render.passes import camera_from_scene, mitsuba_mesh, normal_to_rgb, render_mesh_pass, render_pbr
from ..texture.seam import delta_e_map
from ..config import GeometryConfig, TextureConfig
from ..spec import EditSpec
from ..texture.fuse import fuse_texture
from ..texture.regions import transfer_colors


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
    from ..edit.backends.procedural import PARAMETERS, edit_parameters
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
        edit_parameters(spec)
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
    files = result.files
    # ------------------------------------------------------------ render
    t0 = time.perf_counter()
    original = load_original(spec)
    editor = plan.editor
    spec = resolve_camera(spec, original, editor)
    result.spec = spec
    view = reference_view(spec.camera)
    spp = 16 if fast else 64
    before, mask = reference_render(spec, original, view, spp if fast else None)
    files.append(str(write_image(out / "reference.png", before)))
    files.append(str(write_image(out / "mask.png", mask)))
    stage("render", t0, vertices=len(original.vertices), faces=len(original.faces), camera=asdict(spec.camera),
          **({"scene": spec.scene, "object": spec.object} if spec.object else {}))

    # -------------------------------------------------------------- edit
    t0 = time.perf_counter()
    edited = editor.edit(before, spec, original, mask=mask)
    files.append(str(write_image(out / "edited.png", edited)))
    stage("edit", t0, backend=spec.editor.name)

    # -------------------------------------------------------------- lift
    t0 = time.perf_counter()
    generated = plan.lifter.lift(edited, spec, original)
    files.append(str(write_mesh(out / "generated.ply", generated.vertices, generated.faces,
                                vertex_colors=generated.vertex_colors)))
    stage("lift", t0, backend=spec.lifter.name, vertices=len(generated.vertices))

    # ------------------------------------------------------------- align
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
    files.append(str(write_mesh(out / "aligned.ply", aligned, f_e, vertex_colors=colors_e)))
    stage("align", t0, scale=alignment.scale, rms=alignment.rms, inliers=alignment.inlier_fraction,
          matrix=alignment.matrix.tolist(), overlap=overlap, notes=notes)

    # ----------------------------------------------------------- extract
    t0 = time.perf_counter()
    extract_ops = spec.operation.extractions
    parts = [extract_region(aligned, f_e, v_o, f_o, operation=op) for op in extract_ops]
    for op, part in zip(extract_ops, parts):
        files.append(str(write_mesh(out / f"region_{op}.ply", part.vertices, part.faces)))
    region = ((parts[0].vertices, parts[0].faces) if len(parts) == 1
              else tuple((p.vertices, p.faces) for p in parts))
    notes = [f"extraction: the edited mesh has {p.extra_genus} more handle(s) than the reference (a handle of the "
             "original that the generated mesh lacks, or a tunnel M_r leaves over a thin part of the original); "
             "the blend keeps the Boolean's crease where its band folds there" for p in parts if p.extra_genus]
    stage("extract", t0, pieces=[p.pieces for p in parts], volumes=[p.volume for p in parts],
          extra_genus=[p.extra_genus for p in parts], notes=notes)

    # ------------------------------------------------------ fuse: geometry
    t0 = time.perf_counter()
    boolean, blend = fuse_geometry((v_o, f_o), region, (aligned, f_e), spec.operation, plan.geometry,
                                   check_region=False)
    geometry = save_geometry_outputs(out / "geometry", boolean, blend, (aligned, f_e), (v_o, f_o),
                                     views=2 if fast else 4)
    stage("geometry", t0, **{k: geometry["fused"][k] for k in ("dihedral_seam_max", "step_max_rel", "watertight",
                                                             "self_intersecting_pairs", "original_faces",
                                                             "original_faces_verbatim")},
          boolean_dihedral_seam_max=geometry["boolean"]["dihedral_seam_max"], interrupted=blend.interrupted,
          **{k: geometry[k] for k in ("output", "rejected", "attempts", "notes")})
    if blend.interrupted:              # Ctrl-C in the loop: the best mesh so far is written; stop here
        result.report["interrupted"] = "geometry"
        raise KeyboardInterrupt

    # ------------------------------------------------------- fuse: texture
    t0 = time.perf_counter()
    colors = objects.TexturedMesh(aligned, f_e, vertex_colors=colors_e)
    tex_cfg = plan.texture
    # fusion.colors = "image": the new region's colours from the edited image, projected through the camera
    projection = (edited, view) if spec.fusion.colors == "image" else None
    fused, texture_report = fuse_texture(blend.vertices, blend.faces, original, colors, out, tex_cfg,
                                         texture_size=512 if fast else 1024, seed=spec.seed,
                                         image_projection=projection)
    result.fused = fused
    texture_report.update(rendered_seam(out / "fused.glb", original, boolean.seam_points, blend, fast))
    if spec.object:
        from ..texture.bake import load_glb_back
        from ..render.scene import scene_object
        from ..render.scene_export import write_edited_scene

        obj = scene_object(spec.scene, spec.object, spec.scene_params)
        edited_scene = write_edited_scene(out, obj, load_glb_back(out / "fused.glb"))
        files.append(str(edited_scene))
        result.report["scene_edited"] = str(edited_scene)
    stage("texture", t0, **texture_report)
    if texture_report["interrupted"]:  # the GLB with the colours so far is written; stop before the pictures
        result.report["interrupted"] = "texture"
        raise KeyboardInterrupt

    # ----------------------------------------------------------- pictures
    t0 = time.perf_counter()
    files.extend(_pictures(out, original, fused, boolean, blend, spec, spp))
    files.append(str(write_summary(out)))
    stage("pictures", t0)
    if blend.rejected:
        raise InvalidResult(rejection_message(geometry))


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


def _pictures(out: Path, original, fused, boolean, blend, spec: EditSpec, spp: int) -> list[str]:
    """Before/after renders, normal-map panels and a seam heat map from the reference view and a close-up."""
    files = []
    view = reference_view(spec.camera)
    seam = boolean.seam_points
    close = cameras.rig(seam, n_views=1, elevations=(40.0,), resolution=min(spec.camera.width, 512),
                        axis=tuple(_seam_axis(blend)), fill=0.5)[0]
    fused_meshes = [mitsuba_mesh(part) for part in fused]
    for tag, v in (("reference", view), ("closeup", close)):
        if tag == "reference" and spec.object:   # the two scenes, each through its own sensor and lights
            from ..render.scene import load_scene, render_scene

            before = read_image(out / "reference.png")
            edited = load_scene(out / "scene_edited.xml", spec.scene_params)
            after = to_srgb(render_scene(edited, spp if spp < 64 else None))
        else:
            after = to_srgb(render_pbr(fused_meshes, v, spp=spp)["rgb"])
            before = to_srgb(render_pbr(mitsuba_mesh(original), v, spp=spp)["rgb"])
        files.append(str(write_image(out / f"before_{tag}.png", before)))
        files.append(str(write_image(out / f"after_{tag}.png", after)))
        n_b = render_mesh_pass(boolean.vertices, boolean.faces, v)
        n_a = render_mesh_pass(blend.vertices, blend.faces, v)
        panel = np.concatenate([normal_to_rgb(n_b["normal"], n_b["coverage"]),
                                normal_to_rgb(n_a["normal"], n_a["coverage"])], axis=1)
        files.append(str(write_image(out / f"normals_{tag}.png", panel)))
        files.append(str(write_image(out / f"seam_heatmap_{tag}.png", seam_heatmap(blend.vertices, blend.faces, v))))
        covered = (n_a["coverage"][..., 0] > 0.5) & (render_mesh_pass(original.vertices, original.faces, v)
                                                     ["coverage"][..., 0] > 0.5)
        files.append(str(write_image(out / f"texture_heatmap_{tag}.png", delta_e_map(after, before, covered))))
    return files


def rendered_seam(glb: Path, original, seam_points: np.ndarray, blend, fast: bool = False) -> dict:
    """The texture seam as it is seen (:mod:`cm_mitsuba.texture.seam`) in renders of the GLB written,
    read back by glTF's rules: the texture stage's headline figures."""
    from ..io.files import load_glb_parts
    from ..texture.seam import closeup_views, render_closeups, seam_figures

    views = closeup_views(seam_points, blend.vertices, blend.faces, views=2 if fast else 3, size=128 if fast else 256)
    figures = seam_figures(render_closeups(load_glb_parts(glb), original, views, spp=32 if fast else 256))
    return {f"rendered_{k}": v for k, v in figures.items()}


def _seam_axis(blend) -> np.ndarray:
    from ..mesh.core import vertex_normals

    n = vertex_normals(blend.vertices, blend.faces)[blend.band_mask].sum(0)
    return n / max(np.linalg.norm(n), 1e-12)


def seam_heatmap(vertices: np.ndarray, faces: np.ndarray, view) -> np.ndarray:
    """Per-face maximum dihedral angle (0° blue → 60°+ red) rendered from ``view``, over white."""
    from ..geometry.metrics import dihedral_angles

    angles = dihedral_angles(vertices, faces)
    per_vertex = np.zeros(len(vertices))
    np.maximum.at(per_vertex, angles.edges[:, 0], angles.degrees)
    np.maximum.at(per_vertex, angles.edges[:, 1], angles.degrees)
    face_value = per_vertex[faces].max(axis=1) / 60.0
    aov = render_mesh_pass(vertices, faces, view, face_mask=np.clip(face_value, 0, 1))
    t = aov["mask"][..., 0]
    cov = aov["coverage"][..., :1]
    shade = np.clip(0.35 + 0.65 * np.abs(aov["normal"] @ view.direction)[..., None], 0, 1)
    colour = np.stack([np.clip(2 * t, 0, 1), 1 - np.abs(2 * t - 1), np.clip(2 - 2 * t, 0, 1) * (t < 0.5) +
                       (t >= 0.5) * 0.0], axis=-1) * shade
    return colour * cov + (1 - cov)


def write_summary(out: Path) -> Path:
    """summary.png: reference | edited | fused (reference view), then the close-up before | after
    (same view, same lights) | normals (Boolean, blended) | seam heat map (dihedral angles) |
    texture heat map (CIEDE2000 of after against before), each row scaled to one height."""
    def row(names: list[str], height: int) -> np.ndarray:
        images = []
        for name in names:
            img = read_image(out / name)[..., :3]
            step = max(1, int(round(img.shape[0] / height)))
            images.append(img[::step, ::step])
        h = min(i.shape[0] for i in images)
        return np.concatenate([i[:h] for i in images], axis=1)

    top = row(["reference.png", "edited.png", "after_reference.png"], 256)
    bottom = row(["before_closeup.png", "after_closeup.png", "normals_closeup.png", "seam_heatmap_closeup.png",
                  "texture_heatmap_closeup.png"], 192)
    width = max(top.shape[1], bottom.shape[1])
    pad = lambda a: np.pad(a, ((0, 0), (0, width - a.shape[1]), (0, 0)), constant_values=1.0)  # noqa: E731
    return write_image(out / "summary.png", np.concatenate([pad(top), pad(bottom)], axis=0))
