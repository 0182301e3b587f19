"""Texture fusion of the fused mesh: regions → initial colours → harmonisation → bake → GLB.

M_t^pr keeps M_o's UVs and texels; M_t^new takes its initial colours (base
colour, roughness, metallic) from the aligned generated mesh M_e — and from M_o
where the new surface still lies on M_o's — is harmonised against M_t^pr
(:func:`cm_mitsuba.texture.harmonize.harmonize_texture`) and baked into its own atlas.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .bake import bake_new_region, export_glb, load_glb_back
from ..io.files import write_image, write_json
from ..mesh.core import face_normals, sample_surface, within
from ..mesh.objects import TexturedMesh
from ..config import TextureConfig
from .harmonize import harmonize_texture
from .metrics import texture_report
from .regions import closest_surface_points, project_reference_image, texture_regions, transfer_colors
from .seam import closeup_views
from .targets import albedo_targets


def _faded(kept: np.ndarray, generated: np.ndarray, off: np.ndarray) -> np.ndarray:
    """The initial colours: new surface that still lies on M_o (the re-made band away from the
    fillet) keeps M_o's texture ``kept``; it fades into the ``generated`` colours over ``blend``
    of distance from M_o's surface (``off`` = ``off_original(points)``, 0 to 1)."""
    w = np.asarray(off, np.float64)[:, None]
    return ((1 - w) * kept + w * generated).astype(np.float32)


