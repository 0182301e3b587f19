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
  (:func:`~cm_mitsuba.geometry.boolean.new_defects`); ``self_intersecting_pairs`` counts them all.
* ``verbatim_far``: share of M_o's faces farther than eps0 from V_in found verbatim (faces
  inside an edited region, ``region_*.ply``, are removed by the edit and not counted).
* ``band_normal_p95`` / ``_mean`` (degrees): on the band (result faces within eps1 of V_in),
  area-weighted angle between the result's face normal and M_e's interpolated normal at
  the closest point: tessellation-independent, unlike dihedral angles. ``boolean_*`` the
  same on the Boolean's band.
* ``band_chamfer``: mean distance from the band to M_e's surface; ``band_chamfer_ratio``
  divides it by the Boolean's.
* ``reference_ring_deviation`` (degrees): M_o's faces in the band's outer fifth (0.8-1 eps1 from
  V_in, where the result must be M_o) against M_e's normals: how far the reference itself is
  from M_o where it should coincide with it, a floor under the band figures.
* ``exact_normal_p95`` / ``_mean`` (degrees): the shape a perfect result would have, scored as
  the result is: the band's samples moved onto the exact field the procedural edit's M_e was
  re-meshed from (M_o's own facets, the part's edges, the fillet; the alignment's residual
  similarity applied), with that field's normals, against M_e's interpolated normals
  (:func:`exact_figures`). The re-meshing rounds the part's edges and M_e's smooth normals are
  not M_o's facets, so even a perfect result does not score 0: the band figures' floor for
  results that follow the edit's true shape. NaN without a procedural lifter or for a drag.
  ``exact_chamfer`` / ``exact_chamfer_ratio``: that shape's band Chamfer to M_e, and divided
  by the Boolean's: what marching cubes and the alignment leave between the true shape and
  M_e (a ratio of 0.06-0.09 on the suite's real meshes, 0.22 on the built-in cube and Spot,
  whose results follow M_e's rounding closer than the true shape does).
* ``reference_normal_p95`` / ``_mean`` (degrees): M_e's own faces within eps1 of V_in scored as
  the result is, against M_e's interpolated normals: how far the reference's facets are from
  its own smooth surface. The band bars (:data:`SMOOTH_BAND`: p95 <= 8, mean <= 3) apply where
  the reference itself is smooth in the band, i.e. meets them (``reference_smooth``): at the
  procedural lifter's default 96 marching-cubes cells M_e scores p95 12-16 deg on the suite's
  cases, at 192 cells about half of that.
* ``dihedral_seam_max``: largest dihedral angle of the result within 2% of V_in, next to
  ``reference_dihedral_seam_max``, M_e's own there, and the Boolean's.
* ``coincident_deviation_mean``: where M_e coincides with M_o inside the band (within 0.2% of
  the diagonal, its faces within 5 deg of M_o's), the mean angle between the result's face
  normals and those of M_o's faces there (the band must not damage it; a verbatim copy scores
  0). ``near_original_deviation_mean``: the same wherever M_e lies within 0.2% of M_o, a
  fillet's foot included (the definition before round 8: see docs/geometry_fidelity.md).
* ``removed_volume``: share of M_o's volume the edit removed (deletions remove a part).

Texture (close-up renders of the GLB and of M_o under the same lights, from ``views`` views
around the seam, and texture look-ups):

* ``seam_de_median`` / ``_p95``: CIEDE2000 between adjacent pixels on either side of the
  preserved/new boundary (same surface: depths agree), and ``seam_de_original_*``, the same
  pixel pairs in the original's render (what the texture itself varies by there). Renders
  take 256 samples per pixel: at 32 the Monte Carlo noise alone is ~3.5 between neighbours.
* ``ring_gap``: rendered L* of the ring 1-4 px inside the new region minus the ring 1-4 px
  outside it, along the part of the boundary that is a seam on the surface (not the new
  part's silhouette over what lies behind it), the largest magnitude over the views;
  ``ring_gap_original``: the same rings in the original's render (the texture's own
  difference there); ``ring_gap_added``: their difference, the largest over the views.
* ``seam_albedo_*``: the same across the material boundary in the albedo pass (the texture
  alone: shaded, the seam also shows the new shape's own shading and shadow).
* ``foot_*``: the same figures across the line where the result's surface leaves M_o's
  (:func:`~cm_mitsuba.texture.seam.departed`: the foot of an inserted part, where the new
  colours take over from M_o's texture; the material boundary above lies on M_o, where the
  texture is M_o's by construction), shaded and as ``foot_albedo_*``, the base colour alone
  (lighting and the part's own shadow left out).
* ``albedo_speckle``: share of the new material's pixels that are isolated dots of another
  colour in the albedo pass (:func:`~cm_mitsuba.texture.seam.speckle_share`).
* ``on_original_de_median`` / ``_p95``: where new surface still lies on M_o, CIEDE2000
  between the new material's base colour and M_o's texture at the same points.
* ``detail_kept``: share of M_e's lightness detail the inserted part's colours keep; NaN where
  M_e's part has none to see (``part_lightness_std``, its L* spread, below
  :data:`~cm_mitsuba.texture.metrics.VISIBLE_DETAIL_LIGHTNESS`).
* ``part_de_median`` / ``_p95``: on the same part (farther than 2% of the diagonal from M_o),
  CIEDE2000 between the new material's base colour and M_e's colours at the same points: what
  harmonisation changed of the generated part (a tint, blotches; lightness detail alone does
  not see chroma).
* ``gltf_problems``: the Python structural check of the GLB; ``gltf_errors`` / ``_warnings``:
  the Khronos glTF-Validator's, where Node.js is available.
* ``niqe_before`` / ``niqe_after``: NIQE of the pipeline's close-up renders of M_o and of the
  result (``before_closeup.png`` / ``after_closeup.png``); optional scorers (CLIP, NIMA: see
  :mod:`.scorers`) likewise.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.boolean import new_defects, orient_outward
from ..mesh.checks import clean_mesh, mesh_validity
from ..mesh.core import closest_points, sample_surface, signed_volume, unit_rows, verbatim_faces, vertex_normals
from ..io.color import delta_e2000, lab_from_srgb
from ..io.files import InputError, load_glb_parts, load_mesh, read_image
from ..geometry.metrics import angles_between, band_faces, band_figures, dihedral_angles
from ..mesh.objects import TexturedMesh
from ..texture.seam import closeup_views, render_closeups, seam_figures

SEAM_RADIUS = 0.02       # x diagonal: "at the seam", for dihedral angles
ON_ORIGINAL = 0.001      # x diagonal: new surface this close to M_o still lies on it
#: (p95, mean) degrees: the band figures' bars, and what M_e itself must meet to count as smooth in the band
SMOOTH_BAND = (8.0, 3.0)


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


_FIGURE_NAMES = {"coincident_mean": "coincident_deviation_mean", "near_original_mean": "near_original_deviation_mean"}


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

    orig = (v_o, f_o)
    bands = {name: band_faces(mesh.vertices, mesh.faces, seam, eps1) for name, mesh in (("", fused), ("boolean_", boolean))}
    for name, mesh in (("", fused), ("boolean_", boolean)):
        figures = band_figures(mesh.vertices, mesh.faces, bands[name], (ref_v, ref_f, ref_n), orig, samples, seed)
        out.update({name + _FIGURE_NAMES.get(k, f"band_{k}"): val for k, val in figures.items()})
    out["band_chamfer_ratio"] = out["band_chamfer"] / max(out["boolean_band_chamfer"], 1e-12)
    out.update(floor_figures(files, original, orig, (fused.vertices, fused.faces, bands[""]), (ref_v, ref_f, ref_n),
                             (seam, eps1), out["boolean_band_chamfer"], samples, seed))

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


def floor_figures(files: CaseFiles, original: TexturedMesh, orig: tuple, result: tuple, reference: tuple,
                  seam: tuple, boolean_chamfer: float, samples: int, seed: int) -> dict:
    """What the band figures are judged against, scored as a result is: how far M_e is from M_o
    where the result must be M_o (``orig``, cleaned), M_e's own faces against its smooth normals,
    and the exact shape over the result's band (``result`` = vertices, faces, band mask);
    ``reference`` is M_e's (vertices, faces, normals), ``seam`` (V_in, eps1)."""
    (v_o, f_o), (ref_v, ref_f, _), (seam, eps1) = orig, reference, seam
    diag = float(np.linalg.norm(v_o.max(0) - v_o.min(0)))
    # Where the band meets the frozen surface (its outer fifth) the result must be M_o; a reference
    # that does not lie on M_o there (a coarse re-meshing of thin parts) sets a floor under every
    # band figure that no blend can go below: measured, so cases can be judged with it in view.
    ring = band_faces(v_o, f_o, seam, eps1) & ~band_faces(v_o, f_o, seam, 0.8 * eps1)
    out = {"reference_ring_deviation": band_figures(v_o, f_o, ring, reference, orig, samples // 4, seed)["normal_mean"]}

    # The band figures compare face normals with M_e's interpolated normals; M_e's own faces score
    # above zero against them wherever its facets are coarse for its curvature. Scored as a result
    # is, M_e says how smooth the reference itself is in the band: the bars on the band figures
    # hold where M_e itself meets them (``reference_smooth``).
    own = band_figures(ref_v, ref_f, band_faces(ref_v, ref_f, seam, eps1), reference, orig, samples, seed)
    out.update(reference_normal_p95=own["normal_p95"], reference_normal_mean=own["normal_mean"])
    out["reference_smooth"] = bool(own["normal_p95"] <= SMOOTH_BAND[0] and own["normal_mean"] <= SMOOTH_BAND[1])

    exact = exact_figures(*result, exact_reference(files, original), reference, samples, seed)
    out.update(exact_normal_p95=exact["normal_p95"], exact_normal_mean=exact["normal_mean"],
               exact_chamfer=exact["distance_mean"] / diag)
    out["exact_chamfer_ratio"] = out["exact_chamfer"] / max(boolean_chamfer, 1e-12)
    return out


def exact_reference(files: CaseFiles, original: TexturedMesh):
    """The exact field (N,3) -> (N,) of the run's procedural edit in ``aligned.ply``'s frame, or
    ``None`` (another lifter, an edit whose exact field is not known, a reference that is not the
    build's). The build is re-made from the spec in ``report.json`` (it is deterministic); the
    alignment's residual similarity is fitted on the reference's vertices, which ``aligned.ply``
    keeps in order."""
    from ..edit.align import umeyama
    from ..edit.backends.procedural import ProceduralConfig, build
    from ..spec import spec_from_dict

    spec = spec_from_dict(json.loads(files.report.read_text())["spec"])
    if spec.lifter.name != "procedural":
        return None
    built = build(original, spec, ProceduralConfig.of(spec, spec.lifter.options))
    exact, truth = built.edits[-1].exact, np.asarray(built.reference.vertices, np.float64)
    aligned = np.asarray(load_mesh(files.reference).vertices, np.float64)
    if exact is None or aligned.shape != truth.shape:
        return None
    scale, rot, shift = umeyama(truth, aligned, np.ones(len(truth)))
    return lambda x: scale * exact(((np.asarray(x, np.float64) - shift) @ rot) / scale)


def _unit_gradient(field, points: np.ndarray, h: float) -> np.ndarray:
    """Central differences of ``field`` at ``points`` (N,3), normalised."""
    return unit_rows(np.stack([(field(points + h * e) - field(points - h * e)) / (2 * h) for e in np.eye(3)], axis=1))


def exact_figures(v, f, band, exact, reference, samples: int = 20_000, seed: int = 0) -> dict:
    """A perfect result's band figures: ``band_figures``' ``normal_p95`` / ``normal_mean`` of the
    surface ``exact`` (a signed distance, (N,3) -> (N,)) over the band of the result ``v, f``.

    The band's area-uniform samples (the same as :func:`band_figures` takes) are moved onto
    ``exact``'s zero set by Newton steps; there ``exact``'s own normal (central differences at
    1e-5 of the diagonal) is compared with the reference's interpolated vertex normal at the
    closest point; ``distance_mean`` is the mean distance from there to the reference's surface
    (the band Chamfer of a perfect result, in mesh units). NaN figures when ``exact`` is ``None``
    or the band empty.
    """
    from ..mesh.remesh import project_to_sdf

    nan = float("nan")
    if exact is None or not band.any():
        return {"normal_p95": nan, "normal_mean": nan, "distance_mean": nan}
    ref_v, ref_f, ref_n = reference
    h = 1e-5 * float(np.linalg.norm(v.max(0) - v.min(0)))
    points = sample_surface(v, f[band], samples, seed).points
    on = project_to_sdf(points, exact, lambda p: _unit_gradient(exact, p, h), steps=5)
    c = closest_points(on, ref_v, ref_f)
    dev = angles_between(_unit_gradient(exact, on, h), np.einsum("nk,nkd->nd", c.bary, ref_n[ref_f[c.face]]))
    return {"normal_p95": float(np.percentile(dev, 95)), "normal_mean": float(dev.mean()),
            "distance_mean": float(c.distance.mean())}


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


def _base_color_at(mesh: TexturedMesh, points: np.ndarray) -> np.ndarray:
    """sRGB base colour (glTF rules, factor folded in on reading) at the closest surface points."""
    from ..texture.regions import transfer_colors

    return transfer_colors(points, mesh)


def texture_figures(parts: dict[str, TexturedMesh], original: TexturedMesh, reference: TexturedMesh,
                    samples: int = 6000, seed: int = 0) -> dict:
    """Texture-space figures of the new material: kept where it lies on M_o, detail elsewhere."""
    from ..texture.metrics import detail_kept

    nan = float("nan")
    out = {"on_original_de_median": nan, "on_original_de_p95": nan, "on_original_points": 0, "detail_kept": nan,
           "part_lightness_std": nan, "part_de_median": nan, "part_de_p95": nan}
    if "new" not in parts:
        return out
    new = parts["new"]
    diag = float(np.linalg.norm(original.vertices.max(0) - original.vertices.min(0)))
    s = sample_surface(new.vertices, new.faces, samples, seed)
    colors = _base_color_at(new, s.points)
    d_o = closest_points(s.points, *clean_mesh(original.vertices, original.faces)).distance
    on = d_o < ON_ORIGINAL * diag
    if on.sum() >= 20 and original.texture is not None:
        de = delta_e2000(lab_from_srgb(colors[on]), lab_from_srgb(_base_color_at(original, s.points[on])))
        out.update(on_original_de_median=float(np.median(de)), on_original_de_p95=float(np.percentile(de, 95)),
                   on_original_points=int(on.sum()))
    part = d_o > 0.02 * diag
    if part.sum() >= 50 and reference.vertex_colors is not None:
        generated = _base_color_at(reference, s.points[part])
        de = delta_e2000(lab_from_srgb(colors[part]), lab_from_srgb(generated))
        out.update(part_de_median=float(np.median(de)), part_de_p95=float(np.percentile(de, 95)))
        out["part_lightness_std"] = float(np.std(lab_from_srgb(generated)[:, 0]))
        try:
            out["detail_kept"] = detail_kept(s.points[part], generated, colors[part])
        except ValueError:     # M_e's part has no visible lightness detail to keep
            pass
    return out


def gltf_figures(path: Path) -> dict:
    """Structural problems of the GLB (Python check) and the Khronos validator's counts."""
    from ..io.glb import constant_channel_problems, glb_problems, khronos_report

    out = {"gltf_problems": len(glb_problems(path) + constant_channel_problems(path, materials=("new",)))}
    khronos = khronos_report(path)
    if khronos is None or "failed" in khronos:
        out["gltf_validator_skipped"] = "Node.js/npm not available" if khronos is None else khronos["failed"]
    else:
        out.update(gltf_errors=khronos["errors"], gltf_warnings=khronos["warnings"],
                   gltf_messages=khronos["messages"][:5])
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


#: Close-ups of a ``--fast`` suite run (a smoke run): at 32 samples per pixel Monte Carlo noise
#: alone puts ~3.5 between neighbouring pixels, so its seam figures are not comparable with a full run's.
FAST_CLOSEUPS = {"views": 2, "size": 128, "spp": 32}


def case_metrics(folder, original: TexturedMesh, views: int = 3, size: int = 256, spp: int = 256,
                 seed: int = 0, scorers: dict | None = None) -> tuple[dict, list[dict]]:
    """Every figure of one finished run, from its files, and the close-up renders made for them
    (``views`` close-ups of ``size``² pixels at ``spp`` samples per pixel)."""
    files = CaseFiles(folder)
    out = {"geometry": geometry_metrics(files, original, seed=seed)}
    fused = load_mesh(files.fused)
    seam = np.load(files.seam)
    renders = render_closeups(_parts(files), original, closeup_views(seam, fused.vertices, fused.faces, views, size),
                              spp)
    parts = _parts(files)
    reference = load_mesh(files.reference)
    out["texture"] = {**seam_figures(renders), **texture_figures(parts, original, reference, seed=seed),
                      **gltf_figures(files.glb)}
    report = json.loads(files.report.read_text())
    out["quality"] = image_quality(files, scorers, report.get("spec", {}).get("prompt", ""))
    out["seconds"] = {name: stage.get("seconds") for name, stage in report.get("stages", {}).items()}
    return out, renders
