"""Rams: a simulated hand strikes a surface at a set speed, and what its recorded ticks say.

A ram, for each speed in turn: rest ``REST`` m above the entry point, drive the hand ``BEYOND`` m
past the surface at that speed, hold, slide 10 mm, come back to rest, then press slowly 10 mm in
and come back. The live server renders it in real time (``run_rams``); ``assess`` reads the ticks:

* stranded: ticks in free space, under the velocity limit and after 5 such ticks in a row, with
  the proxy off the tip. Free: on the entry side of the surface and ``CLEAR`` m from every surface;
* deep: ticks 2 mm or more beyond the surface, under the velocity limit; the share whose force
  pushes out along the entry normal, and how many have no force at all;
* all objects: ticks the loop rendered on every object, past the scene thread's cover.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from .. import faults
from .. import kinematics as kin
from ..config import Config
from ..drivers.scripts import start_point
from ..drivers.sim import SimDriver
from ..rendering.bvh import nearest_on_object
from ..scene import load_scene_text
from ..server import Server

SPEEDS = (0.5, 1.0, 1.5, 2.5)  # m/s of the hand
REST = 0.03  # m above the entry point
BEYOND = 0.05  # m past the surface
DEEP = 0.002  # m beyond the surface: a tick that must be pushed back
CLEAR = 0.002  # m from every surface: free space
ON_TIP = 1e-6  # m: the proxy is on the tip
SETTLE = 5  # ticks the proxy has to reach the tip once it is free


@dataclass(frozen=True)
class Entry:
    """Where a ram meets the surface: ``point`` (3,) m and the unit ``normal`` (3,) toward the hand."""

    point: np.ndarray
    normal: np.ndarray


def entry_from_above(scene, arm: kin.Arm) -> Entry:
    """Where a vertical ram from the scene's start point (drivers/scripts.py) meets its surface."""
    origin = start_point(scene, arm) + [0.0, 0.05, 0.0]
    best = (np.inf, None)
    for obj in scene.objects:
        hits, _, _ = obj.mesh.ray.intersects_location([origin], [[0.0, -1.0, 0.0]])
        for h in hits:
            if origin[1] - h[1] < best[0]:
                best = (origin[1] - h[1], h)
    if best[1] is None:
        raise ValueError(f"nothing below {origin} in scene {scene.name!r}")
    return Entry(np.asarray(best[1]), np.array([0.0, 1.0, 0.0]))


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def sheet_scene(folder: Path, tilt_deg: float = 25.0, cells: int = 40, size: float = 0.1, centre=(0.0, -0.02, -0.02)):
    """An open, zero-thickness square sheet of 2 cells^2 triangles, tilted about z; (scene, entry)."""
    g = np.linspace(-size / 2, size / 2, cells + 1)
    xx, zz = np.meshgrid(g, g, indexing="ij")
    vertices = np.column_stack([xx.ravel(), np.zeros(xx.size), zz.ravel()])
    i = np.arange(cells)[:, None] * (cells + 1) + np.arange(cells)[None, :]
    a, b, c, d = i.ravel(), i.ravel() + 1, i.ravel() + cells + 1, i.ravel() + cells + 2
    faces = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    trimesh.Trimesh(vertices, faces, process=False).export(folder / "sheet.stl")
    text = (f'[[object]]\nname = "sheet"\ntype = "mesh"\nmesh = "sheet.stl"\nposition = {list(centre)}\n'
            f"rpy = [0.0, 0.0, {float(np.radians(tilt_deg))!r}]\n")  # fmt: skip
    normal = _unit([-np.sin(np.radians(tilt_deg)), np.cos(np.radians(tilt_deg)), 0.0])
    return load_scene_text(text, str(folder / "sheet.toml"), folder), Entry(np.asarray(centre, float), normal)


def plate_scene(folder: Path, tilt_deg: float = 30.0, thickness: float = 0.0004, centre=(0.0, -0.02, -0.02)):
    """A closed plate 80 x 80 mm and ``thickness`` m thick, tilted about x; (scene, entry on its top)."""
    t = np.radians(tilt_deg)
    normal = _unit([0.0, np.cos(t), np.sin(t)])
    text = (f'[[object]]\nname = "plate"\ntype = "box"\nsize = [0.08, {float(thickness)!r}, 0.08]\n'
            f"position = {list(centre)}\nrpy = [{float(t)!r}, 0.0, 0.0]\n")  # fmt: skip
    return load_scene_text(text, str(folder / "plate.toml"), folder), Entry(np.asarray(centre) + 0.5 * thickness * normal, normal)


