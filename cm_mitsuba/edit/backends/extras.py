"""Optional local generators: FLUX.1 Kontext (image editing), TRELLIS and Hunyuan3D-2 (image to mesh).

None of their packages is a dependency of cm_mitsuba.  Each backend imports its package when
it is constructed and raises one :class:`BackendError` naming what to install when it is
missing; the model weights are fetched by the package itself (Hugging Face hub) on the first
``edit``/``lift``, which needs a GPU and tens of GB of disk.  Check the model licences
(FLUX.1 Kontext [dev] and Hunyuan3D-2 are non-commercial) before use.
"""
from __future__ import annotations

import importlib
import tempfile
from pathlib import Path

import numpy as np

from ...io.files import load_mesh
from ...mesh.objects import TexturedMesh
from ...spec import EditSpec, SpecError
from .base import BackendError, check_options, check_reference_image, fit_to_camera


def require(modules: tuple[str, ...], install: str, backend: str) -> list:
    """Import ``modules``; one :class:`BackendError` naming ``install`` if any is missing."""
    try:
        return [importlib.import_module(m) for m in modules]
    except ImportError as exc:
        raise BackendError(f"the {backend!r} backend needs {exc.name or 'a missing package'}: {install}") from None


def _pil(image: np.ndarray):
    from PIL import Image

    return Image.fromarray(np.round(np.clip(image, 0, 1) * 255).astype(np.uint8), "RGB")


class FluxKontextEditor:
    """Instruction-based image editing with FLUX.1 Kontext through diffusers.

    ==================  =============================================================
    ``model``           Hugging Face id (default ``black-forest-labs/FLUX.1-Kontext-dev``).
    ``device``          torch device (default ``cuda``).
    ``guidance_scale``  default 2.5.
    ``steps``           denoising steps (default 28).
    ==================  =============================================================
    """

    name = "flux_kontext"
    INSTALL = "pip install diffusers transformers accelerate torch"
    OPTIONS = {"model": "Hugging Face model id", "device": "torch device (default cuda)",
               "guidance_scale": "default 2.5", "steps": "denoising steps (default 28)"}

    def __init__(self, options: dict | None = None):
        self.options = check_options(self.name, options or {}, self.OPTIONS)
        self._torch, self._diffusers = require(("torch", "diffusers"), self.INSTALL, self.name)
        if not hasattr(self._diffusers, "FluxKontextPipeline"):
            raise BackendError("this diffusers has no FluxKontextPipeline: pip install -U diffusers")
        self._pipe = None

    def edit(self, image: np.ndarray, spec: EditSpec, original: TexturedMesh,
             mask: np.ndarray | None = None) -> np.ndarray:
        img = check_reference_image(image, spec)
        if not spec.prompt.strip():
            raise SpecError("the flux_kontext editor needs a text prompt (\"prompt\" in the edit spec)")
        torch, device = self._torch, self.options.get("device", "cuda")
        if self._pipe is None:
            model = self.options.get("model", "black-forest-labs/FLUX.1-Kontext-dev")
            self._pipe = self._diffusers.FluxKontextPipeline.from_pretrained(model, torch_dtype=torch.bfloat16)
            self._pipe.to(device)
        result = self._pipe(image=_pil(img), prompt=spec.prompt,
                            guidance_scale=float(self.options.get("guidance_scale", 2.5)),
                            num_inference_steps=int(self.options.get("steps", 28)),
                            generator=torch.Generator(device).manual_seed(int(spec.seed))).images[0]
        return fit_to_camera(np.asarray(result.convert("RGB"), np.float32) / 255.0, spec, "FLUX.1 Kontext")


class TrellisLifter:
    """Image to textured mesh with Microsoft TRELLIS (``trellis`` from its GitHub repository).

    ===============  ====================================================
    ``model``        default ``microsoft/TRELLIS-image-large``.
    ``simplify``     share of triangles removed for the GLB (default 0.95).
    ``texture_size`` GLB texture size (default 1024).
    ===============  ====================================================
    """

    name = "trellis"
    INSTALL = "install TRELLIS from https://github.com/microsoft/TRELLIS (its setup.sh) and torch"
    OPTIONS = {"model": "Hugging Face model id", "simplify": "triangle share removed (default 0.95)",
               "texture_size": "GLB texture size (default 1024)"}

    def __init__(self, options: dict | None = None):
        self.options = check_options(self.name, options or {}, self.OPTIONS)
        _, self._pipelines, self._post = require(("torch", "trellis.pipelines", "trellis.utils.postprocessing_utils"),
                                                 self.INSTALL, self.name)
        self._pipe = None

    def lift(self, image: np.ndarray, spec: EditSpec, original: TexturedMesh) -> TexturedMesh:
        img = check_reference_image(image, spec)
        if self._pipe is None:
            self._pipe = self._pipelines.TrellisImageTo3DPipeline.from_pretrained(
                self.options.get("model", "microsoft/TRELLIS-image-large"))
            self._pipe.cuda()
        out = self._pipe.run(_pil(img), seed=int(spec.seed))
        glb = self._post.to_glb(out["gaussian"][0], out["mesh"][0], simplify=float(self.options.get("simplify", 0.95)),
                                texture_size=int(self.options.get("texture_size", 1024)))
        return _via_file(glb)


class Hunyuan3DLifter:
    """Image to mesh with Tencent Hunyuan3D-2 (``hy3dgen``): shape, then optional painting.

    ===========  ===================================================
    ``model``    default ``tencent/Hunyuan3D-2``.
    ``texture``  run Hunyuan3D-Paint on the shape (default true).
    ===========  ===================================================
    """

    name = "hunyuan3d"
    INSTALL = "install Hunyuan3D-2 from https://github.com/Tencent/Hunyuan3D-2 (pip install -e .) and torch"
    OPTIONS = {"model": "Hugging Face model id", "texture": "paint the shape (default true)"}

    def __init__(self, options: dict | None = None):
        self.options = check_options(self.name, options or {}, self.OPTIONS)
        _, self._shapegen = require(("torch", "hy3dgen.shapegen"), self.INSTALL, self.name)
        self._texgen = require(("hy3dgen.texgen",), self.INSTALL, self.name)[0] if self._texture else None
        self._shape = self._paint = None

    @property
    def _texture(self) -> bool:
        return bool(self.options.get("texture", True))

    def lift(self, image: np.ndarray, spec: EditSpec, original: TexturedMesh) -> TexturedMesh:
        img = _pil(check_reference_image(image, spec))
        model = self.options.get("model", "tencent/Hunyuan3D-2")
        if self._shape is None:
            self._shape = self._shapegen.Hunyuan3DDiTFlowMatchingPipeline.from_pretrained(model)
        mesh = self._shape(image=img)[0]
        if self._texture:
            if self._paint is None:
                self._paint = self._texgen.Hunyuan3DPaintPipeline.from_pretrained(model)
            mesh = self._paint(mesh, image=img)
        return _via_file(mesh)


def _via_file(scene) -> TexturedMesh:
    """A trimesh object exported to GLB and read back, so every lifter yields the same layout."""
    with tempfile.TemporaryDirectory(prefix="cm_lift_") as tmp:
        path = Path(tmp) / "generated.glb"
        scene.export(str(path))
        return load_mesh(path)
