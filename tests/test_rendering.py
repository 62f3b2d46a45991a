"""Rendering kernels: the proxy, penalty force, friction, effects, safety and passivity.

Geometry here is built directly with trimesh, independent of the scene loader. Several tests are
chosen to fail on a naive renderer that pushes the tip to the nearest surface point.
"""

import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from omni_server import faults
from omni_server.rendering import bvh
from omni_server.rendering import force as rf
from omni_server.rendering import layout as L
from omni_server.rendering.passivity import N_PASSIVITY_STATE, passivity_applied, passivity_control, passivity_scene
from omni_server.rendering.proxy import SKIN
from omni_server.rendering.safety import N_SAFETY_STATE, SS, apply_safety, safety_params

K = 500.0
MAX_FORCE = 3.3
DT = 1e-3


class World:
    """Triangles of some closed meshes (one object each), as the kernel sees them, all 'local'."""

    def __init__(self, meshes, two_sided=False, stiffness=K, damping=0.0, mu_s=0.0, mu_d=0.0, effects=()):
        tris = np.ascontiguousarray(np.concatenate([m.triangles for m in meshes]))
        normals = np.ascontiguousarray(np.concatenate([m.face_normals for m in meshes]))
        tri_obj = np.concatenate([np.full(len(m.faces), i, dtype=np.int32) for i, m in enumerate(meshes)])
        offsets = np.concatenate([[0], np.cumsum([len(m.faces) for m in meshes])])
        self.mesh = bvh.build(tris, normals, tri_obj, np.full(len(tris), two_sided), offsets)
        self.near = np.arange(len(meshes), dtype=np.int64)
        self.materials = np.tile([stiffness, damping, mu_s, mu_d], (len(meshes), 1)).astype(float)
        self.effects = np.zeros((max(1, len(effects)), L.N_EFFECT))
        for i, e in enumerate(effects):
            self.effects[i] = e
        self.n_effects = len(effects)
        self.max_slide = np.inf

    def start(self, tip):
        self.state = rf.new_state(np.asarray(tip, float))

    def tick(self, tip, vel=(0.0, 0.0, 0.0)):
        out = np.empty(rf.N_OUT)
        world = rf.World(self.mesh, self.materials, self.effects, self.n_effects)
        rf.render(np.asarray(tip, float), np.asarray(vel, float), world, self.near, len(self.near), self.max_slide, self.state, out)
        return out


def box(extents, center=(0, 0, 0)):
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def quad(corner, u, v):
    """A one-sided square with normal u x v, spanned by u and v from corner."""
    c, u, v = map(np.asarray, (corner, u, v))
    return trimesh.Trimesh([c, c + u, c + u + v, c + v], [[0, 1, 2], [0, 2, 3]], process=False)


def safe(f, tip=(0, 0, 0), vel=(0, 0, 0), flags=0, gain=1.0, max_velocity=10.0):
    out = np.empty(3)
    state = np.zeros(N_SAFETY_STATE)
    state[SS.gain] = gain
    fl = apply_safety(np.asarray(f, float), np.asarray(tip, float), np.asarray(vel, float), flags,
                      safety_params(MAX_FORCE, max_velocity, 0.0, 0.0, DT), state, out)  # fmt: skip
    return out, fl


# --- the proxy never passes through ---------------------------------------------------------


def test_thin_plate_crossed_at_1_m_per_s_never_pops_through():
    plate = box([0.08, 0.001, 0.08])  # 1 mm thick, top face at y = +0.5 mm
    w = World([plate])
    w.start([0.01, 0.01, 0.0])
    top = 0.0005
    touched = False
    for n in range(40):  # 1 m/s at 1 kHz: 1 mm a tick, from 10 mm above to 30 mm below
        y = 0.01 - 0.001 * n
        out = w.tick([0.01, y, 0.0], [0.0, -1.0, 0.0])
        proxy, f = out[rf.OUT.proxy : rf.OUT.proxy + 3], out[rf.OUT.force : rf.OUT.force + 3]
        assert proxy[1] >= top, "proxy left the entry side"
        if y < top:
            touched = True
            assert f[1] > 0 and abs(f[0]) < 1e-9 and abs(f[2]) < 1e-9, f
            # Spring plus damping, both pushing back out (damping 0 here): k times the depth.
            assert f[1] == pytest.approx(K * (top - y), abs=1e-9)
    assert touched


