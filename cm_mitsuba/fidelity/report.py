"""What people look at: a contact-sheet row per case, and the suite's summary and HTML page.

A row is five panels of one height: before and after (the pipeline's reference-view
renders), the close-up of the result made for the metrics, the pipeline's seam heat map and
a texture map of CIEDE2000 between the result and the original in that close-up (blue 0 ->
red 10+, white where either is missing), each captioned. ``summary.json`` holds every case's
record and, per metric, the median and the worst case; ``index.html`` is a table of all cases
with their rows, sortable by any column by clicking its header, worst cases first.
"""
from __future__ import annotations

import html
import json
import math
from pathlib import Path

import numpy as np

from ..io.files import atomic_path, read_image, write_image, write_json
from ..render.passes import captioned
from ..texture.seam import delta_e_map

ROW_HEIGHT = 160
#: The headline metrics: (record key path, label, which direction is worse)
HEADLINE = (
    ("geometry.valid", "valid", "low"),
    ("geometry.verbatim_far", "verbatim far faces", "low"),
    ("geometry.band_normal_p95", "band normal dev p95 (deg)", "high"),
    ("geometry.band_normal_mean", "band normal dev mean (deg)", "high"),
    ("geometry.reference_normal_p95", "the same for M_e's own faces (its smoothness), p95", "info"),
    ("geometry.reference_normal_mean", "the same for M_e's own faces (its smoothness), mean", "info"),
    ("geometry.reference_smooth", "M_e smooth in the band (meets the band bars itself)", "info"),
    ("geometry.exact_normal_p95", "the same for the exact shape (the floor), p95", "info"),
    ("geometry.exact_normal_mean", "the same for the exact shape (the floor), mean", "info"),
    ("geometry.band_chamfer_ratio", "band Chamfer / Boolean's", "high"),
    ("geometry.exact_chamfer_ratio", "the same for the exact shape (the floor)", "info"),
    ("geometry.dihedral_seam_max", "seam dihedral max (deg)", "high"),
    ("geometry.reference_dihedral_seam_max", "M_e's seam dihedral max (deg)", "info"),
    ("geometry.boolean_dihedral_seam_max", "Boolean seam dihedral max (deg)", "info"),
    ("geometry.coincident_deviation_mean", "deviation where M_e = M_o (deg)", "high"),
    ("geometry.near_original_deviation_mean", "deviation where M_e is near M_o (deg)", "info"),
    ("geometry.reference_ring_deviation", "M_e off M_o at the band's edge (deg)", "info"),
    ("geometry.self_intersecting_pairs", "self-intersecting pairs", "high"),
    ("geometry.removed_volume", "removed volume", "info"),
    ("texture.seam_de_median", "seam dE00 median", "high"),
    ("texture.seam_de_p95", "seam dE00 p95", "high"),
    ("texture.seam_de_original_median", "same pixel pairs on M_o, median", "info"),
    ("texture.seam_de_original_p95", "same pixel pairs on M_o, p95", "info"),
    ("texture.seam_de_added_median", "seam dE00 the edit added (pair: result - M_o), median", "abs"),
    ("texture.seam_de_added_p95", "seam dE00 the edit added (pair: result - M_o), p95", "high"),
    ("texture.ring_gap", "ring L* gap", "abs"),
    ("texture.ring_gap_original", "same rings on M_o", "info"),
    ("texture.ring_gap_added", "ring L* gap the edit added", "abs"),
    ("texture.seam_albedo_de_p95", "seam dE00 p95 (albedo)", "high"),
    ("texture.albedo_speckle", "speckled share of the new material (albedo)", "high"),
    ("texture.seam_albedo_ring_gap_added", "ring L* gap added (albedo)", "abs"),
    ("texture.foot_albedo_de_p95", "dE00 p95 where the part leaves M_o (albedo)", "high"),
    ("texture.foot_albedo_ring_gap_added", "ring L* gap there (albedo), added", "abs"),
    ("texture.on_original_de_median", "dE00 to M_o where on M_o, median", "high"),
    ("texture.on_original_de_p95", "dE00 to M_o where on M_o, p95", "high"),
    ("texture.detail_kept", "detail kept", "low"),
    ("texture.part_de_median", "dE00 of the part to M_e's colours, median", "info"),
    ("texture.part_de_p95", "dE00 of the part to M_e's colours, p95", "info"),
    ("texture.gltf_errors", "glTF validator errors", "high"),
    ("texture.gltf_warnings", "glTF validator warnings", "high"),
    ("quality.niqe_before", "NIQE before", "info"),
    ("quality.niqe_after", "NIQE after", "high"),
    ("seconds_total", "wall-clock (s)", "high"),
    ("peak_rss_mb", "peak RSS (MB)", "high"),
)


