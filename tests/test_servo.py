"""The servo engine in-process: the simulated device pressing, tracing and failing, for real time."""

import threading
import time

import numpy as np
import pytest

from omni_server import faults
from omni_server import kinematics as kin
from omni_server.config import load_config
from omni_server.drivers.sim import SimDriver
from omni_server.scene import load_scene_text
from omni_server.server import Server
from omni_server.rendering.safety import SP
from omni_server.servo.loop import CT
from omni_server.servo.record import TICK_DTYPE
from omni_server.servo.shared import Ring

from .conftest import ROOT

WALL = """
[scene]
allow_unsafe_stiffness = true
[[object]]
name = "wall"
type = "box"
position = [0.0, -0.05, -0.02]
size = [0.06, 0.04, 0.06]
[object.material]
stiffness = {k}
damping = 0.0
"""
#: The same wall for a remote load, which may not lift the limits (so k stays within them).
REMOTE_WALL = WALL.replace("[scene]\nallow_unsafe_stiffness = true\n", "")


class Collect:
    def __init__(self):
        self.batches = []

    def __call__(self, batch):
        self.batches.append(batch)

    @property
    def records(self):
        return np.concatenate(self.batches)


def run(overrides=(), seconds=3.0, scene=None, driver=None, during=None):
    config = load_config(None, list(overrides))
    sink = Collect()
    server = Server(config, scene=scene, driver=driver, sinks=[sink])
    server.start(duration_s=seconds)
    if during:
        during(server)
    assert server.wait(seconds + 30)
    summary = server.stop()
    return sink.records, summary, server


def wall(k):
    return load_scene_text(WALL.format(k=k), "<wall>", ROOT)


# --- ring ---------------------------------------------------------------------------------------


def test_ring_readers_count_what_they_missed():
    ring = Ring(1024)
    reader = ring.reader(start=0)
    ring.i8[:, 0] = np.arange(1024)
    ring.head[0] = 1000
    assert len(reader.drain()) == 1000 and reader.missed == 0
    ring.head[0] = 1500  # across the end of the ring: slots 1000-1023, then 0-475
    assert reader.drain()["tick"].tolist() == [n % 1024 for n in range(1000, 1500)]
    ring.head[0] = 4000  # the producer lapped this reader
    got = reader.drain()
    assert reader.missed == 4000 - 1024 - 1500 and len(got) == 1024
    assert got.dtype == TICK_DTYPE
    assert got["tick"].tolist() == [n % 1024 for n in range(4000 - 1024, 4000)]  # oldest first


# --- press: the hand is a spring, the wall another ---------------------------------------------


def settle(records, seconds):
    tail = records[-int(seconds * 1000) - 60 : -60]  # before the shutdown ramp
    return tail["depth"], tail["force"][:, 1]


def test_press_settles_at_the_predicted_penetration():
    force = 1.0
    records, summary, _ = run(["driver.sim.script=press", f"driver.sim.press_force={force}"], seconds=4.0, scene=wall(500.0))
    depth, fy = settle(records, 1.0)
    assert depth.mean() == pytest.approx(force / 500.0, rel=0.10)  # F_hand / k
    assert np.ptp(depth) < 0.2 * depth.mean()  # settled, not oscillating
    assert summary["dropped_records"] == 0


def oscillation(records):
    """Peak-to-peak tip speed in the last second of pressing (m/s)."""
    tail = records[-1060:-60]
    return float(np.ptp(np.linalg.norm(tail["xdot"], axis=1)))


def test_a_wall_stiffer_than_nominal_needs_the_passivity_controller():
    stiff = wall(6000.0)  # 8.6 x the Omni's nominal 700 N/m
    on, _, _ = run(["driver.sim.script=press", "servo.passivity=true"], seconds=4.0, scene=stiff)
    off, _, _ = run(["driver.sim.script=press", "servo.passivity=false"], seconds=4.0, scene=stiff)
    assert oscillation(off) > 5 * oscillation(on), (oscillation(off), oscillation(on))
    # Off, the wall bounces: contact breaks every cycle. On, it holds.
    assert np.mean(off[-1060:-60]["object"] < 0) > 0.2 and np.all(on[-1060:-60]["object"] >= 0)
    depth, _ = settle(on, 1.0)
    assert depth.mean() == pytest.approx(1.0 / 6000.0, rel=0.5)
    assert np.any(on["flags"] & faults.PASSIVITY)


