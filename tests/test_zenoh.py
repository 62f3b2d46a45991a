"""Zenoh for real: sessions on loopback, the server and its clients in separate processes."""

import json
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from omni_server import faults
from omni_server.client import Client, CommandRefused
from omni_server.config import load_config
from omni_server.server import Server
from omni_server.servo.loop import CT
from omni_server.servo.record import TICK_DTYPE, describe
from omni_server.transport import wire
from omni_server.transport.bridge import ZenohBridge

from .conftest import ROOT, run_cli
from .test_servo import Collect


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def server_with_bridge(port, *overrides):
    config = load_config(None, [f'zenoh.listen=["{endpoint(port)}"]', *overrides])
    sink = Collect()
    server = Server(config, sinks=[sink])
    server.attach(ZenohBridge(server, config.zenoh))
    return server, sink


SUBSCRIBER = textwrap.dedent(
    """
    import sys, numpy as np
    from omni_server.client import Client
    with Client(sys.argv[1]) as c:
        got = []
        it = c.states(timeout=float(sys.argv[3]))
        print("ready", flush=True)
        for record, replay in it:
            got.append(record)
        np.save(sys.argv[2], np.array(got))
    """
)


def spawn_python(code, *args):
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_a_subscriber_in_another_process_gets_every_tick_in_order_and_equal(tmp_path):
    port = free_port()
    server, sink = server_with_bridge(port)
    out = tmp_path / "got.npy"
    proc = spawn_python(SUBSCRIBER, endpoint(port), out, 3.0)
    # Its imports done (seconds beside other tests), its generator declares on first next(): give
    # that a moment.
    assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
    time.sleep(0.5)
    server.start(duration_s=10.0)
    assert server.wait(60)
    server.stop()
    proc.communicate(timeout=60)
    assert proc.returncode == 0
    got, sent = np.load(out), sink.records
    assert len(got) >= 0.999 * len(sent), (len(got), len(sent))
    assert np.all(np.diff(got["tick"]) == 1), "out of order or gaps"
    mine = sent[np.isin(sent["tick"], got["tick"])]
    assert mine.tobytes() == got.astype(sent.dtype).tobytes()


def test_liveliness_and_info_from_a_server_process():
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "omni_server", "run", "--duration", "6", "--set", f'zenoh.listen=["{endpoint(port)}"]'],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        with Client(endpoint(port)) as client:
            assert client.wait_alive(60.0)
            info = client.info()
            assert info["device"]["model"] == "omni" and info["wire_versions"] == wire.VERSIONS
            assert info["scene"]["name"] == "default" and info["keys"]["state"] == "omni/omni0/state"
            assert info["replay"] is False and info["remote_control"] is False and info["driver"]["kind"] == "sim"
            proc.wait(timeout=60)
            assert proc.returncode == 0
            time.sleep(0.5)
            assert not client.alive()
    finally:
        proc.kill()


FORCE_SENDER = textwrap.dedent(
    """
    import sys, json
    from omni_server.client import Client
    with Client(sys.argv[1]) as c:
        print(json.dumps(c.send_force([0.0, 0.8, 0.0], ttl=0.3)), flush=True)
    """
)


def test_a_remote_force_reaches_the_rendered_force_and_expires():
    port = free_port()
    server, sink = server_with_bridge(port, "control.allow_remote=true", "driver.sim.script=idle", "servo.ramp_in_s=0")
    server.start(duration_s=120.0)
    while server.control.i8[CT.ticks] < 1500:
        time.sleep(0.01)
    # The sender's start can take seconds beside other tests: the run lasts until it has sent.
    proc = spawn_python(FORCE_SENDER, endpoint(port))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert json.loads(out)["ok"] is True
    time.sleep(1.0)  # past its ttl
    server.stop()
    r = sink.records
    # The remote force as the loop took it (f_ext): one block, as long as its ttl and no longer.
    pushed = np.flatnonzero(r["f_ext"][:, 1] > 0.79)
    assert len(pushed) > 0 and np.all(np.diff(pushed) == 1)
    span_s = (r["t_ns"][pushed[-1]] - r["t_ns"][pushed[0]]) * 1e-9
    assert 0.25 < span_s <= 0.3, span_s
    # Rendered whole on every tick without a fault (a fault that zeroes the force, as a stale
    # scene on a loaded machine does, is not the ttl's business: in one CI run the force held
    # for 67 ms of the 300), then gone.
    clean = pushed[r["flags"][pushed] == 0]
    assert len(clean) > 0 and np.allclose(r["force"][clean], r["f_ext"][clean]), faults.describe(int(np.bitwise_or.reduce(r["flags"][pushed])))
    assert np.all(r["force"][pushed[-1] + 5 :, 1] == 0) and np.all(r["f_ext"][pushed[-1] + 1 :] == 0)


