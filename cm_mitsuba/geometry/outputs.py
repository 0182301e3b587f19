"""Outputs of geometry blending: fused meshes, per-view supervision images, loss curve, seam report."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import drjit as dr
import mitsuba as mi

from ..mesh.checks import self_intersecting_face_pairs
from ..parallel import concurrently
from .boolean import BooleanResult
from .blend import BlendResult
from ..io.files import write_image, write_json, write_mesh, write_npy
from .metrics import seam_metrics
from ..plugins.sdf_normal import integrator_dict, outputs as sdf_outputs
from ..mesh.core import verbatim_faces
from .region import submesh
from ..render.passes import normal_to_rgb
from ..fields.sdfgrid import SDFGrid


def render_sdf_normals(grid: SDFGrid, view) -> tuple[np.ndarray, np.ndarray]:
    """n̂_t: the SDF's normal map (H,W,3) and coverage (H,W) from ``view``."""
    integrator = mi.load_dict(integrator_dict(grid, max_steps=256))
    with dr.suspend_grad():
        image = np.array(mi.render(mi.load_dict({"type": "scene"}), sensor=view.sensor(1), integrator=integrator))
    aov = sdf_outputs(image)
    return aov["normal"], aov["coverage"][..., 0]


def geometry_report(boolean: BooleanResult, blend: BlendResult, reference: tuple[np.ndarray, np.ndarray],
                    original: tuple[np.ndarray, np.ndarray] | None = None, seed: int = 0) -> dict:
    """Seam metrics of the fused mesh and, on the same band, of the plain Boolean result."""
    ref = submesh(*reference, blend.regions.e_in_faces)
    v_o = None if original is None else original[0]
    diag = float(np.linalg.norm(boolean.vertices.max(0) - boolean.vertices.min(0)))
    # self-intersections are searched where the mesh differs from the original only (the rest is
    # the original's own, and a full search of a large mesh costs more than the blend)
    common = dict(seam_points=boolean.seam_points, seam_radius=0.02 * diag, seed=seed,
                  check_self_intersections=original is None)
    fused, plain = concurrently(*(lambda v=v, f=f, band=band: seam_metrics(
        v, f, band, ref.vertices, ref.faces, boolean_vertices=boolean.vertices, original_vertices=v_o, **common)
        for v, f, band in ((blend.vertices, blend.faces, blend.band_mask),
                           (boolean.vertices, boolean.faces, blend.boolean_free))))
    if original is not None:
        for name, (v, f) in (("fused", (blend.vertices, blend.faces)), ("boolean", (boolean.vertices, boolean.faces))):
            match = verbatim_faces(v, f, *original)[0]
            report = fused if name == "fused" else plain
            report["original_faces"] = len(original[1])
            report["original_faces_verbatim"] = int(np.unique(match[match >= 0]).size)
            # fuse_geometry already checked both meshes: no new self-intersections, or it would have failed
            report["self_intersecting_pairs"] = 0 if blend.validated else \
                int(len(self_intersecting_face_pairs(v, f, among=match < 0)))
    return {"fused": fused, "boolean": plain, "output": "boolean" if blend.rejected else "blend",
            "rejected": blend.rejected, "attempts": blend.attempts, "refrozen": blend.refrozen,
            "notes": list(boolean.notes) + _kept_note(blend.attempts),
            "iterations": blend.iterations_run,
            "seconds": blend.seconds, "interrupted": blend.interrupted, "timings": blend.timings,
            "eps0": blend.regions.eps0, "eps1": blend.regions.eps1}


def _kept_note(attempts: list[dict]) -> list[str]:
    """Say so when the band written is a warm start that beat the optimised bands, and when it was
    bound to the meshes' exact distances instead of a grid."""
    kept = [a for a in attempts if a.get("kept")]
    if not kept:
        return []
    notes = []
    if kept[0].get("field") == "mesh":
        notes.append("the band was bound to the two meshes' exact distances, not to the warm start's grid "
                     "(bound to the grid, it broke and had to give vertices back to the Boolean)")
    if kept[0]["settings"].get("iterations") != 0:
        return notes
    others = [a["score"] for a in attempts if "score" in a and not a["kept"] and a["settings"].get("iterations") != 0]
    beaten = f" (seam score {kept[0]['score']:.3g} against the optimised band's {min(others):.3g})" if others else ""
    return notes + ["the warm start (M_e's field faded into M_t's), bound without optimising, made the better seam"
                    f"{beaten} and was kept; loss_curve.png shows the optimisation it beat"]


def save_geometry_outputs(out: str | Path, boolean: BooleanResult, blend: BlendResult,
                          reference: tuple[np.ndarray, np.ndarray], original: tuple[np.ndarray, np.ndarray] | None = None,
                          views: int | None = None) -> dict:
    """Write fused.{ply,obj,glb}, boolean.ply, band.npy, per-view images, loss_curve.png, geometry.json."""
    out = Path(out)
    # the files and the report read the same arrays and nothing of each other: side by side
    files, report = concurrently(lambda: _written_files(out, boolean, blend, views),
                                 lambda: geometry_report(boolean, blend, reference, original))
    if blend.losses:
        files.append(write_loss_curve(out / "loss_curve.png", blend.losses))
    report["files"] = [str(f) for f in files]
    write_json(out / "geometry.json", report)
    return report