def value(record: dict, key: str):
    """``record``'s value at a dotted key (``metrics.`` implied for the metric groups), or None."""
    node = record.get("metrics", {}) if key.split(".")[0] in ("geometry", "texture", "quality") else record
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    if isinstance(node, bool):
        return float(node)
    return node if isinstance(node, (int, float)) and math.isfinite(node) else None


# ----------------------------------------------------------------------------------------
# Pictures
# ----------------------------------------------------------------------------------------

def contact_row(folder, renders: list[dict], height: int = ROW_HEIGHT) -> Path:
    """``fidelity_row.png`` of a case: before | after | close-up | seam heat map | texture dE map."""
    folder = Path(folder)
    panels = []
    for name, caption in (("before_reference.png", "before"), ("after_reference.png", "after")):
        if (folder / name).is_file():
            panels.append(captioned(read_image(folder / name), caption, height))
    if renders:
        r = renders[0]
        panels.append(captioned(r["after"], "close-up (GLB)", height))
        if (folder / "seam_heatmap_closeup.png").is_file():
            panels.append(captioned(read_image(folder / "seam_heatmap_closeup.png"), "seam heat map", height))
        panels.append(captioned(delta_e_map(r["after"], r["before"], r["covered"] & r["covered_before"]),
                             "texture dE00 vs M_o", height))
    row = np.concatenate(panels, axis=1) if panels else np.ones((height, height, 3), np.float32)
    return write_image(folder / "fidelity_row.png", row)


# ----------------------------------------------------------------------------------------
# The suite's summary
# ----------------------------------------------------------------------------------------

def aggregate(records: list[dict]) -> dict:
    """Per headline metric: median, worst value and worst case over the cases that have it."""
    out = {}
    for key, label, worse in HEADLINE:
        vals = [(value(r, key), r["name"]) for r in records]
        vals = [(v, n) for v, n in vals if v is not None]
        if not vals:
            continue
        numbers = np.array([v for v, _ in vals], np.float64)
        if worse == "low":
            k = int(np.argmin(numbers))
        elif worse == "abs":
            k = int(np.argmax(np.abs(numbers)))
        else:
            k = int(np.argmax(numbers))
        out[key] = {"label": label, "median": float(np.median(numbers)), "worst": float(numbers[k]),
                    "worst_case": vals[k][1], "cases": len(vals)}
    return out


def compare(before: list[dict], after: list[dict]) -> dict:
    """Two runs of the suite side by side: each one's status counts, and the headline metrics
    (:func:`aggregate`) over the cases both runs measured, so a change is judged on equal terms."""
    measured = lambda rs: {r["name"]: r for r in rs if r.get("status") in ("ok", "rejected")}  # noqa: E731
    b, a = measured(before), measured(after)
    common = sorted(set(b) & set(a))
    count = lambda rs: {s: sum(r.get("status") == s for r in rs) for s in sorted({r.get("status") for r in rs})}  # noqa: E731
    agg_b, agg_a = aggregate([b[n] for n in common]), aggregate([a[n] for n in common])
    return {"common_cases": common, "status_before": count(before), "status_after": count(after),
            "metrics": {k: {"label": agg_a[k]["label"], "before": agg_b[k], "after": agg_a[k]}
                        for k in agg_a if k in agg_b}}


def compare_table(comparison: dict) -> str:
    """:func:`compare` as a Markdown table (median and worst case, before → after)."""
    lines = [f"cases measured in both runs: {len(comparison['common_cases'])}; status before "
             f"{comparison['status_before']}, after {comparison['status_after']}", "",
             "| metric | median before | median after | worst before | worst after |", "|---|---|---|---|---|"]
    for m in comparison["metrics"].values():
        b, a = m["before"], m["after"]
        lines.append(f"| {m['label']} | {b['median']:.4g} | {a['median']:.4g} | {b['worst']:.4g} ({b['worst_case']}) "
                     f"| {a['worst']:.4g} ({a['worst_case']}) |")
    return "\n".join(lines)


def badness(record: dict) -> float:
    """A single number to sort cases by, worst first: failures, invalid output, then seam figures."""
    if record.get("status") not in ("ok", "rejected"):
        return 1e9
    score = 0.0 if record.get("status") == "ok" else 1e6
    if value(record, "geometry.valid") == 0.0:
        score += 1e5
    for key, scale in (("geometry.band_normal_p95", 8.0), ("geometry.dihedral_seam_max", 30.0),
                       ("texture.seam_de_p95", 5.0), ("texture.on_original_de_p95", 3.0)):
        v = value(record, key)
        score += 0.0 if v is None else v / scale
    return score


