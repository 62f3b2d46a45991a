"""Memory shared between the nogil servo loop and the Python threads around it.

* ``Ring``: single-producer ring of tick records. The loop writes a record, then publishes it by
  advancing ``head``; a consumer copies what is new and learns how many records it missed.
* ``GeometryExchange``: the scene thread's word on the geometry (which objects are near, the cover
  they are complete in, materials, effects, which mesh), behind a seqlock. The loop copies it into
  its own buffer only when a new, untorn version is there (the two buffers of a seqlock double
  buffer), so the scene thread never waits and the loop never sees a torn write.
* ``MeshArena``: two slots for whole scene meshes. A scene swap writes the slot the loop is not
  rendering on, and only then names it in the exchange.

x86 and ARM keep a thread's stores ordered only up to the compiler; ``fence()`` stops both.
"""

from __future__ import annotations

import mmap
from typing import NamedTuple

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

from ..rendering.bvh import N_TREE, Mesh, nodes_for
from ..rendering.layout import N_COVER, N_EFFECT, N_MATERIAL
from ..words import Layout, Words, copy_into, f8, i8
from .record import TICK_DTYPE, WORDS


@intrinsic
def _fence(typingctx):
    def codegen(context, builder, signature, args):
        builder.fence("seq_cst")
        return context.get_dummy_value()

    return types.void(), codegen


@njit(cache=True, nogil=True, inline="always")
def fence():
    """A full memory barrier, for the compiler and the CPU."""
    _fence()


class RingArrays(NamedTuple):
    """The ring as the loop writes it: two views of the records' words, and the head."""

    f8: np.ndarray
    i8: np.ndarray
    head: np.ndarray


class Ring:
    """``capacity`` tick records; ``head[0]`` counts the records ever written."""

    def __init__(self, capacity: int = 1 << 16):
        self.capacity = capacity
        # A mapping of its own: pages from the heap may be resident already, or may not.
        self._map = mmap.mmap(-1, capacity * WORDS * 8)
        self._raw = np.frombuffer(self._map, dtype=np.int64)
        self.i8 = self._raw.reshape(capacity, WORDS)
        self.f8 = self._raw.view(np.float64).reshape(capacity, WORDS)
        self.records = self._raw.view(TICK_DTYPE)
        self.head = np.zeros(1, dtype=np.int64)
        self.arrays = RingArrays(self.f8, self.i8, self.head)

    def prefault(self) -> None:
        """Touch every page now, so the loop's first lap of the ring takes no page faults: with
        transparent huge pages one fault zeroes 2 MB, longer than a period."""
        self._raw.fill(0)

    def reader(self, start: int | None = None) -> RingReader:
        """A consumer starting at record ``start`` (default: the next one written)."""
        return RingReader(self, int(self.head[0]) if start is None else start)


class RingReader:
    """One consumer's cursor. ``missed`` counts records overwritten before it read them."""

    def __init__(self, ring: Ring, cursor: int):
        self.ring, self.cursor, self.missed = ring, cursor, 0

    def drain(self) -> np.ndarray:
        """Copy out the records written since the last call (oldest first)."""
        ring = self.ring
        head = int(ring.head[0])
        oldest = head - ring.capacity
        if self.cursor < oldest:
            self.missed += oldest - self.cursor
            self.cursor = oldest
        end = head
        a, n = self.cursor % ring.capacity, end - self.cursor
        # A slice of the words, not a gather, viewed as records after the copy: a reader woken
        # each tick copies one record, and a copy of structured records takes 5x as long.
        words = ring.i8[a : a + n].copy() if a + n <= ring.capacity else np.concatenate((ring.i8[a:], ring.i8[: a + n - ring.capacity]))
        out = words.reshape(-1).view(TICK_DTYPE)
        # Records the producer lapped while we copied are torn: drop and count them.
        lapped = int(ring.head[0]) - ring.capacity - self.cursor
        if lapped > 0:
            out = out[lapped:]
            self.missed += lapped
        self.cursor = end
        return out


@njit(cache=True, nogil=True)
def ring_publish(head):
    fence()  # the record's stores land before the head that announces it
    head[0] += 1


