"""Backends that read results made elsewhere: an edited image file and a generated mesh file.

Use them when the edit was done by hand (an image editor, a web tool) or by a generator run
outside cm_mitsuba.  Relative paths are resolved against the spec's folder by the caller;
absolute paths are used as given.  The files are only read.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ...io.files import IMAGE_SUFFIXES, InputError, existing_file, load_mesh, read_image
from ...mesh.objects import TexturedMesh
from ...io.color import to_srgb
from ...spec import EditSpec, SpecError
from .base import as_rgb, check_options

LINEAR_SUFFIXES = (".exr", ".hdr")  # float formats hold linear values; the rest are sRGB


def _path(options: dict, key: str, backend: str, example: str) -> Path:
    if not options.get(key):
        raise SpecError(f'the {backend!r} backend needs the option "{key}", e.g. {{"{key}": "{example}"}}')
    return Path(str(options[key])).expanduser()


def read_edited_image(path, width: int, height: int) -> np.ndarray:
    """An edited image file as (H,W,3) float32 sRGB in [0,1], checked to be ``width`` x ``height``.

    PNG, JPEG and TIFF are taken as sRGB, EXR and HDR as linear (and converted); alpha is
    dropped.  Raises :class:`InputError` for a missing, unreadable or wrongly sized file.
    """
    path = existing_file(path, "edited image", "image", IMAGE_SUFFIXES)
    img = as_rgb(read_image(path), str(path))
    if img.shape[:2] != (height, width):
        raise InputError(f"edited image {path.name} is {img.shape[1]}x{img.shape[0]} but the reference camera is "
                         f"{width}x{height}; resize the image to {width}x{height} or set the spec's camera "
                         f"width/height to {img.shape[1]}x{img.shape[0]}")
    if path.suffix.lower() in LINEAR_SUFFIXES:
        return to_srgb(img)
    return np.clip(img, 0.0, 1.0)


class FileEditor:
    """The edited reference image is read from a file.

    =========  ==============================================================
    ``image``  path of the edited image (same size as the reference camera).
    =========  ==============================================================
    """

    name = "files"
    OPTIONS = {"image": "path of the edited reference image"}

    def __init__(self, options: dict | None = None):
        self.options = check_options(self.name, options or {}, self.OPTIONS)
        self.path = _path(self.options, "image", self.name, "edited.png")

    def edit(self, image: np.ndarray, spec: EditSpec, original: TexturedMesh,
             mask: np.ndarray | None = None) -> np.ndarray:
        return read_edited_image(self.path, spec.camera.width, spec.camera.height)

    def __repr__(self) -> str:
        return f"FileEditor(image={str(self.path)!r})"


class FileLifter:
    """The edited reference mesh M_e is read from a file (OBJ, PLY, GLB, glTF, STL, OFF).

    ========  ===========================================
    ``mesh``  path of the generated mesh, in any frame.
    ========  ===========================================
    """

    name = "files"
    OPTIONS = {"mesh": "path of the generated edited reference mesh"}

    def __init__(self, options: dict | None = None):
        self.options = check_options(self.name, options or {}, self.OPTIONS)
        self.path = _path(self.options, "mesh", self.name, "generated.glb")

    def lift(self, image: np.ndarray, spec: EditSpec, original: TexturedMesh) -> TexturedMesh:
        return load_mesh(self.path)

    def __repr__(self) -> str:
        return f"FileLifter(mesh={str(self.path)!r})"
