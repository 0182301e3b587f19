"""Checks of the GLB files the package writes: a structural check in Python, and Khronos' validator.

:func:`glb_problems` reads a GLB the way a loader would and lists what is wrong: header and
chunks, buffer views and accessors inside their buffers, POSITION bounds that match the data,
indices inside the vertex range, unit normals, attribute counts that agree, materials,
textures and images that exist and decode, factors in [0, 1]. It needs nothing but numpy
and Pillow. :func:`constant_channel_problems` names a material whose roughness or metallic is
one value, stored as a texture under a factor of 1 (viewers that ignore the texture show the
factor); the package's own materials must not be one.

:func:`khronos_report` runs the reference glTF-Validator (the ``gltf-validator`` npm package)
with Node.js when ``node`` and ``npm`` are on the PATH, installing the package once into a
cache folder; it returns ``None`` when that is not possible, so callers can say it was skipped.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np

_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
#: the Khronos validator's version this package was checked with
VALIDATOR = "gltf-validator@2.0.0-dev.3.10"


def _chunks(data: bytes) -> tuple[dict, bytes]:
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF" or version != 2:
        raise ValueError(f"not a glTF 2.0 binary (magic {magic!r}, version {version})")
    if length != len(data):
        raise ValueError(f"header length {length} != file size {len(data)}")
    offset, doc, binary = 12, None, b""
    while offset < len(data):
        size, kind = struct.unpack_from("<II", data, offset)
        body = data[offset + 8:offset + 8 + size]
        if kind == 0x4E4F534A:
            doc = json.loads(body.decode("utf-8"))
        elif kind == 0x004E4942:
            binary = body
        offset += 8 + size
    if doc is None:
        raise ValueError("no JSON chunk")
    return doc, binary


def _accessor(doc: dict, binary: bytes, index: int) -> np.ndarray:
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = np.dtype(_COMPONENTS[acc["componentType"]])
    width = _WIDTH[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    stride = view.get("byteStride", dtype.itemsize * width)
    if stride != dtype.itemsize * width:
        raise ValueError(f"accessor {index}: interleaved data is not written by this package")
    end = start + acc["count"] * stride
    if end > view.get("byteOffset", 0) + view["byteLength"] or end > len(binary):
        raise ValueError(f"accessor {index} runs past its buffer view")
    return np.frombuffer(binary[start:end], dtype).reshape(acc["count"], width)


def glb_problems(path: str | os.PathLike) -> list[str]:
    """What is structurally wrong with a GLB file: a list of messages, empty when it is sound."""
    try:
        doc, binary = _chunks(Path(path).read_bytes())
    except (OSError, ValueError, struct.error, UnicodeDecodeError) as exc:
        return [f"unreadable: {exc}"]
    problems = _buffer_problems(doc, binary)
    n_materials = len(doc.get("materials", []))
    for m, mesh in enumerate(doc.get("meshes", [])):
        for p, prim in enumerate(mesh.get("primitives", [])):
            problems += _primitive_problems(doc, binary, prim, f"mesh {m} primitive {p}", n_materials)
    return problems + _material_problems(doc) + _image_problems(doc, binary)


def constant_channel_problems(path: str | os.PathLike, materials: tuple[str, ...] | None = None) -> list[str]:
    """Metallic-roughness textures of the named ``materials`` (all if None) that hold one value,
    other than 1, wherever their faces sample them, under a factor that is not that value.

    Not part of :func:`glb_problems`: such a file is valid glTF (a user's own mesh may be one).
    The package writes a constant channel as its factor in every material it exports, and
    checks its new material for it: viewers that ignore the texture show the factor alone (1.0
    over a texture of 0.6 is fully rough there).
    """
    try:
        doc, binary = _chunks(Path(path).read_bytes())
    except (OSError, ValueError, struct.error, UnicodeDecodeError) as exc:
        return [f"unreadable: {exc}"]
    return _constant_channel_problems(doc, binary, materials)


def _buffer_problems(doc: dict, binary: bytes) -> list[str]:
    """The asset version, and buffer 0 and the buffer views inside the BIN chunk."""
    problems = []
    if doc.get("asset", {}).get("version") != "2.0":
        problems.append("asset.version is not 2.0")
    buffers = doc.get("buffers", [])
    if buffers and buffers[0].get("byteLength", 0) > len(binary):
        problems.append("buffer 0 is longer than the BIN chunk")
    for k, view in enumerate(doc.get("bufferViews", [])):
        if view.get("byteOffset", 0) + view["byteLength"] > len(binary):
            problems.append(f"bufferView {k} runs past the buffer")
    return problems


def _primitive_problems(doc: dict, binary: bytes, prim: dict, where: str, n_materials: int) -> list[str]:
    """One primitive's accessors (bounds, finiteness, counts, unit normals, indices) and material."""
    problems = []
    attrs = prim.get("attributes", {})
    # a broken accessor ends this primitive's data checks with one message, after what they found
    try:
        pos = _accessor(doc, binary, attrs["POSITION"]).astype(np.float64)
        acc = doc["accessors"][attrs["POSITION"]]
        if "min" not in acc or "max" not in acc:
            problems.append(f"{where}: POSITION has no min/max")
        elif not (np.allclose(pos.min(0), acc["min"]) and np.allclose(pos.max(0), acc["max"])):
            problems.append(f"{where}: POSITION min/max do not match the data")
        if not np.isfinite(pos).all():
            problems.append(f"{where}: non-finite positions")
        for name in ("NORMAL", "TEXCOORD_0"):
            if name in attrs:
                data = _accessor(doc, binary, attrs[name])
                if len(data) != len(pos):
                    problems.append(f"{where}: {name} has {len(data)} entries for {len(pos)} positions")
                if name == "NORMAL" and np.abs(np.linalg.norm(data, axis=1) - 1).max() > 5e-4:
                    problems.append(f"{where}: NORMAL vectors are not unit length")
        if "indices" in prim:
            idx = _accessor(doc, binary, prim["indices"]).ravel()
            if len(idx) % 3 or (len(idx) and idx.max() >= len(pos)):
                problems.append(f"{where}: indices are not triangles inside the vertex range")
    except (KeyError, IndexError, ValueError) as exc:
        problems.append(f"{where}: {exc}")
    if "material" in prim and not 0 <= prim["material"] < n_materials:
        problems.append(f"{where}: material {prim['material']} does not exist")
    return problems


def _material_problems(doc: dict) -> list[str]:
    """Material factors in [0, 1], and the textures materials name and their images exist."""
    problems = []
    textures, images = doc.get("textures", []), doc.get("images", [])
    for k, mat in enumerate(doc.get("materials", [])):
        pbr = mat.get("pbrMetallicRoughness", {})
        for key in ("metallicFactor", "roughnessFactor"):
            if not 0.0 <= pbr.get(key, 1.0) <= 1.0:
                problems.append(f"material {k}: {key} outside [0, 1]")
        for key in ("baseColorTexture", "metallicRoughnessTexture"):
            if key in pbr and not 0 <= pbr[key]["index"] < len(textures):
                problems.append(f"material {k}: {key} names texture {pbr[key]['index']}, which does not exist")
    for k, tex in enumerate(textures):
        if not 0 <= tex.get("source", -1) < len(images):
            problems.append(f"texture {k}: no image")
    return problems


def _image_bytes(doc: dict, binary: bytes, image: int) -> io.BytesIO:
    view = doc["bufferViews"][doc["images"][image]["bufferView"]]
    start = view.get("byteOffset", 0)
    return io.BytesIO(binary[start:start + view["byteLength"]])


def _constant_channel_problems(doc: dict, binary: bytes, materials: tuple[str, ...] | None) -> list[str]:
    """:func:`constant_channel_problems` on a parsed GLB. Sampled: the four texels a bilinear
    lookup at each face's corners and centroid reads (TEXCOORD_0), of the faces with an area in UV."""
    from PIL import Image

    problems = []
    for m, mesh in enumerate(doc.get("meshes", [])):
        for p, prim in enumerate(mesh.get("primitives", [])):
            try:
                mat = doc["materials"][prim["material"]]
                pbr = mat.get("pbrMetallicRoughness", {})
                if materials is not None and mat.get("name") not in materials:
                    continue
                if "metallicRoughnessTexture" not in pbr or "TEXCOORD_0" not in prim.get("attributes", {}):
                    continue
                uv = _accessor(doc, binary, prim["attributes"]["TEXCOORD_0"]).astype(np.float64)
                idx = (_accessor(doc, binary, prim["indices"]).ravel() if "indices" in prim
                       else np.arange(len(uv))).reshape(-1, 3)
                source = doc["textures"][pbr["metallicRoughnessTexture"]["index"]]["source"]
                image = np.asarray(Image.open(_image_bytes(doc, binary, source)).convert("RGB"))
            except (KeyError, IndexError, ValueError, OSError):
                continue        # reported by the structural checks
            corners = uv[idx]
            # Faces with no area in UV (a texel's point, all corners on it) are left out: the
            # writer's charts never had them, and the texel they sit on says nothing of the rest.
            d1, d2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
            corners = corners[np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) > 1e-12]
            points = np.concatenate([corners.reshape(-1, 2), corners.mean(axis=1)])
            h, w = image.shape[:2]
            x0, y0 = (np.floor(points[:, k] * n - 0.5).astype(np.int64) for k, n in ((0, w), (1, h)))
            texel = np.concatenate([image[np.clip(y0 + dy, 0, h - 1), np.clip(x0 + dx, 0, w - 1)]
                                    for dy in (0, 1) for dx in (0, 1)])
            for channel, name, key in ((1, "roughness", "roughnessFactor"), (2, "metallic", "metallicFactor")):
                values = np.unique(texel[:, channel])
                if len(values) == 1 and values[0] != 255:
                    value = values[0] / 255 * pbr.get(key, 1.0)
                    problems.append(f"mesh {m} primitive {p}: material {mat.get('name', prim['material'])!r} has "
                                    f"{name} {value:.3g} everywhere its faces sample the texture but {key} "
                                    f"{pbr.get(key, 1.0):.3g}; write {key} {value:.3g} (viewers that ignore the "
                                    "texture show the factor)")
    return problems


