"""Image-edit and image-to-mesh backends (cm_mitsuba.edit.backends).

The procedural backend runs for real on built-in objects; ``command`` runs small Python
scripts written to tmp_path; ``meshy`` is tested against a local HTTP server on 127.0.0.1
that speaks Meshy's documented image-to-3D protocol (no other host is ever contacted).
"""
from __future__ import annotations

import base64
import importlib.util
import json
import socket
import sys
import textwrap
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
import trimesh

from cm_mitsuba.mesh import objects
from cm_mitsuba.io.color import to_srgb
from cm_mitsuba.mesh.core import closest_points
from cm_mitsuba.render import passes as render
from cm_mitsuba.edit import shapes as P
from cm_mitsuba.edit.backends import (BackendError, CommandEditor, CommandLifter, FileEditor, FileLifter, MeshyLifter,
                                 ProceduralBackend, make_editor, make_lifter, reference_view)
from cm_mitsuba.edit.backends import procedural as BP
from cm_mitsuba.render.cameras import camera_rays
from cm_mitsuba.io.files import InputError, write_image
from cm_mitsuba.spec import Arrow, Backend, Camera, EditSpec, SpecError

CAMERA = Camera(origin=(2.2, 1.6, 2.6), width=48, height=48)
FAST = {"resolution": 64, "spp": 8}


# ----------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------

def project(point, camera: Camera) -> np.ndarray:
    """Pixel position (x right, y down, pixel centres at +0.5) of a world point, written out
    independently of Mitsuba: look_at frame (left = up x dir), fov along the smaller side."""
    o, t, up = (np.asarray(x, np.float64) for x in (camera.origin, camera.target, camera.up))
    d = (t - o) / np.linalg.norm(t - o)
    left = np.cross(up, d)
    left /= np.linalg.norm(left)
    q = np.asarray(point, np.float64) - o
    f = 0.5 * min(camera.width, camera.height) / np.tan(np.radians(camera.fov) / 2)
    z = q @ d
    x, y = camera.width / 2 - f * (q @ left) / z, camera.height / 2 - f * (q @ np.cross(d, left)) / z
    return np.array([x - 0.5, y - 0.5])


def reference_render(mesh, camera: Camera = CAMERA) -> np.ndarray:
    return to_srgb(render.render_pbr(render.mitsuba_mesh(mesh), reference_view(camera), spp=8)["rgb"])


def coloured_sphere() -> objects.TexturedMesh:
    ball = objects.sphere(subdivisions=4)
    return objects.TexturedMesh(ball.vertices, ball.faces, vertex_colors=0.5 + 0.4 * ball.vertices)


def run_procedural(mesh, operation="insert", fusion=None, arrows=(), seed=0):
    spec = EditSpec(mesh="builtin:test", operation=operation, camera=CAMERA, fusion={**FAST, **(fusion or {})},
                    arrows=list(arrows), seed=seed)
    editor, lifter = make_editor(spec.editor), make_lifter(spec.lifter)
    ref = reference_render(mesh)
    image = editor.edit(ref, spec, mesh)
    lifted = lifter.lift(image, spec, mesh)
    return spec, ref, image, lifted, editor, lifter


def window(image: np.ndarray, pixel, half: int = 2) -> np.ndarray:
    x, y = (int(round(c)) for c in pixel)
    return image[max(y - half, 0):y + half + 1, max(x - half, 0):x + half + 1]


def surface_distance(mesh_vf, points) -> np.ndarray:
    return closest_points(points, *mesh_vf).distance


@pytest.fixture(scope="module")
def cube_insert():
    return run_procedural(objects.textured_rounded_cube(), "insert", {"direction": [0.2, 0.3, 1.0]})


@pytest.fixture(scope="module")
def bumpy():
    """A sphere with a bump (procedural.deletion's M_o), vertex-coloured; the bump's base point."""
    ball = objects.sphere(subdivisions=4)
    edit = P.deletion(ball.vertices, ball.faces, "sphere", direction=(0.25, 0.35, 1.0), resolution=64)
    v, f = edit.original
    return objects.TexturedMesh(v, f, vertex_colors=0.5 + 0.4 * v), edit.seam_hint


