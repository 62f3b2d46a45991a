"""The FCL-backed local geometry query, and the whole rendering path on shipped scenes."""

import numpy as np
import pytest
import trimesh

from omni_server.rendering import force as rf
from omni_server.rendering.safety import N_SAFETY_STATE, apply_safety, safety_params
from omni_server.scene import load_scene
from omni_server.scene.query import LocalGeometry, LocalQuery

from .conftest import ROOT


@pytest.fixture(scope="module")
def rock():
    return load_scene(ROOT / "scenes" / "dense_mesh.toml")


@pytest.fixture(scope="module")
def default():
    return load_scene(ROOT / "scenes" / "default.toml")


def within(scene, center, radius):
    """Reference: every triangle whose nearest point is within radius, by trimesh's own geometry."""
    cp = trimesh.triangles.closest_point(scene.tris, np.tile(center, (len(scene.tris), 1)))
    return set(np.flatnonzero(np.linalg.norm(cp - center, axis=1) <= radius))


@pytest.mark.parametrize("radius", [0.005, 0.02, 0.05])
def test_query_finds_exactly_the_triangles_in_reach(default, radius):
    q = LocalQuery(default, capacity=256)
    local = LocalGeometry(256)
    center = np.array([0.015, -0.028, -0.01])  # near the box's top edge, above the floor
    n = q.fill(center, radius, local)
    got = {int(np.flatnonzero(np.all(default.tris == t, axis=(1, 2)))[0]) for t in local.tris[:n]}
    assert got == within(default, center, radius)
    assert not local.truncated
    np.testing.assert_array_equal(local.cover, [*center, radius])


def test_dense_mesh_query_shrinks_to_capacity_and_stays_honest(rock):
    q = LocalQuery(rock, capacity=256)
    local = LocalGeometry(256)
    top = rock.bounds[1]
    center = np.array([0.0, top[1] - 0.001, -0.02])
    n = q.fill(center, 0.02, local)
    assert local.truncated and 0 < n <= 256 and local.cover[-1] < 0.02
    # Every triangle nearer than the reported radius is there: the cover is honest.
    got = {int(np.flatnonzero(np.all(rock.tris == t, axis=(1, 2)))[0]) for t in local.tris[:n]}
    assert got == within(rock, center, local.cover[-1] * (1 - 1e-12))


def press_through(scene, path, capacity=256, margin=0.004):
    """Render a tip path with a fresh query each tick (an ideal scene thread)."""
    q, local = LocalQuery(scene, capacity), LocalGeometry(capacity)
    state = rf.new_state(path[0])
    out = np.empty(rf.N_OUT)
    outs = []
    for tip in path:
        q.fill(state[:3].copy(), margin, local)
        rf.render(tip, np.zeros(3), local.tris, local.normals, local.tri_obj, local.two_sided, local.count,
                  local.cover, scene.materials, scene.effects_array, len(scene.effects_array), state, out)  # fmt: skip
        outs.append(out.copy())
    return np.array(outs)


def test_thirty_mm_into_the_dense_mesh_pushes_out_through_the_entry_face(rock):
    top = rock.bounds[1][1]
    x, z = 0.0, -0.02
    path = np.array([[x, top + 0.005 - 0.0005 * i, z] for i in range(71)])  # 35 mm down at 0.5 m/s
    outs = press_through(rock, path)
    deep = path[:, 1] < top - 0.002
    assert deep.sum() > 40
    forces = outs[deep, :3]
    assert np.all(forces[:, 1] > 0), "pushed toward the inside"
    assert np.all(outs[deep, rf.OUT_PROXY + 1] > top - 0.002), "the proxy sank with the tip"
    # Saturated by the safety kernel at the device limit, still pointing up and out.
    out, state = np.empty(3), np.ones(N_SAFETY_STATE)
    apply_safety(forces[-1], path[-1], np.zeros(3), 0, safety_params(3.3, 1.0, 0, 0, 1e-3), state, out)
    assert np.linalg.norm(out) == pytest.approx(3.3) and out[1] / 3.3 > 0.9
    # A naive nearest-surface renderer would push down here: the tip is past the rock's centre.
    nearest, _, _ = trimesh.proximity.closest_point(rock.objects[0].mesh, path[-1][None])
    assert nearest[0][1] < path[-1][1]


def test_reused_fcl_answers_never_lose_a_triangle():
    scene = load_scene(ROOT / "scenes" / "labyrinth.toml")
    q, local = LocalQuery(scene, capacity=4096), LocalGeometry(4096)
    rng = np.random.default_rng(3)
    p = np.array([-0.05, -0.037, -0.05])
    for _ in range(60):  # a random walk over the maze, 0-12 mm a step, sometimes jumping far
        p = p + rng.normal(0, 0.004, 3) if rng.random() > 0.1 else rng.uniform([-0.05, -0.05, -0.06], [0.05, -0.02, 0.02])
        n = q.fill(p, 0.006, local)
        got = {int(np.flatnonzero(np.all(scene.tris == t, axis=(1, 2)))[0]) for t in local.tris[:n]}
        assert got == within(scene, p, 0.006)
