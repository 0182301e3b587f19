"""Every GLB the package writes is sound: a structural check in Python, Khronos' validator where Node is."""
from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from cm_mitsuba.mesh import objects
from cm_mitsuba.texture.export import pbr_factors
from cm_mitsuba.io.glb import glb_problems, khronos_report
from cm_mitsuba.io.files import write_mesh


def _glb(tmp_path):
    box = objects.rounded_box(resolution=6)
    return write_mesh(tmp_path / "box.glb", box.vertices, box.faces)


def test_structural_check_passes_written_glb_and_finds_damage(tmp_path):
    path = _glb(tmp_path)
    assert glb_problems(path) == []
    data = bytearray(path.read_bytes())
    length = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(bytes(data[20:20 + length]))
    doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]["max"] = [9.0, 9.0, 9.0]
    doc["meshes"][0]["primitives"][0]["material"] = 7
    text = json.dumps(doc).encode()
    text += b" " * ((-len(text)) % 4)
    bin_chunk = bytes(data[20 + length:])
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + bin_chunk
    broken = tmp_path / "broken.glb"
    broken.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
    problems = glb_problems(broken)
    assert any("min/max do not match" in p for p in problems) and any("material 7" in p for p in problems)
    (tmp_path / "junk.glb").write_bytes(b"not a glb at all")
    assert glb_problems(tmp_path / "junk.glb")[0].startswith("unreadable")


def test_khronos_validator_on_written_glb(tmp_path):
    report = khronos_report(_glb(tmp_path))
    if report is None:
        pytest.skip("Node.js / npm not available for the Khronos glTF-Validator")
    assert report.get("errors") == 0 and report.get("warnings") == 0, report


def test_pbr_factors_write_constant_channels_as_factors():
    uv = np.random.default_rng(0).random((20, 3, 2))
    mr = np.zeros((8, 8, 3), np.float32)
    mr[..., 1], mr[..., 2] = 0.6, 0.0                       # roughness 0.6, metallic 0 everywhere
    image, rough, metal = pbr_factors(mr, uv, 1.0, 1.0)
    assert image is None and (rough, metal) == pytest.approx((0.6, 0.0))
    mr[..., 1] = np.linspace(0.2, 0.9, 8)[None, :]           # roughness varies: keep it, metallic as factor
    image, rough, metal = pbr_factors(mr, uv, 1.0, 1.0)
    assert image is not None and rough == 1.0 and metal == 0.0 and (image[..., 2] == 1.0).all()
    assert np.array_equal(image[..., 1], mr[..., 1])
