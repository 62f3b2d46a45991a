"""What anyone who reaches the listeners may cost the server: idle TCP connections to zenoh. The
server is the real CLI in another process; the junk comes from raw sockets here, the real clients
from other processes."""

import os
import select
import socket
import subprocess
import sys
import textwrap
import time

from omni_server.config import ZenohConfig

from .test_foxglove import serving
from .test_zenoh import endpoint, free_port

ZEN = ZenohConfig()


def closed_by_server(socks: list[socket.socket], within: float) -> list[bool]:
    """For each socket, whether the server ended it within ``within`` s (what it sent is read and dropped)."""
    ended, deadline = [False] * len(socks), time.monotonic() + within
    while not all(ended):
        left = deadline - time.monotonic()
        ready, _, _ = select.select([s for s, e in zip(socks, ended) if not e], [], [], max(left, 0.0))
        for s in ready:
            try:
                data = s.recv(1 << 16)
            except ConnectionResetError:
                data = b""
            ended[socks.index(s)] |= not data
        if left <= 0 and not ready:
            break
    return ended


def fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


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
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert answered.strip(), "no answer from info within 20 s"
    assert float(answered) < ZEN.accept_timeout_s + 3.0, f"answered {float(answered):.1f} s after the idle connections"
    assert all(ended), f"{ended.count(False)} idle connections still open"
    assert held <= 16, f"the server holds {held} descriptors more"  # zenoh's acceptor runtime starts with the first connection
