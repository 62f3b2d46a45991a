"""Scripts for the simulated operator: where the hand pulls the stylus, over time.

A script is a table of rows (t s, x, y, z m, buttons) that ``sim`` interpolates, plus a start
point where the stylus begins. The hand is a spring of stiffness k_h: to push on a surface of
stiffness k_w with force F it aims F / k_h + F / k_w below the surface, and at equilibrium the
tip penetrates F / k_w.
"""

from __future__ import annotations

import csv
import io
from functools import partial

import numpy as np

from .. import kinematics as kin
from ..config import read_text
from ..errors import ConfigError

#: Sample period of generated paths with tremor (s).
SAMPLE = 0.005


def _rows(points, times, buttons=0) -> np.ndarray:
    t = np.asarray(times, float)
    out = np.zeros((len(t), 5))
    out[:, 0], out[:, 1:4], out[:, 4] = t, points, buttons
    return out


def start_point(scene, arm: kin.Arm, pose=None) -> np.ndarray:
    """A point 25 mm above the middle of the scene's objects (scene frame), reachable by the arm
    whose base has ``pose`` (kinematics.BASE_POSE; default: at the scene's origin)."""
    pose = kin.base_pose() if pose is None else pose
    lo, hi = scene.bounds
    p = np.array([0.5 * (lo[0] + hi[0]), hi[1] + 0.025, 0.5 * (lo[2] + hi[2])])
    for drop in np.arange(0.0, 0.1, 0.005):
        q, ok = kin.inverse(kin.to_base(pose, p - [0, drop, 0])[None], arm)
        if ok[0]:
            return p - [0, drop, 0]
    raise ConfigError("scene", "driver.sim.script", f"no reachable start point above scene {scene.name!r}")


def nearest_surface(scene, point) -> tuple[np.ndarray, np.ndarray, int]:
    """The scene's surface point nearest to ``point``: (point m, outward normal, object index)."""
    best = (np.inf, None, None, -1)
    for i, obj in enumerate(scene.objects):
        cp, dist, tri = obj.mesh.nearest.on_surface(np.asarray(point, float)[None])
        if dist[0] < best[0]:
            best = (dist[0], cp[0], obj.mesh.face_normals[tri[0]], i)
    return best[1], best[2], best[3]


def press_depth(force: float, k_wall: float, k_hand: float) -> float:
    """How far below the surface the hand aims to push with ``force`` (m)."""
    return force / k_hand + force / k_wall


def idle(start) -> np.ndarray:
    return _rows([start], [0.0])


def press(scene, start, force: float, k_hand: float) -> np.ndarray:
    """Approach the nearest surface, then push into it with ``force`` N and hold."""
    surface, normal, obj = nearest_surface(scene, start)
    k_wall = scene.materials[obj, 0]
    above = surface + 0.005 * normal
    target = surface - press_depth(force, k_wall, k_hand) * normal
    return _rows([start, above, target, target], [0.0, 1.0, 2.0, 3600.0])