def write_summary(out, records: list[dict], extra: dict | None = None) -> tuple[Path, Path]:
    """``summary.json`` and ``index.html`` of a batch in ``out``."""
    out = Path(out)
    records = sorted(records, key=badness, reverse=True)
    failures = [r["name"] for r in records if r.get("status") not in ("ok",)]
    summary = {"cases": len(records), "failures": len(failures), "failed_cases": failures,
               "metrics": aggregate(records), **(extra or {}), "records": records}
    summary_path = write_json(out / "summary.json", summary)
    return summary_path, write_html(out / "index.html", summary)


def _cell(v) -> str:
    if v is None:
        return '<td data-v="">–</td>'
    return f'<td data-v="{v:.6g}">{v:.3g}</td>'


_SORT_JS = """
document.querySelectorAll('th').forEach((th, col) => th.addEventListener('click', () => {
  const body = th.closest('table').tBodies[0];
  const rows = Array.from(body.rows);
  const dir = th.dataset.dir === 'desc' ? 'asc' : 'desc';
  document.querySelectorAll('th').forEach(h => delete h.dataset.dir);
  th.dataset.dir = dir;
  const key = r => { const v = r.cells[col].dataset.v; return v === '' || v === undefined ? NaN : parseFloat(v); };
  rows.sort((a, b) => {
    const x = key(a), y = key(b);
    if (isNaN(x) && isNaN(y)) return a.cells[col].textContent.localeCompare(b.cells[col].textContent);
    if (isNaN(x)) return 1; if (isNaN(y)) return -1;
    return dir === 'desc' ? y - x : x - y;
  });
  rows.forEach(r => body.appendChild(r));
}));
"""


def write_html(path, summary: dict) -> Path:
    """The suite's page: aggregates, then one table row per case with its contact-sheet row."""
    path = Path(path)
    head = ["case", "status", "badness"] + [label for _, label, _ in HEADLINE] + ["pictures"]
    rows = []
    for r in summary["records"]:
        picture = Path(r.get("folder", "")) / "fidelity_row.png"
        rel = picture.relative_to(path.parent) if picture.is_absolute() and path.parent in picture.parents \
            else picture
        img = f'<img src="{html.escape(str(rel))}" height="{ROW_HEIGHT // 2}">' if picture.is_file() else ""
        message = html.escape(str(r.get("message", "")))[:300]
        cells = [f'<td data-v="">{html.escape(r["name"])}</td>',
                 f'<td data-v="" title="{message}">{html.escape(r.get("status", "?"))}</td>',
                 _cell(badness(r))] + [_cell(value(r, k)) for k, _, _ in HEADLINE] + [f"<td>{img}</td>"]
        rows.append("<tr>" + "".join(cells) + "</tr>")
    agg = "".join(f"<tr><td>{html.escape(m['label'])}</td><td>{m['median']:.3g}</td><td>{m['worst']:.3g}</td>"
                  f"<td>{html.escape(m['worst_case'])}</td></tr>" for m in summary["metrics"].values())
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>cm_mitsuba fidelity suite</title>
<style>body{{font-family:sans-serif;font-size:13px}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:2px 5px;text-align:right}} th{{cursor:pointer;background:#eee}}
td:first-child{{text-align:left}}</style></head><body>
<h1>Fidelity suite: {summary['cases']} cases, {summary['failures']} not ok</h1>
<h2>Medians and worst cases</h2>
<table><thead><tr><th>metric</th><th>median</th><th>worst</th><th>worst case</th></tr></thead><tbody>{agg}</tbody></table>
<h2>Cases (worst first; click a header to sort)</h2>
<table><thead><tr>{''.join(f'<th>{html.escape(h)}</th>' for h in head)}</tr></thead>
<tbody>{''.join(rows)}</tbody></table>
<script>{_SORT_JS}</script></body></html>
"""
    with atomic_path(path) as tmp:
        tmp.write_text(page)
    return path


def load_records(out) -> list[dict]:
    """Every ``case.json`` under a batch folder, its ``folder`` the one it was found in: a batch
    folder that was copied or moved is read (and re-measured, and its pictures shown) where it
    is now, never where it was written."""
    records = []
    for path in sorted(Path(out).glob("*/case.json")):
        record = json.loads(path.read_text())
        record["folder"] = str(path.parent.resolve())
        records.append(record)
    return records