# --- faults zero the force in the tick they happen ---------------------------------------------


def sim_in_contact(**faults_at):
    config = load_config(None, ["driver.sim.script=press"])
    scene = wall(500.0)
    base = SimDriver.from_config(config, scene)
    return scene, SimDriver(config.device.arm, base.table, base.initial_q(), **faults_at)


@pytest.mark.parametrize("fault", ["nan_tick", "error_tick", "stuck_tick"])
def test_driver_faults_zero_the_force_in_the_same_tick(fault):
    scene, driver = sim_in_contact(**{fault: 2500})
    records, _, _ = run(["driver.sim.script=press"], seconds=3.0, scene=scene, driver=driver)
    at = records[records["tick"] == 2500][0]
    before = records[records["tick"] == 2499][0]
    assert np.linalg.norm(before["force"]) > 0.5 and not before["flags"] & faults.DRIVER_ERROR
    assert at["flags"] & faults.DRIVER_ERROR and np.all(at["force"] == 0) and np.all(at["tau"] == 0)
    assert np.all(np.isfinite(records["tau"]))


def _at_tick(server, tick):
    while server.control.i8[CT.ticks] < tick:
        time.sleep(0.0005)  # a spinning Python thread would starve the scene thread of the GIL


#: By this tick the simulated hand presses the wall with its full 1 N.
PRESSED = 2000


def _pressing(records):
    """Ticks in contact with the wall (object 0) with at least 0.5 N, or ramping out at the end."""
    touching = (records["object"] == 0) & (np.linalg.norm(records["force"], axis=1) > 0.5)
    return touching | (records["flags"] & faults.SHUTDOWN != 0)


def test_the_force_holds_while_the_scene_thread_is_stalled():
    def stall_midway(server):
        _at_tick(server, PRESSED + 200)
        server.feed.stall()
        time.sleep(0.5)  # ten times what zeroed the force before
        server.feed.resume()

    records, _, _ = run(["driver.sim.script=press"], seconds=4.0, scene=wall(500.0), during=stall_midway)
    held = records[records["tick"] >= PRESSED]
    assert _pressing(held).all(), faults.describe(int(np.bitwise_or.reduce(held["flags"])))
    assert not np.any(held["flags"] & faults.ZEROING)


def test_the_force_holds_while_a_python_thread_holds_the_gil():
    def hold_the_gil(server):
        _at_tick(server, PRESSED + 200)
        t0 = time.perf_counter()
        sum(range(30_000_000))  # one C call: the interpreter never lets go of the GIL inside it
        hold_the_gil.seconds = time.perf_counter() - t0

    records, _, _ = run(["driver.sim.script=press"], seconds=4.0, scene=wall(500.0), during=hold_the_gil)
    assert hold_the_gil.seconds > 0.1
    held = records[records["tick"] >= PRESSED]
    assert _pressing(held).all() and not np.any(held["flags"] & faults.ZEROING)


def _swap_midway(scene_text, at=PRESSED + 200):
    def swap(server):
        _at_tick(server, at)
        server.feed.swap(load_scene_text(scene_text, "<swap>", ROOT))
        swap.version = server.feed.version
        while server.feed.version == swap.version:
            time.sleep(0.001)
        swap.tick = int(server.control.i8[CT.ticks])  # the new scene is in, since a few ticks

    return swap


def test_reloading_the_scene_while_pressing_keeps_the_contact_and_the_force():
    swap = _swap_midway(WALL.format(k=500.0))
    records, _, _ = run(["driver.sim.script=press"], seconds=4.0, scene=wall(500.0), during=swap)
    held = records[records["tick"] >= PRESSED]
    assert _pressing(held).all(), faults.describe(int(np.bitwise_or.reduce(held["flags"])))
    force = np.linalg.norm(held[held["flags"] & faults.SHUTDOWN == 0]["force"], axis=1)
    assert np.abs(np.diff(force)).max() < 0.05  # no step at the swap: the proxy stayed on the surface


