"""Metrics of one finished edit, read from the files the run wrote (never from memory).

=====================  ===================================================================
``geometry/fused.ply`` the result: validity, what of M_o survived verbatim, the band
``geometry/boolean.py`` the plain Boolean, the baseline every seam figure is compared with
``aligned.ply``        the reference M_e in M_o's frame (with the generator's colours)
``geometry/seam_points.npy``, ``geometry/geometry.json``  V_in and the radii eps0 / eps1
``fused.glb``          read back by glTF's rules and rendered with Mitsuba
``before_*.png`` / ``after_*.png`` / ``report.json``  what the pipeline showed and timed
=====================  ===================================================================

Geometry (all lengths relative to M_o's bounding-box diagonal):

* ``valid``: closed, edge-manifold, consistently oriented, no new self-intersections
  (:func:`~cm_mitsuba.boolean.new_defects`); ``self_intersecting_pairs`` counts them all.
* ``verbatim_far``: share of M_o's faces farther than eps0 from V_in found verbatim (faces
  inside an edited region, ``region_*.ply``, are removed by the edit and not counted).
* ``band_normal_p95`` / ``_mean`` (degrees): on the band (result faces within eps1 of V_in),
  area-weighted angle between the result's face normal and M_e's interpolated normal at
  the closest point: tessellation-independent, unlike dihedral angles. ``boolean_*`` the
  same on the Boolean's band.
* ``band_chamfer``: mean distance from the band to M_e's surface; ``band_chamfer_ratio``
  divides it by the Boolean's.
* ``dihedral_seam_max``: largest dihedral angle of the result within 2% of V_in, next to
  ``reference_dihedral_seam_max``, M_e's own there, and the Boolean's.
* ``coincident_deviation_mean``: where M_e coincides with M_o inside the band (within 0.2%),
  the mean angle between the result's normals and M_o's (the band must not damage it).
* ``removed_volume``: share of M_o's volume the edit removed (deletions remove a part).

Texture (close-up renders of the GLB and of M_o under the same lights, from ``views`` views
around the seam, and texture look-ups):

* ``seam_de_median`` / ``_p95``: CIEDE2000 between adjacent pixels on either side of the
  preserved/new boundary (same surface: depths agree), and ``seam_de_original_median``, the
  same pixel pairs in the original's render.
* ``ring_gap``: rendered L* of the ring 1-4 px inside the new region minus the ring 1-4 px
  outside it (the largest magnitude over the views).
* ``on_original_de_median`` / ``_p95``: where new surface still lies on M_o, CIEDE2000
  between the new material's base colour and M_o's texture at the same points.
* ``detail_kept``: share of M_e's lightness detail the inserted part's colours keep.
* ``niqe_before`` / ``niqe_after``: NIQE of the pipeline's close-up renders of M_o and of the
  result (``before_closeup.png`` / ``after_closeup.png``); optional scorers (CLIP, NIMA: see
  :mod:`.scorers`) likewise.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..boolean import clean_mesh, new_defects, orient_outward, signed_volume
from ..color import delta_e2000, lab_from_srgb, to_srgb
from ..io import InputError, load_glb_parts, load_mesh, read_image
from ..mesh import face_normals, sample_surface, verbatim_faces, vertex_normals
from ..metrics import dihedral_angles, mesh_validity
from ..objects import TexturedMesh

SEAM_RADIUS = 0.02       # x diagonal: "at the seam", for dihedral angles
COINCIDENT = 0.002       # x diagonal: M_e within this of M_o counts as the same surface
ON_ORIGINAL = 0.001      # x diagonal: new surface this close to M_o still lies on it


class CaseFiles:
    """The files of one run that the metrics read; a missing one is named in the error."""

    NEEDED = ("geometry/fused.ply", "geometry/boolean.ply", "geometry/seam_points.npy", "geometry/geometry.json",
              "aligned.ply", "report.json")

    def __init__(self, folder):
        self.folder = Path(folder)
        missing = [n for n in self.NEEDED if not (self.folder / n).is_file()]
        if missing:
            raise InputError(f"{self.folder} lacks {', '.join(missing)}: not a finished cm-mitsuba edit folder")

    def __getattr__(self, name: str) -> Path:
        return self.folder / {"fused": "geometry/fused.ply", "boolean": "geometry/boolean.ply",
                              "seam": "geometry/seam_points.npy", "geometry": "geometry/geometry.json",
                              "reference": "aligned.ply", "report": "report.json", "glb": "fused.glb"}[name]

    def __repr__(self) -> str:
        return f"CaseFiles({str(self.folder)!r})"


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Degrees between rows of two arrays of vectors (not necessarily unit)."""
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-300)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-300)
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


