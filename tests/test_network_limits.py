"""What anyone who reaches the listeners may cost the server: the live view's scene churn, idle
and stuck WebSocket connections, idle TCP connections to zenoh. The server is the real CLI in
another process; the junk comes from raw sockets here, the real clients from other processes."""

import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import time

from omni_server.config import FoxgloveConfig, ZenohConfig
from omni_server.transport.foxglove import SCENE_RESEND_S, SWEEP_S

from .test_foxglove import decoded, serving, viewer
from .test_hardening import rss_mb
from .test_zenoh import endpoint, free_port

FOX, ZEN = FoxgloveConfig(), ZenohConfig()

UPGRADE = (b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
           b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n")  # fmt: skip


def handshaken(port: int, rcvbuf: int | None = None) -> socket.socket:
    """A WebSocket connection to the view, read up to the end of the server's 101 and no further."""
    s = socket.socket()
    if rcvbuf:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.connect(("127.0.0.1", port))
    s.sendall(UPGRADE)
    head = b""
    while not head.endswith(b"\r\n\r\n"):
        head += s.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return s


def exactly(s: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = s.recv(n - len(data))
        assert chunk, "the server ended the connection"
        data += chunk
    return data


def text_frame(s: socket.socket) -> dict:
    """The next frame the server sends, a text one, as JSON (server frames are not masked)."""
    op, n = exactly(s, 2)
    n &= 0x7F
    if n >= 126:
        (n,) = struct.unpack(">H" if n == 126 else ">Q", exactly(s, 2 if n == 126 else 8))
    assert op == 0x81, op
    return json.loads(exactly(s, n))


def send_text(s: socket.socket, op: dict) -> None:
    """A masked text frame, as a client must send (the mask of zeros leaves the bytes as they are)."""
    data = json.dumps(op).encode()
    size = bytes([0x80 | len(data)]) if len(data) < 126 else bytes([0x80 | 126]) + struct.pack(">H", len(data))
    s.sendall(b"\x81" + size + bytes(4) + data)


def channel_ids(s: socket.socket) -> dict[str, int]:
    """topic -> channel id, from serverInfo and the advertisement that follow the handshake."""
    assert text_frame(s)["op"] == "serverInfo"
    return {c["topic"]: c["id"] for c in text_frame(s)["channels"]}


def closed_by_server(socks: list[socket.socket], within: float) -> list[bool]:
    """For each socket, whether the server ended it within ``within`` s (what it sent is read and dropped)."""
    ended, deadline = [False] * len(socks), time.monotonic() + within
    poller, index = select.poll(), {s.fileno(): i for i, s in enumerate(socks)}  # poll: descriptors past 1,024 too
    for s in socks:
        poller.register(s, select.POLLIN)
    while not all(ended):
        left = deadline - time.monotonic()
        events = poller.poll(max(left, 0.0) * 1e3)
        for fd, _ in events:
            try:
                data = socks[index[fd]].recv(1 << 16)
            except ConnectionResetError:
                data = b""
            if not data:
                ended[index[fd]] = True
                poller.unregister(fd)
        if left <= 0 and not events:
            break
    return ended


def fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def spheres(tmp_path, n: int = 4):
    """A scene of n spheres of 1,280 triangles each: 5,120 triangles, a 370 kB scene message."""
    objects = "".join(f'[[object]]\nname = "ball{i}"\ntype = "sphere"\nposition = [{0.03 * i - 0.045}, -0.05, -0.02]\nradius = 0.012\n\n'
                      for i in range(n))  # fmt: skip
    path = tmp_path / "spheres.toml"
    path.write_text(f'[scene]\nname = "spheres"\n\n{objects}')
    return path


def stopped(proc) -> tuple[str, str]:
    """SIGINT to a run, then its (stdout, stderr) once it has ended."""
    proc.send_signal(signal.SIGINT)
    return proc.communicate(timeout=120)


# --- the live view ---------------------------------------------------------------------------


def test_subscribe_churn_on_the_scene_costs_the_view_no_memory_and_the_other_viewers_few_copies(tmp_path):
    # Each subscribe sent the scene again to every viewer, and one that never reads kept every
    # copy: 150 cycles took the server from 402 to 1,276 MB, 1,158 MB after the churner left.
    proc, view = serving("run", "--duration", "20", "--scene", spheres(tmp_path), "--set", "zenoh.enabled=false")
    try:
        stuck = viewer(view, 60, tmp_path / "stuck.pkl", "stuck")  # subscribes to everything, never reads
        assert stuck.stdout.readline().strip() == "stuck"
        seeing = viewer(view, 60, tmp_path / "seen.pkl")
        assert seeing.stdout.readline().strip() == "subscribed", seeing.stderr.read()
        time.sleep(3.0)
        before = rss_mb(proc.pid)
        with handshaken(view) as churner:  # never reads a byte the server sends
            scene = channel_ids(churner)["/omni0/scene"]
            start = time.monotonic()
            for i in range(150):
                send_text(churner, {"op": "subscribe", "subscriptions": [{"id": i, "channelId": scene}]})
                send_text(churner, {"op": "unsubscribe", "subscriptionIds": [i]})
                time.sleep(0.01)
            churn_s = time.monotonic() - start
            time.sleep(2.0)
            grown = rss_mb(proc.pid) - before
        time.sleep(1.0)
        left = rss_mb(proc.pid) - before
        out, err = stopped(proc)  # checked: no need to wait for its --duration
        assert seeing.wait(30) == 0, seeing.stderr.read()
    finally:
        proc.kill()
        stuck.kill()
    assert proc.returncode == 0, err
    assert grown < 30.0 and left < 30.0, f"the server grew {grown:.1f} MB, {left:.1f} MB after the churner left"
    _, topics = decoded(tmp_path / "seen.pkl")
    copies = len(topics.get("/omni0/scene", []))
    # Its own subscribe's, the stuck viewer's (if it was still due), and one a second of churn.
    assert copies <= 3 + churn_s / SCENE_RESEND_S, (copies, churn_s)


def test_the_view_bounds_its_connections_and_a_new_viewer_still_gets_data(tmp_path):
    # 3,000 idle WebSocket connections held 2,121 descriptors: the SDK waits for a handshake
    # for ever and takes any number of viewers.
    proc, view = serving("run", "--duration", "40", "--set", "zenoh.enabled=false")
    try:
        time.sleep(1.0)
        base = fds(proc.pid)
        opened = time.monotonic()
        raw = [socket.create_connection(("127.0.0.1", view)) for _ in range(50)]  # never a handshake
        idle = [handshaken(view) for _ in range(FOX.max_clients - 1)]  # viewers that never subscribe
        fresh = viewer(view, 3, tmp_path / "seen.pkl")  # the last free place: the raw ones hold none
        assert fresh.wait(60) == 0, fresh.stderr.read()
        assert all(closed_by_server(raw, opened + FOX.handshake_timeout_s + 3 * SWEEP_S + 1 - time.monotonic()))
        assert not any(closed_by_server(idle, 2 * SWEEP_S))
        more = [handshaken(view) for _ in range(12)]
        ended = closed_by_server(more, 3 * SWEEP_S + 1)
        idle_ended = closed_by_server(idle, 1.0)
        held = fds(proc.pid) - base
        out, err = stopped(proc)  # checked: no need to wait for its --duration
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    _, topics = decoded(tmp_path / "seen.pkl")
    assert len(topics["/omni0/ticks"]) > 100
    # Past max_clients, those longest without data go: the first idle viewers, then the earliest of the rest.
    assert all(idle_ended) and sum(ended) == len(more) - FOX.max_clients, (idle_ended, ended)
    # Three a viewer: the front's two (the viewer's, its own to the SDK) and the SDK's.
    assert held <= 3 * FOX.max_clients + 2, f"the view holds {held} descriptors more"
    assert f"the Foxglove view closed a connection: no handshake in {FOX.handshake_timeout_s:g} s" in err, err


STALL_S = 2.0


def test_a_viewer_that_stops_reading_is_dropped_and_one_that_reads_is_not(tmp_path):
    proc, view = serving("run", "--duration", "12", "--set", "zenoh.enabled=false", "--set", f"foxglove.stall_timeout_s={STALL_S}")
    try:
        with handshaken(view, rcvbuf=4096) as stalled:  # its window closes at once
            send_text(stalled, {"op": "subscribe", "subscriptions": [{"id": c, "channelId": c} for c in channel_ids(stalled).values()]})
            seeing = viewer(view, 6, tmp_path / "seen.pkl")
            # The front's buffers first, ~160 kB, a second of this stream (view_front.RELAY_BYTES).
            time.sleep(STALL_S + 3 * SWEEP_S + 2)
            assert closed_by_server([stalled], 10.0) == [True], "the server still sends to it"
        assert seeing.wait(60) == 0, seeing.stderr.read()
        out, err = stopped(proc)  # checked: no need to wait for its --duration
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    _, topics = decoded(tmp_path / "seen.pkl")
    stamps = [t for t, _ in topics["/omni0/ticks"]]
    assert (stamps[-1] - stamps[0]) / 1e9 > 4.0, "the reading viewer was served throughout"
    assert f"the viewer took no data for {STALL_S:g} s" in err, err


def test_a_connection_without_a_handshake_does_not_hold_the_run_at_its_end():
    # The SDK's stop waited for it for ever: SIGINT left `run` hanging after the loop had stopped.
    proc, view = serving("run", "--duration", "60", "--set", "zenoh.enabled=false")
    try:
        with socket.create_connection(("127.0.0.1", view)):
            time.sleep(0.5)
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    # Ended by the view, not left behind: reading the SDK's port while its stop ran raised
    # "Already mutably borrowed".
    assert "warnings" not in json.loads(out.split("loop stats: ")[1].splitlines()[0]), out


# --- zenoh -----------------------------------------------------------------------------------

CONNECTS = textwrap.dedent(
    """
    import sys, time
    from omni_server.client import Client, CommandRefused
    print("ready", flush=True)
    sys.stdin.readline()  # the idle connections are open
    since = time.monotonic()
    while time.monotonic() < since + float(sys.argv[2]):
        with Client(sys.argv[1]) as client:
            try:
                client.info(timeout=1.0)
            except CommandRefused:  # not connected yet: a new session tries again
                time.sleep(0.2)
                continue
        print(time.monotonic() - since)
        break
    """
)


def test_idle_tcp_connections_do_not_lock_new_zenoh_clients_out():
    # With zenoh's defaults, a burst of idle connections filled its 100 pending handshakes for
    # 10 s, and a new client got `Unable to connect` meanwhile.
    port = free_port()
    proc, _ = serving("run", "--duration", "40", "--set", f'zenoh.listen=["{endpoint(port)}"]')
    try:
        client = subprocess.Popen([sys.executable, "-c", CONNECTS, endpoint(port), "20"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)  # fmt: skip
        assert client.stdout.readline().strip() == "ready", client.stderr.read()
        base = fds(proc.pid)
        opened = time.monotonic()
        idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(300)]
        answered, errors = client.communicate("go\n", timeout=60)
        assert client.returncode == 0, errors
        ended = closed_by_server(idle, opened + ZEN.accept_timeout_s + 3 - time.monotonic())
        held = fds(proc.pid) - base
        out, err = stopped(proc)  # checked: no need to wait for its --duration
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert answered.strip(), "no answer from info within 20 s"
    assert float(answered) < ZEN.accept_timeout_s + 3.0, f"answered {float(answered):.1f} s after the idle connections"
    assert all(ended), f"{ended.count(False)} idle connections still open"
    assert held <= 16, f"the server holds {held} descriptors more"  # zenoh's acceptor runtime starts with the first connection
