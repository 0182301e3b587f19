"""Benchmark: the texture stage re-run on a fidelity run's cases under several settings.

    python bench/texture_ablation.py --run out/fidelity_round4 \\
        --variant base '{"theta_image": 0}' --variant img20 '{"theta_image": 20}' [--cases spot-2 bob-2] [--spp 32]

Each case's own files (``geometry/fused.ply``, ``aligned.ply``, the spec's mesh) go through
:func:`cm_mitsuba.texture.fuse.fuse_texture` with :class:`TextureConfig` overrides per
variant; the GLB it writes is read back by glTF's rules and rendered from the suite's close-ups
(:func:`cm_mitsuba.texture.seam.seam_figures`). The geometry is the same for every variant, so
the figures differ by the texture stage alone. Prints a line per case and variant, a table of
medians, then one JSON object as the last line: per variant the median and worst of each figure
and, per case, the figures themselves.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import cm_mitsuba  # noqa: F401  (before drjit / mitsuba)
from cm_mitsuba.io.files import load_glb_parts, load_mesh, load_object
from cm_mitsuba.config import TextureConfig
from cm_mitsuba.fidelity.metrics import texture_figures
from cm_mitsuba.texture.fuse import fuse_texture
from cm_mitsuba.texture.seam import closeup_views, render_closeups, seam_figures

#: (key, what it is, magnitude matters rather than sign, lower is better)
FIGURES = (("foot_albedo_de_p95", "foot dE00 p95, albedo", False, True),
           ("foot_albedo_ring_gap_added", "foot ring gap added, albedo (L*)", True, True),
           ("seam_albedo_de_p95", "seam dE00 p95, albedo", False, True),
           ("seam_de_p95", "seam dE00 p95, shaded", False, True),
           ("ring_gap_added", "seam ring gap added, shaded (L*)", True, True),
           ("detail_kept", "detail kept (stage)", False, False),
           ("part_detail_kept", "detail kept (GLB vs M_e)", False, False),
           ("part_de_median", "part dE00 to M_e, median", False, True),
           ("part_de_p95", "part dE00 to M_e, p95", False, True),
           ("distribution_reduction", "distribution reduction (stage)", False, False),
           ("seconds", "texture stage (s)", False, True))


def run_case(folder: Path, overrides: dict, out: Path, spp: int) -> dict:
    spec = json.loads((folder / "report.json").read_text())["spec"]
    original = load_object(spec["mesh"])
    fused, reference = load_mesh(folder / "geometry" / "fused.ply"), load_mesh(folder / "aligned.ply")
    start = time.perf_counter()
    _, report = fuse_texture(fused.vertices, fused.faces, original, reference, out, TextureConfig(**overrides),
                             seed=spec.get("seed", 0))
    seconds = time.perf_counter() - start
    views = closeup_views(np.load(folder / "geometry" / "seam_points.npy"), fused.vertices, fused.faces, 3, 256)
    parts = load_glb_parts(out / "fused.glb")
    figures = seam_figures(render_closeups(parts, original, views, spp=spp))
    part = texture_figures(parts, original, reference)
    figures.update(part_detail_kept=part["detail_kept"], part_de_median=part["part_de_median"],
                   part_de_p95=part["part_de_p95"])
    figures.update(detail_kept=report["detail_kept"], distribution_reduction=report["distribution_reduction"],
                   seconds=seconds)
    return figures


def summary(per_case: dict) -> dict:
    out = {}
    for key, _, magnitude, lower in FIGURES:
        # None / NaN: undefined for that case (detail kept on a part without visible detail)
        values = {c: f[key] for c, f in per_case.items() if f.get(key) is not None and np.isfinite(f[key])}
        if not values:
            continue
        judged = {c: abs(v) if magnitude else v for c, v in values.items()}
        worst = (max if lower else min)(judged, key=judged.get)
        out[key] = {"median": float(np.median(list(judged.values()))), "worst": values[worst], "worst_case": worst}
        if magnitude or key.endswith("_p95"):      # the bars: 2 L*, and dE00 counted the same way
            out[key]["over_2"] = int(sum(v > 2 for v in judged.values()))
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a fidelity run's folder (bench/fidelity.py --out)")
    ap.add_argument("--variant", nargs=2, action="append", metavar=("NAME", "JSON"), required=True,
                    help="a name and TextureConfig overrides as JSON; repeat for each variant")
    ap.add_argument("--cases", nargs="*", help="case names (default: every case with a fused.glb)")
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--out", default="out/texture_ablation")
    args = ap.parse_args(argv)

    root = Path(args.run) / "cases"
    names = args.cases or sorted(p.name for p in root.iterdir() if (p / "fused.glb").is_file())
    variants = {name: json.loads(text) for name, text in args.variant}
    result = {"run": str(args.run), "spp": args.spp, "variants": {}}
    for name, overrides in variants.items():
        per_case = {}
        for case in names:
            fig = run_case(root / case, overrides, Path(args.out) / name / case, args.spp)
            per_case[case] = fig
            print(name, case, {k: round(fig[k], 3) for k, *_ in FIGURES if k in fig}, flush=True)
        result["variants"][name] = {"overrides": overrides, "summary": summary(per_case), "cases": per_case}
    print(f"\n{len(names)} cases, {args.spp} spp; median (cases over 2) / worst")
    print("| figure | " + " | ".join(variants) + " |\n|---|" + "---|" * len(variants))
    for key, label, *_ in FIGURES:
        cells = []
        for name in variants:
            s = result["variants"][name]["summary"].get(key)
            over = f" ({s['over_2']})" if s and "over_2" in s else ""
            cells.append("" if s is None else f"{s['median']:.3g}{over} / {s['worst']:.3g} {s['worst_case']}")
        print(f"| {label} | " + " | ".join(cells) + " |")
    print(json.dumps(result, default=float))
    return result


if __name__ == "__main__":
    main()
