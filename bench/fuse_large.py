"""Benchmark: ``cm-mitsuba fuse`` end to end on large real meshes, and what it spends outside the loop.

For each mesh (the largest shared ones, and a ~100k-face one made by subdividing the penguin
twice), a cylinder is inserted along the normal at the top (procedural.insertion: M_r, and
M_e as the smooth union re-meshed by marching cubes); the three meshes are written to PLY
and ``cm-mitsuba fuse`` runs on them in a fresh process, default settings. Reported per
mesh: wall-clock of the command, the optimisation loop's share, the stages' timings.

    python bench/fuse_large.py [--meshes fish penguin100k] [--iterations 1000] [--repeat 3]

With ``--repeat N`` every command runs N times and the medians are reported (wall-clock on
these shared 2-core machines varies by ~20 % from run to run). The last line is a JSON object.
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
MESHES = {"fish": ("od_fish", "fish.obj", 0), "bob": ("bob", "bob_tri.obj", 0),
          "penguin100k": ("od_penguin", "penguin.obj", 2)}


def make_case(name: str, folder: Path) -> dict:
    import trimesh

    from cm_mitsuba.edit import shapes as procedural
    from cm_mitsuba.edit.backends.procedural import welded
    from cm_mitsuba.io.files import load_mesh, write_mesh

    sub, file, levels = MESHES[name]
    v, f = welded(load_mesh(SHARED / sub / file))
    for _ in range(levels):
        v, f = trimesh.remesh.subdivide(v, f)
    v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
    edit = procedural.insertion(v, f, "cylinder", direction=(0.0, 1.0, 0.0), size=0.15, resolution=128)
    paths = {k: write_mesh(folder / f"{name}_{k}.ply", *mesh) for k, mesh in
             (("original", (v, f)), ("region", edit.region), ("reference", edit.reference))}
    return {"faces": int(len(f)), **{k: str(p) for k, p in paths.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=list(MESHES), choices=list(MESHES))
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=1, help="runs per mesh; medians are reported")
    args = ap.parse_args()
    if not SHARED.is_dir():
        print(json.dumps({"skipped": f"{SHARED} not found"}))
        return
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in args.meshes:
            case = make_case(name, tmp)
            walls, reports = [], []
            for k in range(max(1, args.repeat)):
                out = tmp / f"{name}_out{k}"
                t0 = time.perf_counter()
                run = subprocess.run([sys.executable, "-m", "cm_mitsuba.cli", "fuse", case["original"],
                                      case["region"], case["reference"], "--iterations", str(args.iterations),
                                      "--out", str(out), "--quiet", "--json"], capture_output=True, text=True)
                walls.append(time.perf_counter() - t0)
                if run.returncode not in (0, 1):
                    break
                reports.append(json.loads((out / "geometry.json").read_text()))
            if run.returncode not in (0, 1):
                results[name] = {"faces": case["faces"], "failed": run.stderr.strip().splitlines()[-1:]}
                continue
            report = reports[-1]
            wall = float(np.median(walls))
            loop = float(np.median([r["timings"]["loop"] for r in reports]))
            share = float(np.median([1 - r["timings"]["loop"] / w for r, w in zip(reports, walls)]))
            timings = {k: float(np.median([r["timings"][k] for r in reports])) for k in report["timings"]}
            results[name] = {"faces": case["faces"], "exit": run.returncode, "runs": len(walls),
                             "wall_s": round(wall, 1), "wall_s_runs": [round(w, 1) for w in walls],
                             "loop_s": round(loop, 1), "outside_loop_share": round(share, 3),
                             "timings": timings, "output": report["output"], "refrozen": report["refrozen"],
                             "dihedral_seam_max": report["fused"]["dihedral_seam_max"],
                             "boolean_dihedral_seam_max": report["boolean"]["dihedral_seam_max"]}
            print(f"{name}: {case['faces']} faces, median of {len(walls)}: {wall:.1f} s wall, loop {loop:.1f} s "
                  f"(outside the loop {100 * share:.0f}%), output {report['output']}", file=sys.stderr)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