@pytest.mark.parametrize("two_sided", [False, True])
def test_thirty_mm_inside_a_box_pushes_out_through_the_entry_face_saturated(two_sided):
    b = box([0.06, 0.06, 0.06])  # top at y = 0.03, bottom at -0.03
    w = World([b], two_sided=two_sided)
    w.start([0.0, 0.05, 0.0])
    for n in range(61):  # down to 30 mm below the top face, 1 mm a tick
        out = w.tick([0.0, 0.05 - 0.001 * n, 0.0])
    assert out[rf.OUT.proxy + 1] >= 0.03
    f, flags = safe(out[rf.OUT.force : rf.OUT.force + 3])
    assert np.linalg.norm(f) == pytest.approx(MAX_FORCE, rel=1e-12) and flags & faults.CLAMPED
    np.testing.assert_allclose(f / np.linalg.norm(f), [0, 1, 0], atol=1e-12)


def test_a_naive_nearest_point_renderer_would_fail_the_deep_box_case():
    # The reference the test above guards against: past the middle, the nearest face is the bottom.
    tip = np.array([0.0, -0.005, 0.0])
    nearest, _, _ = trimesh.proximity.closest_point(box([0.06, 0.06, 0.06]), tip[None])
    assert (nearest[0] - tip)[1] < 0


def test_proxy_follows_the_tip_in_free_space():
    w = World([box([0.02, 0.02, 0.02])])
    w.start([0.05, 0.05, 0.05])
    out = w.tick([0.04, 0.06, 0.05])
    np.testing.assert_array_equal(out[rf.OUT.proxy : rf.OUT.proxy + 3], [0.04, 0.06, 0.05])
    assert not int(out[rf.OUT.flags]) & faults.CONTACT and np.all(out[:3] == 0)


def test_starting_inside_a_solid_lets_the_tip_out():
    w = World([box([0.06, 0.06, 0.06])])
    w.start([0.0, 0.0, 0.0])
    out = w.tick([0.0, 0.05, 0.0])
    np.testing.assert_allclose(out[rf.OUT.proxy : rf.OUT.proxy + 3], [0.0, 0.05, 0.0])


# --- analytic depth, edges and corners --------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(st.floats(-0.025, 0.025), st.floats(-0.025, 0.025), st.floats(1e-5, 0.01))
def test_force_equals_k_times_depth_against_a_box_face(x, z, depth):
    w = World([box([0.06, 0.06, 0.06])])
    w.start([x, 0.04, z])
    out = w.tick([x, 0.03 - depth, z])
    np.testing.assert_allclose(out[rf.OUT.force : rf.OUT.force + 3], [0.0, K * depth, 0.0], atol=1e-9)
    assert out[rf.OUT.depth] == pytest.approx(depth, abs=2e-12)


