"""Local geometry: the scene's triangles near the proxy, copied into fixed arrays for the kernel.

``Scene.broadphase`` finds them (FCL for the objects within reach, an exact cluster scan for their
triangles); the rendering kernel does the exact proxy geometry. python-fcl holds the GIL, so this
runs on the scene thread, never on the servo thread (DESIGN.md section 3).
"""

from __future__ import annotations

import numpy as np

from ..rendering.layout import COVER_CENTER, COVER_RADIUS, N_COVER


class LocalGeometry:
    """Fixed-capacity triangle buffers handed to the rendering kernel (layout: rendering/layout.py).

    ``count`` rows are in use; they hold every scene triangle within ``cover[COVER_RADIUS]`` (m) of
    ``cover[COVER_CENTER]`` (m), the proxy at query time. Where more than ``capacity`` triangles are
    that near (a dense mesh), the query keeps the nearest, shrinks the sphere to the nearest one
    left out and sets ``truncated``: the cover is always honest, and the kernel fails safe if the
    free tip outruns it.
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
    """Answers "which triangles are near here?" for one scene (through its ``broadphase``)."""

    def __init__(self, scene, capacity: int = 256):
        self.scene = scene
        self.capacity = capacity

    def fill(self, center, radius: float, out: LocalGeometry) -> int:
        """Write the triangles within ``radius`` of ``center`` into ``out``; returns the count."""
        center = np.asarray(center, dtype=np.float64)
        n, covered = self.scene.broadphase.fill(center, radius, out.tris, out.normals, out.tri_obj, out.two_sided)
        out.truncated = covered < radius
        out.cover[COVER_CENTER : COVER_CENTER + 3], out.cover[COVER_RADIUS] = center, covered
        out.count = n
        return n
