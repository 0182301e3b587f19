"""The fidelity suite: every case of cm_mitsuba.fidelity.cases through the whole pipeline.

    .venv/bin/python bench/fidelity.py [--quick] [--fast] [--out out/fidelity] [--no-ray]

Writes the cases' specs to OUT/specs, runs them with ``cm-mitsuba batch`` into OUT/cases
(Ray when installed, else worker subprocesses; finished cases are skipped when re-run),
measures each from its files and writes OUT/cases/summary.json and index.html. Prints a
table of the medians and worst cases; the last line is a JSON object with, per metric, the
median and the worst case, and the number of cases that are not ok.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cm_mitsuba  # noqa: E402,F401  (selects libLLVM before Dr.Jit starts)
from cm_mitsuba.batch import BatchConfig, run_batch  # noqa: E402
from cm_mitsuba.fidelity.cases import suite_cases, write_specs  # noqa: E402

SHARED = Path(os.environ.get("CM_MITSUBA_SHARED_MESHES", ROOT.parent / "shared" / "meshes"))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="the three-case subset")
    p.add_argument("--fast", action="store_true", help="reduced iterations and resolutions")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "fidelity")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout", type=float, default=1800.0, help="seconds per case")
    p.add_argument("--no-ray", action="store_true", help="worker subprocesses even if Ray is installed")
    p.add_argument("--scorer", action="append", default=[], metavar="NAME=WEIGHTS")
    args = p.parse_args(argv)

    start = time.perf_counter()
    shared = SHARED if SHARED.is_dir() else None
    if shared is None:
        print(f"note: {SHARED} not found; the suite runs on the built-in objects only", file=sys.stderr)
    cases = suite_cases(shared, seed=args.seed, quick=args.quick)
    specs = write_specs(cases, args.out / "specs")
    cfg = BatchConfig(fast=args.fast, timeout=args.timeout, ray=False if args.no_ray else None,
                      scorers=tuple(args.scorer))
    summary = run_batch(specs, args.out / "cases", cfg,
                        {"suite": {"quick": args.quick, "fast": args.fast, "seed": args.seed}})
    wall = time.perf_counter() - start
    print(f"{'metric':44s} {'median':>10s} {'worst':>10s}  worst case")
    for m in summary["metrics"].values():
        print(f"{m['label']:44s} {m['median']:10.4g} {m['worst']:10.4g}  {m['worst_case']}")
    print(f"{summary['cases']} cases, {summary['failures']} not ok: {summary['failed_cases']}; "
          f"{wall:.0f} s; pictures: {args.out / 'cases' / 'index.html'}")
    result = {"cases": summary["cases"], "failures": summary["failures"], "failed_cases": summary["failed_cases"],
              "runner": summary["runner"], "wall_s": round(wall, 1),
              "metrics": {k: {"median": m["median"], "worst": m["worst"], "worst_case": m["worst_case"]}
                          for k, m in summary["metrics"].items()}}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
