"""Benchmark: Poisson Texture Harmonization on the built-in striped sphere + cylinder case.

    python bench/texture.py [--iterations 2000] [--field grid|hashgrid] [--pbr] [--progress]

Prints readable lines, then one JSON object as the last line: ``seconds_total``
(case construction + harmonisation + metrics), ``seconds_optimise``,
``peak_rss_mb`` and the texture metrics before and after.
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import time

import cm_mitsuba  # noqa: F401  (before drjit / mitsuba)
from cm_mitsuba.config import TextureConfig
from cm_mitsuba.texture.harmonize import harmonize_texture
from cm_mitsuba.texture.metrics import preserved_unchanged, striped_fusion_case, texture_report


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=2000)
    ap.add_argument("--field", choices=("grid", "hashgrid"), default="grid")
    ap.add_argument("--pbr", action="store_true", help="5 channels: sRGB + roughness + metallic")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--progress", action="store_true")
    args = ap.parse_args(argv)

    start = time.perf_counter()
    case = striped_fusion_case(seed=args.seed, pbr=args.pbr)
    pr_before = case["pr_colors"].copy()
    print(f"case: {len(case['new_points'])} new samples, {len(case['pr_points'])} preserved samples, "
          f"{case['new_colors'].shape[1]} channels")
    cfg = TextureConfig(iterations=args.iterations, field=args.field, seed=args.seed, progress=args.progress)
    res = harmonize_texture(case["new_points"], case["new_colors"], case["pr_points"], case["pr_colors"],
                            new_normals=case["new_normals"], config=cfg)
    print(f"harmonised: {args.iterations} iterations in {res.seconds:.1f} s ({res.residual!r})")
    report = texture_report(case["new_points"], case["new_colors"], res.colors, case["pr_points"], case["pr_colors"])
    report["preserved_unchanged"] = preserved_unchanged(pr_before, res.preserved_colors) and \
        preserved_unchanged(pr_before, case["pr_colors"])
    print(f"seam dE2000 median {report['seam_de2000_median_before']:.2f} -> {report['seam_de2000_median_after']:.2f}, "
          f"p95 {report['seam_de2000_p95_before']:.2f} -> {report['seam_de2000_p95_after']:.2f} "
          f"({report['seam_pairs']} pairs)")
    print(f"distribution distance (sliced W1, Lab) {report['distribution_distance_before']:.2f} -> "
          f"{report['distribution_distance_after']:.2f} ({100 * report['distribution_reduction']:.0f}% less)")
    print(f"detail: gradient energy ratio {report['detail_retention']:.3f}, kept {report['detail_kept']:.3f}; "
          f"preserved unchanged: {report['preserved_unchanged']}")
    out = {"bench": "texture", "iterations": args.iterations, "field": args.field, "channels": case["new_colors"].shape[1],
           "new_samples": len(case["new_points"]), "pr_samples": len(case["pr_points"]),
           "seconds_optimise": res.seconds, "seconds_total": time.perf_counter() - start,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, **report}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
