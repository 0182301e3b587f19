"""Files in and out: images through OpenImageIO, meshes through trimesh, JSON.

Every writer is atomic (a temporary file in the same folder, then ``os.replace``),
so an interrupted run never leaves a half-written output, and no writer ever
touches its inputs.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from ..errors import BadInput

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff", ".hdr")


class InputError(BadInput):
    """A file given to cm_mitsuba cannot be used; the message says why and what to do."""


def existing_file(path: str | os.PathLike, what: str, kind: str, suffixes: tuple[str, ...]) -> Path:
    """``path`` as a Path, checked to name a file with one of ``suffixes``; else InputError."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} not found: {path}")
    if path.suffix.lower() not in suffixes:
        raise InputError(f"unsupported {kind} format {path.suffix!r} for {path.name}: "
                         f"use one of {', '.join(suffixes)}")
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path next to ``path``; move it into place only on success."""
    path = Path(path)
    if _PROTECTED and _identity(path) in _PROTECTED:
        raise InputError(f"refusing to overwrite the input {path}; choose another output folder")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; outputs get the usual mode
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_json(path: str | os.PathLike, data: dict) -> Path:
    """Write ``data`` as indented JSON, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    return Path(path)


def write_npy(path: str | os.PathLike, array: np.ndarray) -> Path:
    """Write one numpy array as ``.npy``, atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(array))
    return Path(path)


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


def write_image(path: str | os.PathLike, image: np.ndarray, bits: int = 8) -> Path:
    """Write a float image in [0, 1] (H,W[,C]) as PNG (8/16-bit) or EXR (float), atomically.

    PNG/JPEG values are clipped and quantised; EXR keeps floats as they are.
    """
    import OpenImageIO as oiio

    path = Path(path)
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in (1, 2, 3, 4):
        raise InputError(f"write_image: expected an (H,W), (H,W,C≤4) image, got shape {img.shape}")
    suffix = path.suffix.lower()
    if suffix in (".exr", ".hdr"):
        fmt, data = oiio.FLOAT, img
    elif bits == 16:
        fmt, data = oiio.UINT16, np.round(np.clip(img, 0, 1) * 65535).astype(np.uint16)
    else:
        fmt, data = oiio.UINT8, np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)
    spec = oiio.ImageSpec(img.shape[1], img.shape[0], img.shape[2], fmt)
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(path))
        if out is None or not out.open(str(tmp), spec):
            raise OSError(f"cannot write image {path}: {oiio.geterror()}")
        ok = out.write_image(np.ascontiguousarray(data))
        out.close()
        if not ok:
            raise OSError(f"cannot write image {path}: {oiio.geterror()}")
    return path


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image as float32 (H,W,C) in [0, 1] for integer formats (floats as stored)."""
    import OpenImageIO as oiio

    path = Path(path)
    if not path.is_file():
        raise InputError(f"image not found: {path}")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(f"cannot read image {path}: {oiio.geterror()} (use PNG, JPEG, EXR or TIFF)")
    try:
        data = inp.read_image(oiio.FLOAT)
    finally:
        inp.close()
    if data is None:
        raise InputError(f"cannot decode image {path}: {oiio.geterror()}")
    data = np.asarray(data, np.float32)
    return data[..., None] if data.ndim == 2 else data


def load_object(spec: str):
    """A mesh file, or a built-in object named ``builtin:cube`` / ``builtin:sphere`` / ``builtin:capsule``."""
    from ..mesh import objects

    if not str(spec).startswith("builtin:"):
        return load_mesh(spec)
    name = str(spec).split(":", 1)[1]
    makers = {"cube": objects.textured_rounded_cube, "sphere": objects.sphere, "capsule": objects.capsule}
    if name not in makers:
        raise InputError(f"unknown built-in object {name!r}; choose one of {', '.join(makers)}")
    return makers[name]()