def fuse_texture(fused_vertices: np.ndarray, fused_faces: np.ndarray, original: TexturedMesh,
                 reference: TexturedMesh, out: str | Path, config: TextureConfig | None = None,
                 texture_size: int = 1024, samples: int = 16000, seed: int = 0,
                 blend: float = 0.01, on_original: float = 0.002, image_projection: tuple | None = None,
                 palette: float | None = 0.3, image_views: int = 6,
                 image_size: int = 128) -> tuple[list[TexturedMesh], dict]:
    """Harmonise and bake M_t^new; write ``fused.glb`` and the atlas into ``out``.

    New surface within ``on_original`` (x diagonal) of M_o keeps M_o's texture exactly;
    beyond, M_e's colours fade in over ``blend`` and harmonisation acts with them, through a
    residual field fitted at ``samples`` points of M_t^new (each step draws fixed-size batches
    from them, so more cost little). With 4000 the residual was free between the few samples
    along an inserted part's foot and the boundary term left saturated speckles there in the
    bake (the demo's cylinder: ``albedo_speckle`` 0.0071, against 0.0037 for the colours before
    harmonisation and 0.0027 with 16000).
    ``image_projection=(edited_image, view)`` takes the new region's initial base
    colour from the edited reference image where the camera sees it (M_e's colours
    elsewhere), instead of from M_e alone. With ``config.theta_image`` > 0, ``image_views``
    close-ups of ``image_size`` pixels around the seam give the image-space targets
    (:mod:`cm_mitsuba.texture.targets`). Returns the GLB's parts read back (for
    rendering) and the texture metrics before and after harmonisation.
    """
    out = Path(out)
    clock = [time.perf_counter()]

    def lap() -> float:
        clock.append(time.perf_counter())
        return round(clock[-1] - clock[-2], 3)

    regions = texture_regions(fused_vertices, fused_faces, original)
    if len(regions.preserved_faces) == 0 or len(regions.new_faces) == 0:
        raise ValueError(f"fuse_texture: {regions!r}: texture fusion needs faces kept exactly from the original "
                         "and new faces; pass the fused mesh as produced (vertex coordinates bit-identical)")
    new_f = fused_faces[regions.new_faces]
    pr_f = fused_faces[regions.preserved_faces]
    diag = float(np.linalg.norm(fused_vertices.max(0) - fused_vertices.min(0)))
    new = sample_surface(fused_vertices, new_f, samples, seed)
    new_points, new_normals = new.points, face_normals(fused_vertices, new_f)[new.faces]
    # The preserved palette the new region is matched to: M_t^pr around it (within `palette` of the
    # diagonal), so an edit on one face of an object matches that face, not the whole object.
    if palette is not None:
        near = within(fused_vertices[pr_f].mean(axis=1), new_points, palette * diag)
        if near.sum() >= 50:
            pr_f = pr_f[near]
    pr_points = sample_surface(fused_vertices, pr_f, int(1.5 * samples), seed + 1).points
    fused_normals = face_normals(fused_vertices, fused_faces)   # only their sign is used

    def off_original(points: np.ndarray) -> np.ndarray:
        """0 on M_o's surface (within ``on_original`` of it: the re-made band where the reference
        keeps M_o's shape), rising to 1 over ``blend`` of the diagonal beyond."""
        _, _, d2 = closest_surface_points(points, original.vertices, original.faces)
        return np.clip((np.sqrt(d2) - on_original * diag) / (blend * diag), 0.0, 1.0)

    def generated(points: np.ndarray) -> np.ndarray:
        """The new colours at ``points``: M_e's (or the edited image's where its camera sees them)."""
        colors = transfer_colors(points, reference, pbr=True)
        if image_projection is not None:
            image, view = image_projection
            face, _, _ = closest_surface_points(points, fused_vertices, fused_faces)
            normals = fused_normals[face]
            rgb, seen = project_reference_image(points, normals, image, view,
                                                occluder=(fused_vertices, fused_faces))
            colors[seen, :3] = rgb[seen, :3]
        return colors

    def kept(points: np.ndarray) -> np.ndarray:
        return transfer_colors(points, original, pbr=True)

    def initial(points: np.ndarray, off: np.ndarray) -> np.ndarray:
        return _faded(kept(points), generated(points), off)

    freedom = off_original(new_points)
    new_colors = initial(new_points, freedom)
    pr_colors = transfer_colors(pr_points, original, pbr=True)
    seconds = {"transfer": lap()}
    cfg = config or TextureConfig()
    image = None
    if cfg.theta_image > 0:
        # the rendered passes around the seam, Γ-blended (texture_targets); views other than the
        # close-ups the seam figures are measured from
        is_new = np.zeros(len(fused_faces), bool)
        is_new[regions.new_faces] = True
        seam = fused_vertices[np.intersect1d(new_f.ravel(), pr_f.ravel())]
        views = closeup_views(seam if len(seam) else new_points, fused_vertices, fused_faces, views=image_views,
                              size=image_size, elevations=(35.0, 70.0), azimuth_offset=30.0)
        t = albedo_targets(fused_vertices, fused_faces, is_new, views, off_original, kept, generated)
        image = (t.points, _faded(t.kept, t.generated, t.freedom), t.freedom, t.colors)
        seconds["image_targets"] = lap()
    # Harmonisation acts where the surface is new; on M_o's surface it keeps M_o's texture.
    result = harmonize_texture(new_points, new_colors, pr_points, pr_colors, new_normals, cfg,
                               freedom=freedom, image=image)
    seconds["harmonise"] = lap()
    # Baked per texel from the full-detail initial colours plus the harmonising residual field
    # (the samples alone would blur texture detail finer than their spacing), gated the same way.
    def field(p: np.ndarray) -> np.ndarray:
        off = off_original(p)
        return np.clip(initial(p, off) + off[:, None] * result.residual.eval_numpy(p), 0.0, 1.0)

    atlas = bake_new_region(fused_vertices, new_f, field, texture_size=texture_size, max_size=4 * texture_size)
    seconds["bake"] = lap()
    export_glb(out / "fused.glb", fused_vertices, fused_faces, regions, original, atlas.uv, atlas.image)
    seconds["export"] = lap()
    write_image(out / "texture" / "new_base_color.png", atlas.image[..., :3])
    report = texture_report(new_points, new_colors, result.colors, pr_points, pr_colors)
    report["interrupted"] = result.interrupted
    report.update(preserved_faces=len(regions.preserved_faces), new_faces=len(regions.new_faces), timings=seconds)
    write_json(out / "texture" / "texture.json", report)
    return list(load_glb_back(out / "fused.glb").values()), report