def _closest(points: np.ndarray, v: np.ndarray, f: np.ndarray):
    """(distance, face, barycentric, closest point) on a mesh, per point (libigl's AABB tree)."""
    import igl

    from ..texture_regions import _barycentric

    d2, face, closest = igl.point_mesh_squared_distance(np.ascontiguousarray(points, np.float64), v, f)
    face, closest = np.asarray(face, np.int64), np.asarray(closest)
    return np.sqrt(np.maximum(d2, 0)), face, _barycentric(closest, v[f[face]]), closest


def _band_faces(v: np.ndarray, f: np.ndarray, seam: np.ndarray, radius: float) -> np.ndarray:
    return cKDTree(seam).query(v[f].mean(axis=1))[0] < radius


def _band_figures(v, f, band, ref_v, ref_f, ref_n, orig, diag, samples, seed) -> dict:
    """Normal deviation to M_e, distance to M_e and, where M_e lies on M_o, deviation to M_o."""
    if not band.any():
        return {"normal_p95": float("nan"), "normal_mean": float("nan"), "chamfer": float("nan"),
                "coincident_mean": float("nan")}
    fb = f[band]
    s = sample_surface(v, fb, samples, seed)
    n = face_normals(v, fb)[s.faces]
    dist, face, bary, on_ref = _closest(s.points, ref_v, ref_f)
    ref_normal = np.einsum("nk,nkd->nd", bary, ref_n[ref_f[face]])
    dev = _angles(n, ref_normal)
    out = {"normal_p95": float(np.percentile(dev, 95)), "normal_mean": float(dev.mean()),
           "chamfer": float(dist.mean() / diag)}
    # where the reference coincides with M_o (its closest point lies on M_o), the result must reproduce M_o
    o_v, o_f, o_n = orig
    d_eo, face_o, bary_o, _ = _closest(on_ref, o_v, o_f)
    same = d_eo < COINCIDENT * diag
    out["coincident_mean"] = float(_angles(n[same], np.einsum("nk,nkd->nd", bary_o[same], o_n[o_f[face_o[same]]]))
                                   .mean()) if same.sum() >= 20 else float("nan")
    return out


