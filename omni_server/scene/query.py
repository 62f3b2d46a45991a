"""Local geometry: the scene's triangles near the proxy, found with FCL, copied into fixed arrays.

FCL finds candidate triangles (a sphere collide against each object's BVH; ``contact.b2`` is the
triangle index); the rendering kernel does the exact geometry. python-fcl holds the GIL, so this
runs on the scene thread, never on the servo thread (DESIGN.md section 3).
"""

from __future__ import annotations

import fcl
import numpy as np

from ..rendering.layout import COVER_A, COVER_B, COVER_RADIUS, N_COVER


class LocalGeometry:
    """Fixed-capacity triangle buffers handed to the rendering kernel (layout: rendering/layout.py).

    ``count`` rows are in use; they hold every scene triangle within ``cover[COVER_RADIUS]`` (m) of
    the segment ``cover[COVER_A]``-``cover[COVER_B]`` (m): a capsule around the proxy and the tip.
    Where more than ``capacity`` triangles are that near (a dense mesh), the query narrows the
    capsule until they fit and sets ``truncated``: the cover is always honest, and the kernel
    fails safe if the tip leaves it before the next refresh.
    """

    def __init__(self, capacity: int = 256):
        self.capacity = capacity
        self.tris = np.zeros((capacity, 3, 3))
        self.normals = np.zeros((capacity, 3))
        self.tri_obj = np.zeros(capacity, dtype=np.int32)
        self.two_sided = np.zeros(capacity, dtype=np.bool_)
        self.cover = np.zeros(N_COVER)
        self.count = 0
        self.truncated = False


class LocalQuery:
    """Answers "which triangles are near here?" for one scene, reusing its FCL request objects."""

    def __init__(self, scene, capacity: int = 256):
        self.scene = scene
        self.capacity = capacity
        # One contact more than fits tells "too many" apart from "exactly full".
        self._request = fcl.CollisionRequest(num_max_contacts=capacity + 1, enable_contact=True)
        lo = np.array([scene.tris[a:b].reshape(-1, 3).min(axis=0) for a, b in zip(scene.tri_offset[:-1], scene.tri_offset[1:])])
        hi = np.array([scene.tris[a:b].reshape(-1, 3).max(axis=0) for a, b in zip(scene.tri_offset[:-1], scene.tri_offset[1:])])
        self._lo, self._hi = lo, hi
        self._fits = np.inf  # the last radius that had to shrink to fit the capacity (m)

    def candidates(self, a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
        """Global indices (sorted, unique) of the scene triangles within ``radius`` of segment a-b."""
        lo, hi = np.minimum(a, b) - radius, np.maximum(a, b) + radius
        near = np.all((self._lo <= hi) & (self._hi >= lo), axis=1)
        probe = _capsule(a, b, radius)
        found = []
        for i in np.flatnonzero(near):
            result = fcl.CollisionResult()
            fcl.collide(probe, self.scene.fcl_objects[i], self._request, result)
            offset = self.scene.tri_offset[i]
            # python-fcl reports the mesh as o1 whichever order the objects are passed in.
            found.extend(offset + (c.b1 if isinstance(c.o1, fcl.BVHModel) else c.b2) for c in result.contacts)
        return np.unique(np.asarray(found, dtype=np.int64))

    def fill(self, a, b, radius: float, out: LocalGeometry) -> int:
        """Write the triangles within ``radius`` of the segment a-b into ``out``; returns the count."""
        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        # Start a little above the radius that fit last time, so a steady query costs one collide.
        r = min(radius, 1.25 * self._fits)
        for _ in range(16):
            idx = self.candidates(a, b, r)
            if len(idx) <= out.capacity:
                break
            r *= 0.5  # FCL stopped at num_max_contacts: nearer triangles may be unreported
        else:
            idx, r = idx[:0], 0.0  # cannot fit: cover nothing, and the kernel fails safe
        self._fits = r if r < radius else np.inf
        out.truncated = r < radius
        n = len(idx)
        s = self.scene
        out.tris[:n], out.normals[:n], out.tri_obj[:n], out.two_sided[:n] = s.tris[idx], s.normals[idx], s.tri_obj[idx], s.two_sided[idx]
        out.cover[COVER_A : COVER_A + 3], out.cover[COVER_B : COVER_B + 3], out.cover[COVER_RADIUS] = a, b, r
        out.count = n
        return n


def _capsule(a: np.ndarray, b: np.ndarray, radius: float) -> fcl.CollisionObject:
    """An FCL capsule (or sphere, when a = b) of ``radius`` around the segment a-b."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    center = 0.5 * (a + b)
    if length < 1e-9:
        return fcl.CollisionObject(fcl.Sphere(radius), fcl.Transform(center))
    z = axis / length  # FCL capsules lie along their local z
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    rot = np.stack([x, np.cross(z, x), z], axis=1)
    return fcl.CollisionObject(fcl.Capsule(radius, length), fcl.Transform(rot, center))
