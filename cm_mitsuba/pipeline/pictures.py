"""The pictures of an edit: before/after renders under the same lights, normal maps, the
geometry (dihedral angle) and texture (CIEDE2000) heat maps, and ``summary.png`` that puts them
side by side. They are drawn from the files and results of the stages; they decide nothing."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..edit.backends import reference_view
from ..io.color import to_srgb
from ..io.files import read_image, write_image
from ..render import cameras
from ..render.passes import captioned, mitsuba_mesh, normal_to_rgb, render_mesh_pass, render_pbr
from ..spec import EditSpec
from ..texture.seam import delta_e_map

__all__ = ["edit_pictures", "seam_heatmap", "write_summary"]


def edit_pictures(out: Path, original, fused, boolean, blend, spec: EditSpec, spp: int) -> list[str]:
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


#: Height of the summary's close-up row; the reference-view row above it is twice as high, so
#: that its three square panels are as wide as the six below
SUMMARY_HEIGHT = 192


def write_summary(out: Path) -> Path:
    """summary.png, captioned: reference | edited | fused (reference view), then the close-up
    before | after (same view, same lights) | normals (Boolean, blended) | seam heat map
    (dihedral angles) | texture heat map (CIEDE2000 of after against before); both rows as wide."""
    def row(panels: list[tuple[str, str]], height: int) -> np.ndarray:
        return np.concatenate([captioned(read_image(out / name), caption, height) for name, caption in panels], axis=1)

    bottom = row([("before_closeup.png", "close-up, before"), ("after_closeup.png", "after"),
                  ("normals_closeup.png", "normals: Boolean | blended"),
                  ("seam_heatmap_closeup.png", "dihedral: 0 blue, 60+ deg red"),
                  ("texture_heatmap_closeup.png", "dE00 to before: 0 blue, 10+ red")], SUMMARY_HEIGHT)
    top = row([("reference.png", "before (reference view)"), ("edited.png", "edited image"),
               ("after_reference.png", "after: the fused GLB")], 2 * SUMMARY_HEIGHT)
    width = max(top.shape[1], bottom.shape[1])
    pad = lambda a: np.pad(a, ((0, 0), (0, width - a.shape[1]), (0, 0)), constant_values=1.0)  # noqa: E731
    return write_image(out / "summary.png", np.concatenate([pad(top), pad(bottom)], axis=0))