def geometry_metrics(files: CaseFiles, original: TexturedMesh, samples: int = 20_000, seed: int = 0) -> dict:
    """The geometry figures of one run (see the module docstring), from its files."""
    v_o, f_o = clean_mesh(original.vertices, original.faces)
    diag = float(np.linalg.norm(v_o.max(0) - v_o.min(0)))
    fused, boolean, ref = (load_mesh(p) for p in (files.fused, files.boolean, files.reference))
    ref_v, ref_f = clean_mesh(ref.vertices, ref.faces)
    ref_f, _ = orient_outward(ref_v, ref_f)
    ref_n = vertex_normals(ref_v, ref_f)
    seam = np.load(files.seam)
    radii = json.loads(files.geometry.read_text())
    eps0, eps1 = float(radii["eps0"]), float(radii["eps1"])

    out: dict = {}
    validity = mesh_validity(fused.vertices, fused.faces)
    defects = new_defects(fused.vertices, fused.faces, v_o, f_o)
    out.update(valid=not defects, defects=defects, watertight=validity["watertight"],
               manifold=validity["edge_manifold"], self_intersecting_pairs=validity["self_intersecting_pairs"])
    far = (cKDTree(seam).query(v_o)[0] >= eps0)[f_o].all(axis=1)
    for region in sorted(files.folder.glob("region_*.ply")):    # faces the edit removes are not "kept"
        import igl

        r = load_mesh(region)
        far &= igl.winding_number(r.vertices, r.faces, v_o[f_o].mean(axis=1)) < 0.5
    match = verbatim_faces(fused.vertices, fused.faces, v_o, f_o)[0]
    out["far_faces"] = int(far.sum())
    out["verbatim_far"] = float(np.isin(np.flatnonzero(far), match).mean()) if far.any() else 1.0

    orig = (v_o, f_o, vertex_normals(v_o, f_o))
    for name, mesh in (("", fused), ("boolean_", boolean)):
        band = _band_faces(mesh.vertices, mesh.faces, seam, eps1)
        figures = _band_figures(mesh.vertices, mesh.faces, band, ref_v, ref_f, ref_n, orig, diag, samples, seed)
        out.update({f"{name}band_{k}" if k != "coincident_mean" else f"{name}coincident_deviation_mean": val
                    for k, val in figures.items()})
    out["band_chamfer_ratio"] = out["band_chamfer"] / max(out["boolean_band_chamfer"], 1e-12)

    tree = cKDTree(seam)
    for name, (v, f) in (("", (fused.vertices, fused.faces)), ("boolean_", (boolean.vertices, boolean.faces)),
                         ("reference_", (ref_v, ref_f))):
        angles = dihedral_angles(v, f)
        near = tree.query(v[angles.edges].mean(axis=1))[0] < SEAM_RADIUS * diag
        out[f"{name}dihedral_seam_max"] = float(angles.degrees[near].max()) if near.any() else 0.0
        in_band = tree.query(v[angles.edges].mean(axis=1))[0] < eps1
        out[f"{name}dihedral_band_p95"] = float(np.percentile(angles.degrees[in_band], 95)) if in_band.any() else 0.0
    out["removed_volume"] = 1.0 - signed_volume(fused.vertices, fused.faces) / signed_volume(v_o, f_o)
    return out


# ----------------------------------------------------------------------------------------
# Texture, seen in renders of the GLB
# ----------------------------------------------------------------------------------------

def _parts(files: CaseFiles) -> dict[str, TexturedMesh]:
    if not files.glb.is_file():
        raise InputError(f"{files.folder} has no fused.glb: the texture stage did not finish")
    parts = load_glb_parts(files.glb)
    if "preserved" not in parts and "new" not in parts:
        raise InputError(f"{files.glb} holds neither a 'preserved' nor a 'new' mesh: not a cm-mitsuba GLB")
    return parts


def closeup_views(seam: np.ndarray, vertices: np.ndarray, faces: np.ndarray, views: int = 3, size: int = 256):
    """Cameras around the seam, looking at it from outside along its mean normal."""
    from ..cameras import rig

    normal = vertex_normals(vertices, faces)[cKDTree(vertices).query(seam)[1]].sum(axis=0)
    normal = normal / max(np.linalg.norm(normal), 1e-12)
    diag = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    around = vertices[cKDTree(seam).query(vertices)[0] < 0.12 * diag]
    return rig(around if len(around) else seam, n_views=views, elevations=(55.0,), axis=tuple(normal),
               resolution=size, fill=0.8)