def _written_files(out: Path, boolean: BooleanResult, blend: BlendResult, views) -> list[Path]:
    files = [write_mesh(out / f"fused.{ext}", blend.vertices, blend.faces) for ext in ("ply", "obj", "glb")]
    files.append(write_mesh(out / "boolean.ply", boolean.vertices, boolean.faces))
    files.append(write_npy(out / "band.npy", blend.band_mask))
    files.append(write_npy(out / "seam_points.npy", boolean.seam_points))
    for k, t in enumerate(blend.targets[:views]):
        n_hat, cov = render_sdf_normals(blend.grid, t.view)
        images = {"n_t": normal_to_rgb(t.n_t), "n_e": normal_to_rgb(t.n_e), "n_p": normal_to_rgb(t.n_p),
                  "n_hat": normal_to_rgb(n_hat, cov), "mask": t.mask_opt.astype(np.float32)}
        for name, img in images.items():
            files.append(write_image(out / "views" / f"view{k}_{name}.png", img))
    return files


def write_loss_curve(path: Path, losses: list[float], size: tuple[int, int] = (500, 300)) -> Path:
    """L_geo per iteration on a log scale (grey) with its running median (blue), as a PNG.

    Drawn with Pillow: matplotlib's import and first figure cost ~1 s of CPU at the end of every
    fuse, about a tenth of what a 100k-face fuse spends outside its loop.
    """
    from PIL import Image, ImageDraw, ImageFont

    from ..io.files import atomic_path

    y = np.asarray(losses, np.float64)
    k = max(1, len(y) // 50)
    smooth = np.array([np.median(y[max(0, i - k):i + k + 1]) for i in range(len(y))])
    positive = y[np.isfinite(y) & (y > 0)]
    lo_dec, hi_dec = (np.log10(positive.min()), np.log10(positive.max())) if len(positive) else (-1.0, 0.0)
    pad = max(0.05 * (hi_dec - lo_dec), 0.02)
    lo_dec, hi_dec = lo_dec - pad, hi_dec + pad
    w, h = size
    left, right, top, bottom = 52, 12, 12, 38
    font = ImageFont.load_default(size=11)
    image = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(image)
    n = max(len(y) - 1, 1)

    def xy(values: np.ndarray) -> list[tuple[float, float]]:
        ok = np.isfinite(values) & (values > 0)
        t = (np.log10(np.where(ok, values, 1.0)) - lo_dec) / (hi_dec - lo_dec)
        px = left + (w - left - right) * np.arange(len(values)) / n
        py = top + (h - top - bottom) * (1.0 - t)
        return [(float(a), float(b)) for a, b, good in zip(px, py, ok) if good]

    for value in _log_ticks(lo_dec, hi_dec):                             # grid and labels
        py = top + (h - top - bottom) * (1.0 - (np.log10(value) - lo_dec) / (hi_dec - lo_dec))
        draw.line([(left, py), (w - right, py)], fill=(232, 232, 232))
        draw.text((left - 5, py), f"{value:.3g}", fill="black", font=font, anchor="rm")
    step = _nice_step(len(y))
    for it in np.arange(0, len(y) + 1, step):                           # iterations
        px = left + (w - left - right) * it / n
        if px <= w - right + 0.5:
            draw.line([(px, h - bottom), (px, h - bottom + 4)], fill="black")
            draw.text((px, h - bottom + 6), str(int(it)), fill="black", font=font, anchor="ma")
    draw.text(((left + w - right) / 2, h - 4), "iteration", fill="black", font=font, anchor="md")
    for values, colour, width in ((y, (191, 191, 191), 1), (smooth, (31, 119, 180), 2)):
        points = xy(values)
        if len(points) > 1:
            draw.line(points, fill=colour, width=width, joint="curve")
    draw.rectangle([left, top, w - right, h - bottom], outline="black")
    for row, (label, colour, width) in enumerate((("L_geo", (191, 191, 191), 1),
                                                  ("running median", (31, 119, 180), 2))):
        ly = top + 12 + 15 * row
        draw.line([(w - right - 130, ly), (w - right - 108, ly)], fill=colour, width=width)
        draw.text((w - right - 102, ly), label, fill="black", font=font, anchor="lm")
    with atomic_path(path) as tmp:
        image.save(tmp, format="PNG")
    return path


def _log_ticks(lo: float, hi: float) -> list[float]:
    """Values 1, 2 and 5 x 10^k between 10^lo and 10^hi (every digit where that gives fewer than
    three, as on a curve that spans less than a decade; whole decades, every n-th, where it gives
    more than eight; the middle value where none falls inside, as on a flat curve)."""
    decades = np.arange(np.floor(lo), np.ceil(hi) + 1)
    for digits in ((1, 2, 5), tuple(range(1, 10))):
        ticks = [m * 10.0 ** d for d in decades for m in digits if lo <= np.log10(m) + d <= hi]
        if len(ticks) >= 3:
            break
    if len(ticks) > 8:
        inside = [d for d in decades if lo <= d <= hi]
        ticks = [10.0 ** d for d in inside[::int(np.ceil(len(inside) / 8))]]
    return ticks or [10.0 ** (0.5 * (lo + hi))]


def _nice_step(n: int, ticks: int = 5) -> int:
    """An iteration step of 1, 2 or 5 x 10^k giving about ``ticks`` ticks over ``n`` iterations."""
    raw = max(n / ticks, 1.0)
    base = 10 ** int(np.floor(np.log10(raw)))
    return int(next(m * base for m in (1, 2, 5, 10) if m * base >= raw))


def rejection_message(report: dict) -> str:
    """The one line a caller raises when the blended mesh was rejected (see ``fuse_geometry``)."""
    tries = len(report.get("attempts") or [None])
    worse = all(r.startswith("worse than") for r in report["rejected"])
    what = "a seam worse than the plain Boolean's" if worse else "an invalid mesh"
    return (f"geometry blending produced {what} ({'; '.join(report['rejected'])}"
            f"{f', in all {tries} tries' if tries > 1 else ''}); the plain Boolean result was written as "
            "fused.* instead. Try more iterations or a finer grid (fusion.geometry.grid_resolution), or move "
            "the edit away from thin parts")
