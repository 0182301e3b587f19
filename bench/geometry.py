"""Benchmark: Poisson geometry blending on the built-in insertion case.

Runs the default configuration for 1000 iterations on ``sphere_cylinder_insert``
and then times the loop when the band holds about 4x and 16x as many vertices
(target edge halved / quartered). Prints a JSON object as its last line.

    python bench/geometry.py [--iterations 1000] [--scale-iterations 100]
"""
from __future__ import annotations

import argparse
import json
import resource
import time

import cm_mitsuba  # noqa: F401  (selects libLLVM before Dr.Jit starts)
import numpy as np

from cm_mitsuba.edit import shapes as procedural
from cm_mitsuba.config import GeometryConfig
from cm_mitsuba.geometry.blend import band_edge_length, fuse_geometry
from cm_mitsuba.geometry.outputs import geometry_report

KEYS = ("dihedral_band_p95", "dihedral_band_max", "dihedral_seam_p95", "dihedral_seam_max",
        "chamfer_band_to_reference", "step_max_rel", "step_p95_rel", "frozen_identical_to_boolean_fraction",
        "watertight", "self_intersecting_pairs")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--scale-iterations", type=int, default=100)
    args = ap.parse_args()

    edit = procedural.builtin_case("sphere_cylinder_insert")
    t0 = time.perf_counter()
    boolean, blend = fuse_geometry(edit.original, edit.region, edit.reference, "union",
                                   GeometryConfig(iterations=args.iterations, progress=False))
    total = time.perf_counter() - t0
    report = geometry_report(boolean, blend, edit.reference, edit.original)
    # the loop time covers every optimised attempt; the band written may be a warm start (kept)
    ran = lambda b: sum(a["iterations"] for a in b.attempts)  # noqa: E731
    per_it = blend.timings["loop"] / max(ran(blend), 1)
    print(f"{args.iterations} iterations: {total:.1f} s total, {1e3 * per_it:.1f} ms/iteration "
          f"(setup {blend.timings['setup']:.1f} s), band {int(blend.band_mask.sum())} vertices")

    base_edge = band_edge_length(boolean.vertices, boolean.faces, blend.regions, *edit.reference)
    scaling = {}
    for factor, label in ((2, "4x"), (4, "16x")):
        _, b = fuse_geometry(edit.original, edit.region, edit.reference, "union",
                             GeometryConfig(iterations=args.scale_iterations, bind_every=50, progress=False,
                                         target_edge=base_edge / factor))
        scaling[label] = {"band_vertices": int(b.band_mask.sum()),
                          "seconds_per_iteration": b.timings["loop"] / max(ran(b), 1)}
        print(f"band x{label}: {scaling[label]['band_vertices']} vertices, "
              f"{1e3 * scaling[label]['seconds_per_iteration']:.1f} ms/iteration")

    out = {
        "case": "sphere_cylinder_insert",
        "iterations": ran(blend),
        "kept": next(a["settings"] for a in blend.attempts if a["kept"]),
        "seconds_total": total,
        "seconds_per_iteration": per_it,
        "seconds_setup": blend.timings["setup"],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "band_vertices": int(blend.band_mask.sum()),
        "fused": {k: report["fused"][k] for k in KEYS},
        "boolean": {k: report["boolean"][k] for k in KEYS},
        "band_scaling": scaling,
    }
    print(json.dumps(out, default=lambda o: o.item() if isinstance(o, np.generic) else str(o)))


if __name__ == "__main__":
    main()