# ----------------------------------------------------------------------------------------
# Procedural backend
# ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, operation", [("cube", "insert"), ("cube", "delete"), ("sphere", "insert"),
                                             ("sphere", "delete")])
def test_procedural_image_and_lift(cube_insert, name, operation):
    mesh = objects.textured_rounded_cube() if name == "cube" else coloured_sphere()
    if (name, operation) == ("cube", "insert"):
        spec, ref, image, lifted, editor, lifter = cube_insert
    else:
        spec, ref, image, lifted, editor, lifter = run_procedural(mesh, operation, {"direction": [0.2, 0.3, 1.0]})
    assert image.shape == (CAMERA.height, CAMERA.width, 3) and image.dtype == np.float32
    assert 0.0 <= image.min() and image.max() <= 1.0
    gt = lifter.ground_truth
    assert editor.ground_truth is gt  # editor and lifter share one build
    (edit,) = gt.edits
    assert edit.operation == operation
    # The edit shows in the image (the inserted part's middle, the cut spot); the rest stays put.
    height = 0.5 * edit.part.height if operation == "insert" else 0.0
    spot = project(edit.seam_hint.point + height * edit.seam_hint.normal, CAMERA)
    assert np.abs(window(image, spot) - window(ref, spot)).mean() > 0.08
    assert np.median(np.abs(image - ref).max(-1)) < 0.06
    # Another frame: the similarity is not the identity, and undoing it lays M_e on M_o away from the edit.
    t = gt.transform
    assert abs(np.cbrt(np.linalg.det(t[:3, :3])) - 1) > 0.05 or np.linalg.norm(t[:3, 3]) > 0.1
    back = P.apply_transform(lifted.vertices, np.linalg.inv(t))
    np.testing.assert_allclose(back, gt.reference.vertices, atol=1e-9)
    far = np.linalg.norm(back - edit.seam_hint.point, axis=1) > edit.edit_radius
    diag = P.bounding_diagonal(mesh.vertices)
    assert far.sum() > 0.4 * len(back)
    assert np.percentile(surface_distance((mesh.vertices, mesh.faces), back[far]), 99) < 0.005 * diag
    assert np.linalg.norm(lifted.vertices - back, axis=1).mean() > 0.05 * diag
    # Colours: per vertex; kept surface follows M_o's colours, new surface is shifted.
    assert lifted.vertex_colors is not None and lifted.vertex_colors.shape == (len(lifted.vertices), 3)
    assert lifted.texture is None
    new = gt.new_mask
    assert 0 < new.sum() < 0.5 * len(new)
    plain = BP.surface_colors(mesh, gt.reference.vertices)
    assert np.abs(lifted.vertex_colors[new] - plain[new]).mean() > 0.1
    assert np.abs(lifted.vertex_colors[~new] - plain[~new]).max() < 1e-5
    assert np.all(surface_distance((mesh.vertices, mesh.faces), back[new]) > 0.01 * diag - 1e-9)


def test_procedural_colour_transfer_reads_the_texture():
    """Texture lookups agree with the texture at known UVs (a cube face centre is a tile centre)."""
    cube = objects.textured_rounded_cube()
    face_centres = np.array([[0.125, 0.125, 1.0], [1.0, -0.125, 0.375], [0.375, -1.0, -0.125]])  # square centres
    c = closest_points(face_centres, cube.vertices, cube.faces)
    face, bary = c.face, c.bary
    uv = np.einsum("nk,nkj->nj", bary, cube.uv[cube.uv_faces[face]])
    h, w = cube.texture.shape[:2]
    texels = cube.texture[((1 - uv[:, 1]) * h).astype(int), (uv[:, 0] * w).astype(int)]
    np.testing.assert_allclose(BP.surface_colors(cube, face_centres), texels, atol=0.08)
    grey = objects.sphere(2)
    np.testing.assert_allclose(BP.surface_colors(grey, grey.vertices[:3]), 0.6)