#: Geometry exchange meta words.
GEOMETRY_META = Layout("GeometryMeta",
                       i8("seq", "seqlock sequence: odd while the writer is mid-update"),
                       i8("n_near", "objects in ``near``: every object with surface in the cover"),
                       i8("stamp_ns", "CLOCK_MONOTONIC of the refresh"),
                       i8("n_objects", "material rows"),
                       i8("n_effects", "effect rows"),
                       i8("version", "scene version: bumps on every scene swap"),
                       i8("source", "the tick whose proxy centred the cover (-1: the startup proxy, -2: none yet)"),
                       i8("slot", "the MeshArena slot that holds this version's mesh"),
                       f8("cover", "the sphere the near objects are complete in (rendering.layout)", N_COVER))  # fmt: skip
GM = GEOMETRY_META.at
N_GM = GEOMETRY_META.size


class GeometrySlots(NamedTuple):
    """Copies of the exchange's words, the slot as leading axis: meta (GEOMETRY_META), the near
    objects' indices, material rows (rendering/layout.py MATERIAL) and effect rows (EFFECT)."""

    meta: Words
    near: np.ndarray
    materials: np.ndarray
    effects: np.ndarray


def geometry_slots(slots: int, max_objects: int, max_effects: int) -> GeometrySlots:
    g = GeometrySlots(GEOMETRY_META.new((slots,)), np.zeros((slots, max_objects), dtype=np.int64),
                      np.zeros((slots, max_objects, N_MATERIAL)), np.zeros((slots, max(1, max_effects), N_EFFECT)))  # fmt: skip
    g.meta.i8[:, GM.source] = -2
    return g


class SceneView(NamedTuple):
    """What one tick renders: one slot's meta words (a Words row), the scene's whole mesh
    (rendering/bvh.py), the slot's near objects, ``every`` object's index (0, 1, ...: at least
    ``meta`` n_objects of them), and the slot's materials and effects."""

    meta: Words
    mesh: Mesh
    near: np.ndarray
    every: np.ndarray
    materials: np.ndarray
    effects: np.ndarray


class Geometry(NamedTuple):
    """The loop's view of the scene: the exchange's ``shared`` slot (written by the scene thread),
    its two ``private`` slots, the mesh arena's two slots (``MeshArena.slots``) and ``every``
    object's index (``every_object``)."""

    shared: GeometrySlots
    private: GeometrySlots
    arena: Mesh
    every: np.ndarray


def every_object(max_objects: int) -> np.ndarray:
    """The indices 0 .. max_objects - 1 (int64): the object list that names the whole scene."""
    return np.arange(max_objects, dtype=np.int64)


class GeometryExchange:
    """The scene thread publishes into ``shared`` (one slot); the loop copies each new version into
    the spare of its two ``private`` slots and switches to it only once the copy proved untorn."""

    def __init__(self, max_objects: int = 64, max_effects: int = 16):
        self.max_objects, self.max_effects = max_objects, max(1, max_effects)
        self.shared = geometry_slots(1, max_objects, max_effects)
        self.private = geometry_slots(2, max_objects, max_effects)

    def publish(self, near, cover, materials, effects, version: int, slot: int, stamp_ns: int, source: int) -> None:
        """Writer side (Python): seq odd, write, seq even. ``near``: object indices; ``cover``
        (N_COVER,); ``source``: see GM.source."""
        if len(materials) > self.max_objects or len(effects) > self.max_effects:
            raise ValueError("scene has more objects or effects than the exchange holds")
        s = self.shared
        words, values = s.meta.i8[0], s.meta.f8[0]
        words[GM.seq] += 1
        s.near[0, : len(near)] = near
        s.materials[0, : len(materials)] = materials
        s.effects[0, : len(effects)] = effects
        words[GM.n_near] = len(near)
        values[GM.cover : GM.cover + N_COVER] = cover
        words[GM.stamp_ns], words[GM.version], words[GM.source], words[GM.slot] = stamp_ns, version, source, slot
        words[GM.n_objects], words[GM.n_effects] = len(materials), len(effects)
        words[GM.seq] += 1


