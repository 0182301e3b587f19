"""The cm-mitsuba command line: real renders to files, one-line errors with exit codes."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from cm_mitsuba.cli import main
from cm_mitsuba.io.files import read_image


def test_render_builtin_writes_images(tmp_path, capsys):
    assert main(["render", "builtin:cube", "--out", str(tmp_path), "--size", "32", "--spp", "4", "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(report["files"]) == 3
    shaded = read_image(tmp_path / "view0_shaded.png")
    assert shaded.shape == (32, 32, 3) and shaded.std() > 0.02  # an object, not a blank frame


@pytest.mark.parametrize("args, message", [
    (["render", "missing.obj"], "mesh file not found"),
    (["render", "builtin:teapot"], "unknown built-in object"),
    (["render", "builtin:cube", "--size", "2"], "--size >= 8"),
])
def test_bad_input_is_one_line_with_exit_2(args, message, capsys, tmp_path):
    assert main(args + ["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_unsupported_format(tmp_path, capsys):
    bad = tmp_path / "notes.txt"
    bad.write_text("hello")
    assert main(["render", str(bad), "--out", str(tmp_path)]) == 2
    assert "unsupported mesh format" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["demo", "render", "metrics"])
def test_help(command):
    out = subprocess.run([sys.executable, "-m", "cm_mitsuba.cli", command, "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "usage: cm-mitsuba" in out.stdout


def test_fuse_command_on_mesh_files(tmp_path, capsys):
    from cm_mitsuba.edit import shapes as procedural
    from cm_mitsuba.io.files import write_mesh

    edit = procedural.builtin_case("sphere_cylinder_insert")
    paths = [str(write_mesh(tmp_path / f"{name}.ply", *mesh))
             for name, mesh in (("original", edit.original), ("region", edit.region), ("reference", edit.reference))]
    out = tmp_path / "fused"
    assert main(["fuse", *paths, "--iterations", "300", "--out", str(out), "--quiet", "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["fused"]["watertight"] and (out / "fused.ply").is_file() and (out / "geometry.json").is_file()
    assert main(["fuse", paths[0], paths[0].replace("original", "missing"), paths[2], "--out", str(out)]) == 2


@pytest.mark.parametrize("command", ["edit", "fuse"])
def test_more_help(command):
    out = subprocess.run([sys.executable, "-m", "cm_mitsuba.cli", command, "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "--seed" in out.stdout and "--json" in out.stdout


def _fuse_files(tmp_path):
    from cm_mitsuba.edit import shapes as procedural
    from cm_mitsuba.io.files import write_mesh

    edit = procedural.builtin_case("sphere_cylinder_insert")
    return [str(write_mesh(tmp_path / f"{name}.ply", *mesh))
            for name, mesh in (("original", edit.original), ("region", edit.region), ("reference", edit.reference))]


def _interrupt(cmd: list[str], signals: int, cwd=None) -> tuple[int, str]:
    """Run ``cmd``, send SIGINT ``signals`` times once the geometry loop has started; (exit code, stderr)."""
    import signal
    import time

    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=cwd)
    lines = []
    for line in proc.stderr:                       # the loop announces itself in a log
        lines.append(line)
        if line.startswith("geometry blend:"):
            break
    time.sleep(3.0)
    for _ in range(signals):
        proc.send_signal(signal.SIGINT)
        time.sleep(0.05)
    rest = proc.stderr.read()
    return proc.wait(timeout=120), "".join(lines) + rest


@pytest.mark.parametrize("signals", [1, 2])
def test_ctrl_c_in_fuse_exits_130(signals, tmp_path):
    out = tmp_path / "out"
    code, err = _interrupt([sys.executable, "-m", "cm_mitsuba.cli", "fuse", *_fuse_files(tmp_path),
                            "--iterations", "100000", "--out", str(out)], signals)
    assert code == 130 and "interrupted" in err.strip().splitlines()[-1], err
    leftovers = [p for p in out.rglob(".*")] if out.exists() else []
    assert not leftovers                                             # atomic writes: no partial files
    if signals == 1:                                                 # one Ctrl-C: the best mesh so far is kept
        report = json.loads((out / "geometry.json").read_text())
        assert report["interrupted"] and (out / "fused.ply").is_file() and report["iterations"] < 100000


def test_ctrl_c_in_edit_exits_130_with_report(tmp_path):
    spec = tmp_path / "edit.json"
    spec.write_text(json.dumps({"mesh": "builtin:cube", "camera": {"origin": [2.4, 2.0, 2.8], "width": 32, "height": 32},
                                "fusion": {"geometry": {"iterations": 100000}}}))
    out = tmp_path / "out"
    code, err = _interrupt([sys.executable, "-m", "cm_mitsuba.cli", "edit", str(spec), "--out", str(out), "--fast"], 1)
    assert code == 130, err
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "interrupted" and report["interrupted"] == "geometry"
    assert (out / "geometry" / "fused.ply").is_file() and "texture" not in report["stages"]


def test_command_timeout_leaves_no_process(tmp_path):
    """A shell command's children die with it when it times out (its own process group)."""
    from cm_mitsuba.edit.backends.base import BackendError
    from cm_mitsuba.edit.backends.command import run_command

    marker = f"sleep {987 + os.getpid() % 7}"
    with pytest.raises(BackendError, match="timed out after 1 s"):
        run_command(["sh", "-c", f"{marker}; echo done > out.png"], tmp_path, 1.0, tmp_path / "out.png")
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert marker not in ps


def test_edit_prints_every_stage_note(tmp_path, capsys, monkeypatch):
    """What a stage noted (a re-oriented reference, a tunnel the extraction left) reaches the
    terminal, not only report.json."""
    import types

    import cm_mitsuba.pipeline.run as pipeline

    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"mesh": "builtin:cube", "operation": "insert"}))
    report = {"stages": {"align": {"seconds": 0.1, "notes": ["reference: re-oriented 3 of 12 faces"]},
                         "extract": {"seconds": 0.1, "notes": ["extraction: the edited mesh has 2 more handle(s)"]},
                         "render": {"seconds": 0.1}}}
    monkeypatch.setattr(pipeline, "run_edit", lambda *a, **k: types.SimpleNamespace(files=[], report=report))
    assert main(["edit", str(spec), "--out", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    assert "edit: note: reference: re-oriented 3 of 12 faces" in err and "edit: note: extraction: the edited" in err