def load_mesh(path: str | os.PathLike):
    """Read a triangle mesh file as a :class:`~cm_mitsuba.mesh.objects.TexturedMesh`.

    OBJ (with its MTL texture), PLY, STL, OFF, GLB and glTF; multi-part scenes
    are merged in world space. UVs keep trimesh's convention (v up); vertex
    positions are exactly as stored (no merging, no reordering).
    """
    import trimesh

    from ..mesh.objects import TexturedMesh

    path = existing_file(path, "mesh file", "mesh", MESH_SUFFIXES)
    if path.suffix.lower() == ".obj":
        obj_companions(path)
    try:
        loaded = trimesh.load(str(path), process=False, maintain_order=True)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise InputError(f"cannot read mesh {path}: {exc}") from None
    parts = _mesh_parts(loaded)
    if not parts:
        raise InputError(f"{path} holds no triangle mesh (no faces); export the object as a mesh")
    if len(parts) > 1:
        merged = TexturedMesh(*_merge_parts(parts))
    else:
        merged = _textured(parts[0], stored_normals=path.suffix.lower() in (".glb", ".gltf"))
    if len(merged.faces) == 0:
        raise InputError(f"{path} holds a mesh with no faces; export the object as a triangle mesh")
    if not np.isfinite(merged.vertices).all():
        raise InputError(f"{path} has NaN or infinite vertex coordinates; repair the mesh first")
    return merged


def load_glb_parts(path: str | os.PathLike) -> dict:
    """The meshes of a glTF/GLB file by name, each a TexturedMesh with its own material (glTF
    rules, see :func:`_textured`): what a glTF viewer would show, part by part."""
    import trimesh

    path = existing_file(path, "glTF file", "glTF", (".glb", ".gltf"))
    try:
        scene = trimesh.load(str(path), process=False, force="scene")
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise InputError(f"cannot read glTF {path}: {exc}") from None
    return {name: _textured(g, stored_normals=True) for name, g in scene.geometry.items()
            if len(getattr(g, "faces", ()))}


