"""One rendering tick: proxy, the paper's penalty force with damping, Coulomb friction, field effects.

Section IV of the seed paper: the reaction force is a penalty spring (Hooke's law) between the
surface and the tip, here F = k (proxy - tip) - b v_n, with the proxy from ``proxy.py``. Friction
acts on the proxy (stick/slip): the tangential force is at most mu_s F_n while sticking and
mu_d F_n while sliding.

Arrays (see ``layout.py``): the scene ``mesh`` (bvh.Mesh) and ``objects[:n_objects]``, every
object with surface in the proxy's reach this tick (``covered`` says when the scene thread's near
objects are enough). ``state`` (N_STATE,) persists between ticks; ``out`` (N_OUT,) receives the
result.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from .. import faults
from ..words import Layout, f8
from .bvh import Mesh, first_crossing, nearest_on_object
from .geometry import axpy, dot, norm, scale, sub, vec
from .layout import (COVER, EF, EFFECT_MAGNET, EFFECT_SPRING, EFFECT_VISCOUS, MAT)
from .proxy import MAX_CONSTRAINTS, solve_proxy

#: Room (m) for the offsets the proxy takes besides its moves (SKIN, BACKOFF), and more.
REACH_SLACK = 1e-6

STATE = Layout("RenderState",
               f8("proxy", "the proxy (m)", 3),
               f8("sliding", "1 while the proxy slid on the last tick"),
               f8("contact", "1 while in contact on the last tick"))  # fmt: skip
ST = STATE.at
N_STATE = STATE.size

OUTPUT = Layout("RenderOutput",
                f8("force", "the rendered force (N)", 3),
                f8("proxy", "the proxy (m)", 3),
                f8("normal", "the contact normal (zero out of contact)", 3),
                f8("object", "the touched object's index, -1 for none"),
                f8("constraints", "the surfaces holding the proxy"),
                f8("depth", "penetration depth (m)"),
                f8("flags", "fault and safety bits (faults.py)"))  # fmt: skip
OUT = OUTPUT.at
N_OUT = OUTPUT.size


def new_state(tip) -> np.ndarray:
    """Rendering state with the proxy at the tip, out of contact."""
    s = np.zeros(N_STATE)
    s[ST.proxy : ST.proxy + 3] = tip
    return s


@njit(cache=True, nogil=True)
def _capped(f, max_force):
    m = norm(f)
    return scale(f, max_force / m) if m > max_force else f


@njit(cache=True, nogil=True)
def effects_force(goal, vel, effects, n_effects, mesh):
    """Sum of the scene's field effects at the tip (N): viscous regions, spring anchors, magnets."""
    f = (0.0, 0.0, 0.0)
    for e in range(n_effects):
        kind = int(effects[e, EF.type])
        c = (effects[e, EF.center], effects[e, EF.center + 1], effects[e, EF.center + 2])
        r, gain, cap = effects[e, EF.radius], effects[e, EF.gain], effects[e, EF.max_force]
        if kind == EFFECT_VISCOUS:
            if norm(sub(goal, c)) < r:
                f = axpy(1.0, _capped(scale(vel, -gain), cap), f)
        elif kind == EFFECT_SPRING:
            if r == 0.0 or norm(sub(goal, c)) < r:
                f = axpy(1.0, _capped(scale(sub(goal, c), -gain), cap), f)
        elif kind == EFFECT_MAGNET:
            # Pull toward the nearest point of the object within the snap distance.
            best, best_d = nearest_on_object(goal, r, mesh, int(effects[e, EF.object]))
            if best_d < r:
                f = axpy(1.0, _capped(scale(sub(best, goal), gain), cap), f)
    return f


@njit(cache=True, nogil=True)
def covered(proxy, goal, max_slide, cover) -> bool:
    """Whether everything the proxy can reach this tick lies in ``cover`` (layout.N_COVER,): the
    ball around ``proxy`` (3,) m of radius |goal - proxy| + ``max_slide`` (m), which holds every
    point ``proxy.solve_proxy`` visits, its friction's included. Then the objects complete in the
    cover give the same tick as the whole scene, bit for bit (bvh.first_crossing)."""
    c = (cover[COVER.center], cover[COVER.center + 1], cover[COVER.center + 2])
    p = (proxy[0], proxy[1], proxy[2])
    reach = norm(sub((goal[0], goal[1], goal[2]), p)) + max_slide + REACH_SLACK
    return norm(sub(p, c)) + reach <= cover[COVER.radius]