def test_scene_swap_mid_run_from_the_cli_keeps_the_loop_going():
    port = free_port()
    server, sink = server_with_bridge(port, "control.allow_remote=true")
    server.start(duration_s=6.0)
    while server.control.i8[CT.ticks] < 2000:
        time.sleep(0.01)
    r = run_cli("load-scene", ROOT / "scenes" / "thin_plate.toml", "--connect", endpoint(port), timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["scene"]["name"] == "thin_plate"
    swapped_at = int(server.control.i8[CT.ticks])
    server.wait(60)
    server.stop()
    assert server.scene.name == "thin_plate" and server.feed.version == 2
    rec = sink.records
    window = rec[(rec["tick"] > swapped_at - 500) & (rec["tick"] < swapped_at + 500)]
    # Every tick ran, none zeroed by a fault: the loop never waits on the scene thread.
    assert np.all(np.diff(window["tick"]) == 1)
    zeroed = int(np.bitwise_or.reduce(window["flags"])) & (faults.ZEROING & ~faults.OVERRUN)
    assert not zeroed, faults.describe(zeroed)
    # (Deadlines during the swap are measured by `omni-server bench zenoh`, not asserted here.)


@pytest.fixture(scope="module")
def remote_server():
    port = free_port()
    server, sink = server_with_bridge(port, "control.allow_remote=true")
    server.start()
    client = Client(endpoint(port))
    yield server, client, sink
    client.close()
    server.stop()


BAD = [
    ("force_feedback", bytes(np.random.default_rng(0).integers(0, 256, 40, dtype=np.uint8)), "not a JSON message"),
    ("force_feedback", wire.encode_force([0.0, 0.1, 0.0], 0.1).replace(b"OMNF\x02\x00", b"OMNF\x07\x00", 1), "unsupported force_feedback version 7"),
    ("force_feedback", b'{"version": 2, "force": [NaN, 0, 0], "ttl": 0.1}', "NaN is not a number"),
    ("force_feedback", wire.encode_force([1e9, 0.0, 0.0], 0.1), "exceeds the device limit"),
    ("force_feedback", wire.encode_force([0.1, 0.0, 0.0], 100.0), "ttl must be in"),
    ("cmd/scene", b"x" * (10 << 20), "exceeds the limit"),
    ("cmd/scene", b'title = "not a scene"\n', "unknown key"),
    ("cmd/scene", b"[[object]\nname=", "TOML"),
    ("cmd/params", b'{"version": 2, "max_force": 9.0}', "max_force"),
    ("cmd/params", b'{"version": 2, "materials": {"nope": {"stiffness": 1}}}', "no object 'nope'"),
    ("cmd/params", b'{"version": 3}', "unsupported cmd/params version 3"),
]


@pytest.mark.parametrize("key, payload, reason", BAD, ids=[f"{k}-{r[:20]}" for k, _, r in BAD])
def test_malformed_commands_are_refused_with_the_reason(remote_server, key, payload, reason):
    server, client, _ = remote_server
    before = int(server.control.i8[CT.ticks])
    with pytest.raises(CommandRefused, match=reason.replace("(", r"\(").replace("[", r"\[")):
        client.request(key, payload, timeout=20.0)
    time.sleep(0.01)  # a refusal can come back within one servo period
    assert server.running() and server.control.i8[CT.ticks] > before


def test_the_loop_ran_on_through_the_bad_commands(remote_server):
    server, client, sink = remote_server
    time.sleep(0.5)
    rec = sink.records
    assert np.all(np.diff(rec["tick"]) == 1) and server.running()
    assert not np.any(rec["flags"] & (faults.ZEROING & ~faults.OVERRUN))  # the loop never noticed
    # Good commands still work.
    assert client.set_params(max_force=2.0, materials={"box": {"stiffness": 300.0}})["max_force"] == 2.0
    assert server.safety[0] == 2.0


def test_commands_are_refused_unless_remote_control_is_allowed():
    port = free_port()
    server, _ = server_with_bridge(port)
    server.start()
    try:
        with Client(endpoint(port)) as client:
            with pytest.raises(CommandRefused, match="remote control is disabled"):
                client.send_force([0.0, 0.1, 0.0], ttl=0.1)
            with pytest.raises(CommandRefused, match="remote control is disabled"):
                client.load_scene((ROOT / "scenes" / "thin_plate.toml").read_text())
    finally:
        server.stop()


def test_the_wire_format_doc_matches_the_layouts():
    doc = (ROOT / "docs" / "wire-format.md").read_text()
    for magic, dtype in ((b"OMNS", wire.STATE), (b"OMNJ", wire.JOINTS), (b"OMNP", wire.POSE), (b"OMNF", wire.FORCE)):
        assert f"`{magic.decode()}`" in doc and f"({dtype.itemsize} bytes)" in doc
    for field in describe():
        assert f"| {8 + field['offset']} | " in doc and f" | {field['name']} | " in doc and field["doc"].split(" (")[0] in doc
    example = bytes.fromhex("4f4d4e4602000000" + "00" * 8 + "000000000000e03f" + "000000000000d0bf" + "9a9999999999c93f")
    assert wire.encode_force([0.0, 0.5, -0.25], 0.2) == example


def test_a_new_state_version_breaks_no_client_of_the_other_messages(monkeypatch):
    # One VERSION served every message: a field added to the record would have refused every
    # unchanged force and params client too.
    force_v2, params_v2 = wire.encode_force([0.0, 0.1, 0.0], 0.1), b'{"version": 2, "max_force": 1.0}'
    state_v2 = wire.state_payloads(np.zeros(1, TICK_DTYPE), wire.state_header())[0]
    monkeypatch.setitem(wire.VERSIONS, "state", 3)
    force, ttl = wire.decode_force(force_v2, 3.3, 1.0)
    assert force.tolist() == [0.0, 0.1, 0.0] and ttl == 0.1
    assert wire.decode_json(params_v2, "cmd/params")["max_force"] == 1.0
    with pytest.raises(wire.WireError, match="unsupported state version 2 \\(this side speaks 3\\)"):
        wire.decode_state(state_v2)
    assert wire.decode_state(wire.state_payloads(np.zeros(1, TICK_DTYPE), wire.state_header())[0])[0]["tick"] == 0


def test_echo_prints_decoded_states_from_a_live_server():
    port = free_port()
    server, _ = server_with_bridge(port)
    server.start(duration_s=8.0)
    try:
        r = run_cli("echo", "state", "--connect", endpoint(port), "--count", "3", "--rate", "0", "--duration", "30", timeout=120)
    finally:
        server.stop()
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("omni/omni0/state: ")]
    assert len(lines) >= 3
    first = json.loads(lines[0].split(": ", 1)[1])
    assert set(first) >= {"tick", "t_ns", "q", "x", "force", "flags"} and first["replay"] is False


