"""Bad input through the command line, as a new user would give it: one line, exit 2, nothing touched.

Each probe builds its inputs in a fresh folder, runs ``cm-mitsuba`` in-process and checks:
the exit code, that stderr is one line naming the problem (no traceback), that no input's
bytes changed, and that nothing was left behind (no temporary files; a spec that fails its
checks creates no output folder). Every probe fails before any expensive stage.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from cm_mitsuba.cli import main
from cm_mitsuba.io.files import write_mesh

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def _box(path: Path, extents=(1, 1, 1), centre=(0, 0, 0), drop: int = 0) -> Path:
    b = trimesh.creation.box(extents=extents)
    return write_mesh(path, np.array(b.vertices) + centre, np.array(b.faces)[drop:])


def _ball(path: Path, radius: float, centre) -> Path:
    s = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    return write_mesh(path, np.array(s.vertices) + centre, np.array(s.faces))


def _fuse_inputs(tmp: Path, original=None, region=None, reference=None) -> list[str]:
    o = original or _ball(tmp / "original.ply", 1.0, (0, 0, 0))
    r = region or _box(tmp / "region.ply", (0.3, 0.3, 1.0), (0, 0, 1.0))
    e = reference or (o if original else _ball(tmp / "reference.ply", 1.0, (0, 0, 0)))
    return [str(o), str(r), str(e)]


def _spec(tmp: Path, **fields) -> str:
    data = {"mesh": "builtin:cube", "camera": {"width": 32, "height": 32}}
    data.update(fields)
    path = tmp / "edit.json"
    path.write_text(json.dumps(data))
    return str(path)


def _write(tmp: Path, name: str, content: bytes | str) -> str:
    p = tmp / name
    p.write_bytes(content.encode() if isinstance(content, str) else content)
    return str(p)


def _non_manifold(tmp: Path) -> str:
    a, b = trimesh.creation.box(), trimesh.creation.box()
    b.apply_translation([1.0, 1.0, 0.0])                     # touches the first along one edge
    m = trimesh.util.concatenate([a, b])
    m.merge_vertices()
    return str(write_mesh(tmp / "two_boxes.ply", np.array(m.vertices), np.array(m.faces)))


def _truncated_stl(tmp: Path) -> str:
    b = trimesh.creation.box()
    data = b.export(file_type="stl")
    return _write(tmp, "cut.stl", data[: len(data) // 2 + 7])


def _overwrite(tmp: Path) -> list[str]:
    folder = tmp / "a"
    folder.mkdir()
    _fuse_inputs(folder,  # the previous run's outputs given back as inputs, same folder as --out
                 original=_ball(folder / "fused.ply", 1.0, (0, 0, 0)),
                 region=_box(folder / "boolean.ply", (0.3, 0.3, 1.0), (0, 0, 1.0)),
                 reference=_ball(folder / "fused.obj", 1.0, (0, 0, 0)))
    return ["fuse", *(str(folder / n) for n in ("fused.ply", "boolean.ply", "fused.obj")), "--out", str(folder)]


def _hard_link(tmp: Path) -> list[str]:
    paths = _fuse_inputs(tmp)
    (tmp / "out").mkdir()
    os.link(paths[0], tmp / "out" / "boolean.ply")
    return ["fuse", *paths, "--out", str(tmp / "out")]


def _lifter_mesh_in_out(tmp: Path) -> list[str]:
    generated = _ball(tmp / "generated.ply", 1.0, (0, 0, 0))
    spec = _spec(tmp, lifter={"name": "files", "options": {"mesh": "generated.ply"}})
    return ["edit", spec, "--out", str(tmp), "--fast", "--quiet"], generated


def _missing_texture(tmp: Path) -> str:
    (tmp / "m.mtl").write_text("newmtl m\nmap_Kd nowhere.png\n")
    return _write(tmp, "m.obj", "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")


def _scene(tmp: Path) -> str:
    """A scene with a sphere, a ground rectangle and no mesh file: what the scene probes edit."""
    return _write(tmp, "scene.xml", """<scene version="3.0.0">
    <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="32"/>
        <integer name="height" value="32"/></film></sensor>
    <shape type="sphere" id="ball"/>
    <shape type="rectangle" id="ground"/>
