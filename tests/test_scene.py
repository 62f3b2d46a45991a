"""Scene loading: the shipped scenes, the kernels' array layout, FCL ordering and every malformed input."""

import json
import math
import warnings

import fcl
import numpy as np
import pytest
import trimesh

from omni_server.config import DeviceConfig
from omni_server.errors import SceneError
from omni_server.kinematics import inverse
from omni_server.rendering import layout
from omni_server.scene import load_scene, load_scene_text

from .conftest import ROOT, run_cli

SHIPPED = sorted((ROOT / "scenes").glob("*.toml"))
CONVEX = ("box", "sphere", "cylinder")
BOX = '[[object]]\nname = "box"\ntype = "box"\nsize = [0.02, 0.02, 0.02]\n'
TETRA_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


@pytest.fixture(scope="module")
def shipped():
    return {p.stem: load_scene(p) for p in SHIPPED}


def write(tmp_path, text: str, files: dict | None = None):
    """Write ``text`` as tmp_path/scene.toml and ``files`` (name -> str or bytes) beside it."""
    for name, content in (files or {}).items():
        p = tmp_path / name
        p.write_bytes(content) if isinstance(content, bytes) else p.write_text(content)
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return path


def test_the_five_scenes_are_shipped():
    assert {p.stem for p in SHIPPED} >= {"default", "cylinder", "labyrinth", "thin_plate", "dense_mesh"}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_scene_arrays_follow_the_layout(path, shipped):
    s = shipped[path.stem]
    n, T = len(s.objects), len(s.tris)
    expected = {
        "tris": ((T, 3, 3), np.float64),
        "normals": ((T, 3), np.float64),
        "tri_obj": ((T,), np.int32),
        "two_sided": ((T,), np.bool_),
        "tri_offset": ((n + 1,), np.int64),
        "materials": ((n, layout.N_MATERIAL), np.float64),
        "effects_array": ((len(s.effects), layout.N_EFFECT), np.float64),
        "bounds": ((2, 3), np.float64),
    }
    for name, (shape, dtype) in expected.items():
        a = getattr(s, name)
        assert a.shape == shape and a.dtype == dtype, name
        assert a.flags.c_contiguous and not a.flags.writeable, name
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-12)
    assert s.tri_offset[0] == 0 and s.tri_offset[-1] == T
    for i, o in enumerate(s.objects):
        rows = slice(s.tri_offset[i], s.tri_offset[i + 1])
        assert (s.tri_obj[rows] == i).all() and (s.two_sided[rows] == (not o.closed)).all()
        np.testing.assert_array_equal(s.tris[rows], o.mesh.vertices[o.mesh.faces])
    assert np.all(s.bounds[0] <= s.bounds[1])
    json.dumps(s.summary())


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_closed_objects_face_outward(path, shipped):
    s = shipped[path.stem]
    for i, o in enumerate(s.objects):
        rows = slice(s.tri_offset[i], s.tri_offset[i + 1])
        if o.kind == "plane":
            continue
        assert o.closed and o.mesh.volume > 0, o.name
        if o.kind in CONVEX:
            centre = o.mesh.bounds.mean(axis=0)
            outward = np.einsum("ij,ij->i", s.normals[rows], s.tris[rows].mean(axis=1) - centre)
            assert (outward > 0).all(), o.name


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_scene_lies_in_the_omni_workspace(path, shipped):
    for o in shipped[path.stem].objects:
        points = np.atleast_2d(o.mesh.bounds.mean(axis=0) if o.kind == "plane" else o.mesh.vertices)
        _, ok = inverse(points)
        assert ok.all(), f"{o.name}: {np.count_nonzero(~ok)} unreachable vertices"


def test_shipped_waypoints(shipped):
    assert shipped["labyrinth"].waypoints.shape[1] == 3 and len(shipped["labyrinth"].waypoints) >= 2
    rim = shipped["cylinder"].waypoints
    top = shipped["cylinder"].bounds[1, 1]
    assert rim.shape == (32, 3) and np.allclose(rim[:, 1], top)
    r = np.linalg.norm(rim[:, [0, 2]] - shipped["cylinder"].bounds.mean(axis=0)[[0, 2]], axis=1)
    assert np.allclose(r, r[0], atol=1e-4) and r[0] < 0.033
    assert shipped["default"].waypoints is None


