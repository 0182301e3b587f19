"""Optional learned image-quality scorers for the fidelity suite: CLIP and NIMA, or your own.

No model weights can be downloaded here, so a scorer runs only with weights you supply:

=====================  ==============================================================
``clip=WEIGHTS``       CLIP image-text similarity with the edit's prompt (open_clip,
                       ``ViT-B-32`` unless ``clip:ARCH=WEIGHTS``); needs ``open_clip_torch``
``nima=WEIGHTS``       NIMA (Talebi & Milanfar 2018): mean of the 10-bin aesthetic
                       distribution from a MobileNetV2 backbone with a 10-way head, the
                       weights a state dict of ``torchvision.models.mobilenet_v2`` with
                       ``classifier[1]`` of 10 outputs; needs ``torch`` and ``torchvision``
``NAME=module:func``   any callable ``func(image (H,W,3) sRGB in [0,1], prompt) -> float``
=====================  ==============================================================

:func:`load_scorers` returns the scorers that could be set up and one message for each that
could not (no weights given, package or file missing), so the suite reports it as skipped.
"""
from __future__ import annotations

import importlib
from pathlib import Path
from typing import Callable

import numpy as np

Scorer = Callable[[np.ndarray, str], float]
KNOWN = ("clip", "nima")


def _torch_image(image: np.ndarray, size: int, mean, std):
    import torch

    from skimage.transform import resize

    img = resize(np.asarray(image, np.float32)[..., :3], (size, size), anti_aliasing=True)
    t = torch.from_numpy(((img - np.asarray(mean)) / np.asarray(std)).astype(np.float32)).permute(2, 0, 1)
    return t[None]


def clip_scorer(weights: str, arch: str = "ViT-B-32") -> Scorer:
    """CLIP similarity (x100) of an image and the edit's prompt, with user-supplied weights."""
    import open_clip
    import torch

    model, _, _ = open_clip.create_model_and_transforms(arch, pretrained=str(weights))
    tokenizer = open_clip.get_tokenizer(arch)
    model.eval()

    def score(image: np.ndarray, prompt: str) -> float:
        with torch.no_grad():
            img = model.encode_image(_torch_image(image, 224, (0.4815, 0.4578, 0.4082), (0.2686, 0.2613, 0.2758)))
            txt = model.encode_text(tokenizer([prompt or "a 3D object"]))
            img, txt = img / img.norm(dim=-1, keepdim=True), txt / txt.norm(dim=-1, keepdim=True)
            return float(100.0 * (img * txt).sum())
    return score


def nima_scorer(weights: str) -> Scorer:
    """NIMA's mean aesthetic score (1-10) with user-supplied MobileNetV2 weights."""
    import torch
    import torchvision

    model = torchvision.models.mobilenet_v2(weights=None)
    model.classifier[1] = torch.nn.Linear(model.classifier[1].in_features, 10)
    model.load_state_dict(torch.load(str(weights), map_location="cpu"))
    model.eval()

    def score(image: np.ndarray, prompt: str) -> float:
        with torch.no_grad():
            p = torch.softmax(model(_torch_image(image, 224, (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))), dim=-1)
            return float((p[0] * torch.arange(1, 11, dtype=p.dtype)).sum())
    return score


def _plugin(target: str) -> Scorer:
    module, _, attr = target.partition(":")
    fn = getattr(importlib.import_module(module), attr)
    if not callable(fn):
        raise TypeError(f"{target} is not callable")
    return fn


def load_scorers(requests: list[str] | None) -> tuple[dict[str, Scorer], list[str]]:
    """Scorers from ``NAME=WEIGHTS`` / ``NAME=module:func`` requests; CLIP and NIMA without a
    request are skipped with a message (they need weights)."""
    scorers: dict[str, Scorer] = {}
    skipped: list[str] = []
    asked = {}
    for request in requests or []:
        name, sep, value = request.partition("=")
        if not sep or not value:
            raise ValueError(f"scorer {request!r}: write NAME=WEIGHTS (clip, nima) or NAME=module:function")
        asked[name.strip()] = value.strip()
    for name in KNOWN:
        if not any(n.split(":")[0] == name for n in asked):
            skipped.append(f"{name.upper()}: skipped, no weights given (--scorer {name}=PATH)")
    for name, value in asked.items():
        base, _, arch = name.partition(":")
        try:
            if base in KNOWN and not Path(value).is_file():
                raise FileNotFoundError(f"weights file {value} not found")
            if base == "clip":
                scorers["clip"] = clip_scorer(value, arch or "ViT-B-32")
            elif base == "nima":
                scorers["nima"] = nima_scorer(value)
            else:
                scorers[base] = _plugin(value)
        except (ImportError, FileNotFoundError, AttributeError, TypeError, RuntimeError, OSError) as exc:
            skipped.append(f"{base.upper()}: skipped, {exc}")
    return scorers, skipped
