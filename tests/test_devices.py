"""Several devices: the ``[devices.<name>]`` tables, and one servo loop ticking every device
(servo/loop.py ``run_rig``) with its own proxy, force, safety and faults, and fault groups."""

import dataclasses
import json
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from omni_server import faults
from omni_server import kinematics as kin
from omni_server.config import Config, config_from_table, load_config
from omni_server.drivers.sim import SimDriver
from omni_server.errors import ConfigError
from omni_server.rendering.coupling import coupling_params, coupling_state, peer_link
from omni_server.recording.reader import RecordingError, read
from omni_server.recording.resim import Resimulation, compare, recorded_config
from omni_server.scene import load_scene_text
from omni_server.server import Server
from omni_server.servo import loop as L

from .conftest import ROOT, cli_command, run_cli
from .test_servo import wall
from .test_zenoh import endpoint, free_port, spawn_python

TWO = """
[device]
max_force = 2.0

[devices.left.base]
position = [-0.25, 0.0, 0.0]
yaw = -1.5707963267948966

[devices.left.driver.sim]
script = "press"

[devices.right]
group = "pair"
[devices.right.device]
max_force = 1.0
[devices.right.base]
position = [0.25, 0.0, 0.0]
"""


def test_device_tables_take_the_keys_of_device_and_driver_over_the_configs_own(tmp_path):
    (tmp_path / "two.toml").write_text(TWO)
    config = load_config(tmp_path / "two.toml")
    left, right = config.device_entries()
    assert (left.name, right.name) == ("left", "right"), "in the file's order"
    assert (left.device.max_force, right.device.max_force) == (2.0, 1.0), "[device] is each one's default"
    assert (left.driver.sim.script, right.driver.sim.script) == ("press", "demo")
    assert left.base.position == (-0.25, 0.0, 0.0) and right.base.yaw == 0.0
    assert (left.group, right.group) == ("", "pair")
    # A recording keeps its config as JSON (recording/writer.py): it loads back the same.
    assert config_from_table(json.loads(json.dumps(dataclasses.asdict(config))), "<recording>") == config


def test_a_device_that_cannot_reach_its_scene_is_named_and_one_base_for_several_is_refused(tmp_path):
    (tmp_path / "two.toml").write_text(TWO)
    r = run_cli("--config", tmp_path / "two.toml", "run", "--duration", "1", "--set", "zenoh.enabled=false")
    assert r.returncode == 3 and r.stderr.strip().splitlines() == [
        "omni-server: error: scene: devices.left.driver.sim.script: no reachable start point above scene 'default'"], r.stderr
    (tmp_path / "two.toml").write_text("[base]\nyaw = 1.0\n[devices.left]\n[devices.right]\n")
    r = run_cli("--config", tmp_path / "two.toml", "run", "--duration", "1", "--set", "zenoh.enabled=false")
    assert r.returncode == 3 and r.stderr.strip().splitlines() == [
        f"omni-server: error: {tmp_path / 'two.toml'}: base: places the one device: with [devices], each has its own [devices.<name>.base]"], r.stderr


@settings(max_examples=200, deadline=None)
@given(yaw=st.floats(-2 * math.pi, 2 * math.pi), origin=arrays(np.float64, 3, elements=st.floats(-2.0, 2.0)),
       q=arrays(np.float64, 3, elements=st.floats(-0.9, 0.9)), f=arrays(np.float64, 3, elements=st.floats(-3.3, 3.3)))
def test_a_base_pose_places_the_tip_and_a_scene_force_gives_the_torques_of_the_same_force_in_the_base_frame(yaw, origin, q, f):
    arm = Config().device.arm
    pose = kin.base_pose(origin, yaw)
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about Y, the scene's up
    x, J = kin.forward(q, arm), kin.jacobian(q, arm)
    xs, Js = x.copy(), J.copy()
    kin.to_scene_into(pose, xs, Js)
    assert np.allclose(xs, R @ x + origin, atol=1e-12) and np.allclose(kin.to_base(pose, xs), x, atol=1e-12)
    assert np.allclose(kin.to_scene(pose, x), xs, atol=1e-15)
    # eq. 19 in the scene's frame: J_s^T F_s = J^T (R^T F_s), the torques of the force the base feels
    assert np.allclose(Js.T @ f, J.T @ (R.T @ f), atol=1e-12)
    assert abs(np.linalg.det(Js)) == pytest.approx(abs(np.linalg.det(J)), rel=1e-9, abs=1e-15)


