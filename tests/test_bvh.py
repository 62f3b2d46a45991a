"""The scene tree's exact queries against brute force, and FCL's answer of which objects are near."""

import numpy as np
import pytest
import trimesh

from omni_server.rendering import bvh
from omni_server.rendering import force as rf
from omni_server.scene import load_scene

from .conftest import ROOT


@pytest.fixture(scope="module")
def rock():
    return load_scene(ROOT / "scenes" / "dense_mesh.toml")


def brute_first_crossing(a, b, tris, normals, two_sided):
    """Reference: the smallest t of a crossing into the solid, over every triangle, by barycentric
    coordinates (numpy, all triangles at once). Returns (t, triangles crossed at that t)."""
    v0 = tris[:, 0]
    da, db = np.einsum("ij,ij->i", normals, a - v0), np.einsum("ij,ij->i", normals, b - v0)
    side = np.where(da < 0, -1.0, 1.0)
    ok = ((da >= 0) | two_sided) & (side * db < 0)
    t = np.full(len(tris), np.inf)
    crossing = np.flatnonzero(ok)  # the plane's crossings only: the barycentric test is the cost
    tc = da[crossing] / (da[crossing] - db[crossing])
    bary = trimesh.triangles.points_to_barycentric(tris[crossing], a + tc[:, None] * (b - a))
    t[crossing] = np.where(np.all(bary >= -1e-9, axis=1), tc, np.inf)
    return t.min(), np.flatnonzero(t <= t.min() * (1 + 1e-9) + 1e-15)


@pytest.mark.parametrize("two_sided", [False, True])
def test_first_crossing_on_the_rock_matches_brute_force(rock, two_sided):
    m = rock.mesh
    sides = np.full(len(m.tris), two_sided)
    mesh = m._replace(two_sided=sides)
    near = np.zeros(1, dtype=np.int64)
    rng = np.random.default_rng(11)
    lo, hi = rock.bounds
    found = 0
    for _ in range(300):
        a = rng.uniform(lo - 0.01, hi + 0.01)
        # Half the segments short and anywhere, half long and aimed through the middle.
        b = a + rng.normal(0, 0.01, 3) if rng.random() < 0.5 else rng.uniform(lo, hi) + rng.normal(0, 0.005, 3)
        i, t, side = bvh.first_crossing(tuple(a), tuple(b), mesh, near, 1)
        t_ref, which = brute_first_crossing(a, b, m.tris, m.normals, sides)
        if np.isinf(t_ref):
            assert i == -1
            continue
        found += 1
        assert i in which and t == pytest.approx(t_ref, rel=1e-9, abs=1e-15)
    assert found > 100


def test_nearest_point_on_an_object_matches_brute_force(rock):
    rng = np.random.default_rng(5)
    lo, hi = rock.bounds
    for p in rng.uniform(lo - 0.02, hi + 0.02, (100, 3)):
        # Reference: trimesh's closest point on every triangle, the nearest of them.
        cps = trimesh.triangles.closest_point(rock.tris, np.tile(p, (len(rock.tris), 1)))
        dists = np.linalg.norm(cps - p, axis=1)
        r, d = cps[np.argmin(dists)], dists.min()
        got, got_d = bvh.nearest_on_object(tuple(p), 0.03, rock.mesh, 0)
        if d < 0.03:
            assert got_d == pytest.approx(d, abs=1e-12) and np.allclose(got, r, atol=1e-9)
        else:
            assert got_d == 0.03 and got == tuple(p)


def test_every_triangle_sits_in_its_leaf_box_and_every_box_in_its_parent(rock):
    m = rock.mesh
    base, P, first, count = m.trees[0]
    for j in range(-(-count // bvh.LEAF)):
        leaf = m.tris[first + j * bvh.LEAF : first + min(count, (j + 1) * bvh.LEAF)].reshape(-1, 3)
        row = base + P + j
        assert np.all(leaf >= m.lo[row]) and np.all(leaf <= m.hi[row])
    k = np.arange(1, P)
    assert np.all(m.lo[base + k] <= m.lo[base + 2 * k]) and np.all(m.hi[base + k] >= m.hi[base + 2 * k + 1])
    assert sorted(map(tuple, m.tris.reshape(-1, 9))) == sorted(map(tuple, rock.tris.reshape(-1, 9)))


def within(scene, center, radius):
    """Reference: the objects with a triangle whose nearest point is within radius, by trimesh."""
    cp = trimesh.triangles.closest_point(scene.tris, np.tile(center, (len(scene.tris), 1)))
    return set(scene.tri_obj[np.linalg.norm(cp - center, axis=1) <= radius].tolist())


def test_reused_fcl_answers_never_lose_an_object():
    scene = load_scene(ROOT / "scenes" / "labyrinth.toml")
    rng = np.random.default_rng(3)
    p = np.array([-0.05, -0.037, -0.05])
    for _ in range(60):  # a random walk over the maze, 0-12 mm a step, sometimes jumping far
        p = p + rng.normal(0, 0.004, 3) if rng.random() > 0.1 else rng.uniform([-0.05, -0.05, -0.06], [0.05, -0.02, 0.02])
        near = scene.broadphase.objects_near(p, 0.006)
        assert within(scene, p, 0.006) <= set(near.tolist())
        assert list(near) == sorted(near)


def test_thirty_mm_into_the_dense_mesh_pushes_out_through_the_entry_face(rock):
    top = rock.bounds[1][1]
    x, z = 0.0, -0.02
    path = np.array([[x, top + 0.005 - 0.0005 * i, z] for i in range(71)])  # 35 mm down at 0.5 m/s
    state, out, outs = rf.new_state(path[0]), np.empty(rf.N_OUT), []
    near = np.zeros(1, dtype=np.int64)
    for tip in path:
        rf.render(tip, np.zeros(3), rf.World(rock.mesh, rock.materials, rock.effects_array, 0), near, 1, 0.003, state, out)
        outs.append(out.copy())
    outs = np.array(outs)
    deep = path[:, 1] < top - 0.002
    assert deep.sum() > 40
    assert np.all(outs[deep, 1] > 0), "pushed toward the inside"
    assert np.all(outs[deep, rf.OUT.proxy + 1] > top - 0.002), "the proxy sank with the tip"
    # A naive nearest-surface renderer would push down here: the tip is past the rock's centre.
    nearest, _, _ = trimesh.proximity.closest_point(rock.objects[0].mesh, path[-1][None])
    assert nearest[0][1] < path[-1][1]