def _mesh_parts(loaded) -> list:
    import trimesh

    if isinstance(loaded, trimesh.Scene):
        return [g for g in loaded.dump(concatenate=False) if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if isinstance(loaded, trimesh.Trimesh) and len(loaded.faces):
        return [loaded]
    return []


def _merge_parts(parts) -> tuple[np.ndarray, np.ndarray]:
    """Geometry of several parts as one mesh (their textures cannot share one UV space)."""
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    v = np.concatenate([np.asarray(p.vertices, np.float64) for p in parts])
    f = np.concatenate([np.asarray(p.faces, np.int64) + o for p, o in zip(parts, offsets)])
    return v, f


def _textured(mesh, stored_normals: bool = False):
    """A trimesh mesh as a TexturedMesh, its material read by glTF's rules where it has one:
    base colour = texture (sRGB) x baseColorFactor (linear), factors default to 1.0; with
    ``stored_normals`` (a glTF file), the file's normals where it has them."""
    from .color import to_linear, to_srgb
    from ..mesh.objects import TexturedMesh

    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    visual = mesh.visual
    uv = getattr(visual, "uv", None)
    material = getattr(visual, "material", None)
    image = getattr(material, "image", None) or getattr(material, "baseColorTexture", None)
    texture = _rgb(image) if uv is not None and image is not None else None
    mr_image = getattr(material, "metallicRoughnessTexture", None)
    metallic_roughness = _rgb(mr_image) if uv is not None and mr_image is not None else None
    roughness = getattr(material, "roughnessFactor", None)
    metallic = getattr(material, "metallicFactor", None)
    colors = None
    if getattr(visual, "kind", None) == "vertex":
        colors = np.asarray(visual.vertex_colors, np.float32)[:, :3] / 255.0
    else:
        colors = _ply_float_colors(mesh)
    # glTF's defaults for absent factors are 1.0 (spec 3.9.2); other formats carry no PBR factors.
    gltf = type(material).__name__ == "PBRMaterial"
    factor = getattr(material, "baseColorFactor", None) if gltf else None
    if factor is not None and not np.all(np.asarray(factor)[:3] == 255):
        rgb = np.asarray(factor, np.float32)[:3] / 255.0   # trimesh keeps the factor as 8-bit RGBA
        if texture is not None:
            texture = to_srgb(to_linear(texture) * rgb)
        elif colors is None:
            colors = np.tile(to_srgb(rgb), (len(v), 1))
    if uv is not None and len(uv) != len(v):
        uv = None
    keep_uv = texture is not None or metallic_roughness is not None
    # The file's own normals (trimesh caches them at load; it computes them only when asked):
    # a part of a GLB shades as the whole mesh did, not as a mesh with a border at its seam.
    normals = np.asarray(mesh.vertex_normals, np.float64) if stored_normals and "vertex_normals" in mesh._cache \
        else None
    return TexturedMesh(v, f, uv=uv if keep_uv else None, texture=texture, vertex_colors=colors, normals=normals,
                        roughness=roughness if roughness is not None else (1.0 if gltf else 0.6),
                        metallic=metallic if metallic is not None else (1.0 if gltf else 0.0),
                        metallic_roughness=metallic_roughness)


def _rgb(image) -> np.ndarray:
    """A PIL image as float32 RGB in [0, 1]; grayscale, RGBA and 16-bit images are converted."""
    if image.mode in ("I;16", "I;16B", "I;16L", "I"):
        data = np.asarray(image, np.float32) / (65535.0 if image.mode != "I" else max(float(np.max(image)), 1.0))
        return np.repeat(data[..., None], 3, axis=2)
    return np.asarray(image.convert("RGB"), np.float32) / 255.0


def _ply_float_colors(mesh) -> np.ndarray | None:
    """PLY vertex colours stored as float r, g, b (Mitsuba's convention), which trimesh skips."""
    raw = getattr(mesh, "metadata", {}).get("_ply_raw", {}).get("vertex", {}).get("data")
    names = getattr(getattr(raw, "dtype", None), "names", None) or ()
    for keys in (("r", "g", "b"), ("red", "green", "blue")):
        if all(k in names for k in keys):
            rgb = np.stack([np.asarray(raw[k], np.float32).ravel() for k in keys], axis=1)
            if np.issubdtype(raw[keys[0]].dtype, np.integer):
                rgb /= 255.0
            return rgb if len(rgb) == len(mesh.vertices) else None
    return None


def write_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
               vertex_colors: np.ndarray | None = None) -> Path:
    """Write a plain triangle mesh atomically.

    PLY is binary with float64 positions and OBJ prints 17 significant digits, so
    both read back bit for bit (preserved vertices stay checkable); GLB, STL and
    OFF go through trimesh (glTF stores float32 by specification).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"cannot write mesh format {path.suffix!r}; use one of {', '.join(MESH_SUFFIXES)}")
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    rgb = None if vertex_colors is None else np.round(np.clip(vertex_colors, 0, 1) * 255).astype(np.uint8)
    with atomic_path(path) as tmp:
        if suffix == ".ply":
            tmp.write_bytes(_ply_bytes(v, f, rgb))
        elif suffix == ".obj":
            # one %-format per block (repr: the shortest text that reads back the same bits)
            tmp.write_text(("v %r %r %r\n" * len(v)) % tuple(v.ravel().tolist())
                           + ("f %d %d %d\n" * len(f)) % tuple((f + 1).ravel().tolist()))
        else:
            import trimesh

            mesh = trimesh.Trimesh(v, f, process=False)
            if rgb is not None:
                mesh.visual.vertex_colors = rgb
            tmp.write_bytes(mesh.export(file_type=suffix.lstrip(".")))
            if suffix == ".glb":
                from .glb import glb_problems

                problems = glb_problems(tmp)
                if problems:
                    raise InputError(f"the GLB written for {path.name} is malformed: {'; '.join(problems[:3])}")
    return path


def _ply_bytes(v: np.ndarray, f: np.ndarray, rgb: np.ndarray | None) -> bytes:
    props = "property double x\nproperty double y\nproperty double z\n"
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if rgb is not None:
        props += "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n{props}"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    verts = np.zeros(len(v), dtype=fields)
    verts["x"], verts["y"], verts["z"] = v.T
    if rgb is not None:
        verts["red"], verts["green"], verts["blue"] = rgb.T
    tris = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", 3)])
    tris["n"], tris["i"] = 3, f
    return header.encode() + verts.tobytes() + tris.tobytes()

def obj_companions(path: Path) -> list[Path]:
    """The material libraries and textures an OBJ names; each must exist (trimesh would drop a
    missing one silently), else InputError naming it."""
    with open(path, "r", errors="replace") as fh:
        libraries = [line.split(None, 1)[1].strip() for line in fh if line.startswith("mtllib ")]
    found = []
    for name in libraries:
        mtl = path.parent / name
        if not mtl.is_file():
            raise InputError(f"{path.name} names material library {name!r}, which is not at {mtl}; "
                             "put the .mtl next to the .obj or remove the mtllib line")
        found.append(mtl)
        for line in mtl.read_text(errors="replace").splitlines():
            parts = line.split()
            if parts and parts[0].startswith("map_") and len(parts) > 1:
                texture = mtl.parent / parts[-1]
                if not texture.is_file():
                    raise InputError(f"texture {parts[-1]!r} named by {mtl.name} ({parts[0]}) is missing at "
                                     f"{texture}; put the image there or fix the path in the .mtl")
                found.append(texture)
    return found


def mesh_inputs(path: str | os.PathLike) -> list[Path]:
    """The files reading a mesh reads: the mesh and, for an OBJ, its MTLs and textures."""
    path = Path(path)
    return [path] + (obj_companions(path) if path.suffix.lower() == ".obj" and path.is_file() else [])


# ----------------------------------------------------------------------------
#  Outputs never touch inputs
# ----------------------------------------------------------------------------

_PROTECTED: set[tuple[int, int]] = set()


def _identity(path: Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


@contextlib.contextmanager
def protected(paths):
    """While active, no writer of this module replaces any of ``paths`` (same file: real path or
    hard link); one that would raises InputError instead."""
    added = {i for i in (_identity(Path(p)) for p in paths) if i is not None} - _PROTECTED
    _PROTECTED.update(added)
    try:
        yield
    finally:
        _PROTECTED.difference_update(added)


def check_output_folder(out: str | os.PathLike, inputs, patterns: tuple[str, ...]) -> Path:
    """The output folder, created and tested for writing before anything runs, and checked not to
    hold an input under a name the run would write (``patterns``, relative to it, fnmatch-style).

    Raises InputError naming the folder or the input and what to do instead.
    """
    import fnmatch

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"the output folder {out} is a file; choose a folder with --out")
    root = out.resolve()
    for p in inputs:
        real = Path(p).resolve()
        if root in real.parents:
            rel = real.relative_to(root).as_posix()
            if any(fnmatch.fnmatch(rel, pat) for pat in patterns):
                raise InputError(f"the output folder {out} holds the input {p}, which this run would overwrite; "
                                 "choose another --out")
    ids = {i for i in (_identity(Path(p)) for p in inputs) if i is not None}
    if out.is_dir() and ids:
        for existing in out.rglob("*"):
            if existing.is_file() and _identity(existing) in ids and any(
                    fnmatch.fnmatch(existing.relative_to(out).as_posix(), pat) for pat in patterns):
                raise InputError(f"{existing} in the output folder is the input {existing.name} under another name "
                                 "(a hard link); this run would overwrite it: choose another --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".cm-mitsuba-write-test.", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"cannot write to the output folder {out} ({exc.strerror or exc}); choose another --out "
                         "or fix its permissions") from None
    return out