def test_without_device_tables_the_server_owns_one_device_named_as_before():
    (only,) = Config().device_entries()
    assert (only.name, only.device, only.driver) == ("omni0", Config().device, Config().driver)
    assert load_config(None, ["zenoh.device=bench"]).device_entries()[0].name == "bench"


@pytest.mark.parametrize("table, key, reason", [
    ({"devices": {"2left": {}}}, "devices.2left.name", "letters, digits and _, not starting with a digit, got '2left'"),
    ({"devices": {"left": {"name": "right"}}}, "devices.left.name", "a device is named by its table"),
    ({"devices": {"left": {"base": {"position": [0.0, float("inf"), 0.0]}}}}, "devices.left.base.position", "must be finite, got inf"),
    ({"devices": {"left": {"base": {"position": [3.0, 0.0, 0.0]}}}}, "devices.left.base.position", "within 2 m of the scene's origin"),
    ({"devices": {"left": {"base": {"yaw": "north"}}}}, "devices.left.base.yaw", "must be a number, got 'north'"),
    ({"devices": {"left": {"device": {"max_force": 9.0}}}}, "devices.left.device.max_force", "exceeds the PHANTOM Omni's nominal 3.3"),
    ({"devices": {"left": {"driver": {"kind": "openhaptics"}}, "right": {"driver": {"kind": "openhaptics"}}}},
     "devices.right.driver.openhaptics.device_name", "device 'left' opens 'Default Device' already"),
    ({"devices": {"left": {"wheels": 4}}}, "devices.left.wheels", "unknown key"),
    ({"devices": {"left": {}, "right": {"driver": {"kind": "openhaptics"}}}}, "devices.right.driver.kind",
     "'openhaptics', but device 'left' is 'sim': the devices of one server share a driver kind"),
    ({"devices": {"left": {"group": "a-b"}}}, "devices.left.group", "a group's name is letters"),
    ({"devices": {f"d{i}": {} for i in range(9)}}, "devices", "at most 8 devices, got 9"),
])  # fmt: skip
def test_a_bad_device_table_names_the_file_the_device_the_key_and_the_reason(table, key, reason):
    with pytest.raises(ConfigError) as e:
        config_from_table(table, "hands.toml")
    assert str(e.value).startswith(f"hands.toml: {key}: ") and reason in str(e.value), str(e.value)


def test_two_openhaptics_devices_by_their_own_names_are_two_devices():
    config = config_from_table({"devices": {n: {"driver": {"kind": "openhaptics", "openhaptics": {"device_name": n}}} for n in ("left", "right")}}, "f")
    assert [e.driver.openhaptics.device_name for e in config.device_entries()] == ["left", "right"]


# --- one loop, every device ----------------------------------------------------------------------

SECONDS = 3.2
FAULT_AT = 2300  # the hand presses the wall with its full 1 N by tick 2000


def rig(scripts: list[str], groups: list[int], scenes=None, bases=None, **faults_at):
    """Devices on one wall (or each on its scene of ``scenes``, its base at its (position, yaw)
    of ``bases``), each a sim with its own script, run by ``run_rig`` for SECONDS on this thread;
    the first gets ``faults_at`` (SimDriver's nan_tick, ...). Returns each one's records."""
    servers = []
    for i, script in enumerate(scripts):
        placed = [f"base.position={list(bases[i][0])}", f"base.yaw={bases[i][1]!r}"] if bases else []
        config = load_config(None, ["zenoh.enabled=false", "servo.edge_timeout_ms=0", f"driver.sim.script={script!r}", *placed])
        scene = scenes[i] if scenes else wall(500.0)
        base = SimDriver.from_config(config, scene)
        driver = SimDriver(config.device.arm, base.table, base.initial_q(), **(faults_at if i == 0 else {}))
        server = Server(config, scene=scene, driver=driver)
        server.feed.refresh()  # the scene's words, as the scene thread would give them
        server.control.i8[L.CT.max_ticks] = int(SECONDS * 1000)
        servers.append(server)
    ticks = L.run_rig(tuple(s._args() for s in servers), np.array(groups, dtype=np.int64), coupling_params(), coupling_state(), peer_link())
    assert ticks > SECONDS * 1000, ticks  # and the ramp out
    return [s.ring.records[: s.ring.head[0]] for s in servers]


def force_n(records) -> np.ndarray:
    return np.linalg.norm(records["force"], axis=1)


