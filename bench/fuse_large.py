"""Benchmark: ``cm-mitsuba fuse`` end to end on large real meshes, and what it spends outside the loop.

For each mesh (the largest shared ones, and a ~100k-face one made by subdividing the penguin
twice), a cylinder is inserted along the normal at the top, or into the fish's flank
(procedural.insertion: M_r, and M_e as the smooth union re-meshed by marching cubes); the
three meshes are written to PLY and ``cm-mitsuba fuse`` runs on them in a fresh process,
default settings. Reported per mesh: wall-clock of the command, the optimisation loop's
share, the stages' timings.

    python bench/fuse_large.py [--meshes fish penguin100k] [--iterations 1000] [--repeat 3]
                               [--baseline DIR]

With ``--repeat N`` every command runs N times and the medians are reported (wall-clock on
these shared 2-core machines varies by ~20 % from run to run). ``--baseline DIR`` names another
source tree of the package (e.g. ``git worktree add /tmp/base HEAD~3``): its command runs beside
each of this tree's, on the same files, first and second in turn, and both are reported
(``baseline``), so a change is measured against its peer in the same session rather than
against a number from another day.
The last line is a JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cm_mitsuba  # noqa: E402,F401  (selects libLLVM before Dr.Jit starts)
import numpy as np  # noqa: E402

SHARED = Path(os.environ.get("CM_MITSUBA_SHARED_MESHES", ROOT.parent / "shared" / "meshes"))
#: name: (folder, file, subdivisions, where the cylinder goes in: the top, or the fish's flank,
#: its top being a fin too thin to sink a cylinder into)
MESHES = {"fish": ("od_fish", "fish.obj", 0, (0.0, 0.0, 1.0)), "bob": ("bob", "bob_tri.obj", 0, (0.0, 1.0, 0.0)),
          "penguin100k": ("od_penguin", "penguin.obj", 2, (0.0, 1.0, 0.0))}


def make_case(name: str, folder: Path) -> dict:
    import trimesh

    from cm_mitsuba.edit import shapes as procedural
    from cm_mitsuba.edit.backends.procedural import welded
    from cm_mitsuba.io.files import load_mesh, write_mesh

    sub, file, levels, direction = MESHES[name]
    v, f = welded(load_mesh(SHARED / sub / file))
    for _ in range(levels):
        v, f = trimesh.remesh.subdivide(v, f)
    v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
    edit = procedural.insertion(v, f, "cylinder", direction=direction, size=0.15, resolution=128)
    paths = {k: write_mesh(folder / f"{name}_{k}.ply", *mesh) for k, mesh in
             (("original", (v, f)), ("region", edit.region), ("reference", edit.reference))}
    return {"faces": int(len(f)), **{k: str(p) for k, p in paths.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=list(MESHES), choices=list(MESHES))
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=1, help="runs per mesh; medians are reported")
    ap.add_argument("--baseline", help="another source tree of the package, run alternately with this one")
    args = ap.parse_args()
    if not SHARED.is_dir():
        print(json.dumps({"skipped": f"{SHARED} not found"}))
        return
    trees = {"this": ROOT, **({"baseline": Path(args.baseline).resolve()} if args.baseline else {})}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in args.meshes:
            case = make_case(name, tmp)
            runs = {tree: [] for tree in trees}
            for k in range(max(1, args.repeat)):
                # which goes first alternates: the first of a pair pays for cold caches
                for tree in (list(trees) if k % 2 else list(reversed(trees))):
                    runs[tree].append(_fuse(case, trees[tree], tmp / f"{name}_{tree}{k}", args.iterations))
            summary = {tree: _summary(runs[tree]) for tree in trees}
            results[name] = {"faces": case["faces"], **summary["this"]}
            if args.baseline:
                results[name]["baseline"] = summary["baseline"]
            for tree, r in summary.items():
                if "wall_s" in r:
                    print(f"{name} ({tree}): {case['faces']} faces, median of {r['runs']}: {r['wall_s']:.1f} s wall, "
                          f"loop {r['loop_s']:.1f} s (outside the loop {100 * r['outside_loop_share']:.0f}%), "
                          f"output {r['output']}", file=sys.stderr)
    print(json.dumps(results))


def _fuse(case: dict, tree: Path, out: Path, iterations: int) -> tuple[float, dict | str]:
    """One ``cm-mitsuba fuse`` of the case with the package of ``tree``: (wall, geometry.json or the error)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    t0 = time.perf_counter()
    run = subprocess.run([sys.executable, "-m", "cm_mitsuba.cli", "fuse", case["original"], case["region"],
                          case["reference"], "--iterations", str(iterations), "--out", str(out), "--quiet", "--json"],
                         capture_output=True, text=True, env=env,
                         cwd=out.parent)      # not a tree's root: ``-m`` imports from the working directory first
    wall = time.perf_counter() - t0
    if run.returncode not in (0, 1):
        return wall, (run.stderr.strip().splitlines() or ["no message"])[-1]
    return wall, json.loads((out / "geometry.json").read_text())


def _summary(runs: list[tuple[float, dict | str]]) -> dict:
    """Medians over the runs of one tree (the first failure instead, if one failed)."""
    failed = [r for _, r in runs if isinstance(r, str)]
    if failed:
        return {"failed": failed[:1]}
    walls, reports = [w for w, _ in runs], [r for _, r in runs]
    report = reports[-1]
    return {"exit": 1 if report["rejected"] else 0, "runs": len(walls),
            "wall_s": round(float(np.median(walls)), 1), "wall_s_runs": [round(w, 1) for w in walls],
            "loop_s": round(float(np.median([r["timings"]["loop"] for r in reports])), 1),
            "outside_loop_share": round(float(np.median([1 - r["timings"]["loop"] / w
                                                         for r, w in zip(reports, walls)])), 3),
            "timings": {k: float(np.median([r["timings"][k] for r in reports])) for k in report["timings"]},
            "output": report["output"], "refrozen": report["refrozen"],
            "dihedral_seam_max": report["fused"]["dihedral_seam_max"],
            "boolean_dihedral_seam_max": report["boolean"]["dihedral_seam_max"]}


if __name__ == "__main__":
    main()