</scene>""")


def _scene_spec(tmp: Path, **fields) -> str:
    _scene(tmp)
    data = {"scene": "scene.xml", **fields}
    return _write(tmp, "edit.json", json.dumps(data))


PROBES = [
    # render: files that cannot be meshes
    ("missing mesh", lambda t: ["render", str(t / "nope.obj")], "mesh file not found"),
    ("unsupported format", lambda t: ["render", _write(t, "m.fbx", "x")], "unsupported mesh format"),
    ("empty file", lambda t: ["render", _write(t, "e.ply", b"")], "cannot read mesh"),
    ("truncated STL", lambda t: ["render", _truncated_stl(t)], "cannot read mesh|no faces|no triangle"),
    ("binary renamed .obj", lambda t: ["render", _write(t, "b.obj", bytes(range(256)) * 40)],
     "no triangle mesh|no faces|cannot read mesh"),
    ("point cloud", lambda t: ["render", _write(t, "c.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                                                          "property float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")],
     "no faces|no triangle mesh"),
    ("NaN vertex", lambda t: ["render", _write(t, "n.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")], "NaN"),
    ("missing texture", lambda t: ["render", _missing_texture(t)], "is missing at"),
    ("tiny size", lambda t: ["render", "builtin:cube", "--size", "2"], "--size >= 8"),
    ("unknown built-in", lambda t: ["render", "builtin:teapot"], "unknown built-in object"),
    # fuse: meshes that cannot be fused as given
    ("open original", lambda t: ["fuse", *_fuse_inputs(t, original=_box(t / "open.ply", (2, 2, 2), drop=1),
                                                        region=_box(t / "r.ply", (0.3, 0.3, 1.0), (0, 0, -1.0)))],
     "open boundary"),
    ("non-manifold original", lambda t: ["fuse", *_fuse_inputs(t, original=_non_manifold(t),
                                                                region=_box(t / "r.ply", (0.3, 0.3, 1.0), (0, 0, 0.5)))],
     "non-manifold edges: 1 edge shared"),
    ("region apart", lambda t: ["fuse", *_fuse_inputs(t, region=_box(t / "far.ply", (0.3, 0.3, 0.3), (5, 0, 0)))],
     "does not touch the original"),
    ("misaligned reference", lambda t: ["fuse", *_fuse_inputs(t, reference=_ball(t / "moved.ply", 1.0, (6, 0, 0)))],
     "overlaps the original only 0%"),
    ("outputs over inputs", _overwrite, "would overwrite"),
    ("hard-linked input in out", _hard_link, "hard link"),
    ("output folder is a file", lambda t: ["fuse", *_fuse_inputs(t), "--out", _write(t, "file.txt", "x")], "is a file"),
    ("output under a file", lambda t: ["fuse", *_fuse_inputs(t), "--out", str(Path(_write(t, "f.txt", "x")) / "sub")],
     "cannot write to the output folder"),
    ("negative iterations", lambda t: ["fuse", *_fuse_inputs(t), "--iterations", "-1"], "--iterations must be >= 0"),
    # edit: specs checked whole before anything runs
    ("missing spec", lambda t: ["edit", str(t / "none.json")], "edit spec not found"),
    ("JSON syntax", lambda t: ["edit", _write(t, "bad.json", "{\"mesh\": ")], "is not valid JSON"),
    ("camera width type", lambda t: ["edit", _spec(t, camera={"width": "big"})], "camera.width must be an integer"),
    ("camera fov", lambda t: ["edit", _spec(t, camera={"fov": 0, "width": 32, "height": 32})], "camera.fov must lie in"),
    ("fusion type", lambda t: ["edit", _spec(t, fusion=[1, 2])], "fusion must be a JSON object"),
    ("iterations type", lambda t: ["edit", _spec(t, fusion={"geometry": {"iterations": "many"}})],
     "fusion.geometry.iterations must be an integer"),
    ("setting typo", lambda t: ["edit", _spec(t, fusion={"geometry": {"iterationz": 10}})],
     r"unknown setting\(s\) \['iterationz'\] in fusion.geometry; allowed: .*iterations"),
    ("texture range", lambda t: ["edit", _spec(t, fusion={"texture": {"iterations": 0}})], "iterations must be >= 1"),
    ("seed type", lambda t: ["edit", _spec(t, seed="zero")], "seed must be an integer"),
    ("unknown backend", lambda t: ["edit", _spec(t, editor="photoshop")], "unknown image editor backend 'photoshop'"),
    ("unknown backend option", lambda t: ["edit", _spec(t, lifter={"name": "command", "options": {"cmd": "x"}})],
     r"unknown option\(s\) \['cmd'\]"),
    ("unknown spec field", lambda t: ["edit", _spec(t, colour="red")], "unknown edit-spec field"),
    ("unknown fusion key", lambda t: ["edit", _spec(t, fusion={"sise": 0.2})], r"unknown fusion option\(s\) \['sise'\]"),
    ("procedural range", lambda t: ["edit", _spec(t, fusion={"size": 3})], "size must lie in"),
    ("fusion colours", lambda t: ["edit", _spec(t, fusion={"colors": "magic"})], "fusion.colors must be"),
    ("operation", lambda t: ["edit", _spec(t, operation="intersect")], "operation 'intersect' is not one of"),
    ("drag without arrows", lambda t: ["edit", _spec(t, operation="drag")], "needs at least one arrow"),
    ("spec mesh missing", lambda t: ["edit", _spec(t, mesh="nowhere.obj"), "--out", str(t / "out_missing")],
     "mesh file not found"),
    ("lifter mesh in out", _lifter_mesh_in_out, "would overwrite"),
    # scene edits: the object must be a closed shape of the scene
    ("scene object unknown", lambda t: ["edit", _scene_spec(t, object="teapot")],
     "no shape with id 'teapot'; its shapes: ball, ground"),
    ("scene object open", lambda t: ["edit", _scene_spec(t, object="ground")], "'ground' is a 'rectangle'"),
    ("object without scene", lambda t: ["edit", _write(t, "e.json", json.dumps({"object": "ball"}))],
     "give the scene file"),
    ("scene missing", lambda t: ["edit", _write(t, "e.json", json.dumps({"object": "a", "scene": "no.xml"}))],
     "scene file not found"),
    ("scene render param", lambda t: ["render", _scene(t), "--param", "res"], "give NAME=VALUE"),
    # metrics
    ("metrics reference missing", lambda t: ["metrics", "builtin:cube", "--reference", str(t / "no.ply")],
     "not found|unsupported"),
]


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("name, build, message", PROBES, ids=[p[0] for p in PROBES])
def test_bad_input_gets_one_line_and_exit_2(name, build, message, tmp_path, capsys):
    import re

    built = build(tmp_path)
    args = built[0] if isinstance(built, tuple) else built
    if "--out" not in args and args[0] in ("fuse", "render"):
        args = args + ["--out", str(tmp_path / "out")]
    before = _digest(tmp_path)
    code = main(args + ["--quiet"] if "--quiet" not in args else args)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, (name, err)
    assert len(err) == 1 and err[0].startswith("cm-mitsuba: error: "), err
    assert re.search(message, err[0]), err[0]
    assert "Traceback" not in err[0]
    after = _digest(tmp_path)
    assert {k: v for k, v in after.items() if k in before} == before          # no input changed
    leftovers = [k for k in after if k not in before]
    assert not [k for k in leftovers if Path(k).name.startswith(".")], leftovers   # no temporary files
    if name == "spec mesh missing":
        assert not (tmp_path / "out_missing").exists()                    # checked before creating anything


def test_misaligned_reference_twenty_times(tmp_path, capsys):
    """The case that once segfaulted in libigl: refused up front, every time."""
    args = ["fuse", *_fuse_inputs(tmp_path, reference=_ball(tmp_path / "moved.ply", 1.0, (6, 0, 0))),
            "--out", str(tmp_path / "out"), "--quiet"]
    codes = [main(args) for _ in range(20)]
    assert codes == [2] * 20
    assert capsys.readouterr().err.count("overlaps the original only") == 20