def test_one_loop_ticks_every_device_each_with_its_own_force():
    pressing, idle = rig(["press", "idle"], [0, 1])
    for records in (pressing, idle):
        assert np.array_equal(records["tick"], np.arange(len(records))), "every tick of each, in order"
        assert len(records) >= SECONDS * 1000
    assert np.array_equal(pressing["t_ns"][: len(idle)] <= idle["t_ns"][: len(pressing)], np.ones(min(len(idle), len(pressing)), bool))
    assert force_n(pressing[2000:2900]).min() > 0.5, "the pressing device feels the wall"
    assert force_n(idle).max() == 0.0 and not np.any(idle["flags"] & faults.CONTACT), "the press on one leaves the other at zero"


@pytest.mark.parametrize("together", [False, True])
def test_a_fault_on_one_device_zeroes_its_force_and_its_groups_only(together):
    first, second = rig(["press", "press"], [0, 0] if together else [0, 1], nan_tick=FAULT_AT)
    assert first[FAULT_AT]["flags"] & faults.DRIVER_ERROR and force_n(first[FAULT_AT : FAULT_AT + 1]).max() == 0.0
    assert force_n(second[FAULT_AT - 100 : FAULT_AT]).min() > 0.5
    if together:
        # The second ticks after the first in each period: it stops in the same tick.
        assert second[FAULT_AT]["flags"] & faults.GROUP and force_n(second[FAULT_AT : FAULT_AT + 1]).max() == 0.0
        assert not np.any(first["flags"] & faults.GROUP), "a GROUP fault is not passed back"
        recovered = second[FAULT_AT + 700 : FAULT_AT + 800]
        assert not np.any(recovered["flags"] & faults.GROUP) and force_n(recovered[:100]).min() > 0.5, "it ramps back in"
    else:
        assert not np.any(second["flags"] & faults.ZEROING)
        assert force_n(second[FAULT_AT : FAULT_AT + 500]).min() > 0.5, "the other hand goes on"


BOX = """
[[object]]
name = "box"
type = "box"
position = {position}
rpy = [0.0, {yaw!r}, 0.0]
size = [0.04, 0.04, 0.02]
[object.material]
stiffness = 500.0
"""


def test_a_device_placed_by_its_base_pose_feels_its_scene_as_one_at_the_origin_feels_the_same_scene_unmoved():
    """The second device's base and its box are moved by one pose: in its own frame it meets
    what the first meets, so it moves and pushes the same, its tip and force in the scene's frame
    moved and turned with it (the sim's hand, planned in the scene, moves in the base's frame)."""
    position, yaw = (0.3, 0.02, -0.4), math.pi / 2
    pose = kin.base_pose(position, yaw)
    box = np.array([0.0, -0.05, -0.02])
    scenes = [load_scene_text(BOX.format(position=box.tolist(), yaw=0.0), "<a>", ROOT),
              load_scene_text(BOX.format(position=kin.to_scene(pose, box).tolist(), yaw=yaw), "<b>", ROOT)]
    here, there = rig(["press", "press"], [0, 1], scenes=scenes, bases=[((0.0, 0.0, 0.0), 0.0), (position, yaw)])
    n = min(len(here), len(there))
    here, there = here[:n], there[:n]
    R = pose[kin.BP.rotation : kin.BP.rotation + 9].reshape(3, 3)
    assert force_n(here[2000:2900]).min() > 0.5 and np.all(there[2000:2900]["flags"] & faults.CONTACT), "both press their box"
    assert np.allclose(there["q"], here["q"], atol=1e-9) and np.allclose(there["tau"], here["tau"], atol=1e-9)
    assert np.allclose(there["x"], kin.to_scene(pose, here["x"]), atol=1e-9), "its tip, in the scene"
    assert np.allclose(there["force"], here["force"] @ R.T, atol=1e-9), "its force, in the scene's axes"
    assert np.allclose(there["proxy"], kin.to_scene(pose, here["proxy"]), atol=1e-9)


# --- a live run of two devices ------------------------------------------------------------------

DEVICE_SUBSCRIBER = """
import json, sys, numpy as np
from omni_server.client import Client
with Client(sys.argv[1], device=sys.argv[2]) as c:
    assert c.wait_alive(240.0), "no server"
    info = c.info(timeout=20.0)
    got = []
    it = c.states(timeout=3.0)
    print(json.dumps({"ready": info["keys"]["state"]}), flush=True)
    for record, replay in it:
        got.append(record)
    np.save(sys.argv[3], np.array(got))
"""


