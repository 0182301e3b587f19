"""The cm-mitsuba command line: real renders to files, one-line errors with exit codes."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from cm_mitsuba.cli import main
from cm_mitsuba.io import read_image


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
    from cm_mitsuba import procedural
    from cm_mitsuba.io import write_mesh

    edit = procedural.builtin_case("sphere_cylinder_insert")
    paths = [str(write_mesh(tmp_path / f"{name}.ply", *mesh))
             for name, mesh in (("original", edit.original), ("region", edit.region), ("reference", edit.reference))]
    out = tmp_path / "fused"
    assert main(["fuse", *paths, "--iterations", "30", "--out", str(out), "--quiet", "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["fused"]["watertight"] and (out / "fused.ply").is_file() and (out / "geometry.json").is_file()
    assert main(["fuse", paths[0], paths[0].replace("original", "missing"), paths[2], "--out", str(out)]) == 2


@pytest.mark.parametrize("command", ["edit", "fuse"])
def test_more_help(command):
    out = subprocess.run([sys.executable, "-m", "cm_mitsuba.cli", command, "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "--seed" in out.stdout and "--json" in out.stdout
