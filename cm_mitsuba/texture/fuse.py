"""Texture fusion of the fused mesh: regions → initial colours → harmonisation → bake → GLB.

M_t^pr keeps M_o's UVs and texels; M_t^new takes its initial colours (base
colour, roughness, metallic) from the aligned generated mesh M_e — and from M_o
where the new surface still lies on M_o's — is harmonised against M_t^pr
(:func:`cm_mitsuba.texture.harmonize.harmonize_texture`) and baked into its own atlas
(:mod:`cm_mitsuba.texture.bake`, written by :mod:`cm_mitsuba.texture.export`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import TextureConfig
from ..io.files import load_glb_parts, write_image, write_json
from ..mesh.core import face_normals, sample_surface, within
from ..mesh.objects import TexturedMesh
from .bake import bake_new_region
from .export import export_glb
from .harmonize import HarmonizationResult, harmonize_texture
from .metrics import texture_report
from .regions import (TextureRegions, closest_surface_points, project_reference_image, texture_regions,
                      transfer_colors)
from .seam import closeup_views
from .targets import albedo_targets


def _faded(kept: np.ndarray, generated: np.ndarray, off: np.ndarray) -> np.ndarray:
    """The initial colours: new surface that still lies on M_o (the re-made band away from the
    fillet) keeps M_o's texture ``kept``; it fades into the ``generated`` colours over ``blend``
    of distance from M_o's surface (``off`` = :meth:`_Colours.off_original`, 0 to 1)."""
    w = np.asarray(off, np.float64)[:, None]
    return ((1 - w) * kept + w * generated).astype(np.float32)


def _stopwatch():
    """A ``lap()`` giving the seconds since the previous lap (or the start), to 1 ms."""
    clock = [time.perf_counter()]

    def lap() -> float:
        clock.append(time.perf_counter())
        return round(clock[-1] - clock[-2], 3)

    return lap


@dataclass(frozen=True)
class _Samples:
    """The surface samples harmonisation works on: M_t^new's and the preserved palette's."""

    new_faces: np.ndarray      # (F,3) fused faces of M_t^new
    palette_faces: np.ndarray  # fused faces of M_t^pr the palette is drawn from
    new_points: np.ndarray     # (samples,3) on M_t^new
    new_normals: np.ndarray    # their face normals
    pr_points: np.ndarray      # (1.5 samples,3) on the palette faces


def _sample(fused_vertices: np.ndarray, fused_faces: np.ndarray, regions: TextureRegions, samples: int,
            seed: int, palette: float | None, diag: float) -> _Samples:
    """``samples`` points of M_t^new (``seed``) and 1.5x as many of M_t^pr's palette (``seed + 1``)."""
    new_f = fused_faces[regions.new_faces]
    pr_f = fused_faces[regions.preserved_faces]
    new = sample_surface(fused_vertices, new_f, samples, seed)
    new_points, new_normals = new.points, face_normals(fused_vertices, new_f)[new.faces]
    # The preserved palette the new region is matched to: M_t^pr around it (within `palette` of the
    # diagonal), so an edit on one face of an object matches that face, not the whole object.
    if palette is not None:
        near = within(fused_vertices[pr_f].mean(axis=1), new_points, palette * diag)
        if near.sum() >= 50:
            pr_f = pr_f[near]
    pr_points = sample_surface(fused_vertices, pr_f, int(1.5 * samples), seed + 1).points
    return _Samples(new_f, pr_f, new_points, new_normals, pr_points)


class _Colours:
    """The colour sources of M_t^new as functions of 3D points, since they are evaluated at the
    samples, at the image targets' pixels and, for the bake, at every texel."""

    def __init__(self, fused_vertices: np.ndarray, fused_faces: np.ndarray, original: TexturedMesh,
                 reference: TexturedMesh, diag: float, blend: float, on_original: float,
                 image_projection: tuple | None):
        self.fused_vertices, self.fused_faces = fused_vertices, fused_faces
        self.original, self.reference, self.image_projection = original, reference, image_projection
        self.diag, self.blend, self.on_original = diag, blend, on_original
        self.fused_normals = face_normals(fused_vertices, fused_faces)   # only their sign is used

    def off_original(self, points: np.ndarray) -> np.ndarray:
        """0 on M_o's surface (within ``on_original`` of it: the re-made band where the reference
        keeps M_o's shape), rising to 1 over ``blend`` of the diagonal beyond."""
        _, _, d2 = closest_surface_points(points, self.original.vertices, self.original.faces)
        return np.clip((np.sqrt(d2) - self.on_original * self.diag) / (self.blend * self.diag), 0.0, 1.0)

    def generated(self, points: np.ndarray) -> np.ndarray:
        """The new colours at ``points``: M_e's (or the edited image's where its camera sees them)."""
        colors = transfer_colors(points, self.reference, pbr=True)
        if self.image_projection is not None:
            image, view = self.image_projection
            face, _, _ = closest_surface_points(points, self.fused_vertices, self.fused_faces)
            normals = self.fused_normals[face]
            rgb, seen = project_reference_image(points, normals, image, view,
                                                occluder=(self.fused_vertices, self.fused_faces))
            colors[seen, :3] = rgb[seen, :3]
        return colors

    def kept(self, points: np.ndarray) -> np.ndarray:
        return transfer_colors(points, self.original, pbr=True)

    def initial(self, points: np.ndarray, off: np.ndarray) -> np.ndarray:
        return _faded(self.kept(points), self.generated(points), off)

    def harmonised(self, result: HarmonizationResult):
        """The field to bake: per texel, the full-detail initial colours plus the harmonising
        residual field (the samples alone would blur texture detail finer than their spacing),
        gated the same way."""
        def field(p: np.ndarray) -> np.ndarray:
            off = self.off_original(p)
            return np.clip(self.initial(p, off) + off[:, None] * result.residual.eval_numpy(p), 0.0, 1.0)

        return field