@njit(cache=True, nogil=True)
def take_geometry(src, dst, active):
    """Reader side (loop): if the shared slot ``src`` holds a new, untorn version, copy it into the
    spare of the private slots ``dst`` and return that slot; otherwise return ``active``."""
    seq = src.meta.i8[0, GM.seq]
    if seq == dst.meta.i8[active, GM.seq] or seq % 2 == 1:
        return active
    fence()
    d = 1 - active
    nn, no, ne = src.meta.i8[0, GM.n_near], src.meta.i8[0, GM.n_objects], src.meta.i8[0, GM.n_effects]
    copy_into(dst.near[d, :nn], src.near[0, :nn])
    copy_into(dst.materials[d, :no], src.materials[0, :no])
    copy_into(dst.effects[d, :ne], src.effects[0, :ne])
    copy_into(dst.meta.i8[d, :], src.meta.i8[0, :])
    fence()
    if src.meta.i8[0, GM.seq] != seq:
        return active  # torn by a concurrent write: keep the old slot, retry next tick
    return d


@njit(cache=True, nogil=True, inline="always")
def scene_view(p, a, every, active):
    """The private slot ``active`` of ``p`` (GeometrySlots) and the slot of the arena ``a`` (a Mesh
    of slots) it names, as a SceneView."""
    slot = p.meta.i8[active, GM.slot]
    mesh = Mesh(a.tris[slot], a.normals[slot], a.tri_obj[slot], a.two_sided[slot], a.lo[slot], a.hi[slot], a.trees[slot])
    return SceneView(Words(p.meta.f8[active], p.meta.i8[active]), mesh, p.near[active], every, p.materials[active],
                     p.effects[active])  # fmt: skip


class MeshArena:
    """Two slots, each a ``Mesh`` (rendering/bvh.py) of up to ``max_tris`` triangles in up to
    ``max_objects`` objects. ``slots`` is one Mesh whose arrays have the slot as leading axis.
    Pages are touched only as meshes are written, so an unused capacity costs no memory."""

    def __init__(self, max_tris: int, max_objects: int):
        self.max_tris, self.max_objects = max_tris, max_objects
        nodes = nodes_for(max_tris, max_objects)
        self.slots = Mesh(np.zeros((2, max_tris, 3, 3)), np.zeros((2, max_tris, 3)), np.zeros((2, max_tris), dtype=np.int32),
                          np.zeros((2, max_tris), dtype=np.bool_), np.zeros((2, nodes, 3)), np.zeros((2, nodes, 3)),
                          np.zeros((2, max_objects, N_TREE), dtype=np.int64))  # fmt: skip

    def fits(self, mesh: Mesh) -> bool:
        return len(mesh.tris) <= self.max_tris and len(mesh.trees) <= self.max_objects

    def write(self, slot: int, mesh: Mesh) -> None:
        """Copy ``mesh`` into ``slot``; the loop must not be rendering on it."""
        if not self.fits(mesh):
            raise ValueError(f"a mesh of {len(mesh.tris)} triangles in {len(mesh.trees)} objects does not fit the arena")
        for dst, src in zip(self.slots, mesh):
            dst[slot, : len(src)] = src


#: Feedback words: the loop's latest tip and proxy, for the scene thread's queries, behind a
#: seqlock so a query's centre and the tick it came from always belong together.
FEEDBACK = Layout("Feedback",
                  i8("seq", "odd while the loop is mid-update"),
                  i8("tick", "the tick that wrote them (-1: the startup tip, before the first tick)"),
                  i8("t_ns", "when that tick started"),
                  f8("tip", "m", 3),
                  f8("proxy", "m", 3),
                  i8("slot", "the MeshArena slot the tick rendered on"))  # fmt: skip
FB = FEEDBACK.at
N_FEEDBACK = FEEDBACK.size


@njit(cache=True, nogil=True)
def feedback_publish(feedback, tick, t_ns, tip, proxy, slot):
    """Writer side (the loop)."""
    feedback.i8[FB.seq] += 1
    fence()
    feedback.i8[FB.tick], feedback.i8[FB.t_ns], feedback.i8[FB.slot] = tick, t_ns, slot
    for i in range(3):
        feedback.f8[FB.tip + i], feedback.f8[FB.proxy + i] = tip[i], proxy[i]
    fence()
    feedback.i8[FB.seq] += 1


@njit(cache=True, nogil=True)
def feedback_snapshot(feedback, out) -> bool:
    """Reader side: copy the feedback into ``out``; False if torn (try again)."""
    seq = feedback.i8[FB.seq]
    if seq % 2 == 1:
        return False
    fence()
    copy_into(out.i8, feedback.i8)
    fence()
    return feedback.i8[FB.seq] == seq
