"""What each ``cm-mitsuba`` subcommand does; :mod:`cm_mitsuba.cli` parses and reports."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .render import cameras
from .mesh import objects
from .io.files import InputError, load_glb_parts, load_mesh, load_object, write_image, write_json
from .io.color import to_srgb
from .render.passes import mitsuba_mesh, normal_to_rgb, render_mesh_pass, render_pbr


def render_views(parts: list[objects.TexturedMesh], out: Path, views: list[cameras.View], spp: int,
                 prefix: str = "") -> list[str]:
    """Shaded, albedo and normal PNGs of the meshes (each with its own material) for each view."""
    written = []
    mi_meshes = [mitsuba_mesh(p) for p in parts]
    v = np.vstack([p.vertices for p in parts])
    f = np.vstack([p.faces + o for p, o in zip(parts, np.cumsum([0] + [len(p.vertices) for p in parts[:-1]]))])
    for k, view in enumerate(views):
        pbr = render_pbr(mi_meshes, view, spp=spp)
        aov = render_mesh_pass(v, f, view)
        tag = f"{prefix}view{k}"
        written.append(str(write_image(out / f"{tag}_shaded.png", to_srgb(pbr["rgb"]))))
        written.append(str(write_image(out / f"{tag}_albedo.png", to_srgb(pbr["albedo"]))))
        written.append(str(write_image(out / f"{tag}_normal.png", normal_to_rgb(aov["normal"], aov["coverage"]))))
    return written


def render(args: argparse.Namespace) -> dict:
    """Render a mesh file, a glTF (each mesh with its own material, as a glTF viewer shows it), a
    built-in object, or a Mitsuba scene XML (through its own sensor, integrator and lights)."""
    if Path(args.mesh).suffix.lower() == ".xml":
        return render_scene_file(args)
    args.size = 512 if args.size is None else args.size
    args.spp = 64 if args.spp is None else args.spp
    if args.size < 8 or args.spp < 1 or args.views < 1:
        raise InputError("render needs --size >= 8, --spp >= 1 and --views >= 1")
    gltf = Path(args.mesh).suffix.lower() in (".glb", ".gltf")
    parts = list(load_glb_parts(args.mesh).values()) if gltf else [load_object(args.mesh)]
    points = np.vstack([p.vertices for p in parts])
    views = cameras.rig(points, n_views=args.views, elevations=(25.0,), resolution=args.size, azimuth_offset=30.0)
    files = render_views(parts, args.out, views, args.spp)
    report = {"mesh": args.mesh, "parts": len(parts), "vertices": int(sum(len(p.vertices) for p in parts)),
              "faces": int(sum(len(p.faces) for p in parts)), "files": files}
    write_json(args.out / "render.json", report)
    if not args.json:
        print(f"wrote {len(files)} images to {args.out}")
    return report


def render_scene_file(args: argparse.Namespace) -> dict:
    """``cm-mitsuba render SCENE.xml``: the scene's first sensor to ``OUT/<scene name>.png``."""
    from .render.scene import load_scene, render_scene

    params = {}
    for item in args.param:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise InputError(f"--param {item!r}: give NAME=VALUE, e.g. --param res=128")
        params[name] = value
    if args.spp is not None and args.spp < 1:
        raise InputError("render needs --spp >= 1")
    scene = load_scene(args.mesh, params)
    if not scene.sensors():
        raise InputError(f"scene {args.mesh} has no sensor to render from; add a <sensor>")
    image = to_srgb(render_scene(scene, args.spp))
    file = write_image(args.out / f"{Path(args.mesh).stem}.png", image)
    report = {"scene": str(args.mesh), "shapes": [s.id() for s in scene.shapes()], "size": list(image.shape[:2]),
              "files": [str(file)]}
    write_json(args.out / "render.json", report)
    if not args.json:
        print(f"wrote {file}")
    return report


