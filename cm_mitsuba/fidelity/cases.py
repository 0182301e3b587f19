"""The suite's cases: edit specs on real meshes at seeded surface points of several kinds.

Every closed mesh of ``../shared/meshes`` (Spot, Bob, fish, torus, penguin) and the built-in
textured cube and capsule get six cases and a fine-reference twin, so the suite holds 49. A mesh's six surface
points are drawn by seed from five kinds of spot, each found from the geometry:

==============  ==========================================================================
``convex``      a vertex that stands out of the surface around it (5% of the diagonal)
``concave``     one that lies below it (a crease, the neck of a part)
``thin``        one where the body is thin: a ray inward along -n leaves it within 8%
``seam``        a vertex on a texture seam (UVs split there); the mesh's own on untextured
``protrusion``  a protrusion tip (:func:`~cm_mitsuba.edit.shapes.protrusion_tips`): deletions
==============  ==========================================================================

Part shapes cycle through cylinder, cone, sphere, box and torus handle at two sizes (12% and
20% of the diagonal); every mesh with a protrusion gets one deletion of it (untextured ones
with two, a second in place of the seam spot), one case a 1%
mismatched reference, and every other case (half) has no camera, so the default framing is
exercised. A spot where a part cannot be placed (its tip would stay inside, its base cannot
sink) is replaced by the next candidate of its kind.

The twin (``<mesh>-2-fine``) is the mesh's third case with M_e re-meshed at :data:`FINE_CELLS`
marching-cubes cells instead of the procedural lifter's 96: at 96 cells M_e's own facets are
12-16 deg (p95) off its smooth normals in the band, so the band bars (p95 <= 8, mean <= 3 deg)
cannot be met against it by any surface; at 192 they are 6-7 deg, and the twins are the cases
where the reference itself is smooth in the band (``reference_smooth`` in the metrics).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..edit import shapes as P
from ..io.files import load_object, write_json
from ..mesh.core import unique_rows, vertex_normals

#: (folder, file) of the closed shared meshes; the open photoscan and the two-part avocado are
#: bad-input cases, not edits.
SHARED = (("spot", "spot_triangulated.obj"), ("bob", "bob_tri.obj"), ("od_fish", "fish.obj"),
          ("od_torus", "torus.obj"), ("od_penguin", "penguin.obj"))
BUILTIN = ("builtin:cube", "builtin:capsule")
KINDS = ("cylinder", "cone", "sphere", "box", "handle")
SIZES = (0.12, 0.2)
#: The six cases of a mesh: (kind of spot, operation, mismatch). A mesh without a protrusion
#: gets an insertion at a convex spot instead of the deletion.
SCHEDULE = (("convex", "insert", 0.0), ("concave", "insert", 0.0), ("thin", "insert", 0.0),
            ("seam", "insert", 0.0), ("protrusion", "delete", 0.0), ("convex", "insert", 0.01))
QUICK = ("cube-0", "spot-4", "torus-1")
#: Marching-cubes cells of the fine-reference twins' M_e, and which case of a mesh gets one
FINE_CELLS, FINE_TWIN_OF = 192, 2


@dataclass
class Case:
    """One edit of the suite: an edit spec plus what it is meant to exercise."""

    name: str
    spec: dict
    mesh: str
    spot: str
    operation: str
    kind: str | None
    size: float | None
    mismatch: float
    camera: bool
    tags: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        return (f"Case({self.name}: {self.operation} {self.kind or ''} at a {self.spot} spot, "
                f"camera={'given' if self.camera else 'default'}{', mismatched' if self.mismatch else ''}"
                f"{', M_e at %d cells' % self.tags['reference_cells'] if 'reference_cells' in self.tags else ''})")


def suite_meshes(shared: str | os.PathLike | None) -> list[tuple[str, str]]:
    """``(short name, mesh path or builtin:NAME)`` of the suite's meshes; shared ones only if present."""
    out = []
    root = Path(shared) if shared is not None else None
    for folder, file in SHARED:
        if root is not None and (root / folder / file).is_file():
            out.append((folder.removeprefix("od_"), str(root / folder / file)))
    out += [(b.split(":", 1)[1], b) for b in BUILTIN]
    return out


# ----------------------------------------------------------------------------------------
# Spots
# ----------------------------------------------------------------------------------------