def test_clients_tell_a_replay_from_a_live_device():
    port = free_port()
    config = load_config(None, [f'zenoh.listen=["{endpoint(port)}"]'])
    server = Server(config)
    server.attach(ZenohBridge(server, config.zenoh, replay=True))  # what `omni-server replay` publishes with
    server.start(duration_s=4.0)
    try:
        with Client(endpoint(port)) as client:
            assert client.wait_alive(30.0) and client.info()["replay"] is True
            record, replay = next(client.states(timeout=10.0))
            assert replay is True and record["tick"] >= 0
            latest = client.latest()
            assert latest is not None and latest[1] is True
    finally:
        server.stop()


def test_state_payloads_are_the_state_messages_byte_for_byte():
    records = np.zeros(5, dtype=TICK_DTYPE)
    records["tick"], records["force"][:, 1] = np.arange(5), np.linspace(-1, 1, 5)
    for flags in (0, wire.FLAG_REPLAY):
        assert wire.state_payloads(records, wire.state_header(flags)) == [m.tobytes() for m in wire.states(records, flags)]


def test_the_stats_topic_sums_up_the_ticks_it_saw_since_it_last_spoke():
    # Fed the records in batches of 1-3, as the feeder hands them over; checked against the rows.
    rng = np.random.default_rng(5)
    rows = np.zeros(200, dtype=TICK_DTYPE)
    rows["t_ns"] = np.arange(200) * 1_000_000 + rng.integers(0, 50_000, 200)
    rows["period_error_ns"] = rng.integers(-40_000, 40_000, 200)
    rows["period_error_ns"][[17, 90]] = 3_000_000  # two overruns of a 1 ms period
    rows["force"] = rng.normal(0.0, 1.0, (200, 3))
    rows["flags"][120] = faults.GEOMETRY_STALE
    sent = []
    bridge = ZenohBridge.__new__(ZenohBridge)  # the publishing side alone: no session needed for this
    bridge.pubs = {"stats": type("Pub", (), {"put": staticmethod(sent.append)})}
    bridge.server = type("Host", (), {"period_ns": 1_000_000, "dropped_records": 7})
    bridge.feeder, bridge.flags, bridge._window = None, 0, []
    bridge.endpoints = type("Endpoints", (), {"refusals": type("Refusals", (), {"count": 2})})
    cuts = np.cumsum(rng.integers(1, 4, 200))
    for batch in np.split(rows, cuts[cuts < 200]):
        bridge._window.append((batch["t_ns"], batch["period_error_ns"], batch["flags"], batch["force"]))
    bridge._stats()
    stats = json.loads(sent[0])
    span_s = (rows["t_ns"][-1] - rows["t_ns"][0]) * 1e-9
    assert stats["rate_hz"] == pytest.approx(199 / span_s)
    assert stats["jitter_p99_us"] == pytest.approx(np.percentile(np.abs(rows["period_error_ns"]), 99) / 1e3)
    assert stats["overruns"] == 2 and stats["dropped"] == 7 and stats["rejected_commands"] == 2
    assert stats["faults"] == ["geometry_stale"]
    assert stats["max_force_n"] == pytest.approx(max(np.linalg.norm(f) for f in rows["force"]))
    assert bridge._window == []