def render_closeups(parts: dict[str, TexturedMesh], original: TexturedMesh, views, spp: int = 32) -> list[dict]:
    """Per view: sRGB renders of the result and of M_o, the new-region label, coverage and depth."""
    from ..render import mitsuba_mesh, render_mesh_pass, render_pbr

    names = [n for n in ("preserved", "new") if n in parts]
    offsets = np.cumsum([0] + [len(parts[n].vertices) for n in names])
    v = np.vstack([parts[n].vertices for n in names])
    f = np.vstack([parts[n].faces + o for n, o in zip(names, offsets)])
    is_new = np.concatenate([np.full(len(parts[n].faces), float(n == "new")) for n in names])
    meshes, before = [mitsuba_mesh(parts[n]) for n in names], mitsuba_mesh(original)
    out = []
    for view in views:
        label = render_mesh_pass(v, f, view, face_mask=is_new, spp=1)
        orig = render_mesh_pass(original.vertices, original.faces, view, spp=1)
        out.append({"after": to_srgb(render_pbr(meshes, view, spp=spp)["rgb"]),
                    "before": to_srgb(render_pbr(before, view, spp=spp)["rgb"]),
                    "new": label["mask"][..., 0] > 0.5, "covered": label["coverage"][..., 0] > 0.5,
                    "depth": label["depth"][..., 0], "covered_before": orig["coverage"][..., 0] > 0.5})
    return out


def seam_pixel_pairs(new: np.ndarray, covered: np.ndarray, depth: np.ndarray, tol: float = 0.01):
    """Index pairs ((rows, cols), (rows, cols)) of 4-neighbour pixels on either side of the
    new-region boundary, both on the surface and at (nearly) the same depth."""
    pairs = []
    for dy, dx in ((0, 1), (1, 0)):
        a = (slice(0, new.shape[0] - dy), slice(0, new.shape[1] - dx))
        b = (slice(dy, None), slice(dx, None))
        ok = covered[a] & covered[b] & (new[a] != new[b]) & \
            (np.abs(depth[a] - depth[b]) < tol * np.maximum(depth[a], 1e-12))
        r, c = np.nonzero(ok)
        pairs.append(((r, c), (r + dy, c + dx)))
    rows_a = np.concatenate([p[0][0] for p in pairs])
    cols_a = np.concatenate([p[0][1] for p in pairs])
    rows_b = np.concatenate([p[1][0] for p in pairs])
    cols_b = np.concatenate([p[1][1] for p in pairs])
    return (rows_a, cols_a), (rows_b, cols_b)


def ring_gap(image: np.ndarray, new: np.ndarray, covered: np.ndarray, width: int = 4) -> float:
    """Mean rendered L* of the ring ``width`` px inside the new region minus that just outside it."""
    inside = ndimage.distance_transform_edt(new)
    outside = ndimage.distance_transform_edt(~new)
    ring_in = covered & new & (inside >= 1) & (inside <= width)
    ring_out = covered & ~new & (outside >= 1) & (outside <= width)
    if ring_in.sum() < 10 or ring_out.sum() < 10:
        return float("nan")
    lightness = lab_from_srgb(image)[..., 0]
    return float(lightness[ring_in].mean() - lightness[ring_out].mean())


def seam_figures(renders: list[dict]) -> dict:
    """Image-space seam figures over all close-up renders (see the module docstring)."""
    de, de_orig, gaps = [], [], []
    for r in renders:
        (ra, ca), (rb, cb) = seam_pixel_pairs(r["new"], r["covered"], r["depth"])
        if len(ra):
            lab_after, lab_before = lab_from_srgb(r["after"]), lab_from_srgb(r["before"])
            de.append(delta_e2000(lab_after[ra, ca], lab_after[rb, cb]))
            both = r["covered_before"][ra, ca] & r["covered_before"][rb, cb]
            de_orig.append(delta_e2000(lab_before[ra, ca][both], lab_before[rb, cb][both]))
        gaps.append(ring_gap(r["after"], r["new"], r["covered"]))
    de = np.concatenate(de) if de else np.zeros(0)
    de_orig = np.concatenate(de_orig) if de_orig else np.zeros(0)
    finite = [g for g in gaps if np.isfinite(g)]
    nan = float("nan")
    return {"seam_pixel_pairs": int(len(de)),
            "seam_de_median": float(np.median(de)) if len(de) else nan,
            "seam_de_p95": float(np.percentile(de, 95)) if len(de) else nan,
            "seam_de_original_median": float(np.median(de_orig)) if len(de_orig) else nan,
            "ring_gap": max(finite, key=abs) if finite else nan}


