"""What every backend shares: the two protocols, the error type, option checks and image fitting.

An *image editor* turns the reference render of M_o into the edited reference image; an
*image-to-mesh lifter* turns that image into the edited reference mesh M_e, in whatever
frame and tessellation the generator likes (alignment happens later).  Images are always
(H,W,3) float32 sRGB display values in [0, 1], H x W being the reference camera's film.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ...errors import Failure
from ...render.cameras import View
from ...mesh.objects import TexturedMesh
from ...spec import Camera, EditSpec, SpecError


class BackendError(Failure):
    """A backend failed while running: a command failed or timed out, a service was
    unreachable or reported a failure, or an optional package is not installed."""


@runtime_checkable
class ImageEditor(Protocol):
    name: str

    def edit(self, image: np.ndarray, spec: EditSpec, original: TexturedMesh,
             mask: np.ndarray | None = None) -> np.ndarray:
        """The edited reference image: (H,W,3) float32 sRGB in [0,1], the shape of ``image``.

        ``mask`` (H,W) in [0, 1] is where the edited object is seen in ``image`` (in a scene,
        the other objects are not in it): an editor that can confine its edit uses it."""


@runtime_checkable
class ImageToMesh(Protocol):
    name: str

    def lift(self, image: np.ndarray, spec: EditSpec, original: TexturedMesh) -> TexturedMesh:
        """The edited reference mesh M_e for the edited image, in the generator's own frame."""


def reference_view(camera: Camera) -> View:
    """The spec's reference camera as a :class:`~cm_mitsuba.render.cameras.View`."""
    if camera.origin is None:
        raise SpecError("the reference camera has no origin yet: frame it with "
                        "cm_mitsuba.pipeline.run.resolve_camera(spec, mesh) (run_edit does)")
    distance = float(np.linalg.norm(np.subtract(camera.origin, camera.target))) or 1.0
    # clipping planes relative to the camera's distance, so a mesh of any scale is in range
    return View(tuple(float(x) for x in camera.origin), tuple(float(x) for x in camera.target),
                tuple(float(x) for x in camera.up), float(camera.fov), int(camera.width), int(camera.height),
                near_clip=1e-3 * distance, far_clip=1e3 * distance)


def check_options(backend: str, options: dict, allowed: dict[str, str]) -> dict:
    """A copy of ``options``; unknown keys raise :class:`SpecError` listing ``allowed`` (name: meaning)."""
    if not isinstance(options, dict):
        raise SpecError(f"options of the {backend!r} backend must be a JSON object, got {type(options).__name__}")
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        listing = "; ".join(f"{k}: {v}" for k, v in allowed.items())
        raise SpecError(f"unknown option(s) {unknown} for the {backend!r} backend; allowed: {listing}")
    return dict(options)


def as_rgb(image, what: str = "image") -> np.ndarray:
    """A float32 (H,W,3) copy of a grey, grey+alpha, RGB or RGBA image (alpha dropped)."""
    img = np.array(image, dtype=np.float32)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in (1, 2, 3, 4):
        raise ValueError(f"{what} must be (H,W), (H,W,1-4); got shape {img.shape}")
    if img.shape[2] in (1, 2):
        img = np.repeat(img[..., :1], 3, axis=2)
    return np.ascontiguousarray(img[..., :3])


def check_reference_image(image, spec: EditSpec) -> np.ndarray:
    """The reference image as (H,W,3) float32, checked against the spec's camera size."""
    img = as_rgb(image, "the reference image")
    want = (spec.camera.height, spec.camera.width)
    if img.shape[:2] != want:
        raise ValueError(f"the reference image is {img.shape[1]}x{img.shape[0]} but the spec's camera is "
                         f"{want[1]}x{want[0]}; render it with reference_view(spec.camera)")
    return img


def fit_to_camera(image: np.ndarray, spec: EditSpec, source: str) -> np.ndarray:
    """A generator's output resized to the camera film when only the resolution differs.

    Editing models work at their own resolutions (FLUX, e.g., at multiples of 16), so an
    output with the camera's aspect ratio (within 1%) is resampled; any other shape cannot
    be laid over the reference view and raises :class:`BackendError`.
    """
    img = np.clip(as_rgb(image, f"the image from {source}"), 0.0, 1.0)
    h, w = spec.camera.height, spec.camera.width
    if img.shape[:2] == (h, w):
        return img
    if abs(img.shape[1] / img.shape[0] - w / h) > 0.01 * (w / h):
        raise BackendError(f"{source} returned a {img.shape[1]}x{img.shape[0]} image, whose aspect ratio differs "
                           f"from the {w}x{h} reference camera; make it keep the input's size")
    from skimage.transform import resize

    return np.clip(resize(img, (h, w, 3), order=1, anti_aliasing=True), 0, 1).astype(np.float32)