def _image_targets(fused_vertices: np.ndarray, fused_faces: np.ndarray, regions: TextureRegions,
                   sampled: _Samples, colours: _Colours, image_views: int, image_size: int) -> tuple:
    """The image-space targets of harmonisation: the rendered passes around the seam, Γ-blended
    (:mod:`cm_mitsuba.texture.targets`), as ``(points, initial colours, freedom, targets)``."""
    is_new = np.zeros(len(fused_faces), bool)
    is_new[regions.new_faces] = True
    seam = fused_vertices[np.intersect1d(sampled.new_faces.ravel(), sampled.palette_faces.ravel())]
    # views other than the close-ups the seam figures are measured from
    views = closeup_views(seam if len(seam) else sampled.new_points, fused_vertices, fused_faces,
                          views=image_views, size=image_size, elevations=(35.0, 70.0), azimuth_offset=30.0)
    t = albedo_targets(fused_vertices, fused_faces, is_new, views, colours.off_original, colours.kept,
                       colours.generated)
    return (t.points, _faded(t.kept, t.generated, t.freedom), t.freedom, t.colors)


def _report(sampled: _Samples, new_colors: np.ndarray, pr_colors: np.ndarray, result: HarmonizationResult,
            regions: TextureRegions, seconds: dict) -> dict:
    """The texture metrics before and after harmonisation, the face counts and the timings."""
    report = texture_report(sampled.new_points, new_colors, result.colors, sampled.pr_points, pr_colors)
    report["interrupted"] = result.interrupted
    report.update(preserved_faces=len(regions.preserved_faces), new_faces=len(regions.new_faces), timings=seconds)
    return report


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
    lap = _stopwatch()
    regions = texture_regions(fused_vertices, fused_faces, original)
    if len(regions.preserved_faces) == 0 or len(regions.new_faces) == 0:
        raise ValueError(f"fuse_texture: {regions!r}: texture fusion needs faces kept exactly from the original "
                         "and new faces; pass the fused mesh as produced (vertex coordinates bit-identical)")
    diag = float(np.linalg.norm(fused_vertices.max(0) - fused_vertices.min(0)))
    sampled = _sample(fused_vertices, fused_faces, regions, samples, seed, palette, diag)
    colours = _Colours(fused_vertices, fused_faces, original, reference, diag, blend, on_original,
                       image_projection)
    freedom = colours.off_original(sampled.new_points)
    new_colors = colours.initial(sampled.new_points, freedom)
    pr_colors = transfer_colors(sampled.pr_points, original, pbr=True)
    seconds = {"transfer": lap()}
    cfg = config or TextureConfig()
    image = None
    if cfg.theta_image > 0:
        image = _image_targets(fused_vertices, fused_faces, regions, sampled, colours, image_views, image_size)
        seconds["image_targets"] = lap()
    # Harmonisation acts where the surface is new; on M_o's surface it keeps M_o's texture.
    result = harmonize_texture(sampled.new_points, new_colors, sampled.pr_points, pr_colors, sampled.new_normals,
                               cfg, freedom=freedom, image=image)
    seconds["harmonise"] = lap()
    atlas = bake_new_region(fused_vertices, sampled.new_faces, colours.harmonised(result),
                            texture_size=texture_size, max_size=4 * texture_size)
    seconds["bake"] = lap()
    export_glb(out / "fused.glb", fused_vertices, fused_faces, regions, original, atlas.uv, atlas.image,
               on_original=on_original)
    seconds["export"] = lap()
    write_image(out / "texture" / "new_base_color.png", atlas.image[..., :3])
    report = _report(sampled, new_colors, pr_colors, result, regions, seconds)
    write_json(out / "texture" / "texture.json", report)
    return list(load_glb_parts(out / "fused.glb").values()), report