class World(NamedTuple):
    """What the tip is rendered against: the scene's ``mesh`` (bvh.Mesh), its ``materials``
    (n_objects, N_MATERIAL) and ``effects`` (>= n_effects, N_EFFECT), of which ``n_effects`` count."""

    mesh: Mesh
    materials: np.ndarray
    effects: np.ndarray
    n_effects: int


@njit(cache=True, nogil=True, inline="always")
def render(goal_arr, vel_arr, world, objects, n_objects, max_slide, state, out):
    """One tick. goal_arr: tip position (3,) m; vel_arr: tip velocity (3,) m/s; ``world`` a World,
    of whose objects ``objects[:n_objects]`` may be touched; max_slide: the farthest (m) the proxy
    may slide along surfaces this tick (proxy.solve_proxy); ``state`` (N_STATE,) and ``out``
    (N_OUT,) as ST and OUT say."""
    mesh, materials, effects, n_effects = world
    goal, vel = vec(goal_arr), vec(vel_arr)
    prev = (state[ST.proxy], state[ST.proxy + 1], state[ST.proxy + 2])
    out[:] = 0.0
    out[OUT.object] = -1.0
    constraints = np.empty((MAX_CONSTRAINTS, 5))
    p, nact = solve_proxy(prev, goal, mesh, objects, n_objects, max_slide, constraints)
    f = (0.0, 0.0, 0.0)
    flags = 0
    if nact > 0:
        n = (constraints[0, 0], constraints[0, 1], constraints[0, 2])
        tri = int(constraints[0, 4])
        obj = mesh.tri_obj[tri]
        k = materials[obj, MAT.stiffness]
        depth = dot(n, sub(p, goal))
        sliding = state[ST.sliding] != 0.0
        if nact == 1 and state[ST.contact] != 0.0:
            p, sliding = _friction(p, prev, n, constraints[0, 3], depth, materials[obj, MAT.static_friction],
                                   materials[obj, MAT.dynamic_friction], sliding, mesh, objects, n_objects)  # fmt: skip
        else:
            sliding = False
        spring = sub(p, goal)
        if nact > 1:
            m = norm(spring)
            n = scale(spring, 1.0 / m) if m > 0.0 else n
            depth = m
        f = scale(spring, k)
        f = axpy(-materials[obj, MAT.damping] * dot(vel, n), n, f)
        fn = dot(f, n)
        if fn < 0.0:
            f = axpy(-fn, n, f)  # a surface pushes, it never pulls the tip in
        out[OUT.normal], out[OUT.normal + 1], out[OUT.normal + 2] = n
        out[OUT.object] = obj
        out[OUT.depth] = depth
        flags |= faults.CONTACT
        state[ST.sliding] = 1.0 if sliding else 0.0
    else:
        state[ST.sliding] = 0.0
    f = axpy(1.0, effects_force(goal, vel, effects, n_effects, mesh), f)
    state[ST.proxy], state[ST.proxy + 1], state[ST.proxy + 2] = p
    state[ST.contact] = 1.0 if nact > 0 else 0.0
    out[OUT.force], out[OUT.force + 1], out[OUT.force + 2] = f
    out[OUT.proxy], out[OUT.proxy + 1], out[OUT.proxy + 2] = p
    out[OUT.constraints] = nact
    out[OUT.flags] = flags


@njit(cache=True, nogil=True)
def _friction(p_free, prev, n, offset, depth, mu_s, mu_d, sliding, mesh, objects, n_objects):
    """Coulomb stick/slip on the proxy. The frictionless proxy p_free and the previous proxy,
    both on the constraint plane (n, offset), differ by the tangential stretch of a spring of the
    surface's stiffness, so the tangential force is k |stretch| and the normal force k depth:
    keeping |stretch| <= mu depth bounds the tangential/normal ratio by mu. Returns (proxy, sliding)."""
    anchor = axpy(offset - dot(n, prev), n, prev)  # the previous proxy, back on today's plane
    stretch = sub(anchor, p_free)
    dist = norm(stretch)
    mu = mu_d if sliding else mu_s
    if dist <= mu * depth:
        candidate, sliding = anchor, False
    else:
        candidate, sliding = axpy(mu_d * depth / dist, stretch, p_free), True
    if first_crossing(p_free, candidate, mesh, objects, n_objects)[0] >= 0:
        return p_free, sliding  # the stuck point is behind another surface: let it slip
    return candidate, sliding
