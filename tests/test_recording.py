"""MCAP recordings read back with the mcap reader."""

import json
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from omni_server.config import load_config
from omni_server.drivers.sim import SimDriver
from omni_server.recording import ticks
from omni_server.recording.reader import read
from omni_server.recording.resim import Resimulation
from omni_server.recording.writer import Recorder
from omni_server.scene import load_scene
from omni_server.server import Server
from omni_server.servo.loop import CT
from omni_server.servo.record import TICK_DTYPE

from .conftest import ROOT, run_cli, run_cli_all
from .test_servo import REMOTE_WALL, Collect


def read_ticks(path):
    """The tick channel as records, decoded by mcap_ros2 from the message definition in the file
    alone (not this project's reader), with each message's log and publish time."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        decoded = [(m.log_time, m.publish_time, msg) for _, _, m, msg in reader.iter_decoded_messages(topics=["/omni0/ticks"])]
        metadata = {r.name: r.metadata for r in reader.iter_metadata()}
    records = np.zeros(len(decoded), dtype=TICK_DTYPE)
    for i, (_, _, msg) in enumerate(decoded):
        for name in TICK_DTYPE.names:
            records[i][name] = getattr(msg, name)
    times = np.array([(log, publish) for log, publish, _ in decoded], dtype=np.int64).reshape(-1, 2)
    return summary, records, metadata, times


def test_a_recording_holds_every_tick_equal_to_the_live_records(tmp_path):
    config = load_config(None, ["zenoh.enabled=false"])
    sink = Collect()
    server = Server(config, sinks=[sink])
    recorder = Recorder(server, tmp_path / "r.mcap")
    server.add_service(recorder)
    server.start(duration_s=3.0)
    server.wait(60)
    summary = server.stop()
    mcap_summary, recorded, metadata, times = read_ticks(tmp_path / "r.mcap")
    assert len(recorded) == summary["ticks"] == recorder.ticks
    assert np.array_equal(recorded["tick"], np.arange(len(recorded)))
    for name in TICK_DTYPE.names:  # every field of every tick, as the loop wrote it
        assert np.array_equal(recorded[name], sink.records[name], equal_nan=True), name
    assert recorded.tobytes() == sink.records.tobytes()
    offset = int(metadata["omni_server"]["clock_offset_ns"])
    assert np.array_equal(times[:, 0], sink.records["t_ns"] + offset) and np.array_equal(times[:, 1], times[:, 0]), "stamped with the tick's time"
    assert read(tmp_path / "r.mcap")[0].tobytes() == sink.records.tobytes(), "the project's reader agrees"
    assert np.isnan(recorded["gimbal"]).all() and np.isnan(recorded["orientation"]).all(), "the sim measures no stylus pose"
    stats = mcap_summary.statistics
    tick_channel = next(c.id for c in mcap_summary.channels.values() if c.topic == "/omni0/ticks")
    assert stats.channel_message_counts[tick_channel] == len(recorded)
    assert sum(stats.channel_message_counts.values()) == stats.message_count and len(mcap_summary.chunk_indexes) > 1
    schema = mcap_summary.schemas[mcap_summary.channels[tick_channel].schema_id]
    channel = mcap_summary.channels[tick_channel]
    assert (schema.name, schema.encoding, channel.message_encoding) == ("omni_server/msg/Tick", "ros2msg", "cdr")
    assert metadata["scene"]["name"] == "default" and json.loads(metadata["config"]["json"])["device"]["model"] == "omni"


def test_the_reader_finds_the_ticks_among_other_messages_chunked_or_not(tmp_path):
    # Written by another tool: display-like messages between the ticks, in small chunks that
    # split the ticks, and once with no chunks at all.
    rng = np.random.default_rng(3)
    records = np.zeros(2500, dtype=TICK_DTYPE)
    records["tick"], records["t_ns"] = np.arange(2500), 10**9 + np.arange(2500) * 10**6
    records["force"] = rng.normal(size=(2500, 3))
    for chunked in (True, False):
        path = tmp_path / f"other{chunked}.mcap"
        with open(path, "wb") as f:
            w = Writer(f, chunk_size=20_000, use_chunking=chunked)
            w.start(profile="", library="a test")
            tick = w.register_channel("/omni0/ticks", "cdr", w.register_schema(ticks.SCHEMA_NAME, "ros2msg", ticks.schema()))
            other = w.register_channel("/other", "json", w.register_schema("other", "jsonschema", b"{}"))
            for i, data in enumerate(ticks.payloads(records)):
                w.add_message(tick, log_time=int(records["t_ns"][i]), data=data, publish_time=0, sequence=i)
                if i % 7 == 0:  # a message of the tick's length too, on another channel
                    w.add_message(other, log_time=int(records["t_ns"][i]), data=bytes(len(data)), publish_time=0)
            w.finish()
        assert read(path)[0].tobytes() == records.tobytes(), f"chunked={chunked}"


def test_a_6_s_run_records_every_tick_the_loop_ran_in_under_160_bytes_each(tmp_path):
    path = tmp_path / "cli.mcap"
    r = run_cli("run", "--duration", "6", "--record", path, "--set", "zenoh.enabled=false", timeout=400, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    stats = json.loads(r.stdout.splitlines()[-1].split("loop stats: ")[1])
    _, recorded, _, _ = read_ticks(path)
    assert len(recorded) == stats["ticks"] == stats["recording"]["ticks"]
    assert path.stat().st_size / len(recorded) <= 160


def test_info_describes_a_recording_and_bad_files_get_clear_errors(tmp_path):
    path = tmp_path / "i.mcap"
    r = run_cli("run", "--duration", "2", "--record", path, "--set", "zenoh.enabled=false", timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    info = run_cli("info", path, timeout=120)
    assert info.returncode == 0, info.stderr
    d = json.loads(info.stdout)
    assert d["ticks"] >= 2000 and d["channels"]["/omni0/ticks"] == d["ticks"]
    assert d["gaps"]["missing_records"] == [] and d["configured_rate_hz"] == 1000.0
    t = read(path)[0]["t_ns"]
    assert d["tick_rate_hz"] == pytest.approx((len(t) - 1) * 1e9 / (t[-1] - t[0]), rel=1e-9) and d["tick_rate_hz"] < 1001
    assert "shutdown" in d["faults"]
    bad = {
        "empty.mcap": b"",
        "text.mcap": b"not a recording\n",
        "cut.mcap": path.read_bytes()[: path.stat().st_size // 2],
    }
    for name, data in bad.items():
        (tmp_path / name).write_bytes(data)
    reasons = {"empty.mcap": "empty file", "text.mcap": "not an MCAP file", "cut.mcap": "corrupt or truncated", "missing.mcap": "cannot open"}
    cases = [(command, name) for command in (["info"], ["analyze", "--out", tmp_path / "a"], ["replay", "--resimulate"], ["replay"])
             for name in reasons]  # fmt: skip
    cases += [(["recover"], name) for name in ("empty.mcap", "text.mcap", "missing.mcap")]
    results = run_cli_all([(command[0], tmp_path / name, *command[1:]) for command, name in cases])
    for (command, name), r in zip(cases, results):
        reason = reasons[name] if command != ["recover"] else ""
        assert r.returncode == 7 and str(tmp_path / name) in r.stderr and reason in r.stderr, (command, name, r.stderr)
    assert not (tmp_path / "a").exists()


# --- the recording as a ROS 2 bag ----------------------------------------------------------------


def unit(q):
    return abs(q.w**2 + q.x**2 + q.y**2 + q.z**2 - 1.0) < 1e-9


@pytest.fixture(scope="module")
def eventful_run(tmp_path_factory):
    """3 s on the default scene with a remote force, a driver error, a scene load and new params."""
    path = tmp_path_factory.mktemp("fox") / "events.mcap"
    config = load_config(None, ["zenoh.enabled=false"])
    scene = load_scene(ROOT / "scenes" / "default.toml", config.device)
    base = SimDriver.from_config(config, scene)
    server = Server(config, scene=scene, driver=SimDriver(config.device.arm, base.table, base.initial_q(), error_tick=1500))
    server.add_service(Recorder(server, path))
    server.start(duration_s=3.0)
    for tick, act in ((500, lambda: server.apply_force([0.0, 0.2, 0.0], ttl=0.2)),
                      (2000, lambda: server.load_scene_text(REMOTE_WALL.format(k=400.0), "<wall>")),
                      (2500, lambda: server.set_params(max_force=2.0))):  # fmt: skip
        while server.control.i8[CT.ticks] < tick:
            time.sleep(0.001)
        act()
    assert server.wait(60)
    return path, server.stop()


def test_rosbags_reads_the_recording_as_a_ros2_bag_and_every_message_matches_the_ticks(eventful_run):
    # rosbags (the pure-Python rosbag2 library) opens only ROS 2 bags; its AnyReader builds the
    # types it does not know (the tick message) from the definitions in the file.
    path, _ = eventful_run
    records = read(path)[0]
    with AnyReader([path]) as bag:
        seen = {}
        for connection, t, raw in bag.messages():
            seen.setdefault(connection.topic, []).append((connection.msgtype, t, bag.deserialize(raw, connection.msgtype)))
    types = {topic: {m[0] for m in msgs} for topic, msgs in seen.items()}
    assert types == {"/omni0/ticks": {"omni_server/msg/Tick"}, "/tf": {"tf2_msgs/msg/TFMessage"},
                     "/omni0/joint_states": {"sensor_msgs/msg/JointState"}, "/omni0/pose": {"geometry_msgs/msg/PoseStamped"},
                     "/omni0/wrench": {"geometry_msgs/msg/WrenchStamped"}, "/omni0/haptics": {"visualization_msgs/msg/MarkerArray"},
                     "/omni0/scene": {"visualization_msgs/msg/MarkerArray"}, "/rosout": {"rcl_interfaces/msg/Log"}}  # fmt: skip
    ticks_back = seen["/omni0/ticks"]
    assert len(ticks_back) == len(records)
    for i in (0, 1, len(records) // 2, len(records) - 1):
        for name in records.dtype.names:
            assert np.array_equal(np.asarray(getattr(ticks_back[i][2], name)), records[i][name], equal_nan=True), name
    offset = read_ticks(path)[2]["omni_server"]["clock_offset_ns"]
    by_time = {int(t) + int(offset): rec for t, rec in zip(records["t_ns"], records)}  # wall-clock stamp -> its tick
    # One view per 1/60 s of recorded time that has a tick in it (a loaded machine may stretch the run).
    periods = len(np.unique((records["t_ns"] - records["t_ns"][0]) // round(1e9 / 60)))
    for topic in ("/tf", "/omni0/joint_states", "/omni0/pose", "/omni0/wrench", "/omni0/haptics"):
        assert len(seen[topic]) == periods, topic

    def stamp(header):
        return header.stamp.sec * 10**9 + header.stamp.nanosec

    for (_, t, js), (_, _, pose), (_, _, wrench), (_, _, tf) in zip(*(seen[k] for k in ("/omni0/joint_states", "/omni0/pose", "/omni0/wrench", "/tf"))):
        rec = by_time[stamp(js.header)]
        assert t == stamp(js.header), "logged at the tick's time"
        assert list(js.name) == ["waist", "shoulder", "elbow", "yaw", "pitch", "roll"]
        assert np.array_equal(js.position[:3], rec["q"]) and np.array_equal(js.velocity[:3], rec["qdot"]) and np.array_equal(js.effort[:3], rec["tau"])
        assert np.isnan(js.position[3:]).all(), "the sim measures no gimbal"
        p = pose.pose.position
        assert [p.x, p.y, p.z] == rec["x"].tolist() and unit(pose.pose.orientation) and pose.header.frame_id == "base"
        f = wrench.wrench.force
        assert [f.x, f.y, f.z] == rec["force"].tolist() and by_time[stamp(wrench.header)] is rec
        assert [(x.header.frame_id, x.child_frame_id) for x in tf.transforms] == [("base", "tip"), ("base", "proxy")]
        v = tf.transforms[1].transform.translation
        assert [v.x, v.y, v.z] == rec["proxy"].tolist() and all(unit(x.transform.rotation) for x in tf.transforms)
    scenes = [m for _, _, m in seen["/omni0/scene"]]
    assert len(scenes) == 2, "the starting scene and the one loaded"
    assert scenes[1].markers[0].action == 3 and [m.ns for m in scenes[1].markers[1:]] == ["object/wall"], "DELETEALL, then the wall"
    assert all(len(m.points) % 3 == 0 and m.type == 11 for s in scenes for m in s.markers[1:]), "triangle lists"
    for (_, _, haptics), (_, _, js) in zip(seen["/omni0/haptics"], seen["/omni0/joint_states"]):
        rec, markers = by_time[stamp(js.header)], {m.ns: m for m in haptics.markers}
        arm = np.array([[p.x, p.y, p.z] for p in markers["arm"].points])
        assert markers["arm"].type == 4 and len(arm) == 5, "a line through turret, shoulder, elbow, tip and stylus"
        assert np.allclose(arm[3], rec["x"], atol=1e-12) and np.allclose(np.linalg.norm(np.diff(arm, axis=0), axis=1)[1:3], 0.135)
        p = markers["tip"].pose.position
        assert [p.x, p.y, p.z] == rec["x"].tolist()
    arrows = [m for _, _, a in seen["/omni0/haptics"] for m in a.markers if m.ns == "force"]
    assert arrows and all(m.type == 0 and len(m.points) == 2 for m in arrows), "a force arrow from the tip while in contact"
    logs = [m.msg for _, _, m in seen["/rosout"]]
    for needle in ("started", "remote force", "driver_error at tick 1500", "loaded from <wall>", "parameters set", "stopped"):
        assert any(needle in line for line in logs), (needle, logs)


def test_mid_run_changes_are_kept_as_metadata_and_resimulation_warns_about_them(eventful_run):
    path, _ = eventful_run
    _, _, metadata = read(path)
    assert {"scene.1", "params.1"} <= set(metadata) and "wall" in metadata["scene.1"]["toml"]
    assert json.loads(metadata["params.1"]["json"])["max_force"] == 2.0
    assert len(Resimulation(path).warnings) == 2


def test_the_scene_markers_decode_with_every_vertex_in_both_ros2_readers():
    """The scene's MarkerArray is spliced (recording/ros2.py scene_meshes); rosbags and mcap_ros2
    (from the definition text alone) read every field and every triangle's vertices back."""
    from mcap_ros2._dynamic import generate_dynamic  # what mcap_ros2.decoder decodes with

    from omni_server.recording import ros2

    scene = load_scene(ROOT / "scenes" / "labyrinth.toml")
    data = ros2.scene_meshes(123_456_789_000, scene)
    name = "visualization_msgs/msg/MarkerArray"
    decoders = [lambda b: ros2.STORE.deserialize_cdr(b, name),
                lambda b: generate_dynamic(name, ros2.schema(name).decode())[name](b)]  # fmt: skip
    for decode in decoders:
        markers = decode(data).markers
        assert len(markers) == len(scene.objects) + 1 and markers[0].action == 3  # DELETEALL first
        for i, (obj, m) in enumerate(zip(scene.objects, markers[1:])):
            expected = np.asarray(obj.mesh.vertices)[np.asarray(obj.mesh.faces)].reshape(-1, 3)
            got = np.array([(p.x, p.y, p.z) for p in m.points])
            assert m.ns == f"object/{obj.name}" and m.id == i and m.type == 11  # TRIANGLE_LIST
            assert np.array_equal(got, expected)
            assert m.header.stamp.sec == 123 and m.header.stamp.nanosec == 456_789_000
            assert m.colors == [] and m.text == "" and m.mesh_use_embedded_materials is False