def test_a_stiffer_scene_swapped_in_while_pressing_ramps_from_the_force_sent():
    swap = _swap_midway(WALL.format(k=1000.0))
    records, _, _ = run(["driver.sim.script=press", "driver.sim.press_force=1.0"], seconds=4.0, scene=wall(300.0), during=swap)
    around = records[(records["tick"] >= swap.tick - 40) & (records["tick"] < swap.tick + 600)]
    force = np.linalg.norm(around["force"], axis=1)
    assert _pressing(around).all()
    assert np.abs(np.diff(force)).max() < 0.05, "a kick at the swap"
    assert np.any(around["flags"] & faults.RAMPING)


def test_an_object_swapped_in_around_the_hand_pushes_nothing():
    """The tip and the proxy both inside a solid that was not there: no force until the tip leaves
    it (docs/rendering.md, "A new scene")."""
    around = WALL.format(k=500.0).replace("position = [0.0, -0.05, -0.02]\nsize = [0.06, 0.04, 0.06]",
                                          "position = [0.0, -0.03, -0.02]\nsize = [0.2, 0.2, 0.2]")
    swap = _swap_midway(around)
    records, _, _ = run(["driver.sim.script=press"], seconds=4.0, scene=wall(500.0), during=swap)
    before = records[(records["tick"] >= PRESSED) & (records["tick"] < 2000)]
    after = records[records["tick"] >= swap.tick]
    assert _pressing(before).all()
    assert np.all(after["force"] == 0) and np.all(after["object"] == -1)


# --- the paper's experiments run to completion --------------------------------------------------


@pytest.mark.parametrize("script, scene, seconds", [("cylinder", "cylinder", 8.0), ("labyrinth", "labyrinth", 13.0)])
def test_scripted_experiments_stay_in_the_workspace_and_touch(script, scene, seconds):
    records, summary, server = run([f"driver.sim.script={script}", f"scene.path=scenes/{scene}.toml"], seconds=seconds)
    assert summary["ticks"] >= seconds * 1000
    assert kin.admissible(records["q"]).all()
    touched = records["object"][records["object"] >= 0]
    assert len(touched) > 2000, "the stylus hardly touched the objects"
    if script == "cylinder":
        # The rim is traced: the tip sweeps all around the bottle's axis while in contact.
        x = records["x"][records["object"] >= 0]
        angle = np.arctan2(x[:, 2] + 0.02, x[:, 0])
        assert np.ptp(np.unwrap(angle)) > 1.8 * np.pi
    assert np.all(np.linalg.norm(records["force"], axis=1) <= load_config().device.max_force)


def test_parameters_reach_the_running_loop_without_recompiling():
    def lower_the_limit(server):
        while server.control.i8[CT.ticks] < 2500:
            time.sleep(0.0005)
        server.safety[SP.max_force] = 0.4  # what a params command does

    records, _, _ = run(["driver.sim.script=press", "driver.sim.press_force=1.0"], seconds=3.5, scene=wall(500.0), during=lower_the_limit)
    before = records[(records["tick"] > 2200) & (records["tick"] < 2450)]
    after = records[records["tick"] > 2600]
    assert np.linalg.norm(before["force"], axis=1).max() > 0.9
    assert np.linalg.norm(after["force"], axis=1).max() <= 0.4


def test_a_ring_reader_waits_for_the_next_record_until_it_lands_or_its_time_is_up():
    from omni_server.servo.clock import await_count
    from omni_server.servo.edge import FOLLOW_MARGIN_NS, due_ns

    last = np.zeros(1, dtype=TICK_DTYPE)[0]
    last["t_ns"], last["compute_ns"] = 5_000_000, 15_000
    assert due_ns(last, 1_000_000) == 6_015_000 + FOLLOW_MARGIN_NS

    ts, head = np.zeros(2, dtype=np.int64), np.zeros(1, dtype=np.int64)
    now = time.monotonic_ns()
    assert await_count(head, 0, now + 2_000_000, now + 4_000_000, ts) == 0  # nothing came: it gave up ...
    assert time.monotonic_ns() - now >= 4_000_000  # ... at its time, after sleeping until the wake time
    head[0] = 3
    now = time.monotonic_ns()
    assert await_count(head, 2, 0, now + 10**9, ts) == 3  # already there: at once
    assert time.monotonic_ns() - now < 500_000_000
    landed = threading.Timer(0.02, lambda: head.__setitem__(0, 4))
    landed.start()
    now = time.monotonic_ns()
    assert await_count(head, 3, 0, now + 10**10, ts) == 4  # it lands while the reader spins
    assert time.monotonic_ns() - now < 5 * 10**9
    landed.join()