def metrics(args: argparse.Namespace) -> dict:
    """Geometry seam metrics; for a fused GLB (parts 'preserved' and 'new') the texture seam metrics too."""
    from .geometry.metrics import seam_metrics

    result, reference = load_mesh(args.result), load_mesh(args.reference)
    band = np.ones(len(result.vertices), bool)
    if args.band:
        band = np.load(args.band).astype(bool)
        if band.shape != (len(result.vertices),):
            raise InputError(f"--band mask has {band.shape} entries; the result has {len(result.vertices)} vertices")
    boolean = load_mesh(args.boolean).vertices if args.boolean else None
    original = load_object(args.original) if args.original else None
    report = seam_metrics(result.vertices, result.faces, band, reference.vertices, reference.faces,
                          boolean_vertices=boolean, original_vertices=None if original is None else original.vertices,
                          seed=args.seed)
    if Path(args.result).suffix.lower() == ".glb":
        report.update(glb_texture_metrics(args.result, original, args.seed))
    if not args.json:
        for key, value in report.items():
            print(f"{key:36s} {value}")
    return report


def glb_texture_metrics(path, original: objects.TexturedMesh | None = None, seed: int = 0) -> dict:
    """Texture seam metrics of a fused GLB (parts 'preserved' and 'new'): first as seen, in renders
    of the GLB by glTF's rules next to the original (:mod:`cm_mitsuba.texture.seam`; needs the
    original), then on surface samples (CIEDE2000 across the seam, colour-distribution distance),
    and whether the preserved texels are bit-identical to the original's."""
    from .mesh.core import sample_surface
    from .texture.metrics import distribution_distance, seam_delta_e
    from .texture.regions import transfer_colors

    parts = load_glb_parts(path)
    if not {"preserved", "new"} <= set(parts):
        return {}
    out = {}
    if original is not None:
        from .texture.seam import closeup_views, render_closeups, seam_figures

        # the seam: where the two parts meet (positions they share)
        shared = np.isin(parts["new"].vertices.view(np.dtype((np.void, 24))),
                         parts["preserved"].vertices.view(np.dtype((np.void, 24))))
        seam = parts["new"].vertices[shared.ravel()]
        if len(seam):
            v = np.vstack([parts["preserved"].vertices, parts["new"].vertices])
            f = np.vstack([parts["preserved"].faces, parts["new"].faces + len(parts["preserved"].vertices)])
            figures = seam_figures(render_closeups(parts, original, closeup_views(seam, v, f), spp=256))
            out.update({f"rendered_{k}": x for k, x in figures.items()})
    points, colors = {}, {}
    for name in ("preserved", "new"):
        part = parts[name]
        points[name] = sample_surface(part.vertices, part.faces, 6000, seed).points
        colors[name] = transfer_colors(points[name], part)
    seam = seam_delta_e(points["new"], colors["new"], points["preserved"], colors["preserved"])
    out.update({"texture_seam_de2000_median": seam["median"], "texture_seam_de2000_p95": seam["p95"],
                "texture_distribution_distance": distribution_distance(colors["new"], colors["preserved"])})
    if original is not None and original.texture is not None and parts["preserved"].texture is not None:
        same = np.round(original.texture.astype(np.float64) * 255).astype(np.uint8)
        out["preserved_texels_identical"] = bool(np.array_equal(
            same, np.round(parts["preserved"].texture * 255).astype(np.uint8)))
    return out


def edit(args: argparse.Namespace) -> dict:
    from .pipeline.run import run_edit
    from .spec import load_spec

    spec = load_spec(args.spec)
    spec.seed = args.seed if args.seed else spec.seed
    out = args.out or Path("out") / args.spec.resolve().parent.name
    result = run_edit(spec, out, progress=not args.quiet, fast=args.fast)
    if not args.json:
        print(f"edit: wrote {len(result.files)} files and report.json to {out}")
        if "scene_edited" in result.report:
            print(f"edited scene: {result.report['scene_edited']}")
        for stage in result.report.get("stages", {}).values():
            for note in stage.get("notes", ()):
                print(f"edit: note: {note}", file=sys.stderr)
    return result.report


#: What ``cm-mitsuba fuse`` writes into its output folder (fnmatch patterns)
FUSE_OUTPUTS = ("fused.ply", "fused.obj", "fused.glb", "boolean.ply", "band.npy", "seam_points.npy",
                "geometry.json", "loss_curve.png", "views/*")