def test_procedural_is_deterministic_per_seed(cube_insert):
    spec, *_, lifter = cube_insert
    cube = objects.textured_rounded_cube()
    first = lifter.ground_truth
    BP._CACHE.clear()
    again = ProceduralBackend().lift(np.zeros((48, 48, 3)), spec, cube)
    np.testing.assert_array_equal(again.vertices, first.lifted.vertices)
    np.testing.assert_array_equal(again.vertex_colors, first.lifted.vertex_colors)
    other = EditSpec(**{**vars(spec), "seed": 7})
    moved = ProceduralBackend().result(other, cube)
    assert not np.allclose(moved.transform, first.transform)
    np.testing.assert_array_equal(moved.reference.vertices, first.reference.vertices)


def test_procedural_delete_on_sphere():
    ball = coloured_sphere()
    spec, ref, image, lifted, editor, lifter = run_procedural(ball, "delete")
    gt = lifter.ground_truth
    (edit,) = gt.edits
    assert edit.operation == "delete"
    assert image.shape == (48, 48, 3)
    # Material is removed around the camera-facing point (default spot), nowhere added.
    radii = np.linalg.norm(gt.reference.vertices, axis=1)
    facing = np.asarray(CAMERA.origin) / np.linalg.norm(CAMERA.origin)
    assert radii.max() < 1.01
    assert (gt.reference.vertices @ facing).max() < 0.97
    spot = facing * 0.95
    assert np.abs(window(image, project(spot, CAMERA)) - window(ref, project(spot, CAMERA))).mean() > 0.05
    assert gt.new_mask.any() and lifted.vertex_colors.shape == (len(lifted.vertices), 3)


def test_procedural_delete_removes_a_bump(bumpy):
    mesh, base = bumpy
    assert np.linalg.norm(mesh.vertices, axis=1).max() > 1.3  # the bump sticks out
    spec, ref, image, *_ , lifter = run_procedural(mesh, "delete", {"direction": [0.25, 0.35, 1.0]})
    radii = np.linalg.norm(lifter.ground_truth.reference.vertices, axis=1)
    assert radii.max() < 1.01  # the bump is gone, the body is not grown
    tip = base.point + 0.3 * base.normal
    assert np.abs(window(image, project(tip, CAMERA)) - window(ref, project(tip, CAMERA))).mean() > 0.05


def test_procedural_drag_moves_the_bump(bumpy):
    mesh, base = bumpy
    start = project(base.point + 0.25 * base.normal, CAMERA)
    end = start + np.array([14.0, 8.0])
    spec, ref, image, lifted, _, lifter = run_procedural(mesh, "drag", arrows=[Arrow(tuple(start), tuple(end))])
    gt = lifter.ground_truth
    assert [e.operation for e in gt.edits] == ["delete", "insert"]
    v = gt.reference.vertices
    radii = np.linalg.norm(v, axis=1)
    # Gone from where it was ...
    assert radii[np.linalg.norm(v - base.point, axis=1) < 0.25].max() < 1.01
    # ... and standing where the arrow ends (on the sphere, along that pixel's ray).
    moved = gt.edits[1].seam_hint.point
    assert np.linalg.norm(project(moved / np.linalg.norm(moved), CAMERA) - end) < 3.0
    assert radii[np.linalg.norm(v / radii[:, None] - moved / np.linalg.norm(moved), axis=1) < 0.15].max() > 1.25
    assert np.abs(window(image, end) - window(ref, end)).mean() > 0.05


def test_procedural_replace_on_cube():
    cube = objects.textured_rounded_cube()
    spec, ref, image, lifted, _, lifter = run_procedural(cube, "replace", {"direction": [0, 0, 1.0], "size": 0.15})
    gt = lifter.ground_truth
    cut, insert = gt.edits
    assert (cut.operation, insert.operation, insert.part.kind) == ("delete", "insert", "cone")
    v = gt.reference.vertices
    axis = np.hypot(v[:, 0], v[:, 1])
    assert v[axis < 0.1, 2].max() > 1.0 + 0.1 * P.bounding_diagonal(cube.vertices)  # the cone's tip
    ring = (axis > 0.25) & (axis < 0.4) & (v[:, 2] > 0)
    assert v[ring, 2].max() < 0.95  # the cut around the cone's base
    assert np.abs(image - ref).max(-1).mean() > 0.02


