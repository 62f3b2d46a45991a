"""World-frame triangle meshes of checked scene objects (m, the device frame: Y up, Z toward the user)."""

from __future__ import annotations

import io
import json
import os
import struct
import warnings
from pathlib import Path

import numpy as np
import trimesh

from ..config import clipped, read_regular, shown
from ..errors import OmniWarning, SceneError, describe
from .schema import MAX_REACH, MIN_SCALE, Fail, ObjectSpec

#: Mesh file formats trimesh reads as triangle meshes here.
MESH_FORMATS = ("stl", "obj", "ply", "glb", "off")

#: Faces smaller than this (m^2, after scaling) are degenerate and dropped.
MIN_FACE_AREA = 1e-18

#: Side of the square that stands for a plane (m): larger than any Omni workspace.
PLANE_SIDE = 1.0


def edge_cross(tris: np.ndarray) -> np.ndarray:
    """(T, 3, 3) triangles -> (T, 3) (v1 - v0) x (v2 - v0): the normal scaled by twice the area."""
    return np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])


def _plane() -> trimesh.Trimesh:
    h = 0.5 * PLANE_SIDE
    vertices = [[-h, 0.0, -h], [h, 0.0, -h], [h, 0.0, h], [-h, 0.0, h]]
    return trimesh.Trimesh(vertices, [[0, 2, 1], [0, 3, 2]], process=False)  # counter-clockwise seen from +y


def _cylinder(radius: float, height: float) -> trimesh.Trimesh:
    # trimesh's axis is z; the scene's is local y.
    z_to_y = trimesh.transformations.rotation_matrix(-0.5 * np.pi, [1.0, 0.0, 0.0])
    return trimesh.creation.cylinder(radius=radius, height=height, sections=48, transform=z_to_y)


PRIMITIVES = {
    "box": lambda s: trimesh.creation.box(extents=s["size"]),
    "sphere": lambda s: trimesh.creation.icosphere(subdivisions=3, radius=s["radius"]),
    "cylinder": lambda s: _cylinder(s["radius"], s["height"]),
    "plane": lambda s: _plane(),
}


def mesh_path(base_dir: Path, name: str, fail: Fail, confined: bool) -> Path:
    """The file of a scene's ``mesh = name``. ``confined``: it must be inside ``base_dir`` once
    every link is followed (a remote scene reads nothing else of the server's file system)."""
    path = base_dir / name
    # realpath, not Path.resolve: that raises on a symlink loop, with the server's path in its message.
    if confined and (Path(name).is_absolute() or not Path(os.path.realpath(path)).is_relative_to(base_dir.resolve())):
        raise fail("mesh", f"{shown(name)} is outside the scene folder: a remote scene may name only meshes inside it")
    return path


class LinkedFile(Exception):
    """A mesh file names another file to be read with it; the message is that file's name."""


class _NoLinks(trimesh.resolvers.Resolver):
    """trimesh's resolver for a mesh read from its bytes: it serves no other file (a glTF buffer,
    an image, an OBJ's materials), so what is read is the one file whose size was checked."""

    def __init__(self):
        pass

    def get(self, name):
        raise LinkedFile(name)

    write = namespaced = get

    def keys(self):
        return []


#: Bytes per element of a glTF accessor: its component's size, times the components of its type.
_GLTF_COMPONENT_BYTES = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_GLTF_TYPE_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def _glb_arrays_bytes(data: bytes) -> int:
    """What a GLB's accessors come to as arrays (bytes). trimesh makes each as large as it says,
    even where no byte of the file backs it (zeros), so a 1 kB file could ask for gigabytes."""
    (json_length,) = struct.unpack_from("<I", data, 12)
    header = json.loads(data[20 : 20 + json_length])
    return sum(abs(int(a["count"])) * _GLTF_COMPONENT_BYTES[a["componentType"]] * _GLTF_TYPE_COMPONENTS[a["type"]]
               for a in header.get("accessors", ()))  # fmt: skip


def _placed_triangles(scene: trimesh.Scene) -> int:
    """A loaded file's triangles once each instance is placed: a GLB's nodes may place one mesh
    many times, which concatenating them would build."""
    return sum(len(getattr(scene.geometry.get(g), "faces", ())) * len(nodes) for g, nodes in scene.graph.geometry_nodes.items())


