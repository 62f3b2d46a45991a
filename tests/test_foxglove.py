"""The live Foxglove view: the real CLI serving, real WebSocket viewers in other processes
(tests/foxglove_viewer.py), and every message decoded with the schemas the server advertised."""

import base64
import json
import pickle
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory

from omni_server import kinematics
from omni_server.client import Client
from omni_server.recording.reader import read
from omni_server.servo.record import TICK_DTYPE
from omni_server.transport.foxglove import _shut, connections
from omni_server.transport.view_front import ViewFront

from .conftest import ROOT, cli_command, run_cli
from .test_servo import REMOTE_WALL
from .test_zenoh import endpoint, free_port

VIEWER = ROOT / "tests" / "foxglove_viewer.py"
TYPES = {"/omni0/ticks": "omni_server/msg/Tick", "/tf": "tf2_msgs/msg/TFMessage", "/omni0/joint_states": "sensor_msgs/msg/JointState",
         "/omni0/pose": "geometry_msgs/msg/PoseStamped", "/omni0/wrench": "geometry_msgs/msg/WrenchStamped",
         "/omni0/haptics": "visualization_msgs/msg/MarkerArray", "/omni0/scene": "visualization_msgs/msg/MarkerArray",
         "/rosout": "rcl_interfaces/msg/Log"}  # fmt: skip


