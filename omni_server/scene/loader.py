"""Scene files (TOML) -> ``Scene``: checked objects, the kernels' arrays and one FCL model per object.

The format is documented in ``scenes/default.toml`` and ``schema.py``. Every problem raises a
``SceneError`` naming the file, the object and the dotted field.
"""

from __future__ import annotations

import dataclasses
import pickle
import subprocess
import sys
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import trimesh

from ..config import DeviceConfig, clipped, read_text, toml_table
from ..errors import SceneError
from ..rendering import layout
from ..rendering.bvh import Mesh
from ..rendering.bvh import build as build_mesh
from . import schema
from .broadphase import Broadphase
from .geometry import edge_cross, world_mesh
from .schema import Effect, Material

TOP_LEVEL = ("scene", "object", "effect")


@dataclass(frozen=True)
class SceneLimits:
    """What a scene may cost: objects, triangles in all, and the size of one mesh file."""

    max_objects: int = 1 << 30
    max_triangles: int = 1 << 62
    max_mesh_bytes: int = 1 << 62


@dataclass(frozen=True, eq=False)
class SceneObject:
    """One object: its world-frame mesh (m) and material; ``closed`` if it bounds a solid."""

    name: str
    kind: str
    mesh: trimesh.Trimesh
    material: Material
    closed: bool


@dataclass(frozen=True, eq=False)
class Scene:
    """A loaded scene. The arrays follow ``rendering.layout`` and are read-only.

    Object i owns ``tris[tri_offset[i]:tri_offset[i + 1]]``, in the same order as the triangles of
    ``broadphase.objects[i]`` (for meshes up to ``MESH_LIMIT`` triangles; larger ones are a box in FCL),
    so FCL's triangle index b for object i is row ``tri_offset[i] + b``.
    ``mesh`` holds the same triangles in its tree's order, for the loop.
    """

    source: str
    name: str
    description: str
    text: str
    objects: list[SceneObject]
    effects: list[Effect]
    waypoints: np.ndarray | None  # (K, 3) m, a path for scripted operators
    tris: np.ndarray  # (T, 3, 3) float64 m
    normals: np.ndarray  # (T, 3) float64 unit
    tri_obj: np.ndarray  # (T,) int32
    two_sided: np.ndarray  # (T,) bool
    tri_offset: np.ndarray  # (n_obj + 1,) int64
    materials: np.ndarray  # (n_obj, N_MATERIAL) float64
    effects_array: np.ndarray  # (E, N_EFFECT) float64
    bounds: np.ndarray  # (2, 3) m, min and max corner of the non-plane objects
    broadphase: Broadphase  # an FCL BVH per object: which objects are near the proxy
    mesh: Mesh  # every triangle in a tree, for the loop's exact queries (rendering/bvh.py)

    def summary(self) -> dict:
        """JSON-serialisable description: names, kinds and triangle counts."""
        return {
            "name": self.name,
            "source": self.source,
            "description": self.description,
            "objects": [
                {"name": o.name, "kind": o.kind, "triangles": int(len(o.mesh.faces)), "closed": o.closed}
                for o in self.objects
            ],
            "triangles": int(len(self.tris)),
            "effects": len(self.effects),
        }


def load_scene(path: str | Path, device: DeviceConfig | None = None, limits: SceneLimits = SceneLimits()) -> Scene:
    """Read a scene file; mesh paths are relative to its folder."""
    path = Path(path)
    text = read_text(path, lambda why: SceneError(str(path), None, None, f"scene file {why}"))
    return load_scene_text(text, str(path), path.parent, device, limits=limits)


#: The loader process's niceness: it yields the helper CPU to the edge's publisher and its
#: subscribers while it works (at 0 it raised the state's p50 latency to 1.3 ms for the 2 s of a
#: swap), and still gets a quarter of a CPU from a busy process of niceness 0.
LOADER_NICENESS = 5
#: How often a load in progress asks whether it is still wanted (s), and how long it may take.
POLL_S = 0.1
LOAD_LIMIT_S = 600.0
APART = "import os; os.nice({niceness}); from omni_server.scene.apart import main; main()"


