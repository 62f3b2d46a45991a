"""Write dense_rock.stl: a bumpy closed rock of 81,920 triangles, radius about 25 mm, in millimetres.

Deterministic: an icosphere (6 subdivisions) whose vertices move radially by a fixed sum of smooth
waves of the direction, so the surface stays star-shaped (closed, no self-intersection).
Run: python scenes/meshes/generate.py
"""

from pathlib import Path

import numpy as np
import trimesh

RADIUS_MM = 25.0
#: (amplitude as a fraction of the radius, wave vector, phase): a few low and high frequencies.
WAVES = [
    (0.10, (1.5, 0.5, 1.0), 0.3),
    (0.06, (-1.0, 3.0, 0.5), 1.1),
    (0.04, (4.0, -2.0, 3.0), 2.0),
    (0.02, (-6.0, 5.0, -7.0), 0.7),
]


def rock() -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=6)
    u = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
    r = 1.0 + sum(a * np.sin(u @ np.array(k) + phase) for a, k, phase in WAVES)
    return trimesh.Trimesh(u * (RADIUS_MM * r)[:, None], mesh.faces, process=False)


if __name__ == "__main__":
    mesh, out = rock(), Path(__file__).with_name("dense_rock.stl")
    out.write_bytes(trimesh.exchange.stl.export_stl(mesh))
    print(f"wrote {out} ({len(mesh.faces)} triangles)")
