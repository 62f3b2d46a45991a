"""``omni-server bench rendering``: the rendering kernel per tick, the scene thread's query, a naive
query, and the speed envelope of the live pipeline.

* kernel: ``rendering.force.render`` on the whole 80k-triangle rock (its tree) and on the default
  scene's box, the tip pressed in and circling, timed call by call inside a jitted loop;
* near objects: ``Broadphase.objects_near`` (FCL, gated) along the proxy's path as the scene
  thread sees it (500 Hz, sliding at 0.2 m/s over the rock);
* naive: ``trimesh.proximity.closest_point`` on the whole rock, the per-tick query a renderer
  without a tree would need, on the same points; and the ratio;
* envelope: for each scene, the live server rammed at 0.5-3 m/s (``bench/ram.py``): the highest
  hand speed at which no proxy strands and 99.5 % of deep ticks push back;
  the share pushed back at each speed, and the servo's compute p99 during the rams.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from numba import njit

from ..rendering import force as rf
from ..scene import load_scene
from ..servo.clock import monotonic_ns
from . import ram

ROOT = Path(__file__).resolve().parents[2]
ENVELOPE_SPEEDS = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


@njit(cache=True, nogil=True)
def _time_kernel(path, world, near, max_slide, state, out, durations):
    ts = np.zeros(2, dtype=np.int64)
    vel = np.zeros(3)
    for i in range(path.shape[0]):
        t0 = monotonic_ns(ts)
        rf.render(path[i], vel, world, near, near.shape[0], max_slide, state, out)
        durations[i] = monotonic_ns(ts) - t0


def _stats_ns(samples) -> dict:
    a = np.asarray(samples, dtype=float)
    return {"p50_us": float(np.percentile(a, 50)) / 1e3, "p99_us": float(np.percentile(a, 99)) / 1e3, "n": int(a.size)}


def kernel_cost(scene, obj: int, ticks: int = 20000) -> dict:
    """Render the tip circling 2 mm under the top of object ``obj``, on the whole scene's tree."""
    mesh = scene.objects[obj].mesh
    top = mesh.bounds.mean(axis=0)
    top[1] = mesh.bounds[1][1] + 0.01
    surface, _, tri = trimesh.proximity.closest_point(mesh, top[None])
    point, normal = surface[0], mesh.face_normals[tri[0]]
    u = np.cross(normal, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    phase = np.linspace(0, 20 * np.pi, ticks)
    path = point - 0.002 * normal + 0.005 * (np.cos(phase)[:, None] * u + np.sin(phase)[:, None] * v)
    state = rf.new_state(point + 0.001 * normal)
    out, durations = np.empty(rf.N_OUT), np.empty(ticks, dtype=np.int64)
    near = np.arange(len(scene.objects), dtype=np.int64)
    args = (rf.World(scene.mesh, scene.materials, scene.effects_array, 0), near, 0.003, state, out)
    _time_kernel(path[:10], *args, durations[:10])
    _time_kernel(path, *args, durations)
    return {"scene": scene.name, "triangles": int(len(scene.tris)), **_stats_ns(durations)}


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


def query_cost(scene, margin: float, calls: int = 2000, naive_calls: int = 100) -> dict:
    """The scene thread's query per refresh against the naive per-tick nearest-point query."""
    mesh = scene.objects[-1].mesh
    path = surface_path(mesh, calls)
    near = []
    for p in path:
        t0 = time.perf_counter_ns()
        scene.broadphase.objects_near(p, margin)
        near.append(time.perf_counter_ns() - t0)
    naive = []
    for p in path[:naive_calls]:
        t0 = time.perf_counter_ns()
        trimesh.proximity.closest_point(mesh, p[None])
        naive.append(time.perf_counter_ns() - t0)
    return {"triangles": int(len(mesh.faces)), "objects_near": _stats_ns(near), "naive_closest_point": _stats_ns(naive)}


def envelope(config, name: str, scene, entry: ram.Entry) -> dict:
    """The rams on one scene at every envelope speed, on the live server."""
    rams = ram.run_rams(config, scene, entry, ENVELOPE_SPEEDS)
    results = [ram.assess(r, entry, ram.clearance(scene, r["x"])) for r in rams]
    held = [v for v, r in zip(ENVELOPE_SPEEDS, results) if ram.holds(r)]
    compute = np.concatenate([r["compute_ns"] for r in rams])
    return {
        "scene": name,
        "highest_speed_held_m_s": max(held, default=0.0),
        "held_at_every_speed_up_to_it": held == list(ENVELOPE_SPEEDS[: len(held)]),
        "deep_pushed_share": {f"{v:g}": r["deep_pushed_share"] for v, r in zip(ENVELOPE_SPEEDS, results)},
        "peak_tip_speed_m_s": {f"{v:g}": round(r["peak_tip_speed_m_s"], 3) for v, r in zip(ENVELOPE_SPEEDS, results)},
        "stranded_ticks": sum(r["stranded_ticks"] for r in results),
        "all_objects_ticks": sum(r["all_objects_ticks"] for r in results),
        "compute_p99_us": float(np.percentile(compute, 99)) / 1e3,
    }


def scenes(config, folder: Path):
    """(name, scene, entry) for every shipped scene and the generated sheet, plate and groove."""
    for name in ("default", "thin_plate", "dense_mesh", "cylinder", "labyrinth"):
        scene = load_scene(ROOT / "scenes" / f"{name}.toml", config.device)
        yield name, scene, ram.entry_from_above(scene, config.device.arm)
    yield ("sheet (open, 3,200 triangles, 25 deg)", *ram.sheet_scene(folder))
    yield ("plate (closed, 0.4 mm, 30 deg)", *ram.plate_scene(folder))
    yield ("V-groove (90 deg)", *ram.groove_scene(folder))


def run(config, args) -> dict:
    rock = load_scene(ROOT / "scenes" / "dense_mesh.toml", config.device)
    default = load_scene(ROOT / "scenes" / "default.toml", config.device)
    query = query_cost(rock, config.scene.local_radius)
    with tempfile.TemporaryDirectory() as tmp:
        speed = [envelope(config, name, scene, entry) for name, scene, entry in scenes(config, Path(tmp))]
    return {
        "kernel_per_tick": [kernel_cost(rock, 0), kernel_cost(default, 1)],
        "scene_query": {**query, "naive_over_objects_near_p50": query["naive_closest_point"]["p50_us"] / query["objects_near"]["p50_us"]},
        "speed_envelope": {"max_velocity_m_s": config.servo.max_velocity, "hand_speeds_m_s": list(ENVELOPE_SPEEDS), "scenes": speed},
        "targets": {"kernel_p99_us_on_the_rock_max": 50, "live_compute_p99_us_on_the_rock_max": 50,
                    "envelope_min_m_s": config.servo.max_velocity},  # fmt: skip
    }