def test_procedural_errors():
    cube = objects.textured_rounded_cube()
    spec = EditSpec(mesh="x", camera=CAMERA, editor=Backend("procedural", {"kind": "cone"}),
                    lifter=Backend("procedural", {"kind": "sphere"}))
    with pytest.raises(SpecError, match="kind"):
        ProceduralBackend().result(spec, cube)
    with pytest.raises(SpecError, match="allowed: kind"):
        ProceduralBackend({"colour": "red"})
    with pytest.raises(SpecError, match="size must lie"):
        ProceduralBackend().result(EditSpec(mesh="x", camera=CAMERA, fusion={"size": 0}), cube)
    with pytest.raises(SpecError, match="kind 'pyramid'"):
        ProceduralBackend({"kind": "pyramid"}).result(EditSpec(mesh="x", camera=CAMERA), cube)
    with pytest.raises(ValueError, match="reference image is 10x10"):
        ProceduralBackend().edit(np.zeros((10, 10, 3)), EditSpec(mesh="x", camera=CAMERA), cube)
    opened = objects.TexturedMesh(cube.vertices, cube.faces[:-4])
    with pytest.raises(P.ProceduralError, match="open"):
        ProceduralBackend().result(EditSpec(mesh="x", camera=CAMERA), opened)
    off = EditSpec(mesh="x", operation="drag", camera=CAMERA, arrows=[Arrow((0.0, 0.0), (5.0, 5.0))])
    with pytest.raises(SpecError, match="off the object"):
        ProceduralBackend().result(off, cube)


def test_procedural_config_is_typed_frozen_and_merged_once():
    from dataclasses import FrozenInstanceError

    ProceduralConfig = BP.ProceduralConfig
    spec = EditSpec(mesh="x", camera=CAMERA, operation="replace", fusion={"size": 0.15, "point": [0, 0, 1]},
                    editor=Backend("procedural", {"blend": 0.02}), lifter=Backend("procedural", {"blend": 0.02}))
    cfg = ProceduralConfig.of(spec)
    assert cfg.kind == "cone"                     # a replace's default part
    assert cfg.size == 0.15 and cfg.blend == 0.02 and cfg.point == (0.0, 0.0, 1.0)
    assert cfg.radius is None and cfg.resolution == 96 and cfg.spp == 16
    assert ProceduralConfig.of(EditSpec(mesh="x", camera=CAMERA)).kind == "cylinder"
    with pytest.raises(FrozenInstanceError):
        cfg.size = 0.3
    assert set(BP.PARAMETERS) == {f for f in ProceduralConfig.__dataclass_fields__}
    assert "size=0.15" in repr(cfg)
    for bad, message in (({"resolution": 8}, "resolution must lie"), ({"resolution": 96.5}, "resolution must be an integer"),
                         ({"mismatch": 0.5}, "mismatch must lie"), ({"point": [1, 2]}, "point must have 3 entries"),
                         ({"direction": [0, 0, 0]}, "non-zero"), ({"kind": "pyramid"}, "kind 'pyramid'"),
                         ({"colour": "red"}, "allowed: blend"), ({"depth": -1}, "depth must lie"),
                         ({"size": "big"}, "size must be a number")):
        with pytest.raises(SpecError, match=message):
            ProceduralConfig.parse(bad, spec.operation)


def test_unknown_backend_names_list_the_choices():
    with pytest.raises(SpecError, match="choose one of procedural, files, command, flux_kontext"):
        make_editor(Backend("photoshop"))
    with pytest.raises(SpecError, match="meshy, trellis, hunyuan3d"):
        make_lifter(Backend("nerf"))
    assert isinstance(make_editor("procedural"), ProceduralBackend)


def test_reference_view_matches_the_camera():
    view = reference_view(Camera(origin=(1, 2, 3), fov=30, width=20, height=10))
    assert (view.origin, view.fov, view.width, view.height) == ((1.0, 2.0, 3.0), 30.0, 20, 10)
    # The projection written out above and the backend's Mitsuba rays agree.
    point = np.array([0.3, -0.2, 0.1])
    o, d = camera_rays(reference_view(CAMERA), project(point, CAMERA)[None])
    q = point - o[0]
    assert np.linalg.norm(q - (q @ d[0]) * d[0]) < 1e-4