def read_mesh(path: Path, fail: Fail, shown_as: str, max_bytes: int = 1 << 62, max_triangles: int = 1 << 62) -> trimesh.Trimesh:
    """A mesh file as one triangle mesh in its own units, coincident vertices merged. ``shown_as``:
    how errors name the file (as the scene gave it, never as resolved here). ``max_bytes``: the
    largest file read, and what its arrays may come to; ``max_triangles``: the most it may hold,
    checked before they are built. Materials are not read; a mesh that needs another file is refused."""
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in MESH_FORMATS:
        raise fail("mesh", f"unknown mesh format {shown(path.suffix or path.name)} (expected one of: {', '.join(MESH_FORMATS)})")
    bound = "a mesh may be (scene.max_mesh_mb)"
    data = read_regular(path, lambda why: fail("mesh", f"mesh file {shown_as} {why}"), max_bytes, bound)
    try:
        if fmt == "glb" and (size := _glb_arrays_bytes(data)) > max_bytes:
            raise fail("mesh", f"{shown_as} declares arrays of {size / 1e6:.1f} MB, more than the {max_bytes / 1e6:g} MB {bound}")
        scene = trimesh.load_scene(io.BytesIO(data), file_type=fmt, resolver=_NoLinks(), skip_materials=True, process=False)
        if (count := _placed_triangles(scene)) > max_triangles:
            raise fail("mesh", f"{shown_as} holds {count} triangles, more than the {max_triangles} left of scene.max_triangles")
        mesh = scene.to_mesh()  # a scene's geometry (GLB) in one mesh
    except SceneError:
        raise
    except LinkedFile as e:
        raise fail("mesh", f"{shown_as} names another file, {shown(str(e))}: a mesh must be one self-contained file") from None
    except ImportError:  # trimesh reaches for an optional text-encoding guesser on binary junk
        raise fail("mesh", f"cannot read {shown_as} as a {fmt} mesh: it is not a valid {fmt} file") from None
    except Exception as e:  # trimesh's readers raise anything from ValueError to struct.error
        raise fail("mesh", f"cannot read {shown_as} as a {fmt} mesh: {clipped(describe(e))}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise fail("mesh", f"{shown_as} holds no triangles (empty, or not a {fmt} mesh)")
    if not np.isfinite(mesh.vertices).all():
        raise fail("mesh", f"{shown_as} has NaN or infinite vertex coordinates")
    if (far := float(np.abs(mesh.vertices).max())) > MAX_REACH / MIN_SCALE:  # before merging, which overflows on them
        raise fail("mesh", f"{shown_as} has a vertex {far:.3g} from its origin: no scale brings it within {MAX_REACH:g} m")
    # STL repeats every vertex per face; merging lets is_watertight see the shared edges.
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    return mesh


def world_mesh(spec: ObjectSpec, base_dir: Path, fail: Fail, confined: bool = False, max_bytes: int = 1 << 62,
               max_triangles: int = 1 << 62) -> tuple[trimesh.Trimesh, bool]:  # fmt: skip
    """(mesh in the world frame, closed) of one object: scaled, then rotated, then translated.
    ``confined``: see ``mesh_path``; ``max_bytes`` and ``max_triangles``: see ``read_mesh``.

    Degenerate faces are dropped with a warning. A closed mesh (primitive, plane, watertight file)
    is wound counter-clockwise seen from outside.
    """
    if spec.kind == "mesh":
        name = shown(spec.shape["mesh"])
        local = read_mesh(mesh_path(base_dir, spec.shape["mesh"], fail, confined), fail, name, max_bytes, max_triangles)
        what = f"mesh {name}"
    else:
        local = PRIMITIVES[spec.kind](spec.shape)
        what = spec.kind
    with np.errstate(over="ignore", invalid="ignore"):  # a mesh file's 1e300 is caught below, in one line
        vertices = (local.vertices * spec.scale) @ spec.rotation.T + spec.position
    reach = float(np.abs(vertices).max(initial=0.0))
    if not reach <= MAX_REACH:  # NaN included
        field = "mesh" if spec.kind == "mesh" else "scale"
        raise fail(field, f"the {what} reaches {reach:.3g} m from the origin, past {MAX_REACH:g} m: a units mistake?")
    faces = np.asarray(local.faces)
    keep = 0.5 * np.linalg.norm(edge_cross(vertices[faces]), axis=1) >= MIN_FACE_AREA
    if not keep.any():
        raise fail("mesh" if spec.kind == "mesh" else "scale", f"every face of the {what} is degenerate")
    if not keep.all():
        dropped = f"dropped {np.count_nonzero(~keep)} degenerate face(s) (area < {MIN_FACE_AREA:g} m^2) of the {what}"
        warnings.warn(str(fail(None, dropped)), OmniWarning)
    mesh = trimesh.Trimesh(vertices, faces[keep], process=False)
    mesh.remove_unreferenced_vertices()
    watertight = mesh.is_watertight
    if watertight:
        trimesh.repair.fix_normals(mesh, multibody=True)
    return mesh, spec.kind != "mesh" or watertight