def test_force_equals_k_times_depth_against_a_tilted_plane():
    n = np.array([0.3, 1.0, -0.2]) / np.linalg.norm([0.3, 1.0, -0.2])
    u = np.cross(n, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    plane = quad(-0.5 * u - 0.5 * v, v, u) if np.dot(np.cross(v, u), n) > 0 else quad(-0.5 * u - 0.5 * v, u, v)
    w = World([plane])
    for depth in (1e-4, 1e-3, 7e-3):
        w.start(0.01 * n)
        out = w.tick(-depth * n + 0.002 * u)
        np.testing.assert_allclose(out[rf.OUT.force : rf.OUT.force + 3], K * depth * n, atol=1e-9)


def corner_world():
    """Floor y=0 (up), walls x=0 (facing +x) and z=0 (facing +z): a concave corner at the origin."""
    s = 0.1
    floor = quad([0, 0, 0], [0, 0, s], [s, 0, 0])
    wall_x = quad([0, 0, 0], [0, s, 0], [0, 0, s])
    wall_z = quad([0, 0, 0], [s, 0, 0], [0, s, 0])
    for m in (floor, wall_x, wall_z):
        assert np.all(m.face_normals @ np.ones(3) > 0)
    return World([floor, wall_x, wall_z])


def test_proxy_slides_into_a_concave_edge_under_two_constraints():
    w = corner_world()
    w.start([0.03, 0.03, 0.05])
    out = w.tick([-0.01, -0.01, 0.05])  # into the floor/wall_x edge, along it no motion
    p = out[rf.OUT.proxy : rf.OUT.proxy + 3]
    assert out[rf.OUT.constraints] == 2
    np.testing.assert_allclose(p, [SKIN, SKIN, 0.05], atol=1e-11)
    np.testing.assert_allclose(out[:3], K * (p - [-0.01, -0.01, 0.05]), atol=1e-9)


def test_proxy_settles_in_a_concave_corner_under_three_constraints():
    w = corner_world()
    w.start([0.03, 0.04, 0.05])
    out = w.tick([-0.01, -0.02, -0.005])
    assert out[rf.OUT.constraints] == 3
    np.testing.assert_allclose(out[rf.OUT.proxy : rf.OUT.proxy + 3], [SKIN, SKIN, SKIN], atol=1e-11)
    assert np.all(out[:3] > 0)


def test_proxy_slides_off_a_convex_edge():
    w = World([box([0.04, 0.04, 0.04])])  # top at y = 0.02, side at x = 0.02
    w.start([0.0, 0.03, 0.0])
    w.tick([0.0, 0.018, 0.0])  # press into the top
    out = w.tick([0.03, 0.018, 0.0])  # past the edge: beside the box, in free space
    np.testing.assert_allclose(out[rf.OUT.proxy : rf.OUT.proxy + 3], [0.03, 0.018, 0.0])
    assert np.all(out[:3] == 0)


def test_sliding_along_a_face_keeps_one_constraint():
    w = World([box([0.06, 0.06, 0.06])])
    w.start([-0.02, 0.04, 0.0])
    for x in np.linspace(-0.02, 0.02, 41):
        out = w.tick([x, 0.028, 0.0])
        assert out[rf.OUT.constraints] == 1
        np.testing.assert_allclose(out[rf.OUT.proxy : rf.OUT.proxy + 3], [x, 0.03 + SKIN, 0.0], atol=1e-12)


# --- friction ---------------------------------------------------------------------------------


def test_friction_sticks_then_slips_within_the_coulomb_cone():
    mu_s, mu_d = 0.5, 0.3
    w = World([box([0.1, 0.02, 0.1])], mu_s=mu_s, mu_d=mu_d)  # top at y = 0.01
    depth = 0.002
    w.start([0.0, 0.02, 0.0])
    w.tick([0.0, 0.01 - depth, 0.0])
    ratios, slid = [], []
    for x in np.linspace(0.0, 0.01, 101)[1:]:
        out = w.tick([x, 0.01 - depth, 0.0])
        f = out[:3]
        fn, ft = f[1], math.hypot(f[0], f[2])
        assert fn == pytest.approx(K * depth, rel=1e-9)
        ratios.append(ft / fn)
        slid.append(w.state[rf.ST.sliding] == 1.0)
    ratios, slid = np.array(ratios), np.array(slid)
    # Sticking: the stretch grows with the tip, under mu_s.
    assert not slid[0] and ratios[0] == pytest.approx(1e-4 * K / (K * depth), rel=1e-6)
    assert ratios.max() <= mu_s + 1e-9
    # Once it slips, the tangential force is mu_d F_n, and the proxy trails the tip.
    assert slid[-20:].all()
    np.testing.assert_allclose(ratios[-20:], mu_d, rtol=1e-9)
    # Friction opposes the motion (+x), so the force points back (-x).
    assert out[0] < 0


def test_frictionless_surface_has_no_tangential_force():
    w = World([box([0.1, 0.02, 0.1])])
    w.start([0.0, 0.02, 0.0])
    for x in np.linspace(0, 0.01, 11):
        out = w.tick([x, 0.008, 0.0])
    assert abs(out[0]) < 1e-12 and out[1] > 0


# --- damping and work -------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(
    st.floats(-0.02, 0.02), st.floats(1e-5, 0.01), st.floats(-0.02, 0.02),
    st.tuples(st.floats(-1, 1), st.floats(-1, -1e-6), st.floats(-1, 1)), st.floats(0, 5),
)  # fmt: skip
def test_the_force_does_no_positive_work_while_the_tip_moves_in(x, depth, z, vel, damping):
    w = World([box([0.06, 0.06, 0.06])], damping=damping)
    w.start([x, 0.04, z])
    out = w.tick([x, 0.03 - depth, z], vel)
    f, flags = safe(out[:3], vel=vel)
    assert np.dot(f, vel) <= 1e-15