def fuse(args: argparse.Namespace) -> dict:
    """Boolean + Poisson geometry blending of three mesh files; see ``cm-mitsuba fuse --help``."""
    from .edit.align import check_overlap
    from .geometry.boolean import orient_outward
    from .mesh.checks import clean_mesh
    from .errors import InvalidResult
    from .config import GeometryConfig
    from .geometry.blend import fuse_geometry
    from .geometry.outputs import rejection_message, save_geometry_outputs
    from .io.files import check_output_folder, mesh_inputs, protected

    if args.iterations < 0:
        raise InputError("--iterations must be >= 0")
    paths = [args.original, args.region, args.reference]
    meshes = [load_mesh(p) for p in paths]
    inputs = [q for p in paths for q in mesh_inputs(p)]
    check_output_folder(args.out, inputs, FUSE_OUTPUTS)
    original, region, reference = (clean_mesh(m.vertices, m.faces) for m in meshes)
    f_ref, flipped = orient_outward(*reference)
    reference = (reference[0], f_ref)
    check_overlap(*reference, *original, "the reference mesh")
    cfg = GeometryConfig(iterations=args.iterations, progress=not args.quiet, seed=args.seed)
    with protected(inputs):
        boolean, blend = fuse_geometry(original, region, reference, args.operation, cfg)
        report = save_geometry_outputs(args.out, boolean, blend, reference, original)
    if flipped:
        report["notes"].insert(0, f"reference: re-oriented {flipped} of {len(f_ref)} faces that were wound inward")
    for note in report["notes"]:
        print(f"fuse: note: {note}", file=sys.stderr)
    if blend.interrupted:
        raise KeyboardInterrupt        # the best mesh so far is written (geometry.json says interrupted)
    if blend.rejected:
        raise InvalidResult(rejection_message(report))
    if not args.json:
        f, b = report["fused"], report["boolean"]
        print(f"fuse: seam dihedral max {b['dihedral_seam_max']:.1f}° -> {f['dihedral_seam_max']:.1f}°, "
              f"outputs in {args.out}")
    return report


def batch(args: argparse.Namespace) -> dict:
    """Run many edit specs (``cm-mitsuba batch``); see :mod:`cm_mitsuba.pipeline.batch`."""
    from .pipeline.batch import BatchConfig, run_batch

    specs = []
    for p in args.specs:
        specs += sorted(q for q in p.glob("*.json") if q.name != "cases.json") if p.is_dir() else [p]
    if not specs:
        raise InputError(f"no edit specs found in {', '.join(map(str, args.specs))}")
    kwargs = {} if args.cpus_per_task is None else {"cpus_per_task": args.cpus_per_task}
    cfg = BatchConfig(fast=args.fast, metrics=not args.no_metrics, timeout=args.timeout, ray=args.ray,
                      address=args.address, scorers=tuple(args.scorer), progress=not args.quiet, **kwargs)
    summary = run_batch(specs, args.out, cfg)
    if not args.json:
        print(f"batch: {summary['cases']} cases, {summary['failures']} not ok ({summary['runner']}); "
              f"summary in {args.out / 'summary.json'}, pictures in {args.out / 'index.html'}")
    summary.pop("records")
    return summary


def demo(args: argparse.Namespace) -> dict:
    """The default edit on the built-in textured cube: insert a part with the procedural backends."""
    from .pipeline.run import run_edit
    from .spec import Camera, EditSpec

    size = 256 if args.fast else 512
    spec = EditSpec(mesh="builtin:cube", operation="insert", prompt="add a handle-like cylinder on top",
                    camera=Camera(origin=(2.4, 2.0, 2.8), width=size, height=size),
                    fusion={"kind": "cylinder", "direction": [0.35, 1.0, 0.25], "size": 0.22}, seed=args.seed)
    result = run_edit(spec, args.out, progress=not args.quiet, fast=args.fast)
    if not args.json:
        print(f"demo: wrote {len(result.files)} files and report.json to {args.out}")
    return result.report