def test_two_devices_in_one_run_each_under_its_own_keys_every_tick_delivered_and_forces_apart(tmp_path):
    port = free_port()
    (tmp_path / "two.toml").write_text(f'[zenoh]\nlisten = ["{endpoint(port)}"]\n\n[scene]\npath = "{ROOT / "scenes" / "default.toml"}"\n\n'
                                       '[devices.left.driver.sim]\nscript = "press"\n\n[devices.right.driver.sim]\nscript = "idle"\n'
                                       '[devices.right.base]\nposition = [0.01, 0.0, 0.0]\nyaw = 0.3\n')  # the right one placed  # fmt: skip
    recording = tmp_path / "two.mcap"
    proc = subprocess.Popen(cli_command("--config", tmp_path / "two.toml", "run", "--duration", "60", "--record", recording), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    subs = {name: spawn_python(DEVICE_SUBSCRIBER, endpoint(port), name, tmp_path / f"{name}.npy") for name in ("left", "right")}
    try:
        for name, sub in subs.items():
            line = sub.stdout.readline()
            assert line, sub.stderr.read()
            assert json.loads(line) == {"ready": f"omni/{name}/state"}
        echoed = run_cli("echo", "--connect", endpoint(port), "--device", "right", "--count", "2", "--rate", "0")
        wildcard = run_cli("echo", "--connect", endpoint(port), "--device", "*", "--count", "1")
        time.sleep(3.0)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
        for sub in subs.values():
            assert sub.wait(60) == 0, sub.stderr.read()
    finally:
        proc.kill()
        for sub in subs.values():
            sub.kill()
    assert proc.returncode == 0, err
    assert err == "", err
    assert echoed.returncode == 0 and [line.split(":")[0] for line in echoed.stdout.splitlines()] == ["omni/right/state"] * 2, echoed
    assert wildcard.returncode == 2 and "--device: a device's name is letters, digits and _" in wildcard.stderr, wildcard.stderr
    stats = json.loads(out.split("loop stats: ")[1].splitlines()[0])["devices"]
    lines = [line for line in out.splitlines() if line.lstrip().startswith(("left |", "right |"))]
    assert {line.split("|")[0].strip() for line in lines} == {"left", "right"}, "a status line per device"
    got = {name: np.load(tmp_path / f"{name}.npy") for name in subs}
    for name, states in got.items():
        assert stats[name]["ticks"] > 3000 and stats[name]["dropped_by"] == {"zenoh transport": 0}
        assert len(states) > 3000 and np.all(np.diff(states["tick"]) == 1), f"{name}: every tick, in order"
    assert np.linalg.norm(got["left"]["force"], axis=1).max() > 0.9, "the left hand presses the box"
    assert np.linalg.norm(got["right"]["force"], axis=1).max() == 0.0, "the right one, idle, feels nothing"
    check_two_device_recording(recording, stats, json.loads(out.split("loop stats: ")[1].splitlines()[0])["recording"])


def check_two_device_recording(path, stats, summary):
    """One file, each device's channels under its name; each device reads back whole, on its
    own, and re-simulates bit for bit."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = {c.topic for c in reader.get_summary().channels.values()}
        # ROS 2 tools read it: every device's frames hang from the scene's, apart.
        transforms = [t for *_, msg in reader.iter_decoded_messages(topics=["/tf"]) for t in msg.transforms]
    frames = {(t.header.frame_id, t.child_frame_id) for t in transforms}
    right = {(t.transform.translation.x, t.transform.rotation.y, t.transform.rotation.w) for t in transforms if t.child_frame_id == "right/base"}
    assert right == {(0.01, math.sin(0.15), math.cos(0.15))}, "where its base pose puts it"
    per_device = {"ticks", "joint_states", "pose", "wrench", "haptics", "scene"}
    assert topics == {f"/{n}/{t}" for n in ("left", "right") for t in per_device} | {"/tf", "/rosout"}, topics
    with pytest.raises(RecordingError, match=r"holds 2 devices \(left, right\): choose one with --device"):
        read(path)
    assert summary["ticks_by_device"] == {name: stats[name]["ticks"] for name in ("left", "right")}
    for name in ("left", "right"):
        records, _, metadata = read(path, name)
        assert len(records) == stats[name]["ticks"] and np.array_equal(records["tick"], np.arange(len(records)))
        assert recorded_config(metadata, str(path)).zenoh.device == name
        resim = Resimulation(path, device=name)
        assert compare(records, resim.run())["bit_exact"], f"{name} re-simulates bit for bit"
    pressed = np.linalg.norm(read(path, "left")[0]["force"], axis=1).max()
    assert pressed > 0.9 and np.linalg.norm(read(path, "right")[0]["force"], axis=1).max() == 0.0
    assert frames == {("world", f"{n}/{child}") for n in ("left", "right") for child in ("tip", "proxy", "base")}, frames
    info = json.loads(run_cli("info", path).stdout)
    assert set(info["devices"]) == {"left", "right"} and info["devices"]["left"]["ticks"] == stats["left"]["ticks"]


ROS_COUNTER = """
import json, os, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"peer"'); c.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
s, got = zenoh.open(c), {}
def count(sample):
    topic = "/".join(str(sample.key_expr).split("/")[1:-2])  # <domain>/<topic...>/<type>/<hash>
    got[topic] = got.get(topic, 0) + 1
sub = s.declare_subscriber("0/**", count)
print("ready", flush=True)
sys.stdin.readline()  # the run has ended
time.sleep(0.5)
print(json.dumps(got), flush=True)
os._exit(0)  # its zenoh session's threads would keep the process
"""


def test_each_device_is_its_own_namespace_on_the_ros2_graph(tmp_path):
    from .test_ros2 import ROUTER

    port = free_port()
    router = subprocess.Popen([sys.executable, "-c", ROUTER, endpoint(port)], stdout=subprocess.PIPE, text=True)
    counter = None
    try:
        assert router.stdout.readline().strip() == "router up"
        counter = subprocess.Popen([sys.executable, "-c", ROS_COUNTER, endpoint(port)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True)  # fmt: skip
        assert counter.stdout.readline().strip() == "ready", counter.stderr.read()
        r = run_cli("--config", ROOT / "scenes" / "two_hands" / "config.toml", "run", "--duration", "4", "--ros2", endpoint(port),
                    "--set", "zenoh.enabled=false", timeout=240)  # the node's own session only: 7447 may be another's
        assert r.returncode == 0 and r.stderr == "", r.stderr
        ticks = {name: s["ticks"] for name, s in json.loads(r.stdout.split("loop stats: ")[1].splitlines()[0])["devices"].items()}
        got = json.loads(counter.communicate("\n", timeout=30)[0])
    finally:
        router.kill()
        if counter is not None:
            counter.kill()
    for name in ("left", "right"):
        for topic in ("joint_states", "pose", "wrench"):
            assert got[f"{name}/{topic}"] == ticks[name], (name, topic, got, ticks)
        assert got[f"{name}/button"] >= 1


def test_one_foxglove_view_shows_every_device_under_its_own_topics(tmp_path):
    import pickle

    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    from .test_foxglove import records_of, serving, viewer

    (tmp_path / "two.toml").write_text('[zenoh]\nenabled = false\n\n[devices.left.driver.sim]\nscript = "press"\n\n'
                                       '[devices.right.driver.sim]\nscript = "idle"\n')  # fmt: skip
    proc, port = serving("--config", tmp_path / "two.toml", "run", "--duration", "60")
    try:
        seeing = viewer(port, 5, tmp_path / "seen.pkl")
        assert seeing.wait(60) == 0, seeing.stderr.read()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0 and err == "", err
    assert "foxglove view on ws://" not in out, "one address for both: said once, at start (serving read it)"
    got = pickle.load(open(tmp_path / "seen.pkl", "rb"))
    topics = {c["topic"] for c in got["channels"].values()}
    assert {f"/{d}/{t}" for d in ("left", "right") for t in ("ticks", "joint_states", "pose", "wrench", "haptics", "scene")} <= topics, topics
    factory, by_topic = DecoderFactory(), {}
    for cid, _, payload in got["messages"]:
        c = got["channels"][cid]
        decode = factory.decoder_for("cdr", Schema(id=cid, name=c["schemaName"], encoding="ros2msg", data=c["schema"].encode()))
        by_topic.setdefault(c["topic"], []).append((0, decode(payload)))
    left, right = (records_of(by_topic[f"/{d}/ticks"]) for d in ("left", "right"))
    assert len(left) > 250 and len(right) > 250 and set(np.diff(left["tick"])) == set(np.diff(right["tick"])) == {4}
    assert np.linalg.norm(left["force"], axis=1).max() > 0.9 and np.linalg.norm(right["force"], axis=1).max() == 0.0
    assert len(by_topic["/left/scene"]) >= 1 and len(by_topic["/right/scene"]) >= 1, "each device's scene, to a late viewer too"
