"""The device as a ROS 2 node over rmw_zenoh: its names and framing against rmw_zenoh's design
document, its CDR against rosbags' serializer, and a live run on the graph, with a zenoh router
standing in for rmw_zenohd, watched by a raw zenoh subscriber and by zenoh-ros2-sdk, an rmw_zenoh
client nobody here wrote. No ROS 2 runs here: there is none in Debian or on PyPI."""

import inspect
import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from rosbags.typesys import Stores, get_typestore

from omni_server.recording import ros2 as display
from omni_server.recording.reader import read
from omni_server.servo.record import TICK_DTYPE
from omni_server.transport import rmw
from omni_server.transport.cdr import Messages
from omni_server.transport.ros2_messages import Frames, templates
from omni_server.transport.ros2_node import TYPES, typestore

from .conftest import ROOT, cli_command
from .test_zenoh import endpoint, free_port

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


# --- 1. names and framing, as rmw_zenoh's design document gives them -----------------------------

def test_type_hashes_are_the_published_ones():
    # From `ros2 topic info -v` outputs and rmw_zenoh's design document (std_msgs/String).
    store = typestore()
    assert store.hash_rihs01("std_msgs/msg/String") == STRING_HASH
    assert store.hash_rihs01(TYPES["joint_states"]) == "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
    assert store.hash_rihs01(TYPES["pose"]) == "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
    assert store.hash_rihs01(TYPES["wrench"]) == "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77"
    assert store.hash_rihs01(TYPES["tf"]) == "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"


def test_keys_and_tokens_are_the_design_documents_examples():
    assert rmw.data_key(0, "/chatter", "std_msgs/msg/String", STRING_HASH) == f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert rmw.data_key(0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH).startswith("0/robot1/chatter/std_msgs::msg::dds_::String_/")
    listener = rmw.Node(0, "aac3178e146ba6f1fc6e6a4085e77f21", "/", "listener")
    assert listener.token() == "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    talker = rmw.Node(0, "8b20917502ee955ac4476e0266340d5c", "/", "talker")
    assert talker.endpoint_token(10, rmw.PUBLISHER, "/chatter", "std_msgs/msg/String", STRING_HASH, rmw.Qos(depth=7)) == (
        f"@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")
    assert [rmw.Qos(depth=10).token_field(), rmw.Qos(rmw.BEST_EFFORT, depth=5).token_field(),
            rmw.Qos(durability=rmw.TRANSIENT_LOCAL, depth=1).token_field(), rmw.Qos(depth=42).token_field()] == [
        "::,10:,:,:,,", "2::,5:,:,:,,", ":1:,1:,:,:,,", "::,:,:,:,,"]  # fmt: skip


def test_a_gid_and_an_attachment_are_an_rmw_zenoh_talkers():
    # A real rmw_zenoh (Jazzy) talker's token and the attachment of its third sample.
    token = f"@ros2_lv/87/78cf7f7f723020cd89f943acf3eb2710/0/11/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,"
    gid = bytes.fromhex("31b1bb10e2fda68e3b7018e216540748")
    assert rmw.gid(token) == gid
    raw = bytes.fromhex("0300000000000000dca5f02d39ace818" "10" "31b1bb10e2fda68e3b7018e216540748")
    assert rmw.read_attachment(raw) == (3, 1794873813091001820, gid)
    assert rmw.attachment(3, 1794873813091001820, gid) == raw
    with pytest.raises(ValueError, match="33 bytes"):
        rmw.read_attachment(raw[:-1])


# --- 2. CDR: the templates against rosbags, byte for byte ----------------------------------------

FRAMES = Frames("/omni0")
#: A device placed in the scene by a base pose: its tip and proxy hang from ``world``, and so does its base.
PLACED = Frames("/left", ((0.1, 0.2, -0.3), 0.7))
STORE = get_typestore(Stores.ROS2_HUMBLE)  # the display's own store: its messages, one at a time

values = st.floats(allow_nan=True, allow_infinity=True, width=64)