# ----------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------

def test_file_editor(tmp_path):
    img = np.random.default_rng(1).random((48, 48, 3)).astype(np.float32)
    path = write_image(tmp_path / "edited.png", img)
    before = path.read_bytes()
    spec = EditSpec(mesh="x", camera=CAMERA, editor=Backend("files", {"image": str(path)}))
    out = make_editor(spec.editor).edit(np.zeros((48, 48, 3)), spec, objects.sphere(1))
    assert out.shape == (48, 48, 3) and np.abs(out - img).max() <= 0.5 / 255 + 1e-6
    assert path.read_bytes() == before
    rgba = write_image(tmp_path / "rgba.png", np.concatenate([img, np.ones((48, 48, 1))], 2))
    assert FileEditor({"image": str(rgba)}).edit(None, spec, None).shape == (48, 48, 3)
    small = write_image(tmp_path / "small.png", img[:32, :40])
    with pytest.raises(InputError, match=r"small.png is 40x32 but the reference camera is 48x48; resize"):
        FileEditor({"image": str(small)}).edit(None, spec, None)
    with pytest.raises(InputError, match="not found"):
        FileEditor({"image": str(tmp_path / "nope.png")}).edit(None, spec, None)
    (tmp_path / "notes.txt").write_text("hi")
    with pytest.raises(InputError, match="unsupported image format '.txt'"):
        FileEditor({"image": str(tmp_path / "notes.txt")}).edit(None, spec, None)
    with pytest.raises(SpecError, match='needs the option "image"'):
        FileEditor({})


def test_file_lifter(tmp_path):
    box = trimesh.creation.box()
    box.visual.vertex_colors = np.tile([255, 0, 0, 255], (8, 1))
    path = tmp_path / "gen.glb"
    box.export(path)
    mesh = FileLifter({"mesh": str(path)}).lift(None, None, None)
    assert len(mesh.faces) == 12 and mesh.vertex_colors is not None
    np.testing.assert_allclose(mesh.vertex_colors[0], [1, 0, 0])
    with pytest.raises(InputError, match="mesh file not found"):
        FileLifter({"mesh": str(tmp_path / "missing.glb")}).lift(None, None, None)


# ----------------------------------------------------------------------------------------
# Command
# ----------------------------------------------------------------------------------------

def script(tmp_path, name: str, body: str) -> str:
    path = tmp_path / name
    path.write_text(textwrap.dedent(body))
    return f"{sys.executable} {path}"


EDIT_SCRIPT = """
    import sys
    import cm_mitsuba
    from cm_mitsuba.io.files import read_image, write_image
    args = dict(zip(sys.argv[1::2], sys.argv[2::2]))
    if args["--prompt"] != "make it red" or args["--size"] != "48x48":
        sys.exit(3)
    write_image(args["--out"], 1.0 - read_image(args["--in"]))
"""


def test_command_editor_runs_a_program(tmp_path):
    cmd = script(tmp_path, "edit.py", EDIT_SCRIPT) + " --in {input} --out {output} --prompt {prompt}" \
        " --size {width}x{height}"
    spec = EditSpec(mesh="x", prompt="make it red", camera=CAMERA, editor=Backend("command", {"command": cmd}))
    img = np.random.default_rng(2).random((48, 48, 3)).astype(np.float32)
    out = make_editor(spec.editor).edit(img, spec, None)
    assert np.abs(out - (1 - img)).max() <= 1 / 255 + 1e-6


def test_command_editor_gets_the_mask(tmp_path):
    cmd = script(tmp_path, "masked.py", """
        import shutil, sys
        shutil.copy(sys.argv[1], sys.argv[2])
    """) + " {mask} {output}"
    spec = EditSpec(mesh="x", camera=CAMERA)
    mask = np.zeros((48, 48), np.float32)
    mask[10:30, 5:20] = 1.0
    out = CommandEditor({"command": cmd}).edit(np.zeros((48, 48, 3)), spec, None, mask=mask)
    assert np.array_equal(out[..., 0], mask) and np.array_equal(out[..., 2], mask)
    everywhere = CommandEditor({"command": cmd}).edit(np.zeros((48, 48, 3)), spec, None)
    assert (everywhere == 1.0).all()     # no mask given: the whole image may change