def groove_scene(folder: Path, half_angle_deg: float = 45.0, bottom=(0.0, -0.03, -0.02)):
    """A concave V-groove along z: two 5 mm slabs whose inner faces meet at ``bottom``, each
    ``half_angle_deg`` from the vertical; (scene, entry at the bottom, rammed straight down)."""
    a = np.radians(half_angle_deg)
    objects = []
    for side in (-1.0, 1.0):
        up = np.array([side * np.sin(a), np.cos(a), 0.0])  # along the wall, from the bottom up
        away = np.array([side * np.cos(a), -np.sin(a), 0.0])  # the wall's outer normal
        centre = np.asarray(bottom) + 0.025 * up + 0.0025 * away  # 5 mm past the bottom: the slabs overlap there
        objects.append(f'[[object]]\nname = "wall{int(side > 0)}"\ntype = "box"\nsize = [0.06, 0.005, 0.06]\n'
                       f"position = {centre.tolist()}\nrpy = [0.0, 0.0, {float(np.arctan2(up[1], up[0]))!r}]\n")  # fmt: skip
    return load_scene_text("".join(objects), str(folder / "groove.toml"), folder), Entry(np.asarray(bottom, float), np.array([0.0, 1.0, 0.0]))


def clearance(scene, points: np.ndarray, reach: float = 0.05) -> np.ndarray:
    """Each point's distance (m) to the scene's nearest surface, up to ``reach``."""
    out = np.full(len(points), reach)
    for i, p in enumerate(points):
        for obj in range(len(scene.objects)):
            out[i] = min(out[i], nearest_on_object((p[0], p[1], p[2]), reach, scene.mesh, obj)[1])
    return out


def script(entry: Entry, speeds=SPEEDS) -> tuple[np.ndarray, list[float]]:
    """The hand's table for the sim driver, (t s, x, y, z m, buttons) rows: one ram per speed; and
    the time (s) each ram starts."""
    s, n = entry.point, entry.normal
    tangent = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 0.0, 1.0])
    tangent /= np.linalg.norm(tangent)
    rest, beyond, pressed = s + REST * n, s - BEYOND * n, s - 0.01 * n
    rows, t, starts = [(0.0, rest)], 0.0, []
    for v in speeds:
        starts.append(t)
        for p, dt in ((rest, 0.3), (beyond, (REST + BEYOND) / v), (beyond, 0.4), (beyond + 0.01 * tangent, 0.2),
                      (rest, (REST + BEYOND) / 0.3), (rest, 0.3), (pressed, 0.3), (pressed, 0.2), (rest, 0.3)):  # fmt: skip
            t += dt
            rows.append((t, p))
    starts.append(t)
    rows.append((t + 3600.0, rest))
    return np.array([[t, *p, 0.0] for t, p in rows]), starts


def ram_driver(config: Config, table: np.ndarray) -> SimDriver:
    """The sim device, its stylus at the table's first point, held by the configured hand."""
    d, arm = config.driver.sim, config.device.arm
    q0 = kin.inverse(table[0, 1:4], arm)
    return SimDriver(arm, table, q0, hand_stiffness=d.hand_stiffness, hand_damping=d.hand_damping)


def run_rams(config: Config, scene, entry: Entry, speeds=SPEEDS) -> list[np.ndarray]:
    """Run the rams on the live server (real time, every thread); the tick records of each ram.
    The sim's clock advances one period a tick, so tick k is at k / rate_hz s of the script."""
    table, starts = script(entry, speeds)
    batches: list[np.ndarray] = []
    server = Server(config, scene=scene, driver=ram_driver(config, table), sinks=[batches.append])
    server.start(duration_s=starts[-1])
    server.wait(starts[-1] + 60.0)
    server.stop()
    records = np.concatenate(batches)
    t = records["tick"] / config.servo.rate_hz
    return [records[(t >= a) & (t < b)] for a, b in zip(starts[:-1], starts[1:])]


def assess(records: np.ndarray, entry: Entry, clearance: np.ndarray) -> dict:
    """The properties of a ram's ticks; ``clearance`` (N,) m: each tick's tip to the nearest surface."""
    s, n = entry.point, entry.normal
    x, proxy, force, flags = records["x"], records["proxy"], records["force"], records["flags"]
    depth = (s - x) @ n
    fast = (flags & faults.VELOCITY_LIMIT) != 0
    free = (depth <= -CLEAR) & (clearance >= CLEAR) & ~fast
    settled = np.convolve(free, np.ones(SETTLE), "full")[: len(free)] >= SETTLE  # SETTLE free ticks in a row
    off_tip = np.linalg.norm(proxy - x, axis=1) > ON_TIP
    deep = (depth >= DEEP) & ~fast
    pushed = force @ n > 0.0
    none = np.all(force == 0.0, axis=1)
    return {
        "ticks": int(len(records)),
        "peak_tip_speed_m_s": float(np.linalg.norm(records["xdot"], axis=1).max()),
        "deepest_m": float(depth.max()),
        "stranded_ticks": int(np.count_nonzero(settled & off_tip)),
        "deep_ticks": int(np.count_nonzero(deep)),
        "deep_pushed_share": float(pushed[deep].mean()) if deep.any() else 1.0,
        "deep_without_force": int(np.count_nonzero(deep & none)),
        "velocity_limit_ticks": int(np.count_nonzero(fast)),
        "all_objects_ticks": int(np.count_nonzero(flags & faults.ALL_OBJECTS)),
    }


def holds(result: dict) -> bool:
    """Properties 1 and 2 of a ram: no stranding, deep ticks pushed back (99.5 %)."""
    return result["stranded_ticks"] == 0 and result["deep_pushed_share"] >= 0.995
