"""Stage "spec": what an edit asks for, read from a JSON file or built in Python.

An edit is: an operation (insert, delete, replace, drag), an intent (a text
prompt, or drag arrows in the reference view), the reference camera, the
backends that edit the image and lift it to 3D, and fusion parameters.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .errors import BadInput

OPERATIONS = ("insert", "delete", "replace", "drag")


class SpecError(BadInput):
    """An edit spec is malformed; the message names the field and what is allowed."""


@dataclass
class Camera:
    """The reference camera: a pinhole looking from ``origin`` at ``target``.

    With no ``origin`` the pipeline frames one (:func:`cm_mitsuba.pipeline.resolve_camera`):
    the whole object, seen from the side where the edit sits.
    """

    origin: tuple[float, float, float] | None = None
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov: float = 40.0
    width: int = 512
    height: int = 512


@dataclass
class Arrow:
    """A drag: from ``start`` to ``end`` in reference-image pixels (x right, y down)."""

    start: tuple[float, float]
    end: tuple[float, float]


@dataclass
class Backend:
    """A backend by name, with its options (e.g. ``{"command": "...", "timeout": 600}``)."""

    name: str = "procedural"
    options: dict = field(default_factory=dict)


@dataclass
class EditSpec:
    """Everything one edit needs. ``mesh`` is a file path (or ``builtin:NAME``).

    ``scene`` optionally names a Mitsuba scene XML holding the object, lights and
    the reference sensor; its first sensor then replaces ``camera``.
    """

    mesh: str
    scene: str = ""
    operation: str = "insert"
    prompt: str = ""
    arrows: list[Arrow] = field(default_factory=list)
    camera: Camera = field(default_factory=Camera)
    editor: Backend = field(default_factory=Backend)
    lifter: Backend = field(default_factory=Backend)
    fusion: dict = field(default_factory=dict)
    seed: int = 0

    def __post_init__(self):
        if self.operation not in OPERATIONS:
            raise SpecError(f"operation {self.operation!r} is not one of {', '.join(OPERATIONS)}")
        if self.operation == "drag" and not self.arrows:
            raise SpecError("a drag edit needs at least one arrow: \"arrows\": [{\"start\": [x, y], \"end\": [x, y]}]")
        if self.camera.width < 8 or self.camera.height < 8:
            raise SpecError(f"camera size {self.camera.width}x{self.camera.height} is too small (>= 8 pixels)")

    def to_dict(self) -> dict:
        return asdict(self)

    def __repr__(self) -> str:
        return (f"EditSpec({self.operation}, mesh={self.mesh!r}, editor={self.editor.name}, "
                f"lifter={self.lifter.name}, prompt={self.prompt!r})")


def spec_from_dict(data: dict, base: str | os.PathLike | None = None) -> EditSpec:
    """An :class:`EditSpec` from plain data; relative paths resolve against ``base``."""
    if not isinstance(data, dict):
        raise SpecError("an edit spec must be a JSON object")
    known = set(EditSpec.__dataclass_fields__)
    unknown = set(data) - known
    if unknown:
        raise SpecError(f"unknown edit-spec field(s) {sorted(unknown)}; allowed: {sorted(known)}")
    if "mesh" not in data:
        raise SpecError('the edit spec needs "mesh": a mesh file or "builtin:cube"')
    d = dict(data)
    mesh = str(d["mesh"])
    if base is not None and not mesh.startswith("builtin:") and not os.path.isabs(mesh):
        mesh = str(Path(base) / mesh)
    d["mesh"] = mesh
    if d.get("scene") and base is not None and not os.path.isabs(d["scene"]):
        d["scene"] = str(Path(base) / d["scene"])
    try:
        d["camera"] = Camera(**d.get("camera", {}))
        d["arrows"] = [Arrow(tuple(a["start"]), tuple(a["end"])) for a in d.get("arrows", [])]
        d["editor"] = Backend(**d["editor"]) if isinstance(d.get("editor"), dict) else Backend(d.get("editor", "procedural"))
        d["lifter"] = Backend(**d["lifter"]) if isinstance(d.get("lifter"), dict) else Backend(d.get("lifter", "procedural"))
    except (TypeError, KeyError) as exc:
        raise SpecError(f"malformed edit spec: {exc}") from None
    if base is not None:  # file options of backends (the files backend) are relative to the spec too
        for backend in (d["editor"], d["lifter"]):
            for key in ("image", "mesh"):
                value = backend.options.get(key)
                if isinstance(value, str) and not os.path.isabs(value):
                    backend.options[key] = str(Path(base) / value)
    return EditSpec(**d)


def load_spec(path: str | os.PathLike) -> EditSpec:
    """Read an edit spec JSON file (see ``scenes/*/edit.json``)."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"edit spec not found: {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise SpecError(f"{path} is not valid JSON: {exc}") from None
    return spec_from_dict(data, base=path.parent)