def records(n):
    return st.builds(lambda fields, buttons, t: (fields, buttons, t),
                     st.fixed_dictionaries({f: arrays(np.float64, (n, k), elements=values)
                                            for f, k in (("q", 3), ("qdot", 3), ("tau", 3), ("x", 3), ("force", 3),
                                                         ("proxy", 3), ("gimbal", 3), ("orientation", 4))}),
                     arrays(np.int64, n, elements=st.integers(0, 3)),
                     arrays(np.int64, n, elements=st.integers(0, 2**31 * 10**9 - 1)))  # int32 seconds: until 2038  # fmt: skip


def display_message(name: str, rec, t_ns: int, frames: Frames):
    """What recording/ros2.py builds for ``name``, in the node's frames (its wrench in the scene's
    frame, where a recording's is at the tip)."""
    T = STORE.types
    if name == "joint_states":
        return display.joint_states(t_ns, rec)
    if name == "pose":
        return display.pose(t_ns, rec, frames)
    if name == "wrench":
        header = T["std_msgs/msg/Header"](stamp=display._time(t_ns), frame_id=frames.scene)
        return T["geometry_msgs/msg/WrenchStamped"](header=header, wrench=display.wrench(t_ns, rec).wrench)
    if name == "tf":
        return display.frame_transforms(t_ns, rec, frames)
    raise AssertionError(name)


@pytest.mark.parametrize("frames", [FRAMES, PLACED], ids=["at the origin", "placed"])
@settings(max_examples=40, deadline=None)
@given(batch=records(3))
def test_each_template_is_the_generic_serializers_message_byte_for_byte(frames, batch):
    fields, buttons, t_ns = batch
    rec = np.zeros(len(t_ns), dtype=TICK_DTYPE)
    for f, v in fields.items():
        rec[f] = v
    rec["buttons"] = buttons
    made = Messages(templates(frames)).payloads(rec, t_ns)
    for name in ("joint_states", "pose", "wrench", "tf"):
        for i in range(len(rec)):
            assert made[name][i] == display.serialize(display_message(name, rec[i], int(t_ns[i]), frames)), (name, i)
    grey_white = [(m[4:8], m[8:12]) for m in made["button"]]
    assert grey_white == [((b & 1).to_bytes(4, "little"), (b >> 1 & 1).to_bytes(4, "little")) for b in buttons.tolist()]


# --- 3. live, on a graph ---------------------------------------------------------------------------

def zenoh_session(mode: str, endpoint: str):
    """A zenoh session: a router listening on ``endpoint``, or a peer joining it there."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints" if mode == "router" else "connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


#: The head of the scripts run in processes of their own.
SESSION = "import json, sys, time, zenoh\n\n" + inspect.getsource(zenoh_session)

ROUTER = SESSION + """
s = zenoh_session("router", sys.argv[1])
print("router up", flush=True)
while True:
    time.sleep(1)
"""

#: zenoh-ros2-sdk as a ROS 2 node of its own: it lists the graph, subscribes to the joint states,
#: publishes a WrenchStamped, and reports.
SDK = """
import json, os, sys, time, traceback
import zenoh_ros2_sdk as sdk
messages, port, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
sdk.get_registry(messages)  # the local definitions: it would clone them from git
try:
    topics = []
    for _ in range(50):
        topics = sdk.get_topic_names_and_types(domain_id=0, router_ip="127.0.0.1", router_port=port, timeout=1.0)
        listed = dict(topics)
        if {"/omni0/joint_states", "/omni0/pose", "/omni0/wrench", "/omni0/button", "/tf"} <= set(listed) and len(listed.get("/omni0/force_feedback", [])) == 2:
            break  # the whole graph: a liveliness query may answer before every token has come
    stamps = []
    sub = sdk.ROS2Subscriber("/omni0/joint_states", "sensor_msgs/msg/JointState",
                             lambda m: stamps.append((m.header.stamp.sec, m.header.stamp.nanosec, list(m.position[:3]))),
                             node_name="sdk_listener", domain_id=0, router_ip="127.0.0.1", router_port=port)
    pub = sdk.ROS2Publisher("/omni0/force_feedback", "geometry_msgs/msg/WrenchStamped", node_name="sdk_pusher",
                            domain_id=0, router_ip="127.0.0.1", router_port=port)
    Header, Time = sdk.get_message_class("std_msgs/msg/Header"), sdk.get_message_class("builtin_interfaces/msg/Time")
    Wrench, Vector3 = sdk.get_message_class("geometry_msgs/msg/Wrench"), sdk.get_message_class("geometry_msgs/msg/Vector3")
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        pub.publish(header=Header(stamp=Time(sec=0, nanosec=0), frame_id="omni0/base"),
                    wrench=Wrench(force=Vector3(x=0.0, y=0.25, z=0.0), torque=Vector3(x=0.0, y=0.0, z=0.0)))
        time.sleep(0.005)
    sub.close(); pub.close()
    print(json.dumps({"topics": topics, "stamps": stamps}), flush=True)
