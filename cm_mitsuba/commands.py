"""What each ``cm-mitsuba`` subcommand does; :mod:`cm_mitsuba.cli` parses and reports."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from . import cameras, objects
from .io import InputError, load_mesh, load_object, write_image, write_json
from .render import mitsuba_mesh, normal_to_rgb, render_mesh_pass, render_pbr, to_srgb


def render_views(mesh: objects.TexturedMesh, out: Path, views: list[cameras.View], spp: int,
                 prefix: str = "") -> list[str]:
    """Shaded, albedo and normal PNGs of ``mesh`` for each view; returns the files written."""
    written = []
    mi_mesh = mitsuba_mesh(mesh)
    for k, view in enumerate(views):
        pbr = render_pbr(mi_mesh, view, spp=spp)
        aov = render_mesh_pass(mesh.vertices, mesh.faces, view)
        tag = f"{prefix}view{k}"
        written.append(str(write_image(out / f"{tag}_shaded.png", to_srgb(pbr["rgb"]))))
        written.append(str(write_image(out / f"{tag}_albedo.png", to_srgb(pbr["albedo"]))))
        written.append(str(write_image(out / f"{tag}_normal.png", normal_to_rgb(aov["normal"], aov["coverage"]))))
    return written


def render(args: argparse.Namespace) -> dict:
    mesh = load_object(args.mesh)
    if args.size < 8 or args.spp < 1 or args.views < 1:
        raise InputError("render needs --size >= 8, --spp >= 1 and --views >= 1")
    views = cameras.rig(mesh.vertices, n_views=args.views, elevations=(25.0,), resolution=args.size,
                        azimuth_offset=30.0)
    files = render_views(mesh, args.out, views, args.spp)
    report = {"mesh": args.mesh, "vertices": len(mesh.vertices), "faces": len(mesh.faces), "files": files}
    write_json(args.out / "render.json", report)
    if not args.json:
        print(f"wrote {len(files)} images to {args.out}")
    return report


def metrics(args: argparse.Namespace) -> dict:
    """Geometry seam metrics; for a fused GLB (parts 'preserved' and 'new') the texture seam metrics too."""
    from .metrics import seam_metrics

    result, reference = load_mesh(args.result), load_mesh(args.reference)
    band = np.ones(len(result.vertices), bool)
    if args.band:
        band = np.load(args.band).astype(bool)
        if band.shape != (len(result.vertices),):
            raise InputError(f"--band mask has {band.shape} entries; the result has {len(result.vertices)} vertices")
    boolean = load_mesh(args.boolean).vertices if args.boolean else None
    original = load_mesh(args.original) if args.original else None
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
    """Texture seam metrics of a fused GLB: ΔE2000 across the seam, colour-distribution distance,
    and (given the original) whether the preserved texels are bit-identical to it."""
    from .export import load_glb_back
    from .texture_fuse import sample_faces
    from .texture_metrics import distribution_distance, seam_delta_e
    from .texture_regions import transfer_colors

    parts = load_glb_back(path)
    if not {"preserved", "new"} <= set(parts):
        return {}
    points, colors = {}, {}
    for name in ("preserved", "new"):
        part = parts[name]
        points[name], _ = sample_faces(part.vertices, part.faces, 6000, seed)
        colors[name] = transfer_colors(points[name], part)
    seam = seam_delta_e(points["new"], colors["new"], points["preserved"], colors["preserved"])
    out = {"texture_seam_de2000_median": seam["median"], "texture_seam_de2000_p95": seam["p95"],
           "texture_distribution_distance": distribution_distance(colors["new"], colors["preserved"])}
    if original is not None and original.texture is not None and parts["preserved"].texture is not None:
        same = np.round(original.texture * 255).astype(np.uint8)
        out["preserved_texels_identical"] = bool(np.array_equal(
            same, np.round(parts["preserved"].texture * 255).astype(np.uint8)))
    return out


def edit(args: argparse.Namespace) -> dict:
    from .pipeline import run_edit
    from .spec import load_spec

    spec = load_spec(args.spec)
    spec.seed = args.seed if args.seed else spec.seed
    out = args.out or Path("out") / args.spec.resolve().parent.name
    result = run_edit(spec, out, progress=not args.quiet, fast=args.fast)
    if not args.json:
        print(f"edit: wrote {len(result.files)} files and report.json to {out}")
    return result.report


def fuse(args: argparse.Namespace) -> dict:
    from .boolean import clean_mesh, orient_outward
    from .errors import InvalidResult
    from .geometry_blend import BlendConfig, fuse_geometry
    from .geometry_outputs import rejection_message, save_geometry_outputs

    meshes = [load_mesh(p) for p in (args.original, args.region, args.reference)]
    original, region, reference = (clean_mesh(m.vertices, m.faces) for m in meshes)
    f_ref, flipped = orient_outward(*reference)
    reference = (reference[0], f_ref)
    if args.iterations < 0:
        raise InputError("--iterations must be >= 0")
    cfg = BlendConfig(iterations=args.iterations, progress=not args.quiet, seed=args.seed)
    boolean, blend = fuse_geometry(original, region, reference, args.operation, cfg)
    report = save_geometry_outputs(args.out, boolean, blend, reference, original)
    if flipped:
        report["notes"].insert(0, f"reference: re-oriented {flipped} of {len(f_ref)} faces that were wound inward")
    for note in report["notes"]:
        print(f"fuse: note: {note}", file=sys.stderr)
    if blend.rejected:
        raise InvalidResult(rejection_message(report))
    if not args.json:
        f, b = report["fused"], report["boolean"]
        print(f"fuse: seam dihedral max {b['dihedral_seam_max']:.1f}° -> {f['dihedral_seam_max']:.1f}°, "
              f"outputs in {args.out}")
    return report


def batch(args: argparse.Namespace) -> dict:
    """Run many edit specs (``cm-mitsuba batch``); see :mod:`cm_mitsuba.batch`."""
    from .batch import BatchConfig, run_batch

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
    from .pipeline import run_edit
    from .spec import Camera, EditSpec

    size = 256 if args.fast else 512
    spec = EditSpec(mesh="builtin:cube", operation="insert", prompt="add a handle-like cylinder on top",
                    camera=Camera(origin=(2.4, 2.0, 2.8), width=size, height=size),
                    fusion={"kind": "cylinder", "direction": [0.35, 1.0, 0.25], "size": 0.22}, seed=args.seed)
    result = run_edit(spec, args.out, progress=not args.quiet, fast=args.fast)
    if not args.json:
        print(f"demo: wrote {len(result.files)} files and report.json to {args.out}")
    return result.report
