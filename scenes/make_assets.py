"""Write the meshes the example scenes use (run once; the outputs are committed).

    python scenes/make_assets.py
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from cm_mitsuba.mesh import objects
from cm_mitsuba.edit import shapes as procedural
from cm_mitsuba.io.files import write_image

HERE = Path(__file__).resolve().parent / "assets"


def write_textured_obj(mesh: objects.TexturedMesh, name: str) -> None:
    """OBJ + MTL + PNG, OBJ-style UV indexing, so the geometry stays welded."""
    write_image(HERE / f"{name}.png", mesh.texture)
    (HERE / f"{name}.mtl").write_text(f"newmtl {name}\nKd 1 1 1\nmap_Kd {name}.png\n")
    lines = [f"mtllib {name}.mtl", f"usemtl {name}"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.9g} {v:.9g}" for u, v in mesh.uv]
    lines += [f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}"
              for (a, b, c), (ta, tb, tc) in zip(mesh.faces, mesh.uv_faces)]
    (HERE / f"{name}.obj").write_text("\n".join(lines) + "\n")


def main() -> None:
    HERE.mkdir(exist_ok=True)
    write_textured_obj(objects.textured_rounded_cube(resolution=20, texture_size=128), "cube")
    # a ball with a bump, vertex-coloured: the body the delete and drag scenes edit
    ball = objects.sphere(subdivisions=4)
    bump = procedural.deletion(ball.vertices, ball.faces, "sphere", direction=(0.3, 1.0, 0.4), resolution=56)
    v, f = bump.original
    colors = 0.55 + 0.25 * np.stack([np.sin(3 * v[:, 0]), np.cos(2 * v[:, 1]), np.sin(2 * v[:, 2] + 1)], 1) * 0.5
    write_colored_ply(HERE / "bumpy_ball.ply", v, f, np.clip(colors, 0, 1))


def write_colored_ply(path: Path, v: np.ndarray, f: np.ndarray, colors: np.ndarray) -> None:
    """Binary PLY with float r, g, b per vertex (Mitsuba reads them as ``vertex_color`` in [0, 1])."""
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property float r\nproperty float g\nproperty float b\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    verts = np.concatenate([v, colors], axis=1).astype("<f4")
    faces = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", 3)])
    faces["n"], faces["i"] = 3, f
    path.write_bytes(header.encode() + verts.tobytes() + faces.tobytes())


if __name__ == "__main__":
    main()