def test_default_floor_is_a_plane_under_the_box(shipped):
    s = shipped["default"]
    floor, box = s.objects
    assert floor.kind == "plane" and len(floor.mesh.faces) == 2
    np.testing.assert_allclose(s.normals[: s.tri_offset[1]], [[0.0, 1.0, 0.0]] * 2)
    assert math.isclose(box.mesh.bounds[0, 1], floor.mesh.vertices[0, 1])
    assert s.materials[1, layout.MAT.stiffness] == 500.0 and s.materials[1, layout.MAT.static_friction] > 0


def test_dense_mesh_is_dense(shipped):
    s = shipped["dense_mesh"]
    assert len(s.tris) >= 80_000 and s.objects[0].closed


def test_dense_rock_generator_is_deterministic():
    import importlib.util

    spec = importlib.util.spec_from_file_location("generate", ROOT / "scenes" / "meshes" / "generate.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    shipped_stl = (ROOT / "scenes" / "meshes" / "dense_rock.stl").read_bytes()
    assert trimesh.exchange.stl.export_stl(gen.rock()) == shipped_stl


def mesh_triangle(contact) -> int:
    """The BVH's triangle index in a contact: python-fcl reports the mesh as o1 even when it was
    the second argument of collide (b2 is then -1)."""
    return contact.b1 if isinstance(contact.o1, fcl.BVHModel) else contact.b2


@pytest.mark.parametrize("name", ["default", "labyrinth"])
def test_fcl_triangle_index_is_the_row_of_tris(name, shipped):
    s = shipped[name]
    request = fcl.CollisionRequest(num_max_contacts=64, enable_contact=True)
    for i, o in enumerate(s.objects):
        for row in range(s.tri_offset[i], s.tri_offset[i + 1], 3):
            probe = fcl.CollisionObject(fcl.Sphere(1e-4), fcl.Transform(s.tris[row].mean(axis=0)))
            result = fcl.CollisionResult()
            fcl.collide(probe, s.broadphase.objects[i], request, result)
            assert row in {s.tri_offset[i] + mesh_triangle(c) for c in result.contacts}, (o.name, row)


# --- features --------------------------------------------------------------------------------


def test_degenerate_faces_are_dropped_with_a_warning(tmp_path):
    obj = TETRA_OBJ + "v 2 0 0\nf 1 2 5\n"  # collinear: zero area
    path = write(tmp_path, '[[object]]\nname = "tet"\ntype = "mesh"\nmesh = "t.obj"\n', {"t.obj": obj})
    with pytest.warns(UserWarning, match="degenerate") as caught:
        s = load_scene(path)
    assert str(path) in str(caught[0].message) and "'tet'" in str(caught[0].message)
    assert len(s.tris) == 4 and s.objects[0].closed and s.objects[0].mesh.volume > 0


def test_vertices_beyond_any_scale_are_refused_before_anything_overflows(tmp_path, capfd):
    # numpy warned on stderr from trimesh's vertex merging ("invalid value encountered in cast").
    obj = TETRA_OBJ.replace("v 1 0 0", "v 3e158 0 0")
    path = write(tmp_path, '[[object]]\nname = "far"\ntype = "mesh"\nmesh = "t.obj"\nscale = 1e-6\n', {"t.obj": obj})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(SceneError, match=r"'t.obj' has a vertex 3e\+158 from its origin: no scale brings it within 100 m"):
            load_scene(path)
    assert capfd.readouterr().err == ""


def test_the_cli_says_a_dropped_face_in_one_line(tmp_path):
    # It was Python's two-line warning, with the source line that raised it.
    obj = TETRA_OBJ + "v 2 0 0\nf 1 2 5\n"
    path = write(tmp_path, '[[object]]\nname = "tet"\ntype = "mesh"\nmesh = "t.obj"\nscale = 0.02\nposition = [0, -0.06, -0.02]\n', {"t.obj": obj})
    r = run_cli("run", "--scene", path, "--duration", "0.5", "--set", "zenoh.enabled=false", timeout=300)
    assert r.returncode == 0, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"omni-server: warning: {path}: object 'tet': dropped 1 degenerate face(s)"), lines


