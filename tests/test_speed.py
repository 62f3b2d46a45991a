"""Rendering at every speed a hand moves, on the live pipeline: the server runs in real time with
every thread (scene thread, exchange, loop, edge), a simulated hand rams each scene at 0.5, 1.0,
1.5 and 2.5 m/s (omni_server/bench/ram.py), and the recorded ticks must show

1. no stranding: in free space under the velocity limit, the proxy is on the tip within 5 ticks;
2. no felt pop-through: 2 mm or more beyond the surface under the limit, the force pushes out of
   the entry side (99.5 % of ticks, and never none at all), and the proxy never crosses a surface;
3. above the limit the force is off only on the limit's ticks, and the proxy remembers its side;
4. the scene thread never takes the force away: no tick is zeroed for the geometry.

Scenes: the shipped ones, and sheets, plates and V-grooves these tests generate with their own
random tilts and sizes. Free space and crossings are judged with trimesh, not the server's code.
"""

import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from omni_server import faults
from omni_server.bench import ram
from omni_server.config import load_config
from omni_server.scene import load_scene
from omni_server.server import Server
from omni_server.servo.loop import CT

from .conftest import ROOT

RNG = np.random.default_rng(20261215)
CONFIG = load_config(None, ["zenoh.enabled=false"])


def generated(kind):
    folder = Path(tempfile.mkdtemp(prefix=f"omni-{kind}-"))
    if kind == "sheet":
        return ram.sheet_scene(folder, tilt_deg=RNG.uniform(15, 35), cells=int(RNG.integers(20, 45)))
    if kind == "plate":
        return ram.plate_scene(folder, tilt_deg=RNG.uniform(20, 40), thickness=RNG.uniform(0.0003, 0.0006))
    return ram.groove_scene(folder, half_angle_deg=RNG.uniform(30, 55))


def shipped(name):
    scene = load_scene(ROOT / "scenes" / f"{name}.toml")
    return scene, ram.entry_from_above(scene, CONFIG.device.arm)


def clearance_by_trimesh(scene, points):
    """Each point's distance to the nearest surface, by trimesh's own query."""
    return np.min([trimesh.proximity.closest_point(o.mesh, points)[1] for o in scene.objects], axis=0)


def crossings(scene, entry, records):
    """Ticks whose proxy is inside a closed object (trimesh's signed distance, > 0.1 um) or, for
    an open sheet, on the far side of the plane it was entered by."""
    contact = np.flatnonzero(np.linalg.norm(records["proxy"] - records["x"], axis=1) > 0)
    pick = contact[np.linspace(0, len(contact) - 1, min(len(contact), 150)).astype(int)] if len(contact) else contact
    bad = set()
    for o in scene.objects:
        if o.closed and o.kind != "plane":
            inside = trimesh.proximity.signed_distance(o.mesh, records["proxy"][pick]) > 1e-7
            bad |= set(pick[inside].tolist())
        else:
            bad |= set(np.flatnonzero((records["proxy"] - entry.point) @ entry.normal < -1e-9).tolist())
    return sorted(bad)


SCENES = ["sheet", "plate", "groove", "default", "thin_plate", "dense_mesh", "cylinder", "labyrinth"]


@pytest.mark.parametrize("name", SCENES)
def test_rams_at_every_speed_hold_the_surface(name):
    scene, entry = generated(name) if name in ("sheet", "plate", "groove") else shipped(name)
    rams = ram.run_rams(CONFIG, scene, entry)
    assert len(rams) == len(ram.SPEEDS)
    for speed, records in zip(ram.SPEEDS, rams):
        depth = (entry.point - records["x"]) @ entry.normal
        clear = np.zeros(len(records))
        above = depth <= -ram.CLEAR
        clear[above] = clearance_by_trimesh(scene, records["x"][above])
        r = ram.assess(records, entry, clear)
        what = f"{name} at {speed} m/s: {r}"
        assert r["deepest_m"] > 0.03 and r["deep_ticks"] > 300, what  # the hand did go through
        assert r["stranded_ticks"] == 0, what
        assert r["deep_pushed_share"] >= 0.995 and r["deep_without_force"] == 0, what
        assert not np.any(records["flags"] & (faults.GEOMETRY_STALE | faults.GEOMETRY_EXHAUSTED)), what
        assert crossings(scene, entry, records) == [], what
        if speed > CONFIG.servo.max_velocity:
            assert r["velocity_limit_ticks"] > 0, what  # property 3 was exercised


def test_a_stalled_scene_thread_leaves_the_proxy_on_the_tip_and_the_loop_on_every_object():
    """Property 4: the scene thread stalls while the hand sweeps 80 mm in free space, so its cover
    is left behind; the loop renders on every object meanwhile and the proxy never leaves the tip."""
    scene, entry = generated("plate")
    above = entry.point + 0.03 * entry.normal
    side = np.cross(entry.normal, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    table = np.array([[0.0, *above, 0], [1.0, *above, 0], [1.2, *(above + 0.08 * side), 0], [3600.0, *(above + 0.08 * side), 0]])
    batches = []
    server = Server(CONFIG, scene=scene, driver=ram.ram_driver(CONFIG, table), sinks=[batches.append])
    server.start(duration_s=2.5)
    while server.control.i8[CT.ticks] < 950:
        time.sleep(0.001)
    server.feed.stall()
    time.sleep(0.3)
    server.feed.resume()
    server.wait(30)
    server.stop()
    rec = np.concatenate(batches)
    wide = (rec["flags"] & faults.ALL_OBJECTS) != 0
    assert wide[1000:1250].sum() > 100, "the sweep left the stalled cover"
    assert not wide[-200:].any(), "back on the near objects once the thread refreshed"
    assert not np.any(rec["flags"] & faults.ZEROING & ~faults.VELOCITY_LIMIT)
    moving = rec[200:]
    assert np.all(np.linalg.norm(moving["proxy"] - moving["x"], axis=1) < ram.ON_TIP)