def serving(*args) -> tuple[subprocess.Popen, int]:
    """The CLI with ``args`` and ``--foxglove 127.0.0.1:0``; returns it and its view's port once
    the loop runs."""
    proc = subprocess.Popen(cli_command(*args, "--foxglove", "127.0.0.1:0"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    port, deadline = None, time.monotonic() + 240
    while True:
        line = proc.stdout.readline()
        assert line and time.monotonic() < deadline, proc.stderr.read() if proc.poll() is not None else "no first tick"
        if m := re.match(r"foxglove view on ws://127\.0\.0\.1:(\d+)$", line.strip()):
            port = int(m.group(1))
        if line.startswith(("first tick", "replaying")) or (port and args[0] == "replay"):
            return proc, port


def viewer(port: int, seconds: float, out, *extra) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(VIEWER), str(port), str(seconds), str(out), *extra], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def decoded(out) -> tuple[dict, dict[str, list]]:
    """What a viewer got (pickled by tests/foxglove_viewer.py): see ``decode``."""
    with open(out, "rb") as f:
        return decode(pickle.load(f))


def decode(got: dict) -> tuple[dict, dict[str, list]]:
    """(serverInfo, topic -> [(log time, message)]) from what a viewer got, each message decoded
    by mcap_ros2 from the schema text the server advertised, nothing of this project's."""
    factory, decoders = DecoderFactory(), {}
    for cid, c in got["channels"].items():
        assert (c["encoding"], c["schemaEncoding"]) == ("cdr", "ros2msg"), c
        decoders[cid] = (c["topic"], factory.decoder_for("cdr", Schema(id=cid, name=c["schemaName"], encoding="ros2msg", data=c["schema"].encode())))
    assert {c["topic"]: c["schemaName"] for c in got["channels"].values()} == TYPES
    topics: dict[str, list] = {}
    for cid, log_time, payload in got["messages"]:
        topic, decode = decoders[cid]
        topics.setdefault(topic, []).append((log_time, decode(payload)))
    return got["info"], topics


def records_of(messages) -> np.ndarray:
    records = np.zeros(len(messages), dtype=TICK_DTYPE)
    for i, (_, msg) in enumerate(messages):
        for name in TICK_DTYPE.names:
            records[i][name] = getattr(msg, name)
    return records


def stamp(header) -> int:
    return header.stamp.sec * 10**9 + header.stamp.nanosec


def test_a_live_view_shows_the_run_to_viewers_in_other_processes_and_a_stuck_one_holds_none_back(tmp_path):
    port = free_port()
    proc, view = serving("run", "--duration", "120", "--set", f'zenoh.listen=["{endpoint(port)}"]', "--set", "control.allow_remote=true")
    try:
        stuck = viewer(view, 60, tmp_path / "stuck.pkl", "stuck")  # subscribes to everything, then never reads
        assert stuck.stdout.readline().strip() == "stuck"
        time.sleep(1.0)  # the second viewer comes late: the scene went out at start
        seeing = viewer(view, 60, tmp_path / "seen.pkl")
        assert seeing.stdout.readline().strip() == "subscribed", seeing.stderr.read()  # its start takes seconds on a busy machine
        time.sleep(3.0)
        with Client(endpoint(port)) as client:
            client.load_scene(REMOTE_WALL.format(k=400.0))  # however long a busy machine takes
        time.sleep(1.5)  # the wall reaches the viewer
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
        assert seeing.wait(30) == 0, seeing.stderr.read()
    finally:
        proc.kill()
        stuck.kill()
    assert proc.returncode == 0, err
    info, topics = decoded(tmp_path / "seen.pkl")
    assert info["op"] == "serverInfo" and info["name"] == "omni_server omni0" and info["capabilities"] == [], "it takes no commands"

    # The tick channel: every field, one tick in four (1 kHz / tick_hz 250), none lost to the stuck viewer.
    ticks = records_of(topics["/omni0/ticks"])
    assert len(ticks) > 4 * 250 and set(np.diff(ticks["tick"])) == {4} and not ticks["tick"][0] % 4
    assert np.array_equal(ticks["x"], kinematics.forward(ticks["q"])), "the decoded angles give the decoded tip"
    assert np.linalg.norm(ticks["force"], axis=1).max() <= 3.3 and np.linalg.norm(ticks["force"], axis=1).max() > 0.1
    offset = np.array([t for t, _ in topics["/omni0/ticks"]]) - ticks["t_ns"]
    assert len(set(offset)) == 1, "logged at the tick's time, on one wall clock"

    # The 3D view at 60 Hz of tick time: a display period's first tick each.
    states = topics["/omni0/joint_states"]
    spacing = np.diff([stamp(m.header) for _, m in states]) / 1e6
    assert len(states) > 4 * 60 and np.median(spacing) == pytest.approx(1000 / 60, abs=1.0)
    assert all(list(m.name) == ["waist", "shoulder", "elbow", "yaw", "pitch", "roll"] for _, m in states)
    # The channels of one display tick share its stamp (each channel's subscription took effect on its own).
    by_stamp = [{stamp(header(m)): m for _, m in topics[topic]} for topic, header in (
        ("/tf", lambda m: m.transforms[0].header), ("/omni0/haptics", lambda m: m.markers[0].header), ("/omni0/pose", lambda m: m.header))]
    common = sorted(set(by_stamp[0]) & set(by_stamp[1]) & set(by_stamp[2]))
    assert len(common) >= len(states) - 2
    for tf, haptics, pose in ([views[t] for views in by_stamp] for t in common):
        markers = {m.ns: m for m in haptics.markers}
        arm = np.array([[p.x, p.y, p.z] for p in markers["arm"].points])
        tip = tf.transforms[0].transform.translation
        assert np.allclose(arm[3], [tip.x, tip.y, tip.z]) and np.allclose(np.linalg.norm(np.diff(arm, axis=0), axis=1)[1:3], 0.135)
        assert [tip.x, tip.y, tip.z] == [pose.pose.position.x, pose.pose.position.y, pose.pose.position.z]
        assert {"arm", "tip", "proxy"} <= set(markers)
    assert any("force" in {m.ns for m in h.markers} for _, h in topics["/omni0/haptics"]), "a force arrow in contact"

    # The scene: sent to the late viewer when it subscribed, then the wall loaded mid-run.
    scenes = [m for _, m in topics["/omni0/scene"]]
    assert [[m.ns for m in s.markers[1:]] for s in scenes] == [["object/floor", "object/box"], ["object/wall"]]
    assert all(s.markers[0].action == 3 and all(m.type == 11 and len(m.points) % 3 == 0 for m in s.markers[1:]) for s in scenes)
    logs = [m.msg for _, m in topics["/rosout"]]
    assert any(line.endswith("loaded from <remote scene>") for line in logs) and any(line.startswith("shutdown at tick") for line in logs), logs


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("fox") / "r.mcap"
    r = run_cli("run", "--duration", "3", "--record", path, "--set", "zenoh.enabled=false")
    assert r.returncode == 0, r.stderr
    return path


def ws_protocol_viewer(port: int, seconds: float) -> subprocess.Popen:
    """A viewer on Foxglove's own client library, which offers only ``foxglove.websocket.v1``
    (tests/node: installed by .ci/run with npm)."""
    return subprocess.Popen(["node", str(ROOT / "tests" / "node" / "ws_protocol_viewer.cjs"), str(port), str(seconds)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip


@pytest.mark.parametrize("client", ["websockets, foxglove.sdk.v1", "@foxglove/ws-protocol, foxglove.websocket.v1"])
def test_a_replay_serves_the_recorded_ticks_to_a_viewer_of_either_protocol_name(recording, tmp_path, client):
    # The SDK answered a client offering only the older name with HTTP 400: Foxglove's own
    # @foxglove/ws-protocol client, older Foxglove and Lichtblick releases.
    proc, view = serving("replay", recording, "--set", "zenoh.enabled=false")
    try:
        seeing = viewer(view, 60, tmp_path / "seen.pkl") if client.startswith("websockets") else ws_protocol_viewer(view, 60)
        out, err = proc.communicate(timeout=120)
        seen, problems = seeing.communicate(timeout=30)
        assert seeing.returncode == 0, problems
    finally:
        proc.kill()
    assert proc.returncode == 0 and json.loads(out.strip().splitlines()[-1])["published"] > 0, err
    if client.startswith("websockets"):
        _, topics = decoded(tmp_path / "seen.pkl")
    else:
        got = json.loads(seen)
        assert got["subprotocol"] == got["offered"] == "foxglove.websocket.v1" and got["errors"] == [], got["errors"]
        got["messages"] = [(int(c), int(t), base64.b64decode(p)) for c, t, p in got["messages"]]
        got["channels"] = {int(c): v for c, v in got["channels"].items()}
        _, topics = decode(got)
    recorded = read(recording)[0]
    got = records_of(topics["/omni0/ticks"])
    assert len(got) > 100 and set(np.diff(got["tick"])) == {4}
    by_tick = recorded[np.searchsorted(recorded["tick"], got["tick"])]
    assert got.tobytes() == by_tick.tobytes(), "every field as recorded"
    assert [m.ns for m in topics["/omni0/scene"][0][1].markers[1:]] == ["object/floor", "object/box"]


def test_a_port_in_use_is_one_line_with_the_config_code():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        r = run_cli("run", "--duration", "1", "--foxglove", str(s.getsockname()[1]), "--set", "zenoh.enabled=false")
    assert r.returncode == 3 and "Traceback" not in r.stderr, r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert "foxglove.port: cannot serve the Foxglove view on 127.0.0.1" in line and "Address already in use" in line
    r = run_cli("run", "--duration", "1", "--foxglove", "localhost:http")
    assert r.returncode == 3 and "--foxglove: foxglove.port: expected [HOST:]PORT, got 'localhost:http'" in r.stderr, r.stderr


FLOOD = """
import asyncio, os, sys, websockets
async def flood():
    async with websockets.connect("ws://127.0.0.1:" + sys.argv[1], subprotocols=["foxglove.sdk.v1"]) as ws:
        for _ in range(3000):  # message data on a client channel never advertised
            await ws.send(b"\\x01\\x01\\x00\\x00\\x00" + os.urandom(16))
        await asyncio.sleep(1.0)
asyncio.run(flood())
"""


def test_a_client_flooding_bad_frames_neither_floods_stderr_nor_stops_the_run():
    proc, view = serving("run", "--duration", "6", "--set", "zenoh.enabled=false")
    try:
        flood = subprocess.run([sys.executable, "-c", FLOOD, str(view)], capture_output=True, text=True, timeout=60)
        assert flood.returncode == 0, flood.stderr
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0 and "Traceback" not in err, err
    said = [line for line in err.splitlines() if "unknown channel" in line]
    assert 1 <= len(said) <= 3, said  # the SDK's line for each of 3,000 bad frames, once a second
    assert said[0].startswith("omni-server: warning: foxglove view: ")


def upgrade_answer(port: int, offer: str | None) -> bytes:
    """The HTTP head the view answers an upgrade request offering ``offer`` with (None: no header)."""
    protocol = f"Sec-WebSocket-Protocol: {offer}\r\n" if offer is not None else ""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n" + protocol.encode() + b"\r\n")  # fmt: skip
        head = b""
        while b"\r\n\r\n" not in head and (chunk := s.recv(4096)):
            head += chunk
    return head.split(b"\r\n\r\n")[0]


def test_the_view_front_names_the_old_protocol_back_to_a_client_that_offers_only_it_and_passes_the_rest_as_asked():
    import foxglove

    sdk = foxglove.start_server(name="t", host="127.0.0.1", port=0, context=foxglove.Context())
    front = ViewFront("127.0.0.1", 0)
    front.start(sdk.port)
    try:
        def chosen(offer):
            head = upgrade_answer(front.port, offer)
            status = head.split(b"\r\n")[0].decode()
            named = re.search(rb"(?im)^sec-websocket-protocol:\s*([^\r\n]*)", head)
            return status.split(" ")[1], named and named.group(1).decode()

        assert chosen("foxglove.websocket.v1") == ("101", "foxglove.websocket.v1")
        assert chosen("chat, foxglove.websocket.v1") == ("101", "foxglove.websocket.v1")
        assert chosen("foxglove.sdk.v1") == ("101", "foxglove.sdk.v1")
        assert chosen("foxglove.websocket.v1, foxglove.sdk.v1") == ("101", "foxglove.sdk.v1"), "the new name when both are offered"
        assert chosen("chat")[0] == chosen(None)[0] == "400", "what the SDK refuses is refused"

        # A connection that sends nothing is ended at once when the SDK's side is shut: the Gate's
        # way out for one past handshake_timeout_s or max_clients.
        before = {c.inode for c in connections(sdk.port)}  # the handshakes above may linger at the SDK a moment
        with socket.create_connection(("127.0.0.1", front.port)) as idle:
            deadline = time.monotonic() + 10
            while not (fresh := [c for c in connections(sdk.port) if c.inode not in before]) and time.monotonic() < deadline:
                time.sleep(0.05)
            (inner,) = fresh
            since = time.monotonic()
            _shut(inner)
            assert idle.recv(1) == b"" and time.monotonic() - since < 0.5
    finally:
        front.close()
        sdk.stop()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", front.port), timeout=1.0)