def trace(waypoints, start, duration: float, press_by: float, tremor: float = 0.0, hesitations: int = 0,
          seed: int = 0) -> np.ndarray:  # fmt: skip
    """Go to the first waypoint, sink ``press_by`` m below the path, follow it in ``duration`` s at
    constant speed, then lift. ``tremor`` (m) adds a 4-7 Hz tremor and ``hesitations`` pauses, as a
    patient with a motor disability would (the paper's experiment 2)."""
    way = np.asarray(waypoints, float) - [0.0, press_by, 0.0]
    seg = np.linalg.norm(np.diff(way, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(0.0, duration + SAMPLE / 2, SAMPLE)
    rng = np.random.default_rng(seed)
    progress = t / duration
    if hesitations:
        # Pauses of 0.4-0.8 s at random places; the path still ends at `duration` plus the pauses.
        at = np.sort(rng.uniform(0.15, 0.85, hesitations))
        pause = rng.uniform(0.4, 0.8, hesitations)
        t_total = duration + pause.sum()
        t = np.arange(0.0, t_total + SAMPLE / 2, SAMPLE)
        moving = np.interp(t, *_pause_warp(at * duration, pause))
        progress = moving / duration
    path = np.stack([np.interp(progress * s[-1], s, way[:, k]) for k in range(3)], axis=1)
    if tremor:
        for freq in rng.uniform(4.0, 7.0, 2):
            phase = rng.uniform(0, 2 * np.pi, 3)
            path += 0.5 * tremor * np.sin(2 * np.pi * freq * t[:, None] + phase) * [1.0, 0.3, 1.0]
    lead = 1.0
    above = way[0] + [0.0, press_by + 0.01, 0.0]
    head = _rows([start, above, way[0]], [0.0, lead, lead + 0.5])
    body = _rows(path, lead + 0.5 + t)
    end = body[-1, 0]
    tail = _rows([way[-1] + [0.0, press_by + 0.01, 0.0]] * 2, [end + 0.5, 3600.0])
    return np.concatenate([head, body[1:], tail])


def _pause_warp(at, pause):
    """Map wall time to path time for pauses of ``pause`` s starting at path times ``at``."""
    wall, path = [0.0], [0.0]
    for a, p in zip(at, pause):
        wall += [a + (wall[-1] - path[-1]), a + (wall[-1] - path[-1]) + p]
        path += [a, a]
    return np.array(wall), np.array(path)


def demo(scene, start, k_hand: float, cycles: int = 400) -> np.ndarray:
    """The default job: touch each object in turn, slide a little, lift; ``cycles`` times over."""
    cycle, t = [], 0.0
    for obj in scene.objects:
        centre = obj.mesh.bounds.mean(axis=0) if obj.kind != "plane" else start
        surface, normal, hit = nearest_surface(scene, centre + [0.0, 0.06, 0.0])
        target = surface - press_depth(1.0, scene.materials[hit, 0], k_hand) * normal
        for p, dt in ((surface + 0.01 * normal, 1.0), (target, 0.6), (target + [0.01, 0.0, 0.0], 1.0), (start, 1.0)):
            t += dt
            cycle.append([t, *p, 0.0])
    one = np.array(cycle)
    rows = [np.array([[0.0, *start, 0.0]])] + [one + [k * t, 0, 0, 0, 0] for k in range(cycles)]
    return np.concatenate(rows)


#: A script file's largest size: rows are interpolated, so 50 MB is hours of them.
MAX_SCRIPT_BYTES = 50_000_000


def from_csv(path: str) -> np.ndarray:
    """Rows of t, x, y, z (s, m) and, if a fifth column is there, the stylus buttons held from
    that row on (bits: 1 grey, 2 white); a header line is allowed."""
    text = read_text(path, partial(ConfigError, path, "driver.sim.script_file"), MAX_SCRIPT_BYTES, "a script file may be")
    data = [r for r in csv.reader(io.StringIO(text, newline="")) if r and not r[0].strip().startswith("#")]
    if data and not _is_number(data[0][0]):
        data = data[1:]
    try:
        table = np.array([[float(v) for v in r[:5]] for r in data])
    except ValueError as e:
        raise ConfigError(path, "driver.sim.script_file", f"not a CSV of numbers t, x, y, z[, buttons]: {e}") from None
    if table.ndim != 2 or table.shape[1] not in (4, 5) or len(table) == 0 or not np.isfinite(table).all():
        raise ConfigError(path, "driver.sim.script_file", "needs rows of 4 or 5 finite numbers, all alike: t, x, y, z[, buttons]")
    if np.any(np.diff(table[:, 0]) < 0):
        raise ConfigError(path, "driver.sim.script_file", "times must not decrease")
    if table.shape[1] == 4:
        return np.concatenate([table, np.zeros((len(table), 1))], axis=1)
    if not np.isin(table[:, 4], (0, 1, 2, 3)).all():
        raise ConfigError(path, "driver.sim.script_file", "buttons must be 0 to 3 (bits: 1 grey, 2 white)")
    return table


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def build(config, scene) -> tuple[np.ndarray, np.ndarray]:
    """The (table, start point) for ``config.driver.sim.script`` on this scene, in the device's
    base frame: planned in the scene's (a script file's rows too), then brought to the base's by
    its pose (``config.base``), where the simulated hand moves."""
    pose = config.base.pose()
    table, start = _planned(config, scene, pose)
    table = table.copy()
    table[:, 1:4] = kin.to_base(pose, table[:, 1:4])
    return table, kin.to_base(pose, start)


def _planned(config, scene, pose) -> tuple[np.ndarray, np.ndarray]:
    """``build``'s table and start point in the scene's frame."""
    d = config.driver.sim
    arm = config.device.arm
    if d.script == "file":  # it starts where its first row is
        if not d.script_file:
            raise ConfigError("config", "driver.sim.script_file", "script = 'file' needs driver.sim.script_file")
        table = from_csv(d.script_file)
        return table, table[0, 1:4]
    start = start_point(scene, arm, pose)
    k_hand = d.hand_stiffness
    if d.script in ("idle", "limp"):
        return idle(start), start
    if d.script == "press":
        return press(scene, start, d.press_force, k_hand), start
    if d.script in ("cylinder", "labyrinth"):
        if scene.waypoints is None:
            raise ConfigError("config", "driver.sim.script", f"script {d.script!r} needs a scene with waypoints, {scene.name!r} has none")
        duration = 5.0 if d.script == "cylinder" else 10.0
        impaired = d.operator == "impaired"
        k_wall = float(scene.materials[:, 0].min())
        table = trace(scene.waypoints, start, duration, press_depth(0.5, k_wall, k_hand),
                      tremor=0.004 if impaired else 0.0, hesitations=3 if impaired else 0)  # fmt: skip
        return table, start
    return demo(scene, start, k_hand), start
