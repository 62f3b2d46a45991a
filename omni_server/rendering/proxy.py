"""The surface proxy (god-object, Zilles & Salisbury 1995): a point that follows the tip in free
space and never passes through a surface, sliding along up to three constraint planes.

Each tick it moves from where it was toward the tip (the goal). Every surface it would cross
becomes a constraint plane, offset by ``SKIN`` to the proxy's side; the next subgoal is the point
nearest the goal on the active planes. Constraints the goal no longer presses on are released, so
the proxy slides off convex edges and settles into concave edges (two planes) and corners (three).

Every triangle of the objects it is handed is in their trees (``bvh.py``), so a move sees every
surface of them it would cross, however long it is. The caller hands it every object with
surface within the proxy's reach this tick (``force.covered``): all of them, or the scene
thread's near ones when their cover holds that reach.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .bvh import first_crossing
from .geometry import axpy, dot, norm, project_on_planes, sub, vec

#: The proxy rests this far (m) on the free side of a surface, so it never starts a segment on one.
#: It adds at most stiffness x SKIN (< 1e-9 N for stiffness < 1000 N/m) to the force.
SKIN = 1e-12
#: How far short of a crossing the proxy stops along its move (m), before it goes onto the plane.
BACKOFF = 8 * SKIN
MAX_CONSTRAINTS = 3
MAX_ITERATIONS = 8
#: Slack (m) when checking that a subgoal is on the free side of every active plane.
PLANE_SLACK = 1e-13


@njit(cache=True, nogil=True, inline="always")
def _keep(a, idx, size):
    """``a[:size] = a[idx[:size]]`` for ``size`` <= 3 distinct indices, each read before any write
    (an index may name a slot that is also filled)."""
    last = size - 1
    v0, v1, v2 = a[idx[0]], a[idx[min(1, last)]], a[idx[min(2, last)]]
    a[0] = v0
    if size > 1:
        a[1] = v1
    if size > 2:
        a[2] = v2


@njit(cache=True, nogil=True)
def _subgoal(goal, nx, ny, nz, d, tri, nact, fallback):
    """Project the goal on the smallest subset of active planes that includes the newest one and
    leaves the result on the free side of all of them; drop the others. Returns (target, nact)."""
    newest = nact - 1
    idx = np.empty(3, dtype=np.int64)
    # Candidate subsets, newest plane always in: {new}, {new, 0}, {new, 1}, {0, 1, new}.
    for size in range(1, nact + 1):
        for other in range(newest if size == 2 else 1):
            idx[0] = newest
            if size == 2:
                idx[1] = other
            elif size == 3:
                idx[1], idx[2] = 0, 1
            x, ok = project_on_planes(goal, nx, ny, nz, d, idx, size)
            if not ok:
                continue
            free = True
            for j in range(nact):
                if nx[j] * x[0] + ny[j] * x[1] + nz[j] * x[2] - d[j] < -PLANE_SLACK:
                    free = False
            if not free:
                continue
            # Keep only the chosen planes, in slots 0..size-1.
            for a in (nx, ny, nz, d):
                _keep(a, idx, size)
            _keep(tri, idx, size)
            return x, size
    return fallback, nact


@njit(cache=True, nogil=True)
def solve_proxy(proxy, goal, mesh, objects, n_objects, max_slide, constraints):
    """Move the proxy toward the goal without crossing any triangle of ``objects[:n_objects]`` in
    ``mesh`` (bvh.Mesh). Along surfaces it moves at most ``max_slide`` m in all: a tip far beyond a convex
    object projects onto a tangent plane far away, and an unbounded slide would carry the proxy
    around the object in one tick, so it would forget the side the tip came in by.

    proxy, goal: 3-tuples (m). constraints: (MAX_CONSTRAINTS, 5) float64 output, one active
    plane per row: unit normal toward the free side (3), offset d with n . x = d (m), triangle index.
    Every point it visits is within |goal - proxy| + max_slide (plus SKIN-sized offsets) of ``proxy``.
    Returns (new proxy 3-tuple, number of active constraints).
    """
    nx, ny, nz, d = np.empty(4), np.empty(4), np.empty(4), np.empty(4)
    tri = np.empty(4, dtype=np.int64)
    p = proxy
    target = goal
    nact = 0
    budget = max_slide
    for _ in range(MAX_ITERATIONS):
        if nact > 0:
            step = sub(target, p)
            length = norm(step)
            if length > budget:
                target = axpy(budget / length, step, p)
            budget -= min(length, budget)
        i, t, side = first_crossing(p, target, mesh, objects, n_objects)
        if i < 0:
            p = target
            if nact > 0 and first_crossing(p, goal, mesh, objects, n_objects)[0] < 0:
                p, nact = goal, 0  # the goal is free again: release all
            break
        n = (side * mesh.normals[i, 0], side * mesh.normals[i, 1], side * mesh.normals[i, 2])
        offset = dot(n, vec(mesh.tris[i, 0])) + SKIN
        # Stop BACKOFF short of the crossing: where two surfaces meet (a groove, a crease), the
        # crossing of the first is on the second too, and there the proxy would sit on its plane,
        # not on its free side, and pass through it on the next move.
        step = sub(target, p)
        hit = axpy(max(0.0, t - BACKOFF / norm(step)), step, p)
        p = axpy(offset - dot(n, hit), n, hit)  # onto the offset plane, exactly
        if nact == MAX_CONSTRAINTS:
            break  # pinned in a corner: stay at the crossing
        nx[nact], ny[nact], nz[nact], d[nact], tri[nact] = n[0], n[1], n[2], offset, i
        nact += 1
        target, nact = _subgoal(goal, nx, ny, nz, d, tri, nact, p)
    for c in range(nact):
        constraints[c, 0], constraints[c, 1], constraints[c, 2] = nx[c], ny[c], nz[c]
        constraints[c, 3], constraints[c, 4] = d[c], tri[c]
    return p, nact