def _image_problems(doc: dict, binary: bytes) -> list[str]:
    """Images whose bytes Pillow cannot decode."""
    from PIL import Image

    problems = []
    for k in range(len(doc.get("images", []))):
        try:
            Image.open(_image_bytes(doc, binary, k)).load()
        except Exception as exc:  # any decoding failure is the finding
            problems.append(f"image {k}: cannot be decoded ({type(exc).__name__})")
    return problems


def _validator_dir() -> Path:
    return Path(os.environ.get("CM_MITSUBA_CACHE", Path.home() / ".cache" / "cm_mitsuba")) / "gltf-validator"


_SCRIPT = """
const fs = require('fs');
const validator = require('gltf-validator');
validator.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])), {maxIssues: 100})
  .then(r => console.log(JSON.stringify({errors: r.issues.numErrors, warnings: r.issues.numWarnings,
      infos: r.issues.numInfos, messages: r.issues.messages.filter(m => m.severity <= 1)
        .map(m => m.code + ': ' + m.message + ' at ' + m.pointer), validator: r.validatorVersion})))
  .catch(e => { console.log(JSON.stringify({failed: String(e)})); process.exit(1); });
"""


def khronos_report(path: str | os.PathLike, install: bool = True, timeout: float = 120.0) -> dict | None:
    """The Khronos glTF-Validator's verdict on a GLB: ``{errors, warnings, infos, messages}``,
    or ``None`` when Node.js (or npm, for the first install) is not available."""
    node, npm = shutil.which("node"), shutil.which("npm")
    folder = _validator_dir()
    if node is None:
        return None
    if not (folder / "node_modules" / "gltf-validator").is_dir():
        if not install or npm is None:
            return None
        folder.mkdir(parents=True, exist_ok=True)
        done = subprocess.run([npm, "install", "--silent", "--no-audit", "--no-fund", "--prefix", str(folder),
                               VALIDATOR], capture_output=True, text=True, timeout=timeout)
        if done.returncode != 0:
            return None
    script = folder / "validate.js"
    if not script.is_file() or script.read_text() != _SCRIPT:
        script.write_text(_SCRIPT)
    run = subprocess.run([node, str(script), str(Path(path).resolve())], capture_output=True, text=True,
                         timeout=timeout, cwd=folder)
    try:
        return json.loads(run.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        return {"failed": (run.stderr or run.stdout)[-500:]}