def _base_color_at(mesh: TexturedMesh, points: np.ndarray) -> np.ndarray:
    """sRGB base colour (glTF rules, factor folded in on reading) at the closest surface points."""
    from ..texture_regions import transfer_colors

    return transfer_colors(points, mesh)


def texture_figures(parts: dict[str, TexturedMesh], original: TexturedMesh, reference: TexturedMesh,
                    samples: int = 6000, seed: int = 0) -> dict:
    """Texture-space figures of the new material: kept where it lies on M_o, detail elsewhere."""
    from ..texture_metrics import detail_kept

    nan = float("nan")
    out = {"on_original_de_median": nan, "on_original_de_p95": nan, "on_original_points": 0, "detail_kept": nan}
    if "new" not in parts:
        return out
    new = parts["new"]
    diag = float(np.linalg.norm(original.vertices.max(0) - original.vertices.min(0)))
    s = sample_surface(new.vertices, new.faces, samples, seed)
    colors = _base_color_at(new, s.points)
    d_o = _closest(s.points, *clean_mesh(original.vertices, original.faces))[0]
    on = d_o < ON_ORIGINAL * diag
    if on.sum() >= 20 and original.texture is not None:
        de = delta_e2000(lab_from_srgb(colors[on]), lab_from_srgb(_base_color_at(original, s.points[on])))
        out.update(on_original_de_median=float(np.median(de)), on_original_de_p95=float(np.percentile(de, 95)),
                   on_original_points=int(on.sum()))
    part = d_o > 0.02 * diag
    if part.sum() >= 50 and reference.vertex_colors is not None:
        generated = _base_color_at(reference, s.points[part])
        try:
            out["detail_kept"] = detail_kept(s.points[part], generated, colors[part])
        except ValueError:     # the generated part has no lightness detail to keep
            pass
    return out


def image_quality(files: CaseFiles, scorers: dict | None = None, prompt: str = "") -> dict:
    """NIQE (and any optional scorers) of the pipeline's before/after close-up renders, read from
    ``before_closeup.png`` / ``after_closeup.png``; a figure that cannot be computed says why."""
    from .niqe import NIQEUnavailable, niqe

    out: dict = {}
    images = {}
    for which in ("before", "after"):
        path = files.folder / f"{which}_closeup.png"
        if not path.is_file():
            return {"niqe_skipped": f"{path.name} was not written"}
        images[which] = read_image(path)[..., :3]
    try:
        out.update({f"niqe_{w}": niqe(img) for w, img in images.items()})
    except (NIQEUnavailable, ValueError) as exc:
        out["niqe_skipped"] = str(exc)
    for name, scorer in (scorers or {}).items():
        out.update({f"{name}_{w}": float(scorer(img, prompt)) for w, img in images.items()})
    return out


def case_metrics(folder, original: TexturedMesh, views: int = 3, size: int = 256, spp: int = 32,
                 seed: int = 0, scorers: dict | None = None) -> tuple[dict, list[dict]]:
    """Every figure of one finished run, from its files, and the close-up renders made for them."""
    files = CaseFiles(folder)
    out = {"geometry": geometry_metrics(files, original, seed=seed)}
    fused = load_mesh(files.fused)
    seam = np.load(files.seam)
    renders = render_closeups(_parts(files), original, closeup_views(seam, fused.vertices, fused.faces, views, size),
                              spp)
    parts = _parts(files)
    reference = load_mesh(files.reference)
    out["texture"] = {**seam_figures(renders), **texture_figures(parts, original, reference, seed=seed)}
    report = json.loads(files.report.read_text())
    out["quality"] = image_quality(files, scorers, report.get("spec", {}).get("prompt", ""))
    out["seconds"] = {name: stage.get("seconds") for name, stage in report.get("stages", {}).items()}
    return out, renders