except BaseException:
    traceback.print_exc()
    sys.stderr.flush()
    os._exit(1)
os._exit(0)  # its zenoh session's threads would keep the process
"""

#: A raw zenoh subscriber: every sample of the node's keys, with its attachment.
RAW = SESSION + """
s = zenoh_session("peer", sys.argv[1])
got = []
sub = s.declare_subscriber("0/**", lambda x: got.append((str(x.key_expr), bytes(x.payload).hex(), bytes(x.attachment).hex() if x.attachment else "")))
time.sleep(float(sys.argv[2]))
sub.undeclare()
tokens = [str(r.ok.key_expr) for r in s.liveliness().get("@ros2_lv/0/**", timeout=3.0) if r.ok is not None]
print(json.dumps({"samples": got, "tokens": tokens}), flush=True)
"""


def write_definitions(folder):
    """The message definitions zenoh-ros2-sdk reads, as <pkg>/msg/<Name>.msg files, from rosbags'."""
    store = typestore()
    for typename in (*TYPES.values(), "std_msgs/msg/String"):
        text = store.generate_msgdef(typename, ros_version=2)[0]
        parts = re.split(r"\n=+\nMSG: (\S+)\n", "\n" + text.strip() + "\n")
        for name, body in [(typename, parts[0]), *zip(parts[1::2], parts[2::2])]:
            package, *_, short = name.split("/")
            path = folder / package / "msg" / f"{short}.msg"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(body.strip() + "\n")