def test_damping_opposes_the_normal_velocity_only():
    w = World([box([0.06, 0.06, 0.06])], damping=2.0)
    w.start([0.0, 0.04, 0.0])
    out = w.tick([0.0, 0.029, 0.0], [0.3, -0.1, 0.0])
    np.testing.assert_allclose(out[:3], [0.0, K * 0.001 + 2.0 * 0.1, 0.0], atol=1e-9)
    # Moving out fast: damping would pull the tip in; a surface only pushes.
    out = w.tick([0.0, 0.0295, 0.0], [0.0, 1.0, 0.0])
    assert out[1] == 0.0


# --- field effects ----------------------------------------------------------------------------


def effect(kind, center=(0, 0, 0), radius=0.0, gain=0.0, max_force=10.0, obj=0):
    e = np.zeros(L.N_EFFECT)
    e[L.EF.type] = kind
    e[L.EF.center : L.EF.center + 3] = center
    e[L.EF.radius], e[L.EF.gain], e[L.EF.max_force], e[L.EF.object] = radius, gain, max_force, obj
    return e


def test_viscous_region_spring_anchor_and_magnet():
    far = box([0.01, 0.01, 0.01], center=(0.5, 0.5, 0.5))
    w = World([far], effects=[effect(L.EFFECT_VISCOUS, radius=0.05, gain=2.0)])
    w.start([0.0, 0.0, 0.0])
    np.testing.assert_allclose(w.tick([0.01, 0, 0], [0.1, -0.2, 0.0])[:3], [-0.2, 0.4, 0.0])
    assert np.all(w.tick([0.1, 0, 0], [0.1, 0, 0])[:3] == 0)  # outside the region

    w = World([far], effects=[effect(L.EFFECT_SPRING, center=(0.01, 0, 0), gain=100.0, max_force=1.5)])
    w.start([0.0, 0.0, 0.0])
    np.testing.assert_allclose(w.tick([0.0, 0.0, 0.0])[:3], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(w.tick([-0.1, 0.0, 0.0])[:3], [1.5, 0.0, 0.0])  # capped

    target = box([0.04, 0.04, 0.04])  # top at y = 0.02
    w = World([target], effects=[effect(L.EFFECT_MAGNET, radius=0.01, gain=200.0, max_force=1.0)])
    w.start([0.0, 0.025, 0.0])
    np.testing.assert_allclose(w.tick([0.0, 0.025, 0.0])[:3], [0.0, -1.0, 0.0])  # 5 mm away: 200 N/m x 5 mm
    w.start([0.0, 0.04, 0.0])
    assert np.all(w.tick([0.0, 0.04, 0.0])[:3] == 0)  # beyond the snap distance


# --- the cover ------------------------------------------------------------------------------


#: Twelve boxes and spheres 30 mm apart on a grid, for the cover's property test.
SCATTERED = [box([0.02, 0.02, 0.02], (0.03 * i, 0.03 * j, 0.0)) if (i + j) % 2 else
             trimesh.creation.icosphere(2, radius=0.012).apply_translation((0.03 * i, 0.03 * j, 0.0))
             for i in range(4) for j in range(3)]  # fmt: skip
SCATTERED_WORLD = World(SCATTERED, mu_s=0.4, mu_d=0.3)
coordinate = st.floats(-0.02, 0.11)


@settings(max_examples=300, deadline=None)
@given(st.tuples(coordinate, coordinate, st.floats(-0.03, 0.03)), st.tuples(*[st.floats(-0.03, 0.03)] * 3),
       st.floats(0.0, 0.006), st.floats(0.002, 0.05), st.integers(0, 3))  # fmt: skip
def test_objects_near_a_cover_that_holds_the_reach_give_the_tick_of_the_whole_scene(proxy, move, max_slide, radius, ticks):
    """The near objects, by trimesh's distance (an independent count), within a cover centred on
    the proxy: whenever ``covered`` says the tick's reach is inside it, the tick on them equals the
    tick on every object, bit for bit; and ``covered`` holds exactly when the reach ball fits."""
    w = SCATTERED_WORLD
    proxy, goal = np.array(proxy), np.array(proxy) + np.array(move)
    cover = np.array([*proxy, radius])
    distance = np.array([trimesh.proximity.closest_point(m, proxy[None])[1][0] for m in SCATTERED])
    near = np.flatnonzero(distance < radius).astype(np.int64)
    reach = np.linalg.norm(goal - proxy) + max_slide
    assert rf.covered(proxy, goal, max_slide, cover) == (reach + rf.REACH_SLACK <= radius)
    if not rf.covered(proxy, goal, max_slide, cover):
        return
    # A few ticks from a proxy in free space, the goal pressing on: contact, sliding, friction.
    state_all, state_near = rf.new_state(proxy), rf.new_state(proxy)
    out_all, out_near = np.empty(rf.N_OUT), np.empty(rf.N_OUT)
    for _ in range(ticks + 1):
        world = rf.World(w.mesh, w.materials, w.effects, 0)
        rf.render(goal, np.zeros(3), world, w.near, len(w.near), max_slide, state_all, out_all)
        rf.render(goal, np.zeros(3), world, near, len(near), max_slide, state_near, out_near)
        np.testing.assert_array_equal(out_all, out_near)
        np.testing.assert_array_equal(state_all, state_near)
        if not rf.covered(state_all[rf.ST.proxy : rf.ST.proxy + 3], goal, max_slide, cover):
            break


# --- safety -----------------------------------------------------------------------------------

finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=1000, deadline=None)
@given(st.tuples(finite_or_not, finite_or_not, finite_or_not), st.tuples(finite_or_not, finite_or_not, finite_or_not),
       st.integers(0, 0xFFF), st.floats(0, 1))  # fmt: skip
