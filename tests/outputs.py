"""Checks of a finished edit's output folder, shared by the tests that run whole edits."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

STAGES = ["render", "edit", "lift", "align", "extract", "geometry", "texture", "pictures"]


def check_edit_outputs(out: Path) -> dict:
    """Assert what every successful edit leaves in ``out`` (read from its files): every stage
    ran, a valid fused solid whose seam beats the Boolean's, a GLB with both materials, an
    edited image that differs from the reference, and pictures that are not blank. Returns
    the report."""
    import trimesh

    from cm_mitsuba.io.files import read_image

    report = json.loads((out / "report.json").read_text())
    stages = report["stages"]
    assert report["status"] == "ok" and list(stages) == STAGES
    assert stages["geometry"]["watertight"] and stages["geometry"]["self_intersecting_pairs"] == 0
    assert stages["geometry"]["dihedral_seam_max"] < stages["geometry"]["boolean_dihedral_seam_max"]
    glb = trimesh.load(out / "fused.glb", force="scene")
    assert {"preserved", "new"} <= set(glb.geometry)
    edited, reference = read_image(out / "edited.png"), read_image(out / "reference.png")
    assert edited.shape == reference.shape and np.abs(edited - reference).mean() > 1e-3
    for png in ("after_closeup.png", "normals_closeup.png", "seam_heatmap_closeup.png"):
        assert read_image(out / png).std() > 0.01
    # the summary: every panel captioned, the reference-view row as wide as the close-ups' when
    # the camera is square (no empty corner), the last panel of each row drawn
    from cm_mitsuba.pipeline.pictures import SUMMARY_HEIGHT as H

    summary = read_image(out / "summary.png")[..., :3]
    top_width = 3 * round(2 * H * reference.shape[1] / reference.shape[0])
    assert summary.shape[0] == 3 * H and summary.shape[1] == max(top_width, 6 * H)
    for row, right in ((0, top_width), (2 * H, 6 * H)):
        strip = summary[row + 1:row + 12, :right]
        assert strip.max() > 0.95 and (strip.min(axis=(0, 2)) < 0.5).any()   # dark text on white
        assert summary[row + 14:row + H, right - H // 2:right].std() > 0.01
    return report
