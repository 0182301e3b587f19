"""Stages "edit image" and "lift to 3D": the generators CraftMesh treats as black boxes.

Backends are chosen by name in the edit spec (``"editor"`` / ``"lifter"``, see
:class:`cm_mitsuba.spec.Backend`):

==============  ========  ========  ===========================================================
name            editor    lifter    what it runs
==============  ========  ========  ===========================================================
procedural      yes       yes       built-in stand-in with ground truth (default, any closed mesh)
files           yes       yes       reads an edited image / a generated mesh from a file
command         yes       yes       an external program through an argument template
meshy           .         yes       Meshy's hosted image-to-3D REST API
flux_kontext    yes       .         FLUX.1 Kontext through diffusers (optional packages)
trellis         .         yes       Microsoft TRELLIS (optional packages)
hunyuan3d       .         yes       Tencent Hunyuan3D-2 (optional packages)
==============  ========  ========  ===========================================================

Failures while running raise :class:`BackendError`; unusable user files raise
:class:`~cm_mitsuba.io.files.InputError`; bad names or options raise :class:`~cm_mitsuba.spec.SpecError`.
"""
from __future__ import annotations

from ...spec import Backend, SpecError
from .base import BackendError, ImageEditor, ImageToMesh, reference_view
from .command import CommandEditor, CommandLifter
from .extras import FluxKontextEditor, Hunyuan3DLifter, TrellisLifter
from .files import FileEditor, FileLifter
from .meshy import MeshyLifter
from .procedural import ProceduralBackend, ProceduralResult

EDITORS = {"procedural": ProceduralBackend, "files": FileEditor, "command": CommandEditor,
           "flux_kontext": FluxKontextEditor}
LIFTERS = {"procedural": ProceduralBackend, "files": FileLifter, "command": CommandLifter, "meshy": MeshyLifter,
           "trellis": TrellisLifter, "hunyuan3d": Hunyuan3DLifter}


def _make(backend: Backend, table: dict, role: str):
    if isinstance(backend, str):
        backend = Backend(backend)
    if not isinstance(backend, Backend):
        raise SpecError(f"an {role} must be a Backend(name, options) or a name, got {type(backend).__name__}")
    if backend.name not in table:
        raise SpecError(f"unknown {role} backend {backend.name!r}; choose one of {', '.join(table)}")
    return table[backend.name](backend.options)


def make_editor(backend: Backend | str) -> ImageEditor:
    """The image editor named by ``backend`` (see the table in this module's docstring)."""
    return _make(backend, EDITORS, "image editor")


def make_lifter(backend: Backend | str) -> ImageToMesh:
    """The image-to-mesh lifter named by ``backend`` (see the table in this module's docstring)."""
    return _make(backend, LIFTERS, "image-to-mesh lifter")


__all__ = ["BackendError", "ImageEditor", "ImageToMesh", "make_editor", "make_lifter", "reference_view",
           "ProceduralBackend", "ProceduralResult", "FileEditor", "FileLifter", "CommandEditor", "CommandLifter",
           "MeshyLifter", "FluxKontextEditor", "TrellisLifter", "Hunyuan3DLifter", "EDITORS", "LIFTERS"]