def test_command_lifter_reads_the_mesh(tmp_path):
    cmd = script(tmp_path, "lift.py", """
        import sys, trimesh
        assert sys.argv[1].endswith("input.png")
        trimesh.creation.icosphere(subdivisions=1).export(sys.argv[2])
    """) + " {input} {output}"
    spec = EditSpec(mesh="x", camera=CAMERA)
    mesh = CommandLifter({"command": cmd}).lift(np.zeros((48, 48, 3)), spec, None)
    assert len(mesh.faces) == 80
    ply = CommandLifter({"command": cmd, "output_suffix": "ply"}).lift(np.zeros((48, 48, 3)), spec, None)
    assert len(ply.faces) == 80


def test_command_errors(tmp_path):
    spec = EditSpec(mesh="x", camera=CAMERA)
    img = np.zeros((48, 48, 3))
    fail = script(tmp_path, "fail.py", """
        import sys
        print("loading weights", file=sys.stderr)
        print("boom: no GPU found", file=sys.stderr)
        sys.exit(2)
    """)
    with pytest.raises(BackendError, match="exited with status 2.*boom: no GPU found"):
        CommandEditor({"command": fail + " {input} {output}"}).edit(img, spec, None)
    slow = script(tmp_path, "slow.py", "import time\ntime.sleep(30)\n")
    with pytest.raises(BackendError, match="timed out after 0.5 s"):
        CommandEditor({"command": slow, "timeout": 0.5}).edit(img, spec, None)
    lazy = script(tmp_path, "lazy.py", "print('done')\n")
    with pytest.raises(BackendError, match="wrote no output.glb"):
        CommandLifter({"command": lazy + " {output}"}).lift(img, spec, None)
    with pytest.raises(BackendError, match="command not found"):
        CommandEditor({"command": "no-such-program-xyz {input}"}).edit(img, spec, None)
    with pytest.raises(SpecError, match=r"unknown placeholder \{depth\}"):
        CommandEditor({"command": lazy + " {depth}"}).edit(img, spec, None)
    with pytest.raises(SpecError, match="the lifter's command has no mask"):
        CommandLifter({"command": lazy + " {mask} {output}"}).lift(img, spec, None)
    with pytest.raises(SpecError, match='needs the option "command"'):
        CommandEditor({"timeout": 5})
    with pytest.raises(SpecError, match="output_suffix '.fbx'"):
        CommandLifter({"command": lazy, "output_suffix": ".fbx"})


# ----------------------------------------------------------------------------------------
# Meshy (a local server speaking the documented protocol)
# ----------------------------------------------------------------------------------------

class MeshyStandIn(BaseHTTPRequestHandler):
    """Meshy's image-to-3D protocol on 127.0.0.1: ``mode`` picks success, failure or a stuck task."""

    key = "test-key"

    def log_message(self, *args):  # keep pytest output clean
        pass

    def _send(self, code: int, body: bytes, kind: str = "application/json"):
        self.send_response(code)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def _authorised(self) -> bool:
        if self.headers.get("Authorization") != f"Bearer {self.key}":
            self._send(401, json.dumps({"message": "Invalid API key provided"}).encode())
            return False
        return True

    def do_POST(self):
        state = self.server.state
        if self.path != "/openapi/v1/image-to-3d" or not self._authorised():
            return None if self.path == "/openapi/v1/image-to-3d" else self._send(404, b"{}")
        state["request"] = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        self._send(202, json.dumps({"result": "task-42"}).encode())

    def do_GET(self):
        state = self.server.state
        if self.path == "/assets/model.glb":
            state["download_auth"] = self.headers.get("Authorization")
            return self._send(200, state["glb"], "model/gltf-binary")
        if self.path != "/openapi/v1/image-to-3d/task-42" or not self._authorised():
            return None if self.path == "/openapi/v1/image-to-3d/task-42" else self._send(404, b"{}")
        state["polls"] += 1
        status = {"id": "task-42", "status": "IN_PROGRESS", "progress": 30 * state["polls"], "model_urls": {},
                  "task_error": {"message": ""}}
        if state["mode"] == "failed" and state["polls"] > 1:
            status.update(status="FAILED", task_error={"message": "image has no recognisable object"})
        elif state["mode"] == "ok" and state["polls"] > 2:
            # Assets live on "another host" (localhost vs 127.0.0.1): the key must not go there.
            port = self.server.server_address[1]
            glb = f"http://localhost:{port}/assets/model.glb"
            status.update(status="SUCCEEDED", progress=100, model_urls={"glb": glb})
        self._send(200, json.dumps(status).encode())


