"""``omni-server bench rendering``: the rendering kernel per tick, the local query, and a naive query.

* kernel: ``rendering.force.render`` on 8, 64 and 256 local triangles of the 80k-triangle rock,
  the tip pressed in and circling, timed call by call inside a jitted loop;
* local query: ``LocalQuery.fill`` on the 12-, 5k- and 80k-triangle meshes, along the proxy's
  path as the scene thread sees it (500 Hz, sliding at 0.2 m/s over each surface);
* naive: ``trimesh.proximity.closest_point`` on the whole mesh, the per-tick query a renderer
  without local geometry would need, on the same points; and the ratio.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from numba import njit

from ..rendering import force as rf
from ..scene import load_scene, load_scene_text
from ..scene.query import LocalGeometry, LocalQuery
from ..servo.clock import monotonic_ns

ROOT = Path(__file__).resolve().parents[2]


@njit(cache=True, nogil=True)
def _time_kernel(path, tris, normals, tri_obj, two_sided, count, cover, materials, effects, state, out, durations):
    ts = np.zeros(2, dtype=np.int64)
    vel = np.zeros(3)
    for i in range(path.shape[0]):
        t0 = monotonic_ns(ts)
        rf.render(path[i], vel, tris, normals, tri_obj, two_sided, count, cover, materials, effects, 0, state, out)
        durations[i] = monotonic_ns(ts) - t0


def _stats_ns(samples) -> dict:
    a = np.asarray(samples, dtype=float)
    return {"p50_us": float(np.percentile(a, 50)) / 1e3, "p99_us": float(np.percentile(a, 99)) / 1e3, "n": int(a.size)}


def kernel_cost(scene, n_tris: int, ticks: int = 20000) -> dict:
    """Render on the n nearest triangles to a point on the rock's top, the tip circling just under it."""
    top = np.array([0.0, scene.bounds[1][1], -0.02])
    mesh = scene.objects[0].mesh
    surface, _, tri = trimesh.proximity.closest_point(mesh, (top + [0, 0.01, 0])[None])
    point, normal = surface[0], mesh.face_normals[tri[0]]
    d = np.linalg.norm(trimesh.triangles.closest_point(scene.tris, np.tile(point, (len(scene.tris), 1))) - point, axis=1)
    order = np.argsort(d)
    local = LocalGeometry(n_tris)
    idx = order[:n_tris]
    local.tris[:], local.normals[:], local.tri_obj[:], local.two_sided[:] = scene.tris[idx], scene.normals[idx], scene.tri_obj[idx], scene.two_sided[idx]
    r = float(d[order[n_tris]])  # every triangle nearer than the first one left out is in
    local.cover[:] = [*point, r]
    u = np.cross(normal, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    phase = np.linspace(0, 20 * np.pi, ticks)
    path = point - 0.2 * r * normal + 0.3 * r * (np.cos(phase)[:, None] * u + np.sin(phase)[:, None] * v)
    state = rf.new_state(point + 0.1 * r * normal)
    out, durations = np.empty(rf.N_OUT), np.empty(ticks, dtype=np.int64)
    args = (local.tris, local.normals, local.tri_obj, local.two_sided, n_tris, local.cover, scene.materials, scene.effects_array, state, out)
    _time_kernel(path[:10], *args, durations[:10])
    _time_kernel(path, *args, durations)
    return {"triangles": n_tris, **_stats_ns(durations)}


def surface_path(mesh: trimesh.Trimesh, n: int, speed: float = 0.2, rate: float = 500.0) -> np.ndarray:
    """n proxy positions 1 mm above the mesh, as the scene thread sees them at ``rate`` Hz while the
    stylus slides over the upper half at ``speed`` m/s: a circle around the top, projected."""
    lo, hi = mesh.bounds
    c = 0.5 * (lo + hi)
    r = 0.3 * (hi[0] - lo[0])
    a = np.arange(n) * speed / rate / r
    around = np.stack([c[0] + r * np.cos(a), np.full(n, hi[1] + 0.01), c[2] + r * np.sin(a)], axis=1)
    surface, _, tri = trimesh.proximity.closest_point(mesh, around)
    return surface + 0.001 * mesh.face_normals[tri]


def query_cost(scene, capacity: int, margin: float, calls: int = 2000, naive_calls: int = 100) -> dict:
    mesh = scene.objects[-1].mesh
    path = surface_path(mesh, calls)
    q, local = LocalQuery(scene, capacity), LocalGeometry(capacity)
    fill, counts = [], []
    for i in range(len(path)):
        t0 = time.perf_counter_ns()
        q.fill(path[i], margin, local)
        fill.append(time.perf_counter_ns() - t0)
        counts.append(local.count)
    naive = []
    for p in path[:naive_calls]:
        t0 = time.perf_counter_ns()
        trimesh.proximity.closest_point(mesh, p[None])
        naive.append(time.perf_counter_ns() - t0)
    f, nv = _stats_ns(fill), _stats_ns(naive)
    return {
        "triangles": int(len(mesh.faces)),
        "local_query": f,
        "naive_closest_point": nv,
        "naive_over_local_p50": nv["p50_us"] / f["p50_us"],
        "mean_local_triangles": float(np.mean(counts)),
    }


def _mesh_scene(mesh: trimesh.Trimesh, name: str):
    with tempfile.TemporaryDirectory() as tmp:
        mesh.export(Path(tmp) / f"{name}.stl")
        text = f'[[object]]\nname = "{name}"\ntype = "mesh"\nmesh = "{name}.stl"\n'
        return load_scene_text(text, f"<bench {name}>", Path(tmp))


def run(config, args) -> dict:
    rock = load_scene(ROOT / "scenes" / "dense_mesh.toml", config.device)
    centre = rock.bounds.mean(axis=0)
    box = trimesh.creation.box(extents=[0.04, 0.04, 0.04], transform=trimesh.transformations.translation_matrix(centre))
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.025)  # 5,120 triangles
    sphere.apply_translation(centre)
    return {
        "kernel_per_tick": [kernel_cost(rock, n) for n in (8, 64, 256)],
        "local_query": {
            "capacity": config.scene.local_capacity,
            "margin_m": config.scene.local_radius,
            "meshes": [query_cost(s, config.scene.local_capacity, config.scene.local_radius)
                       for s in (_mesh_scene(box, "box"), _mesh_scene(sphere, "sphere"), rock)],
        },
        "targets": {"kernel_p99_us_at_64_max": 10, "query_p99_us_at_80k_max": 100, "naive_over_local_min": 100},
    }
