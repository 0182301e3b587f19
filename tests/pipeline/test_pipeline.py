"""The whole edit, end to end: scenes, the CLI, real meshes and every bad-input path."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cm_mitsuba.edit.align import AlignmentError
from cm_mitsuba.edit.backends import BackendError
from cm_mitsuba.cli import main
from cm_mitsuba.io.files import InputError
from cm_mitsuba.pipeline.run import run_edit
from cm_mitsuba.spec import Backend, Camera, EditSpec, SpecError

SCENES = Path(__file__).resolve().parents[2] / "scenes"
FAST = dict(fast=True, progress=False)


def _small(spec: EditSpec, size: int = 96) -> EditSpec:
    spec.camera = Camera(spec.camera.origin, spec.camera.target, spec.camera.up, spec.camera.fov, size, size)
    return spec


def test_cli_edit_exit_codes(tmp_path, capsys):
    assert main(["edit", str(tmp_path / "missing.json")]) == 2
    assert "edit spec not found" in capsys.readouterr().err


def _spec(mesh: str, **kw) -> EditSpec:
    return EditSpec(mesh=mesh, camera=Camera(width=64, height=64), **kw)


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_unsupported_format_and_faceless_mesh(tmp_path):
    with pytest.raises(InputError, match="unsupported mesh format"):
        run_edit(_spec(str(_write(tmp_path, "m.fbx", "x"))), tmp_path / "o1", **FAST)
    cloud = _write(tmp_path, "cloud.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                   "property float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    with pytest.raises(InputError, match="no faces|no triangle mesh"):
        run_edit(_spec(str(cloud)), tmp_path / "o2", **FAST)


def test_bad_spec_fields():
    with pytest.raises(SpecError, match="operation"):
        EditSpec(mesh="builtin:cube", operation="explode")
    with pytest.raises(SpecError, match="arrow"):
        EditSpec(mesh="builtin:cube", operation="drag")


def test_edited_image_of_the_wrong_size_keeps_earlier_outputs(tmp_path):
    from cm_mitsuba.io.files import write_image

    wrong = write_image(tmp_path / "edited.png", np.zeros((40, 50, 3)))
    spec = _spec("builtin:cube", editor=Backend("files", {"image": str(wrong)}))
    with pytest.raises(InputError, match="40|50"):
        run_edit(spec, tmp_path / "out", **FAST)
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert "render" in report["stages"] and "InputError" in report["failed"]["error"]
    assert (tmp_path / "out" / "reference.png").is_file()


def test_generated_mesh_that_does_not_overlap(tmp_path):
    import trimesh

    torus = trimesh.creation.torus(1.0, 0.3)
    path = tmp_path / "torus.ply"
    torus.export(path)
    spec = _spec("builtin:cube", lifter=Backend("files", {"mesh": str(path)}))
    with pytest.raises(AlignmentError, match="does not overlap"):
        run_edit(spec, tmp_path / "out", **FAST)
    assert (tmp_path / "out" / "generated.ply").is_file()  # what was computed before is kept


def test_failing_and_slow_backend_commands(tmp_path):
    import sys

    fail = _write(tmp_path, "fail.py", "import sys; sys.stderr.write('model exploded\\n'); sys.exit(3)")
    slow = _write(tmp_path, "slow.py", "import time; time.sleep(30)")
    cmd = lambda script, **o: Backend("command", {"command": f"{sys.executable} {script} {{input}} {{output}}", **o})  # noqa: E731
    with pytest.raises(BackendError, match="model exploded"):
        run_edit(_spec("builtin:cube", editor=cmd(fail)), tmp_path / "o1", **FAST)
    with pytest.raises(BackendError, match="(?i)time"):
        run_edit(_spec("builtin:cube", editor=cmd(slow, timeout=1)), tmp_path / "o2", **FAST)


def test_unreachable_service(tmp_path):
    import socket

    with socket.socket() as s:  # a local port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    spec = _spec("builtin:cube", lifter=Backend("meshy", {"api_key": "test", "base_url": f"http://127.0.0.1:{port}",
                                                         "timeout": 5}))
    with pytest.raises(BackendError, match="(?i)reach"):
        run_edit(spec, tmp_path / "out", **FAST)


# Spot is edited in a scene by notebooks/05 and measured by the fidelity suite, so it is not run
# a third time here.
@pytest.mark.parametrize("folder, name", [("bob", "bob_tri.obj"), ("od_fish", "fish.obj")])
def test_cli_edit_on_real_meshes(shared_meshes, folder, name, tmp_path, capsys):
    src = shared_meshes / folder
    work = tmp_path / folder
    shutil.copytree(src, work)  # the shared folder is read-only; inputs must stay untouched anyway
    before = {p.name: p.read_bytes() for p in work.iterdir()}
    spec = {"mesh": str(work / name), "operation": "insert", "camera": {"width": 64, "height": 64,
            "origin": [2.5, 1.5, 2.5]}, "fusion": {"kind": "cylinder", "size": 0.12}}
    path = tmp_path / "edit.json"
    path.write_text(json.dumps(spec))
    assert main(["edit", str(path), "--out", str(tmp_path / "out"), "--fast", "--quiet", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert printed == report        # --json prints the report the run wrote
    assert report["stages"]["geometry"]["watertight"]
    # harmonisation never makes the seam worse (next to it, new surface on M_o keeps M_o's texture)
    texture = report["stages"]["texture"]
    assert texture["seam_de2000_median_after"] <= texture["seam_de2000_median_before"] + 1e-9
    assert {p.name: p.read_bytes() for p in work.iterdir()} == before


def test_new_colours_from_the_projected_edited_image(tmp_path):
    spec = EditSpec(mesh="builtin:cube", camera=Camera(origin=(2.4, 2.0, 2.8), width=96, height=96),
                    fusion={"kind": "cylinder", "direction": [0.35, 1.0, 0.25], "size": 0.22, "colors": "image"})
    report = run_edit(spec, tmp_path, **FAST).report
    texture = report["stages"]["texture"]
    assert texture["new_faces"] > 0 and texture["seam_de2000_median_after"] < 5.0