@pytest.mark.parametrize("flipped", [["f 1 3 2"], ["f 1 3 2", "f 1 2 4", "f 1 4 3", "f 2 3 4"]], ids=["one", "all"])
def test_closed_mesh_wound_inward_is_turned_outward(tmp_path, flipped):
    obj = TETRA_OBJ
    for face in flipped:
        obj = obj.replace(face, "f " + " ".join(face.split()[:0:-1]))
    s = load_scene(write(tmp_path, '[[object]]\nname = "tet"\ntype = "mesh"\nmesh = "t.obj"\n', {"t.obj": obj}))
    assert s.objects[0].mesh.volume > 0
    assert (np.einsum("ij,ij->i", s.normals, s.tris.mean(axis=1) - 0.25) > 0).all()


def test_open_mesh_is_two_sided(tmp_path):
    square = "v 0 0 0\nv 0.01 0 0\nv 0.01 0 0.01\nv 0 0 0.01\nf 1 2 3\nf 1 3 4\n"
    s = load_scene(write(tmp_path, '[[object]]\nname = "sheet"\ntype = "mesh"\nmesh = "s.obj"\n', {"s.obj": square}))
    assert not s.objects[0].closed and s.two_sided.all() and len(s.tris) == 2


def test_glb_scene_geometry_is_concatenated(tmp_path):
    parts = trimesh.Scene([trimesh.creation.box(extents=[0.01] * 3), trimesh.creation.box(extents=[0.01] * 3)])
    glb = parts.export(file_type="glb")
    s = load_scene(write(tmp_path, '[[object]]\nname = "two"\ntype = "mesh"\nmesh = "t.glb"\n', {"t.glb": glb}))
    assert len(s.tris) == 24


def test_allow_unsafe_stiffness_lets_stiffness_above_the_limit_through(tmp_path):
    text = BOX + "material = { stiffness = 2000.0 }\n"
    with pytest.raises(SceneError, match="max_stiffness"):
        load_scene(write(tmp_path, text))
    s = load_scene(write(tmp_path, "[scene]\nallow_unsafe_stiffness = true\n" + text))
    assert s.materials[0, layout.MAT.stiffness] == 2000.0


def test_the_device_sets_the_stiffness_limit():
    with pytest.raises(SceneError, match="material.stiffness"):
        load_scene(ROOT / "scenes" / "default.toml", DeviceConfig(max_stiffness=450.0))


def test_defaults(tmp_path):
    s = load_scene(write(tmp_path, BOX))
    assert s.name == "scene" and s.description == "" and s.waypoints is None and s.effects == []
    np.testing.assert_array_equal(s.materials, [[400.0, 0.5, 0.0, 0.0]])
    np.testing.assert_allclose(s.bounds, [[-0.01] * 3, [0.01] * 3])


def test_rpy_and_quaternion_give_the_same_vertices(tmp_path):
    rpy = (0.1, -0.4, 0.7)
    q = trimesh.transformations.quaternion_from_euler(*rpy, "sxyz")
    pose = 'position = [0.01, 0.02, -0.03]\nscale = [1.0, 2.0, 0.5]\n'
    a = load_scene(write(tmp_path, BOX + pose + f"rpy = {list(rpy)}\n"))
    b = load_scene(write(tmp_path, BOX + pose + f"quaternion = {[3.0 * float(v) for v in q]}\n"))  # normalised
    np.testing.assert_allclose(a.tris, b.tris, atol=1e-15)
    R = trimesh.transformations.euler_matrix(*rpy, "sxyz")[:3, :3]
    np.testing.assert_allclose(a.tris.mean(axis=(0, 1)), [0.01, 0.02, -0.03], atol=1e-15)
    local = a.normals @ R  # R^T n per row: back in the box's frame, every normal is an axis
    np.testing.assert_allclose(np.abs(local).max(axis=1), 1.0, atol=1e-12)