def load_scene_apart(text: str, source: str, base_dir: Path, device: DeviceConfig, going=lambda: None, **options) -> Scene:
    """``load_scene_text`` in a process of its own (``scene/apart.py``), for a server that must not
    stall while it loads: reading and checking meshes and building the tree hold the GIL for long
    stretches, which starved the scene thread. The child's memory goes with it, so a refused scene
    costs the server nothing. FCL's objects cannot cross processes; they are built here (quickly:
    large meshes are boxes). What can be checked without a mesh is checked here first.

    ``going()`` is asked every ``POLL_S`` while the child works; when it raises (the server stops,
    the client gave up), the child is killed and its exception raised: a load nobody waits for
    must not hold a CPU for minutes."""
    read_scene_text(text, source, device, allow_unsafe=options.get("allow_unsafe", True), limits=options.get("limits", SceneLimits()))
    args = pickle.dumps((text, source, base_dir, device, options), protocol=pickle.HIGHEST_PROTOCOL)
    child = subprocess.Popen([sys.executable, "-c", APART.format(niceness=LOADER_NICENESS)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    started, given = time.monotonic(), args
    try:
        while True:
            try:
                out, err = child.communicate(given, timeout=POLL_S)
                break
            except subprocess.TimeoutExpired:
                given = None  # once only: communicate keeps writing what it was given
                going()
                if time.monotonic() - started > LOAD_LIMIT_S:
                    raise SceneError(source, None, None, f"the scene loader took more than {LOAD_LIMIT_S:g} s") from None
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
    if child.returncode != 0 or not out:
        last = (err.decode(errors="replace").strip().splitlines() or ["no output"])[-1]
        raise SceneError(source, None, None, f"the scene loader failed: {clipped(last)}")
    kind, value = pickle.loads(out)
    if kind == "error":
        raise value
    return dataclasses.replace(value, broadphase=Broadphase(value.tris, value.tri_offset))


def read_scene_text(text: str, source: str, device: DeviceConfig, *, allow_unsafe: bool = True,
                    limits: SceneLimits = SceneLimits()) -> tuple:  # fmt: skip
    """Everything of a scene that is checked without reading a mesh: (head, object specs, effects,
    effect rows). Cheap, so a server checks a remote scene with it before anything costly."""
    fail = schema.failer(source)
    doc = toml_table(text, partial(fail, None))
    for key in doc:
        if key not in TOP_LEVEL:
            raise fail(clipped(key), f"unknown key (expected one of: {', '.join(TOP_LEVEL)})")
    head = schema.read(doc.get("scene", {}), schema.SCENE, fail, {}, "scene.")
    if head["allow_unsafe_stiffness"] and not allow_unsafe:
        raise fail("scene.allow_unsafe_stiffness", "may not be set here: this server does not let a remote scene lift the "
                   "device's limits ([control] allow_unsafe_scenes)")  # fmt: skip
    bounds = {} if head["allow_unsafe_stiffness"] else {"max_stiffness": device.max_stiffness, "max_damping": device.max_damping}
    tables = {key: doc.get(key, []) for key in ("object", "effect")}
    for key, items in tables.items():
        if not isinstance(items, list):
            raise fail(key, f"must be an array of tables ([[{key}]])")
    if not tables["object"]:
        raise fail("object", "no objects: a scene needs at least one [[object]]")
    if len(tables["object"]) > limits.max_objects:
        raise fail("object", f"{len(tables['object'])} objects: at most {limits.max_objects} fit this server")
    specs = [schema.read_object(t, i, source, bounds) for i, t in enumerate(tables["object"], 1)]
    effects = [schema.read_effect(t, i, source, bounds) for i, t in enumerate(tables["effect"], 1)]

    index = {}
    for i, s in enumerate(specs):
        if s.name in index:
            raise SceneError(source, s.name, "name", f"duplicate object name (also object #{index[s.name] + 1})")
        index[s.name] = i
    rows = []
    for i, e in enumerate(effects, 1):
        if e.object is not None and e.object not in index:
            raise SceneError(source, i, "object", f"unknown object {e.object!r} (objects: {clipped(', '.join(index))})", item="effect")
        rows.append(e.row(index.get(e.object, -1)))

    return head, specs, effects, rows


def load_scene_text(text: str, source: str, base_dir: Path, device: DeviceConfig | None = None, *,
                    allow_unsafe: bool = True, confined: bool = False, limits: SceneLimits = SceneLimits(),
                    fcl: bool = True) -> Scene:  # fmt: skip
    """Build a scene from TOML ``text``; ``source`` names it in errors, ``base_dir`` anchors mesh
    paths. For a remote scene: ``allow_unsafe``, whether it may set ``allow_unsafe_stiffness``;
    ``confined``, its meshes must lie inside ``base_dir``. ``limits`` are checked before the work
    they would cost: objects before any mesh is read, a file's size before it is read, triangles
    before the trees are built. ``fcl=False`` leaves ``broadphase`` None (see load_scene_apart)."""
    device = device or DeviceConfig()
    head, specs, effects, rows = read_scene_text(text, source, device, allow_unsafe=allow_unsafe, limits=limits)
    objects, triangles = [], 0
    for s in specs:
        mesh, closed = world_mesh(s, base_dir, schema.failer(source, s.name), confined, limits.max_mesh_bytes,
                                  limits.max_triangles - triangles)  # fmt: skip
        objects.append(SceneObject(s.name, s.kind, mesh, s.material, closed))
        triangles += len(mesh.faces)
        if triangles > limits.max_triangles:
            raise SceneError(source, s.name, None, f"{triangles} triangles so far: at most {limits.max_triangles} fit this server (scene.max_triangles)")
    arrays = _arrays(objects, rows)
    return Scene(
        source=source,
        name=head["name"] or Path(source).stem,
        description=head["description"],
        text=text,
        objects=objects,
        effects=effects,
        waypoints=None if head["waypoints"] is None else _frozen(head["waypoints"]),
        broadphase=Broadphase(arrays["tris"], arrays["tri_offset"]) if fcl else None,
        mesh=build_mesh(arrays["tris"], arrays["normals"], arrays["tri_obj"], arrays["two_sided"], arrays["tri_offset"]),
        **arrays,
    )


def _frozen(a: np.ndarray, dtype=np.float64) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=dtype)
    a.setflags(write=False)
    return a


def _arrays(objects: list[SceneObject], effect_rows: list[np.ndarray]) -> dict[str, np.ndarray]:
    """The ``rendering.layout`` arrays of the objects, in object order and each mesh's face order."""
    tris = np.concatenate([o.mesh.vertices[o.mesh.faces] for o in objects])
    n = edge_cross(tris)
    counts = [len(o.mesh.faces) for o in objects]
    solids = [o.mesh.vertices for o in objects if o.kind != "plane"] or [tris.reshape(-1, 3)]
    lo, hi = np.vstack(solids).min(axis=0), np.vstack(solids).max(axis=0)
    return {
        "tris": _frozen(tris),
        "normals": _frozen(n / np.linalg.norm(n, axis=1, keepdims=True)),
        "tri_obj": _frozen(np.repeat(np.arange(len(objects)), counts), np.int32),
        "two_sided": _frozen(np.repeat([not o.closed for o in objects], counts), np.bool_),
        "tri_offset": _frozen(np.concatenate([[0], np.cumsum(counts)]), np.int64),
        "materials": _frozen([o.material.row() for o in objects]),
        "effects_array": _frozen(np.reshape(effect_rows, (len(effect_rows), layout.N_EFFECT))),
        "bounds": _frozen([lo, hi]),
    }