@pytest.fixture(scope="module")
def graph(tmp_path_factory):
    """A router, the server on it with remote control on and a recording, a raw subscriber and
    zenoh-ros2-sdk's node beside it, then SIGINT."""
    folder = tmp_path_factory.mktemp("ros2")
    write_definitions(folder / "msgs")
    port = free_port()
    router = subprocess.Popen([sys.executable, "-c", ROUTER, endpoint(port)], stdout=subprocess.PIPE, text=True)
    assert router.stdout.readline().strip() == "router up"
    out, err = folder / "out.txt", folder / "err.txt"
    recording = folder / "run.mcap"
    run = None
    try:
        with open(out, "w") as o, open(err, "w") as e:
            run = subprocess.Popen(cli_command("run", "--ros2", endpoint(port), "--duration", "600", "--record", str(recording),
                                               "--set", "zenoh.enabled=false", "--set", "control.allow_remote=true"),
                                   stdout=o, stderr=e, env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
        deadline = time.monotonic() + 240  # a first start compiles the kernels
        while "first tick" not in out.read_text():
            assert run.poll() is None and time.monotonic() < deadline, err.read_text()
            time.sleep(0.1)
        raw = subprocess.Popen([sys.executable, "-c", RAW, endpoint(port), "3"], stdout=subprocess.PIPE, text=True)
        sdk = subprocess.Popen([sys.executable, "-c", SDK, str(folder / "msgs"), str(port), "2"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)  # fmt: skip
        raw_out, _ = raw.communicate(timeout=120)
        sdk_out, sdk_err = sdk.communicate(timeout=120)
        assert sdk.returncode == 0, sdk_err[-3000:]
        bad = bad_cdr(port)
        time.sleep(0.5)
        run.send_signal(signal.SIGINT)
        run.wait(timeout=120)
    finally:
        for proc in (run, router):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
    stats = json.loads(next(line for line in out.read_text().splitlines() if line.startswith("loop stats: "))[len("loop stats: "):])
    return {"raw": json.loads(raw_out), "sdk": json.loads(sdk_out), "run": run, "stats": stats, "err": err.read_text(),
            "recording": recording, "bad": bad}  # fmt: skip


def bad_cdr(port: int) -> int:
    """Puts 200 payloads that are not a WrenchStamped on its key, fast; returns how many."""
    s = zenoh_session("peer", endpoint(port))
    key = rmw.data_key(0, "/omni0/force_feedback", TYPES["force_feedback"], typestore().hash_rihs01(TYPES["force_feedback"]))
    pub = s.declare_publisher(key)
    time.sleep(0.5)  # the server's subscription is reached through the router
    junk = [b"", b"\x00\x01\x00\x00", b"\x00\x01\x00\x00" + b"\xff" * 40, os.urandom(600), b"\x00\x01\x00\x00" + b"\x10\x00\x00\x00" * 20]
    for i in range(200):
        pub.put(junk[i % len(junk)])
    time.sleep(0.5)
    s.close()
    return 200


def test_the_graph_shows_the_node_its_topics_and_types(graph):
    # As `ros2 node list` and `ros2 topic list -t` see it: the tokens, and the SDK's own listing.
    tokens = graph["raw"]["tokens"]
    assert any(t.endswith("/0/0/NN/%/%omni0/omni_server") for t in tokens), tokens
    listed = dict((name, types) for name, types in graph["sdk"]["topics"])
    for name, typename, topic in (("joint_states", TYPES["joint_states"], "/omni0/joint_states"), ("pose", TYPES["pose"], "/omni0/pose"),
                                  ("wrench", TYPES["wrench"], "/omni0/wrench"), ("tf", TYPES["tf"], "/tf"),
                                  ("button", TYPES["button"], "/omni0/button")):  # fmt: skip
        assert typename in listed.get(topic, []), (topic, listed)
    assert {TYPES["force_feedback"], TYPES["omni_feedback"]} <= set(listed.get("/omni0/force_feedback", [])), listed


def test_every_tick_reaches_a_raw_subscriber_with_rmw_zenohs_key_attachment_and_cdr(graph):
    store = typestore()
    by_key: dict[str, list] = {}
    for key, payload, attachment in graph["raw"]["samples"]:
        by_key.setdefault(key, []).append((bytes.fromhex(payload), bytes.fromhex(attachment)))
    key = f"0/omni0/joint_states/sensor_msgs::msg::dds_::JointState_/{store.hash_rihs01(TYPES['joint_states'])}"
    assert key in by_key, list(by_key)
    joints = by_key[key]
    assert len(joints) > 2000, "3 s of ticks at 1 kHz"
    sequences = [rmw.read_attachment(a)[0] for _, a in joints]
    assert np.all(np.diff(sequences) == 1), "every tick, none lost"
    token = next(t for t in graph["raw"]["tokens"] if "/MP/" in t and "%omni0%joint_states/" in t)
    assert {rmw.read_attachment(a)[2] for _, a in joints} == {rmw.gid(token)}
    stamps = []
    for payload, attachment in joints:
        assert payload[:4] == b"\x00\x01\x00\x00"
        msg = store.deserialize_cdr(payload, TYPES["joint_states"])
        stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        assert rmw.read_attachment(attachment)[1] == stamps[-1], "the source timestamp is the message's stamp"
        assert list(msg.name) == ["waist", "shoulder", "elbow", "yaw", "pitch", "roll"] and np.isfinite(msg.position[:3]).all()
    assert np.all(np.diff(stamps) > 0) and abs(stamps[-1] * 1e-9 - time.time()) < 600
    for name in ("pose", "wrench", "tf"):
        samples = [p for k, v in by_key.items() if f"/{store.hash_rihs01(TYPES[name])}" in k for p, _ in v]
        assert samples and all(store.deserialize_cdr(p, TYPES[name]) for p in samples), name


def test_zenoh_ros2_sdk_receives_the_joint_states_and_its_wrench_is_felt(graph):
    stamps = graph["sdk"]["stamps"]
    assert len(stamps) > 1000, len(stamps)
    ns = [s * 1_000_000_000 + n for s, n, _ in stamps]
    assert np.all(np.diff(ns) > 0)
    records, _, _ = read(graph["recording"])
    pushed = records["f_ext"][:, 1] == 0.25
    assert pushed.sum() > 500, "the SDK's WrenchStamped, 0.25 N along y, reached the device as a remote force"
    assert np.all(records["f_ext"][pushed][:, [0, 2]] == 0.0)


def test_bad_cdr_on_the_force_topic_is_refused_in_a_line_a_second_and_the_run_goes_on(graph):
    assert graph["run"].returncode == 0 and "failed" not in graph["stats"]
    refused = [line for line in graph["err"].splitlines() if "refused /omni0/force_feedback" in line]
    assert 1 <= len(refused) <= 3, graph["err"][-2000:]
    assert "Traceback" not in graph["err"]


def test_without_a_router_the_run_stops_at_once_and_says_where_it_looked():
    port = free_port()
    t0 = time.monotonic()
    done = subprocess.run(cli_command("run", "--ros2", endpoint(port), "--duration", "5", "--set", "zenoh.enabled=false",
                                      "--set", "ros2.router_wait_s=1"), capture_output=True, text=True, timeout=300)  # fmt: skip
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode != 0 and len(lines) == 1, done.stderr
    assert f"no zenoh router answers at {endpoint(port)}" in lines[0] and "ros2.router" in lines[0], lines
    assert "first tick" not in done.stdout
    assert time.monotonic() - t0 < 120


def test_beside_ros2_the_servers_own_session_joins_the_router_it_would_have_listened_on():
    from omni_server.config import load_config
    from omni_server.sinks import beside_ros2

    config = load_config(None, ["ros2.enabled=true"])
    zc = beside_ros2(config)
    assert zc.listen == () and zc.connect == ("tcp/127.0.0.1:7447",), "both default to 7447 on loopback"
    other = load_config(None, ["ros2.enabled=true", 'zenoh.listen=["tcp/127.0.0.1:7450"]'])
    assert beside_ros2(other) == other.zenoh
    assert beside_ros2(load_config(None, [])) == load_config(None, []).zenoh



def test_a_replay_puts_every_recorded_tick_on_the_graph():
    recording = ROOT / "tests" / "data" / "recorded_before_the_plumbing_refactor.mcap"
    ticks = len(read(recording)[0])
    port = free_port()
    router = subprocess.Popen([sys.executable, "-c", ROUTER, endpoint(port)], stdout=subprocess.PIPE, text=True)
    try:
        assert router.stdout.readline().strip() == "router up"
        raw = subprocess.Popen([sys.executable, "-c", RAW, endpoint(port), "12"], stdout=subprocess.PIPE, text=True)
        time.sleep(1.0)  # subscribed before the first tick is played
        done = subprocess.run(cli_command("replay", str(recording), "--ros2", endpoint(port), "--speed", "2", "--set", "zenoh.enabled=false"),
                              capture_output=True, text=True, timeout=300)  # fmt: skip
        assert done.returncode == 0, done.stderr
        seen = json.loads(raw.communicate(timeout=60)[0])
    finally:
        router.kill()
        router.wait()
    joints = [a for k, _, a in seen["samples"] if "/joint_states/" in k]
    assert len(joints) == ticks, (len(joints), ticks)
    assert [rmw.read_attachment(bytes.fromhex(a))[0] for a in joints] == list(range(1, ticks + 1))