@pytest.fixture
def meshy_server():
    server = ThreadingHTTPServer(("127.0.0.1", 0), MeshyStandIn)
    buffer = trimesh.creation.box(extents=(1, 2, 3)).export(file_type="glb")
    server.state = {"mode": "ok", "polls": 0, "glb": buffer}
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()


def meshy(server, **options) -> MeshyLifter:
    base = f"http://127.0.0.1:{server.server_address[1]}"
    return MeshyLifter({"api_key": "test-key", "base_url": base, "poll_interval": 0.01, "timeout": 10, **options})


def test_meshy_client_against_local_server(meshy_server):
    img = np.random.default_rng(3).random((48, 48, 3)).astype(np.float32)
    mesh = meshy(meshy_server).lift(img, EditSpec(mesh="x", camera=CAMERA), None)
    state = meshy_server.state
    assert state["polls"] == 3 and len(mesh.faces) == 12
    np.testing.assert_allclose(np.ptp(mesh.vertices, axis=0), [1, 2, 3])
    request = state["request"]
    assert request["enable_pbr"] is True and request["image_url"].startswith("data:image/png;base64,")
    png = base64.b64decode(request["image_url"].split(",", 1)[1])
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and png[16:24] == (48).to_bytes(4, "big") * 2  # IHDR width, height
    assert state["download_auth"] is None  # the key went to the API host only


def test_meshy_errors(meshy_server, monkeypatch):
    img = np.zeros((48, 48, 3))
    spec = EditSpec(mesh="x", camera=CAMERA)
    meshy_server.state["mode"] = "failed"
    with pytest.raises(BackendError, match="task-42 FAILED: image has no recognisable object"):
        meshy(meshy_server).lift(img, spec, None)
    with pytest.raises(BackendError, match="HTTP 401: Invalid API key provided .check the API key"):
        meshy(meshy_server, api_key="wrong").lift(img, spec, None)
    meshy_server.state.update(mode="stuck", polls=0)
    with pytest.raises(BackendError, match="did not finish within 0.2 s .status IN_PROGRESS"):
        meshy(meshy_server, timeout=0.2, poll_interval=0.05).lift(img, spec, None)
    monkeypatch.delenv("MESHY_API_KEY", raising=False)
    with pytest.raises(BackendError, match="no Meshy API key"):
        MeshyLifter({"base_url": "http://127.0.0.1:9"}).lift(img, spec, None)


def test_meshy_unreachable_host():
    with socket.socket() as s:  # a port that was free a moment ago and now has no listener
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    lifter = MeshyLifter({"api_key": "k", "base_url": f"http://127.0.0.1:{port}", "timeout": 5})
    with pytest.raises(BackendError, match=f"cannot reach Meshy at http://127.0.0.1:{port}"):
        lifter.lift(np.zeros((48, 48, 3)), EditSpec(mesh="x", camera=CAMERA), None)


# ----------------------------------------------------------------------------------------
# Optional generators
# ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("role, name, needs", [("editor", "flux_kontext", "pip install diffusers"),
                                              ("lifter", "trellis", "microsoft/TRELLIS"),
                                              ("lifter", "hunyuan3d", "Tencent/Hunyuan3D-2")])
def test_optional_backends_say_what_to_install(role, name, needs):
    if importlib.util.find_spec("torch") is not None:
        pytest.skip("torch is installed here: the missing-package message cannot be checked")
    make = make_editor if role == "editor" else make_lifter
    with pytest.raises(BackendError, match=f"the '{name}' backend needs torch: .*{needs}"):
        make(Backend(name))
