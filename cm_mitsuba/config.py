"""Typed, frozen, validated configuration: each stage's settings, and the one JSON parser.

:class:`GeometryConfig` and :class:`TextureConfig` are the geometry and texture stages' settings,
:class:`FusionConfig` nests them in an edit spec (``EditSpec.fusion``). Every JSON value the package
reads goes through :func:`typed_config` / :func:`typed_value`, so a wrong name, type or range is one
:class:`SpecError` naming the field and what is allowed. This module imports only ``errors``: every
stage may import it.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from .errors import BadInput

__all__ = ["SpecError", "GeometryConfig", "TextureConfig", "FusionConfig", "typed_config", "typed_value", "json_kind"]


class SpecError(BadInput):
    """An edit spec or a configuration is malformed; the message names the field and what is allowed."""


def json_kind(value) -> str:
    """How a JSON value reads in a message: 'a list', 'an object', or its type and value."""
    return "a list" if isinstance(value, list) else "an object" if isinstance(value, dict) else \
        f"{type(value).__name__} {value!r}"


def typed_value(value, annotation, where: str):
    """``value`` checked against a dataclass field's annotation (int, float, bool, str, tuples of
    numbers, ``X | None``), converted where JSON cannot say it (a list for a tuple); SpecError else."""
    import typing

    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return typed_value(value, inner[0], where)
    if annotation is bool:
        if not isinstance(value, bool):
            raise SpecError(f"{where} must be true or false, got {json_kind(value)}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SpecError(f"{where} must be an integer, got {json_kind(value)}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
            raise SpecError(f"{where} must be a number, got {json_kind(value)}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise SpecError(f"{where} must be a string, got {json_kind(value)}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise SpecError(f"{where} must be a list, got {json_kind(value)}")
        items = list(value)
        if args and args[-1] is not Ellipsis and len(items) != len(args):
            raise SpecError(f"{where} must have {len(args)} entries, got {len(items)}")
        kinds = [args[0]] * len(items) if args and args[-1] is Ellipsis else list(args)
        return tuple(typed_value(x, k, f"{where}[{i}]") for i, (x, k) in enumerate(zip(items, kinds)))
    if origin is dict or annotation is dict:
        if not isinstance(value, dict):
            raise SpecError(f"{where} must be a JSON object, got {json_kind(value)}")
        return dict(value)
    return value


def typed_config(cls, options, where: str, skip: tuple[str, ...] = ()):
    """A ``cls`` dataclass (a stage's configuration) from JSON-like ``options``: unknown keys are
    named with the allowed ones, every value is type-checked (:func:`typed_value`) and the class'
    own range checks turn into SpecError naming ``where``."""
    import dataclasses
    import typing

    if not isinstance(options, dict):
        raise SpecError(f"{where} must be a JSON object, got {json_kind(options)}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.name not in skip}
    unknown = sorted(set(options) - set(fields))
    if unknown:
        raise SpecError(f"unknown setting(s) {unknown} in {where}; allowed: {', '.join(sorted(fields))}")
    missing = [k for k, f in fields.items() if f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING and k not in options]
    if missing:
        raise SpecError(f"{where} needs {', '.join(repr(k) for k in missing)}")
    hints = typing.get_type_hints(cls)
    values = {k: typed_value(v, hints[k], f"{where}.{k}") for k, v in options.items()}
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:
        raise SpecError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class GeometryConfig:
    """Settings of :func:`~cm_mitsuba.geometry.blend.blend_geometry` (the geometry stage); distances
    are fractions of the merged mesh's bounding-box diagonal.

    ================== ================================================================
    iterations         optimisation steps (1000; 0 binds the warm start only)
    views              cameras of the rig that supervise the band (8)
    elevations         their elevations in degrees ((35, 65))
    image_size         normal-map resolution per view (96)
    grid_resolution    nodes of the band's SDF grid along its longest side (64)
    learning_rate      Adam step, in voxel sizes (0.05)
    smooth_weight      λ1, the Laplacian energy (voxel units) of the grid in the band (0.1)
    eikonal_weight     λ2, (|∇f| − 1)² over the band's nodes (0.1)
    eps0               radius of M_t^in / M_e^in (None: region.py's 0.08; a deletion grows
                       it to take in its whole cut)
    eps1               radius of M_t^opt, the band (None: region.py's 0.05)
    target_edge        the band's edge length (None: band_edge_length())
    falloff            share of eps1 over which the SDF's freedom fades to 0 (0.3)
    warm_start         start from M_e's field faded into M_t's (True)
    exact_rebind       a warm start whose band broke is bound to the exact blend too (True)
    remesh_iterations  remeshing passes of the band per binding (4)
    bind_every         keep the grid of the lowest recent loss, checked this often (250)
    settle             put the band back on M_t where M_e keeps its shape (True)
    follow             with settle: the band takes M_e's own surface where that is closer
                       to M_e's normals than the grid's level set (True)
    keep_coincident    M_o's faces that M_e lies on stay frozen (True)
    seed               seeds the views' jitter and the samplers
    progress           show a progress bar (quiet when not a TTY)
    ================== ================================================================
    """

    iterations: int = 1000
    views: int = 8
    elevations: tuple[float, ...] = (35.0, 65.0)
    image_size: int = 96
    grid_resolution: int = 64
    learning_rate: float = 0.05
    smooth_weight: float = 0.1
    eikonal_weight: float = 0.1
    eps0: float | None = None
    eps1: float | None = None
    target_edge: float | None = None
    falloff: float = 0.3
    warm_start: bool = True
    exact_rebind: bool = True
    remesh_iterations: int = 4
    bind_every: int = 250
    settle: bool = True
    follow: bool = True
    keep_coincident: bool = True
    seed: int = 0
    progress: bool = True

    def __post_init__(self):
        if self.iterations < 0 or self.views < 1 or self.image_size < 8 or self.grid_resolution < 8:
            raise SpecError("GeometryConfig: need iterations >= 0, views >= 1, image_size >= 8, grid_resolution >= 8")
        for name in ("eps0", "eps1", "target_edge"):
            if getattr(self, name) is not None and not getattr(self, name) > 0:
                raise SpecError(f"GeometryConfig: {name} must be > 0 (or left out for the default), got {getattr(self, name)}")
        if not 0 < self.falloff <= 1 or self.bind_every < 1 or self.remesh_iterations < 0:
            raise SpecError("GeometryConfig: need 0 < falloff <= 1, bind_every >= 1, remesh_iterations >= 0")


@dataclass(frozen=True)
class TextureConfig:
    """Settings of :func:`~cm_mitsuba.texture.harmonize.harmonize_texture` (the texture stage); lengths are relative to the new region's box diagonal.

    ================ ==========================================================
    iterations       Adam steps (default 2000).
    batch            New samples per step: KDE queries/references and L_grad points (512).
    pr_batch         Preserved colours per step for rho_pr (512).
    boundary_batch   Seam-band samples per step for L_boundary (512).
    w_distribution   Weight of L_distribution (1; 0 disables).
    theta_grad       theta_1, weight of L_grad (0 disables).
    theta_boundary   theta_2, weight of L_boundary (0 disables).
    theta_image      Weight of L_image, the rendered passes against their Γ-blended
                     targets (:mod:`cm_mitsuba.texture.targets`; 0 or no targets disables;
                     20 measured best of 0, 20 and 100, ``docs/texture_seam.md``).
    image_batch      Target pixels per step for L_image (1024).
    sigma            KDE bandwidth in loss-space units (Lab/100 or RGB).
    space            ``"lab"`` (CIELAB / 100) or ``"rgb"`` for L_distribution.
    kde_queries      ``"both"``: compare the densities at new and preserved colours;
                     ``"new"``: at the new colours only (the paper's literal form).
    gamma_scale      gamma = gamma_scale x RMS of the initial numerical gradients.
    delta_rel        Boundary width delta = delta_rel x box diagonal.
    h_rel            Finite-difference step h = h_rel x mean sample spacing.
    field            ``"grid"`` (multi-level dense grid) or ``"hashgrid"`` (hash grid + MLP).
    lr               Adam learning rate of the residual field.
    seed             Seeds mini-batches and the network initialisation.
    progress         Show a tqdm progress bar.
    log_every        Record the losses every this many steps.
    ================ ==========================================================
    """

    iterations: int = 2000
    batch: int = 512
    pr_batch: int = 512
    boundary_batch: int = 512
    w_distribution: float = 1.0
    theta_grad: float = 80.0
    theta_boundary: float = 100.0
    theta_image: float = 20.0
    image_batch: int = 1024
    sigma: float = 0.1
    space: str = "lab"
    kde_queries: str = "both"
    gamma_scale: float = 2.0
    delta_rel: float = 0.1
    h_rel: float = 1.0
    field: str = "grid"
    lr: float = 1e-2
    seed: int = 0
    progress: bool = False
    log_every: int = 50

    def __post_init__(self):
        for name in ("iterations", "batch", "pr_batch", "boundary_batch", "image_batch", "log_every"):
            if int(getattr(self, name)) < 1:
                raise SpecError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("w_distribution", "theta_grad", "theta_boundary", "theta_image"):
            if not getattr(self, name) >= 0:
                raise SpecError(f"{name} must be >= 0 (0 disables the term), got {getattr(self, name)}")
        if self.w_distribution == self.theta_grad == self.theta_boundary == self.theta_image == 0:
            raise SpecError("all loss weights are 0; enable at least one of the terms")
        for name in ("sigma", "gamma_scale", "delta_rel", "h_rel", "lr"):
            if not getattr(self, name) > 0:
                raise SpecError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.space not in ("lab", "rgb"):
            raise SpecError(f"space must be 'lab' or 'rgb', got {self.space!r}")
        if self.kde_queries not in ("both", "new"):
            raise SpecError(f"kde_queries must be 'both' or 'new', got {self.kde_queries!r}")
        if self.field not in ("grid", "hashgrid"):
            raise SpecError(f"field must be 'grid' or 'hashgrid', got {self.field!r}")


@dataclass(frozen=True)
class FusionConfig:
    """How an edit is fused, the ``"fusion"`` object of an edit spec.

    ============ ==================================================================
    geometry     :class:`GeometryConfig` (JSON: an object of its settings)
    texture      :class:`TextureConfig` (JSON: an object of its settings)
    colors       where the new region's colours come from: ``"generated"`` (M_e's) or
                 ``"image"`` (the edited image, projected through the camera)
    procedural   the procedural backend's edit parameters as JSON (``kind``, ``point``,
                 ``size``, ...): that backend's options, typed and checked by its
                 :class:`~cm_mitsuba.edit.backends.procedural.ProceduralConfig` (this layer
                 knows no backend)
    ============ ==================================================================

    :meth:`parse` reads the JSON form; the stage settings a spec leaves out keep their defaults
    (``explicit`` remembers which were given, so ``--fast`` lowers only the others).
    """

    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    texture: TextureConfig = field(default_factory=TextureConfig)
    colors: str = "generated"
    procedural: dict = field(default_factory=dict)
    explicit: frozenset = frozenset()

    def __post_init__(self):
        if self.colors not in ("generated", "image"):
            raise SpecError(f"fusion.colors must be 'generated' or 'image', got {self.colors!r}")

    @classmethod
    def parse(cls, data) -> "FusionConfig":
        """From the spec's JSON ``"fusion"`` object. Keys other than ``geometry``, ``texture`` and
        ``colors`` are the procedural edit's (the backend checks them:
        :func:`~cm_mitsuba.pipeline.run.check_spec`)."""
        if isinstance(data, FusionConfig):
            return data
        if not isinstance(data, dict):
            raise SpecError(f"fusion must be a JSON object of options, got {json_kind(data)}")
        own = ("geometry", "texture", "colors")
        procedural = {k: v for k, v in data.items() if k not in own}
        stages = {}
        for name, kind in (("geometry", GeometryConfig), ("texture", TextureConfig)):
            value = data.get(name, {})
            stages[name] = value if isinstance(value, kind) else typed_config(kind, value, f"fusion.{name}",
                                                                              skip=("progress", "seed"))
        explicit = frozenset(f"{name}.{k}" for name in ("geometry", "texture")
                             if isinstance(data.get(name), dict) for k in data[name])
        colors = typed_value(data.get("colors", "generated"), str, "fusion.colors")
        return cls(stages["geometry"], stages["texture"], colors, procedural, explicit)

    def to_dict(self) -> dict:
        """The JSON form :meth:`parse` reads back to an equal config: the settings the spec gave."""
        out: dict = {}
        for name in ("geometry", "texture"):
            given = {k: v for k, v in asdict(getattr(self, name)).items() if f"{name}.{k}" in self.explicit}
            if given:
                out[name] = {k: list(v) if isinstance(v, tuple) else v for k, v in given.items()}
        if self.colors != "generated":
            out["colors"] = self.colors
        return {**out, **self.procedural}

    def __repr__(self) -> str:
        given = self.to_dict()
        return (f"FusionConfig(geometry={given.get('geometry', {})}, texture={given.get('texture', {})}, "
                f"colors={self.colors!r}, procedural={self.procedural})")

    def overriding(self, stage: str, **settings) -> "FusionConfig":
        """A copy with ``settings`` of ``stage`` ('geometry' or 'texture') given, as a spec would give
        them: ``spec.fusion = spec.fusion.overriding("texture", iterations=150)``."""
        config = replace(getattr(self, stage), **settings)
        return replace(self, **{stage: config}, explicit=self.explicit | {f"{stage}.{k}" for k in settings})

    def with_defaults(self, stage: str, defaults: dict) -> "FusionConfig":
        """A copy whose ``stage`` ('geometry' or 'texture') takes ``defaults`` for the settings
        the spec did not give (``--fast``)."""
        config = getattr(self, stage)
        changes = {k: v for k, v in defaults.items() if f"{stage}.{k}" not in self.explicit}
        return replace(self, **{stage: replace(config, **changes)})