def test_rotated_plane_normal_is_the_rotated_y_axis(tmp_path):
    s = load_scene(write(tmp_path, '[[object]]\nname = "slope"\ntype = "plane"\nrpy = [0.3, 0.0, 0.0]\n'))
    np.testing.assert_allclose(s.normals, [[0.0, math.cos(0.3), math.sin(0.3)]] * 2, atol=1e-15)
    assert s.objects[0].closed and not s.two_sided.any()


@pytest.mark.parametrize("scale, extents", [("2.0", [0.04] * 3), ("[2.0, 1.0, 0.5]", [0.04, 0.02, 0.01])])
def test_scale_is_applied(tmp_path, scale, extents):
    s = load_scene(write(tmp_path, BOX + f"scale = {scale}\n"))
    np.testing.assert_allclose(s.bounds[1] - s.bounds[0], extents)


def test_primitives(tmp_path):
    text = BOX.replace('"box"', '"b"', 1) + (
        '[[object]]\nname = "ball"\ntype = "sphere"\nradius = 0.01\n'
        '[[object]]\nname = "can"\ntype = "cylinder"\nradius = 0.01\nheight = 0.04\n'
    )
    s = load_scene(write(tmp_path, text))
    assert [len(o.mesh.faces) for o in s.objects] == [12, 1280, 192]
    np.testing.assert_allclose(s.objects[2].mesh.extents, [0.02, 0.04, 0.02], atol=1e-12)  # axis along y


def test_effects_array(tmp_path):
    text = BOX + (
        '[[effect]]\ntype = "viscous"\ncenter = [0.0, 0.01, 0.0]\nradius = 0.03\ndamping = 2.0\nmax_force = 1.0\n'
        '[[effect]]\ntype = "spring"\ncenter = [0.0, 0.0, 0.01]\nstiffness = 100.0\nmax_force = 1.5\n'
        '[[effect]]\ntype = "magnet"\nobject = "box"\nradius = 0.005\nstiffness = 200.0\nmax_force = 0.5\n'
    )
    s = load_scene(write(tmp_path, text))
    V, S, M = layout.EFFECT_VISCOUS, layout.EFFECT_SPRING, layout.EFFECT_MAGNET
    np.testing.assert_array_equal(
        s.effects_array,
        [[V, 0.0, 0.01, 0.0, 0.03, 2.0, 1.0, -1], [S, 0.0, 0.0, 0.01, 0.0, 100.0, 1.5, -1], [M, 0, 0, 0, 0.005, 200.0, 0.5, 0]],
    )
    assert [e.kind for e in s.effects] == ["viscous", "spring", "magnet"] and s.summary()["effects"] == 3


def test_load_scene_text_names_its_source_and_resolves_meshes_from_base_dir(tmp_path):
    (tmp_path / "t.obj").write_text(TETRA_OBJ)
    text = '[[object]]\nname = "tet"\ntype = "mesh"\nmesh = "t.obj"\nscale = 0.01\n'
    s = load_scene_text(text, "remote:tet", tmp_path)
    assert s.source == "remote:tet" and s.text == text and len(s.tris) == 4
    with pytest.raises(SceneError, match="^remote:tet: object 'x'"):
        load_scene_text(text.replace('"tet"', '"x"').replace("t.obj", "u.obj"), "remote:tet", tmp_path)


# --- malformed scenes ------------------------------------------------------------------------

MESH = '[[object]]\nname = "rock"\ntype = "mesh"\nmesh = "{}"\n'
SPRING = '[[effect]]\ntype = "spring"\ncenter = [0.0, 0.0, 0.0]\nstiffness = 100.0\nmax_force = 1.0\n'

