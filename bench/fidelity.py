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
from cm_mitsuba.pipeline.batch import BatchConfig, run_batch  # noqa: E402
from cm_mitsuba.fidelity.cases import suite_cases, write_specs  # noqa: E402

SHARED = Path(os.environ.get("CM_MITSUBA_SHARED_MESHES", ROOT.parent / "shared" / "meshes"))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="the three-case subset")
    p.add_argument("--fast", action="store_true", help="reduced iterations, resolutions and close-up samples (a smoke run)")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "fidelity")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout", type=float, default=1800.0, help="seconds per case")
    p.add_argument("--no-ray", action="store_true", help="worker subprocesses even if Ray is installed")
    p.add_argument("--scorer", action="append", default=[], metavar="NAME=WEIGHTS")
    p.add_argument("--cases", nargs="+", default=None, metavar="NAME", help="run only these cases (e.g. spot-1)")
    p.add_argument("--remeasure", action="store_true",
                   help="do not run anything: measure the finished cases in OUT again from their files")
    p.add_argument("--compare", type=Path, default=None, metavar="BEFORE",
                   help="do not run anything: compare the suite in OUT with the one in BEFORE (same cases)")
    args = p.parse_args(argv)
    if args.compare:
        return compare_runs(args.compare / "cases", args.out / "cases")
    if args.remeasure:
        return remeasure(args.out / "cases", tuple(args.scorer))

    start = time.perf_counter()
    shared = SHARED if SHARED.is_dir() else None
    if shared is None:
        print(f"note: {SHARED} not found; the suite runs on the built-in objects only", file=sys.stderr)
    cases = suite_cases(shared, seed=args.seed, quick=args.quick)
    if args.cases:
        unknown = set(args.cases) - {c.name for c in cases}
        if unknown:
            p.error(f"unknown case(s) {sorted(unknown)}; the suite has {', '.join(c.name for c in cases)}")
        cases = [c for c in cases if c.name in args.cases]
    specs = write_specs(cases, args.out / "specs")
    cfg = BatchConfig(fast=args.fast, timeout=args.timeout, ray=False if args.no_ray else None,
                      scorers=tuple(args.scorer))
    summary = run_batch(specs, args.out / "cases", cfg,
                        {"suite": {"quick": args.quick, "fast": args.fast, "seed": args.seed}})
    return report(summary, time.perf_counter() - start, args.out / "cases")


def remeasure(folder: Path, scorers: tuple[str, ...]) -> dict:
    """Measure every finished case under ``folder`` again (current metrics code, same files)."""
    from cm_mitsuba.fidelity.metrics import FAST_CLOSEUPS, case_metrics
    from cm_mitsuba.fidelity.report import contact_row, load_records, write_summary
    from cm_mitsuba.fidelity.scorers import load_scorers
    from cm_mitsuba.io.files import load_object, write_json

    start = time.perf_counter()
    loaded, skipped = load_scorers(list(scorers))
    previous = json.loads((folder / "summary.json").read_text()) if (folder / "summary.json").is_file() else {}
    closeups = FAST_CLOSEUPS if previous.get("suite", {}).get("fast") else {}     # as the run measured them
    records = []
    for record in load_records(folder):
        if record.get("status") in ("ok", "rejected"):
            case = Path(record["folder"])
            mesh = json.loads((case / "report.json").read_text())["spec"]["mesh"]
            figures, renders = case_metrics(case, load_object(mesh), scorers=loaded, **closeups)
            figures["quality"]["skipped"] = skipped
            record.update(metrics=figures, row=str(contact_row(case, renders)))
            write_json(case / "case.json", record)
        records.append(record)
    keep = {k: previous[k] for k in ("runner", "ran", "skipped", "seconds", "config", "suite") if k in previous}
    summary_path, _ = write_summary(folder, records, {**keep, "remeasured": True})
    return report(json.loads(summary_path.read_text()), time.perf_counter() - start, folder)


def compare_runs(before: Path, after: Path) -> dict:
    """Print the before/after table (Markdown) of two suite folders; last line: JSON."""
    from cm_mitsuba.fidelity.report import compare, compare_table, load_records

    comparison = compare(load_records(before), load_records(after))
    print(compare_table(comparison))
    result = {k: comparison[k] for k in ("status_before", "status_after")}
    result["common_cases"] = len(comparison["common_cases"])
    result["metrics"] = {k: {"before": m["before"]["median"], "after": m["after"]["median"]}
                         for k, m in comparison["metrics"].items()}
    print(json.dumps(result))
    return result


def report(summary: dict, wall: float, folder: Path) -> dict:
    """Print the table and the final JSON line."""
    print(f"{'metric':44s} {'median':>10s} {'worst':>10s}  worst case")
    for m in summary["metrics"].values():
        print(f"{m['label']:44s} {m['median']:10.4g} {m['worst']:10.4g}  {m['worst_case']}")
    print(f"{summary['cases']} cases, {summary['failures']} not ok: {summary['failed_cases']}; "
          f"{wall:.0f} s; pictures: {folder / 'index.html'}")
    result = {"cases": summary["cases"], "failures": summary["failures"], "failed_cases": summary["failed_cases"],
              "runner": summary.get("runner"), "wall_s": round(wall, 1),
              "metrics": {k: {"median": m["median"], "worst": m["worst"], "worst_case": m["worst_case"]}
                          for k, m in summary["metrics"].items()}}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
