"""Stage "spec": what an edit asks for, read from a JSON file or built in Python.

An edit is: an operation (insert, delete, replace, drag), an intent (a text
prompt, or drag arrows in the reference view), the reference camera, the
backends that edit the image and lift it to 3D, and fusion parameters.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from enum import Enum
from pathlib import Path

from .config import FusionConfig, SpecError, json_kind, typed_config, typed_value



class Operation(str, Enum):
    """What an edit does, in one vocabulary from the spec to the Boolean.

    ============ ========================== ====================== =================
    member       the user asks              regions extracted      the Boolean
    ============ ========================== ====================== =================
    ``INSERT``   a new part                 the inserted piece     union
    ``DELETE``   a part removed             the removed piece      difference
    ``REPLACE``  a part swapped for another the cut, the new part  cut, then union
    ``DRAG``     a part moved (arrows)      the cut, the new part  cut, then union
    ============ ========================== ====================== =================

    The Boolean's own words are accepted as aliases (``"union"`` is ``INSERT``,
    ``"difference"`` is ``DELETE``), so ``cm-mitsuba fuse --operation union`` reads as before.
    Members are strings: they compare equal to, print and serialise as their value.
    """

    INSERT = "insert"
    DELETE = "delete"
    REPLACE = "replace"
    DRAG = "drag"

    @classmethod
    def of(cls, value: "str | Operation", allowed: "tuple[Operation, ...] | None" = None,
           error: type[Exception] | None = None) -> "Operation":
        """``value`` as an Operation (an alias or a member); anything else, or a member outside
        ``allowed``, raises ``error`` (default :class:`SpecError`) naming the allowed words."""
        allowed = tuple(cls) if allowed is None else allowed
        op = _OPERATION_ALIASES.get(value, value) if isinstance(value, str) else value
        try:
            op = cls(op)
        except ValueError:
            op = None
        if op not in allowed:
            raise (error or SpecError)(f"operation {value!r} is not one of {', '.join(a.value for a in allowed)}")
        return op

    @property
    def extractions(self) -> "tuple[Operation, ...]":
        """The regions cut out of M_e for this edit, in order: the piece removed, then the piece added."""
        return {Operation.INSERT: (Operation.INSERT,), Operation.DELETE: (Operation.DELETE,)}.get(
            self, (Operation.DELETE, Operation.INSERT))

    @property
    def two_parts(self) -> bool:
        """The Boolean takes ``(cut, new)`` instead of one region (replace, drag)."""
        return self in (Operation.REPLACE, Operation.DRAG)

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)


_OPERATION_ALIASES = {"union": "insert", "difference": "delete"}
OPERATIONS = tuple(op.value for op in Operation)


@dataclass
class Camera:
    """The reference camera: a pinhole looking from ``origin`` at ``target``.

    With no ``origin`` the pipeline frames one (:func:`cm_mitsuba.pipeline.run.resolve_camera`):
    the whole object, seen from the side where the edit sits.
    """

    origin: tuple[float, float, float] | None = None
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov: float = 40.0
    width: int = 512
    height: int = 512

    def __post_init__(self):
        if not (isinstance(self.width, int) and isinstance(self.height, int)) or min(self.width, self.height) < 8:
            raise SpecError(f"camera size {self.width}x{self.height} must be integers of at least 8 pixels")
        if not 0 < float(self.fov) < 180:
            raise SpecError(f"camera.fov must lie in (0, 180) degrees, got {self.fov}")
        for name in ("origin", "target", "up"):
            value = getattr(self, name)
            if value is not None and (len(value) != 3 or not all(math.isfinite(float(x)) for x in value)):
                raise SpecError(f"camera.{name} must be three finite numbers, got {value!r}")
        if self.origin is not None and tuple(map(float, self.origin)) == tuple(map(float, self.target)):
            raise SpecError("camera.origin and camera.target are the same point; the camera must look somewhere")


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
    """Everything one edit needs: ``mesh``, a file path (or ``builtin:NAME``), or a ``scene``
    and the ``object`` in it.

    ``scene`` names a Mitsuba scene XML; its first sensor replaces ``camera``. With
    ``object``, the id of one of its shapes, that shape (its mesh and BSDF) is what is edited,
    the reference is the scene's own render and the edited scene is written back
    (:mod:`cm_mitsuba.render.scene`); without, the scene only lends the edit its sensor.
    """

    mesh: str = ""
    scene: str = ""
    object: str = ""
    scene_params: dict = field(default_factory=dict)   # the scene's <default> values, e.g. {"res": 128}
    operation: Operation = Operation.INSERT
    prompt: str = ""
    arrows: list[Arrow] = field(default_factory=list)
    camera: Camera = field(default_factory=Camera)
    editor: Backend = field(default_factory=Backend)
    lifter: Backend = field(default_factory=Backend)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    seed: int = 0

    def __post_init__(self):
        if self.object and not self.scene:
            raise SpecError(f'"object": {self.object!r} names a shape of a scene: give the scene file as "scene"')
        if self.object and self.mesh:
            raise SpecError('give either "mesh" or a "scene" and its "object", not both: the object is the mesh')
        if not self.mesh and not self.object:
            raise SpecError('the edit spec needs "mesh" (a mesh file or "builtin:cube") or a "scene" and the '
                            '"object" in it to edit')
        if isinstance(self.operation, str) and self.operation in _OPERATION_ALIASES:   # the Boolean's words are for the Boolean, not the spec
            raise SpecError(f"operation {self.operation!r} is not one of {', '.join(OPERATIONS)}")
        self.operation = Operation.of(self.operation)
        if self.operation == "drag" and not self.arrows:
            raise SpecError("a drag edit needs at least one arrow: \"arrows\": [{\"start\": [x, y], \"end\": [x, y]}]")
        self.fusion = FusionConfig.parse(self.fusion)

    def to_dict(self) -> dict:
        """The spec as JSON-ready data that :func:`spec_from_dict` reads back to an equal spec."""
        return {**asdict(self), "operation": self.operation.value, "fusion": self.fusion.to_dict()}

    def __repr__(self) -> str:
        what = f"object={self.object!r} of {Path(self.scene).name}" if self.object else f"mesh={self.mesh!r}"
        return (f"EditSpec({self.operation}, {what}, editor={self.editor.name}, "
                f"lifter={self.lifter.name}, prompt={self.prompt!r})")


def _backend(value, role: str) -> Backend:
    if isinstance(value, str):
        return Backend(value)
    if not isinstance(value, dict):
        raise SpecError(f'"{role}" must be a backend name or {{"name": ..., "options": {{...}}}}, got {json_kind(value)}')
    backend = typed_config(Backend, value, role)
    if not isinstance(backend.options, dict):
        raise SpecError(f"{role}.options must be a JSON object")
    return backend


def spec_from_dict(data: dict, base: str | os.PathLike | None = None) -> EditSpec:
    """An :class:`EditSpec` from plain data; relative paths resolve against ``base``.

    Every field is checked here, before anything runs: unknown fields are named with the
    allowed ones, types and ranges are checked (a camera width must be an integer >= 8, a
    seed an integer...). The fusion options are checked against the stages' configurations
    by :func:`cm_mitsuba.pipeline.run.check_spec` (run_edit calls it first).
    """
    if not isinstance(data, dict):
        raise SpecError(f"an edit spec must be a JSON object, got {json_kind(data)}")
    known = set(EditSpec.__dataclass_fields__)
    unknown = set(data) - known
    if unknown:
        raise SpecError(f"unknown edit-spec field(s) {sorted(unknown)}; allowed: {sorted(known)}")
    if "mesh" not in data and "object" not in data:
        raise SpecError('the edit spec needs "mesh" (a mesh file or "builtin:cube") or a "scene" and the '
                        '"object" in it to edit')
    d = dict(data)
    for key in ("mesh", "scene", "object", "operation", "prompt"):
        if key in d:
            d[key] = typed_value(d[key], str, key)
    if "seed" in d:
        d["seed"] = typed_value(d["seed"], int, "seed")
    mesh = d.get("mesh", "")
    if mesh and base is not None and not mesh.startswith("builtin:") and not os.path.isabs(mesh):
        mesh = str(Path(base) / mesh)
    d["mesh"] = mesh
    if d.get("scene") and base is not None and not os.path.isabs(d["scene"]):
        d["scene"] = str(Path(base) / d["scene"])
    d["camera"] = typed_config(Camera, d.get("camera", {}), "camera")
    arrows = d.get("arrows", [])
    if not isinstance(arrows, list):
        raise SpecError(f'"arrows" must be a list of {{"start": [x, y], "end": [x, y]}}, got {json_kind(arrows)}')
    d["arrows"] = [typed_config(Arrow, a, f"arrows[{i}]") for i, a in enumerate(arrows)]
    d["editor"] = _backend(d.get("editor", "procedural"), "editor")
    d["lifter"] = _backend(d.get("lifter", "procedural"), "lifter")
    d["fusion"] = typed_value(d.get("fusion", {}), dict, "fusion")
    d["scene_params"] = typed_value(d.get("scene_params", {}), dict, "scene_params")
    for key, value in d["scene_params"].items():
        if isinstance(value, (dict, list)) or value is None:
            raise SpecError(f"scene_params.{key} must be a number, string or boolean (a <default> value of the "
                            f"scene), got {json_kind(value)}")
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