#: id -> (scene text, extra files, object part of the message, field)
BAD = {
    "toml syntax": ("[[object]\nname = 1\n", {}, None, None),
    "unknown top-level key": (BOX + "[[objects]]\nname = 'x'\n", {}, None, "objects"),
    "unknown scene key": ("[scene]\ncolour = 'red'\n" + BOX, {}, None, "scene.colour"),
    "scene not a table": ("scene = 3\n" + BOX, {}, None, "scene"),
    "object not an array": ('[object]\nname = "box"\ntype = "box"\nsize = [0.02, 0.02, 0.02]\n', {}, None, "object"),
    "no objects": ("[scene]\nname = 'empty'\n", {}, None, "object"),
    "unknown object key": (BOX + "colour = 'red'\n", {}, "object 'box'", "colour"),
    "key of another type": (BOX + "radius = 0.01\n", {}, "object 'box'", "radius"),
    "unknown material key": (BOX + "material = { hardness = 3.0 }\n", {}, "object 'box'", "material.hardness"),
    "material not a table": (BOX + "material = 3.0\n", {}, "object 'box'", "material"),
    "unknown effect key": (BOX + SPRING + "strength = 1.0\n", {}, "effect #1", "strength"),
    "unknown type": (BOX.replace('"box"\nsize', '"cone"\nsize'), {}, "object 'box'", "type"),
    "unknown effect type": (BOX + '[[effect]]\ntype = "vortex"\n', {}, "effect #1", "type"),
    "missing name": ('[[object]]\ntype = "box"\nsize = [0.02, 0.02, 0.02]\n', {}, "object #1", "name"),
    "missing name, second": (BOX + '[[object]]\nname = ""\ntype = "plane"\n', {}, "object #2", "name"),
    "missing type": ('[[object]]\nname = "box"\n', {}, "object 'box'", "type"),
    "missing size": ('[[object]]\nname = "box"\ntype = "box"\n', {}, "object 'box'", "size"),
    "missing radius": ('[[object]]\nname = "ball"\ntype = "sphere"\n', {}, "object 'ball'", "radius"),
    "missing height": ('[[object]]\nname = "can"\ntype = "cylinder"\nradius = 0.01\n', {}, "object 'can'", "height"),
    "missing mesh": ('[[object]]\nname = "rock"\ntype = "mesh"\n', {}, "object 'rock'", "mesh"),
    "missing effect field": (BOX + '[[effect]]\ntype = "viscous"\nmax_force = 1.0\n', {}, "effect #1", "center"),
    "duplicate name": (BOX + BOX, {}, "object 'box'", "name"),
    "missing mesh file": (MESH.format("nowhere.stl"), {}, "object 'rock'", "mesh"),
    "unknown mesh format": (MESH.format("r.xyz"), {"r.xyz": "0 0 0\n1 0 0\n0 1 0\n"}, "object 'rock'", "mesh"),
    "unreadable mesh": (MESH.format("r.stl"), {"r.stl": b"\x00garbage" * 20}, "object 'rock'", "mesh"),
    "point cloud": (MESH.format("r.ply"), {"r.ply": "ply\nformat ascii 1.0\nelement vertex 1\n"
                    "property float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n"}, "object 'rock'", "mesh"),
    "empty mesh": (MESH.format("r.obj"), {"r.obj": ""}, "object 'rock'", "mesh"),
    "all faces degenerate": (MESH.format("r.obj"), {"r.obj": "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n"}, "object 'rock'", "mesh"),
    "nan vertex": (MESH.format("r.obj"), {"r.obj": "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n"}, "object 'rock'", "mesh"),
    "inf vertex": (MESH.format("r.obj"), {"r.obj": "v 0 0 0\nv 1 0 0\nv inf 1 0\nf 1 2 3\n"}, "object 'rock'", "mesh"),
    "scale zero": (BOX + "scale = 0.0\n", {}, "object 'box'", "scale"),
    "scale negative": (BOX + "scale = [1.0, -1.0, 1.0]\n", {}, "object 'box'", "scale"),
    "scale of two": (BOX + "scale = [1.0, 1.0]\n", {}, "object 'box'", "scale"),
    "size zero": (BOX.replace("[0.02, 0.02, 0.02]", "[0.02, 0.0, 0.02]"), {}, "object 'box'", "size"),
    "radius negative": ('[[object]]\nname = "ball"\ntype = "sphere"\nradius = -0.01\n', {}, "object 'ball'", "radius"),
    "height zero": ('[[object]]\nname = "can"\ntype = "cylinder"\nradius = 0.01\nheight = 0\n', {}, "object 'can'", "height"),
    "nan radius": ('[[object]]\nname = "ball"\ntype = "sphere"\nradius = nan\n', {}, "object 'ball'", "radius"),
    "nan position": (BOX + "position = [0.0, nan, 0.0]\n", {}, "object 'box'", "position"),
    "inf damping": (BOX + "material = { damping = inf }\n", {}, "object 'box'", "material.damping"),
    "string radius": ('[[object]]\nname = "ball"\ntype = "sphere"\nradius = "big"\n', {}, "object 'ball'", "radius"),
    "bool stiffness": (BOX + "material = { stiffness = true }\n", {}, "object 'box'", "material.stiffness"),
    "string position": (BOX + "position = 'here'\n", {}, "object 'box'", "position"),
    "number name": ('[[object]]\nname = 3\ntype = "plane"\n', {}, "object #1", "name"),
    "string flag": ("[scene]\nallow_unsafe_stiffness = 'yes'\n" + BOX, {}, None, "scene.allow_unsafe_stiffness"),
    "bad waypoints": ("[scene]\nwaypoints = [[0.0, 0.0]]\n" + BOX, {}, None, "scene.waypoints"),
    "stiffness above max": (BOX + "material = { stiffness = 701.0 }\n", {}, "object 'box'", "material.stiffness"),
    "stiffness zero": (BOX + "material = { stiffness = 0.0 }\n", {}, "object 'box'", "material.stiffness"),
    "negative damping": (BOX + "material = { damping = -1.0 }\n", {}, "object 'box'", "material.damping"),
    "negative friction": (BOX + "material = { static_friction = -0.1 }\n", {}, "object 'box'", "material.static_friction"),
    "dynamic above static friction": (
        BOX + "material = { static_friction = 0.2, dynamic_friction = 0.3 }\n", {}, "object 'box'", "material.dynamic_friction"
    ),
    "rpy and quaternion": (BOX + "rpy = [0.0, 0.0, 0.0]\nquaternion = [1.0, 0.0, 0.0, 0.0]\n", {}, "object 'box'", "quaternion"),
    "zero quaternion": (BOX + "quaternion = [0.0, 0.0, 0.0, 0.0]\n", {}, "object 'box'", "quaternion"),
    "spring stiffness above max": (BOX + SPRING.replace("100.0", "900.0"), {}, "effect #1", "stiffness"),
    "effect max_force zero": (BOX + SPRING.replace("max_force = 1.0", "max_force = 0.0"), {}, "effect #1", "max_force"),
    "magnet unknown object": (
        BOX + '[[effect]]\ntype = "magnet"\nobject = "ghost"\nradius = 0.01\nstiffness = 100.0\nmax_force = 1.0\n',
        {}, "effect #1", "object",
    ),
}  # fmt: skip


@pytest.mark.parametrize("case", BAD, ids=str)
def test_malformed_scene_names_file_object_and_field(tmp_path, case):
    text, files, obj, field = BAD[case]
    path = write(tmp_path, text, files)
    with pytest.raises(SceneError) as caught:
        load_scene(path)
    e = caught.value
    message = str(e)
    assert message.startswith(f"{path}: ") and e.exit_code == 5
    if obj is not None:
        assert f": {obj}: " in message
    if field is not None:
        assert f"field {field!r}" in message and e.field == field
    assert e.reason and e.reason in message


def test_missing_scene_file(tmp_path):
    path = tmp_path / "absent.toml"
    with pytest.raises(SceneError, match="not found") as caught:
        load_scene(path)
    assert str(caught.value).startswith(str(path))