def _welded(mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Welded geometry and, per welded vertex, whether it lies on a texture seam."""
    v, inverse = unique_rows(mesh.vertices, return_inverse=True)
    inverse = inverse.reshape(-1)
    f = inverse[mesh.faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    seam = np.zeros(len(v), bool)
    if mesh.uv is not None and mesh.texture is not None:
        if mesh.uv_faces is not None:   # OBJ-style: a position with several UV indices is on a seam
            pairs = unique_rows(np.stack([f.ravel(), mesh.uv_faces.ravel()], 1))
            seam = np.bincount(pairs[:, 0], minlength=len(v)) > 1
        else:                           # split vertices: a position stored more than once
            seam = np.bincount(inverse, minlength=len(v)) > 1
    return v, f[keep], seam


def spot_candidates(vertices: np.ndarray, faces: np.ndarray, seam: np.ndarray, seed: int = 0,
                    per_kind: int = 24) -> dict[str, list[int]]:
    """Vertex indices of each kind of spot, best first (a few dozen per kind)."""
    v, f = vertices, faces
    diag = P.bounding_diagonal(v)
    n = vertex_normals(v, f)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(v), size=min(2500, len(v)), replace=False)
    tree = cKDTree(v)
    r = 0.05 * diag
    height = np.array([(v[i] - v[tree.query_ball_point(v[i], r)].mean(0)) @ n[i] / r for i in pick])
    order = np.argsort(-height)
    # convex: clearly curved outward but not the very tips (a part's base must fit in the body)
    band = order[int(0.03 * len(order)):int(0.25 * len(order))]
    out = {"convex": pick[rng.permutation(band)[:per_kind]].tolist(),
           "concave": pick[order[::-1][:per_kind]].tolist()}
    # thickness: first hit of a ray from just inside along -n
    from ..render.passes import ray_cast

    probe = pick[rng.permutation(len(pick))[:600]]
    hits, ok = ray_cast(v, f, v[probe] - 1e-4 * diag * n[probe], -n[probe])
    thick = np.where(ok, np.linalg.norm(hits - v[probe], axis=1), np.inf)
    thin = probe[np.argsort(thick)]
    out["thin"] = [int(i) for i in thin[:per_kind] if thick[np.flatnonzero(probe == i)[0]] < 0.08 * diag] \
        or [int(i) for i in thin[:per_kind]]
    on_seam = np.flatnonzero(seam)
    out["seam"] = rng.permutation(on_seam)[:per_kind].tolist() if len(on_seam) else \
        pick[rng.permutation(len(pick))[:per_kind]].tolist()
    tips = P.protrusion_tips(v, f, count=per_kind)
    from ..edit.backends.procedural import TIP_PROMINENCE

    out["protrusion"] = [int(tree.query(t.point)[1]) for t, prominence in tips if prominence >= TIP_PROMINENCE]
    return out


def _placeable(v, f, kind, point, normal, height) -> bool:
    try:
        P.place_primitive(kind, v, f, P.SurfacePoint(point, normal), height)
        return True
    except P.ProceduralError:
        return False


def _camera_at(v: np.ndarray, point: np.ndarray, normal: np.ndarray, diag: float, size: int) -> dict:
    """A camera a user would set for this edit: along the spot's normal, framing the part."""
    d = normal + 0.5 * (point - v.mean(0)) / max(np.linalg.norm(point - v.mean(0)), 1e-12)
    d /= np.linalg.norm(d)
    origin = point + 0.9 * diag * d
    up = (0.0, 1.0, 0.0) if abs(d[1]) < 0.95 else (0.0, 0.0, 1.0)
    return {"origin": origin.tolist(), "target": point.tolist(), "up": list(up), "fov": 40.0,
            "width": size, "height": size}


def mesh_cases(name: str, mesh_path: str, index: int, seed: int = 0, image_size: int = 384) -> list[Case]:
    """The six cases of one mesh (see :data:`SCHEDULE`), spots drawn with ``seed``."""
    mesh = load_object(mesh_path)
    v, f, seam = _welded(mesh)
    diag = P.bounding_diagonal(v)
    n = vertex_normals(v, f)
    cands = spot_candidates(v, f, seam, seed=seed + index)
    rng = np.random.default_rng(seed + 100 * index)
    chosen: list[np.ndarray] = []
    cases = []
    textured = mesh.texture is not None
    for k, (spot, operation, mismatch) in enumerate(SCHEDULE):
        if spot == "seam" and not textured and len(cands["protrusion"]) > 1:
            spot, operation = "protrusion", "delete"      # no seams to visit: a second deletion instead
        if operation == "delete" and len(cands["protrusion"]) <= sum(c.operation == "delete" for c in cases):
            spot, operation = "convex", "insert"
        kind = KINDS[(index + k) % len(KINDS)] if operation == "insert" else None
        size = SIZES[(index + k) % 2] if operation == "insert" else None
        pool = list(cands[spot])
        if spot == "protrusion":   # most prominent first, each tip once
            order = pool[sum(c.operation == "delete" for c in cases):]
        else:
            order = [pool[i] for i in rng.permutation(len(pool))]
        vertex = None
        # a spot of this kind that takes the part, else a smaller part, else any convex spot
        for tries, scale in ((order, 1.0), (order, 0.7), (cands["convex"], 0.7), (cands["convex"], 0.5)):
            for i in tries:
                far_enough = all(np.linalg.norm(v[i] - c) > 0.12 * diag for c in chosen)
                if far_enough and (operation == "delete" or _placeable(v, f, kind, v[i], n[i], scale * size * diag)):
                    vertex = i
                    break
            if vertex is not None:
                size = None if size is None else round(scale * size, 4)
                break
        if vertex is None:
            raise RuntimeError(f"no spot on {name} takes a {kind} of size {size}")
        chosen.append(v[vertex])
        with_camera = k % 2 == 0
        fusion = {"point": v[vertex].tolist()}
        if operation == "insert":
            fusion.update(kind=kind, size=size)
        if mismatch:
            fusion["mismatch"] = mismatch
        spec = {"mesh": mesh_path, "operation": operation, "fusion": fusion, "seed": seed + k,
                "prompt": f"{operation} {kind or 'the part'} (fidelity case {name}-{k})",
                "camera": _camera_at(v, v[vertex], n[vertex], diag, image_size) if with_camera
                else {"width": image_size, "height": image_size}}
        cases.append(Case(f"{name}-{k}", spec, name, spot, operation, kind, size, mismatch, with_camera,
                          {"textured": textured}))
    return cases + [fine_twin(cases[FINE_TWIN_OF])]


def fine_twin(case: Case, cells: int = FINE_CELLS) -> Case:
    """The same edit with M_e re-meshed at ``cells`` marching-cubes cells (the procedural lifter's
    ``resolution``): a reference smooth enough in the band to judge the band bars against."""
    spec = dict(case.spec, lifter={"name": "procedural", "options": {"resolution": cells}},
                prompt=case.spec["prompt"].replace(f"case {case.name})", f"case {case.name}-fine, M_e at {cells} cells)"))
    return Case(f"{case.name}-fine", spec, case.mesh, case.spot, case.operation, case.kind, case.size, case.mismatch,
                case.camera, {**case.tags, "reference_cells": cells, "twin_of": case.name})


def suite_cases(shared: str | os.PathLike | None, seed: int = 0, quick: bool = False,
                image_size: int = 384) -> list[Case]:
    """Every case of the suite (or the :data:`QUICK` three), in a stable order."""
    cases = []
    for index, (name, path) in enumerate(suite_meshes(shared)):
        if quick and not any(q.startswith(name + "-") for q in QUICK):
            continue
        cases += mesh_cases(name, path, index, seed, image_size)
    return [c for c in cases if c.name in QUICK] if quick else cases


def write_specs(cases: list[Case], folder: str | os.PathLike) -> list[Path]:
    """One edit-spec JSON per case (``<name>.json``) plus ``cases.json`` describing them all."""
    folder = Path(folder)
    paths = [write_json(folder / f"{c.name}.json", c.spec) for c in cases]
    write_json(folder / "cases.json", {c.name: {k: v for k, v in vars(c).items() if k != "spec"} for c in cases})
    return paths


def load_case_table(folder: str | os.PathLike) -> dict:
    """``cases.json`` of a specs folder (what each case exercises), or {} if absent."""
    path = Path(folder) / "cases.json"
    return json.loads(path.read_text()) if path.is_file() else {}