def test_safe_force_never_exceeds_the_limit(f, v, upstream, gain):
    out, flags = safe(f, vel=v, flags=upstream, gain=gain)
    assert np.all(np.isfinite(out))
    assert np.linalg.norm(out) <= MAX_FORCE
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(v))):
        assert flags & faults.NONFINITE and np.all(out == 0)
    if flags & faults.ZEROING:
        assert np.all(out == 0)


def test_clamp_keeps_direction_and_faults_zero_at_once():
    out, flags = safe([30.0, -40.0, 0.0])
    np.testing.assert_allclose(out, [0.6 * 3.3, -0.8 * 3.3, 0.0], rtol=1e-12)
    assert flags & faults.CLAMPED
    out, flags = safe([1.0, 0.0, 0.0], vel=[5.0, 0.0, 0.0], max_velocity=1.0)
    assert np.all(out == 0) and flags & faults.VELOCITY_LIMIT
    for bit in (faults.DRIVER_ERROR, faults.GEOMETRY_STALE, faults.OVERRUN, faults.EDGE_DEAD):
        out, flags = safe([1.0, 0.0, 0.0], flags=bit)
        assert np.all(out == 0) and flags & bit


def test_ramps_in_after_a_fault_and_out_on_shutdown():
    params = safety_params(MAX_FORCE, 10.0, 0.1, 0.02, DT)  # 100 ticks in, 20 ticks out
    state = np.zeros(N_SAFETY_STATE)
    out = np.empty(3)
    z = np.zeros(3)
    mags = []
    for _ in range(120):
        apply_safety(np.array([1.0, 0, 0]), z, z, 0, params, state, out)
        mags.append(out[0])
    np.testing.assert_allclose(mags[:100], np.arange(1, 101) / 100)
    assert mags[-1] == 1.0
    apply_safety(np.array([1.0, 0, 0]), z, z, faults.DRIVER_ERROR, params, state, out)
    assert out[0] == 0.0
    apply_safety(np.array([1.0, 0, 0]), z, z, 0, params, state, out)
    assert out[0] == pytest.approx(0.01)  # ramping in again from zero
    state[0] = 1.0
    down = []
    for _ in range(25):
        apply_safety(np.array([1.0, 0, 0]), z, z, faults.SHUTDOWN, params, state, out)
        down.append(out[0])
    assert down[0] == pytest.approx(0.95) and down[19] == 0.0 and all(np.diff(down) <= 0)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 20.0), min_size=1, max_size=300), st.floats(0.05, 2.0), st.floats(0.001, 1.0))
def test_the_heat_of_the_force_never_passes_the_continuous_limit(magnitudes, continuous, thermal_time):
    params = safety_params(MAX_FORCE, 10.0, 0.0, 0.0, DT, continuous, thermal_time)
    alpha = min(1.0, DT / thermal_time)
    state, out, z = np.zeros(N_SAFETY_STATE), np.empty(3), np.zeros(3)
    heat = 0.0
    for m in magnitudes:
        apply_safety(np.array([0.6 * m, 0.0, -0.8 * m]), z, z, 0, params, state, out)
        f = np.linalg.norm(out)
        heat += alpha * (f * f - heat)  # the filter again, here in numpy
        assert f <= MAX_FORCE and heat <= continuous**2 * (1 + 1e-9)
    assert state[SS.heat] == pytest.approx(heat, rel=1e-9, abs=1e-15)


def test_a_cool_device_takes_a_peak_and_a_sustained_press_settles_at_the_continuous_force():
    params = safety_params(MAX_FORCE, 10.0, 0.0, 0.0, DT, 0.88, 0.5)
    state, out, z = np.zeros(N_SAFETY_STATE), np.empty(3), np.zeros(3)
    for _ in range(20):  # 20 ms at 3 N: well within the heat budget
        flags = apply_safety(np.array([0.0, 3.0, 0.0]), z, z, 0, params, state, out)
        assert out[1] == 3.0 and not flags & faults.CLAMPED
    for _ in range(3000):  # 3 s at 2 N asked: six time constants
        flags = apply_safety(np.array([0.0, 2.0, 0.0]), z, z, 0, params, state, out)
    assert flags & faults.CLAMPED and out[1] == pytest.approx(0.88, rel=1e-3)
    for _ in range(3000):  # a fault's zero force lets the motors cool
        apply_safety(np.array([0.0, 2.0, 0.0]), z, z, faults.DRIVER_ERROR, params, state, out)
    assert state[SS.heat] < 0.01 * 0.88**2


# --- passivity --------------------------------------------------------------------------------


def sampled_wall(stiffness, controller, ticks=3000, dt=DT, max_damping=50.0):
    """A wall whose force is computed from the position at each tick and held for the period while
    the tip oscillates through it: zero-order hold makes it generate energy. Returns (observed
    energy, forces sent). Without the controller the observer still runs (max_damping = 0)."""
    t = np.arange(ticks) * dt
    x = -0.002 - 0.002 * np.sin(2 * np.pi * 8 * t)  # inside the wall (x < 0), 8 Hz
    v = -0.002 * 2 * np.pi * 8 * np.cos(2 * np.pi * 8 * t)
    state = np.zeros(N_PASSIVITY_STATE)
    energy, forces = [], []
    held = 0.0
    for i in range(ticks):
        f = np.array([held, 0.0, 0.0])  # computed from the last sample, as a 1-tick-late device
        passivity_control(f, np.array([x[i], 0.0, 0.0]), np.array([v[i], 0.0, 0.0]), dt, max_damping if controller else 0.0, state)
        passivity_scene(f, state)
        passivity_applied(f, f, state)
        energy.append(state[0])
        forces.append(f[0])
        held = -stiffness * x[i]
    return np.array(energy), np.array(forces)


def test_passivity_observer_sees_a_sampled_wall_generate_energy_and_the_controller_stops_it():
    e_off, f_off = sampled_wall(5000.0, controller=False)
    assert e_off[-1] < -1e-4  # active: it gave the operator energy
    e_on, f_on = sampled_wall(5000.0, controller=True, max_damping=1e9)
    assert e_on[-1] > -1e-6 and e_on.min() > 0.05 * e_off.min()
    assert np.any(f_on != f_off)
    # Bounded by a device's damping limit, it still removes most of the generated energy.
    e_capped, _ = sampled_wall(5000.0, controller=True, max_damping=5.0)
    assert e_capped.min() > 0.5 * e_off.min()


def test_passivity_controller_leaves_a_passive_damper_alone():
    state = np.zeros(N_PASSIVITY_STATE)
    x = 0.0
    for i in range(1000):
        v = np.array([math.sin(i * 0.01), 0.0, 0.0])
        x += v[0] * DT
        f = -2.0 * v
        expect = f.copy()
        assert passivity_control(f, np.array([x, 0.0, 0.0]), v, DT, 5.0, state) == 0.0
        passivity_scene(f, state)
        passivity_applied(f, f, state)
        np.testing.assert_array_equal(f, expect)
    assert state[0] > 0
