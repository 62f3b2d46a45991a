"""The secure profile (docs/secure): a server that takes logins, operators who may command,
viewers who may only watch, and nobody else. Real sessions on loopback: the server is the CLI in
another process with the shipped json5 file, only its port and credentials' path changed."""

import json
import subprocess
import time

import numpy as np
import pytest
import zenoh

from omni_server.client import Client, CommandRefused
from omni_server.transport import wire
from omni_server.transport.session import exposed_without_login

from .conftest import ROOT, cli_command, run_cli
from .test_zenoh import endpoint, free_port

SECURE = ROOT / "docs" / "secure"


def profile(tmp_path, name, port):
    """A copy of a shipped json5 file on ``port``, with the credentials' path made absolute."""
    text = (SECURE / name).read_text().replace("7447", str(port))
    text = text.replace('"docs/secure/credentials.example"', json.dumps(str(SECURE / "credentials.example")))
    path = tmp_path / name
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def secure_server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("secure")
    port = free_port()
    server_file = profile(tmp, "server.json5", port)
    err = open(tmp / "err.txt", "w+")
    proc = subprocess.Popen(cli_command("run", "--script", "press", "--duration", "90", "--set", f"zenoh.config_file={server_file!r}",
                                        "--set", "control.allow_remote=true"), stdout=subprocess.DEVNULL, stderr=err)  # fmt: skip
    files = {role: profile(tmp, f"{role}.json5", port) for role in ("operator", "viewer")}
    deadline = time.monotonic() + 120
    while True:
        try:
            with Client(None, config_file=files["operator"]) as c:
                if c.wait_alive(1.0):
                    break
        except zenoh.ZError:
            pass
        assert time.monotonic() < deadline and proc.poll() is None, (tmp / "err.txt").read_text()
        time.sleep(0.5)
    yield port, files
    proc.terminate()
    proc.wait(60)


def test_a_client_without_a_login_or_with_a_wrong_one_is_refused(secure_server, tmp_path):
    port, files = secure_server
    # A peer without a login opens its own session, but the server lets nothing through to it.
    with Client(endpoint(port)) as stranger:
        assert not stranger.wait_alive(1.0)
        assert list(zip(range(1), stranger.states(timeout=2.0))) == []
        with pytest.raises(CommandRefused, match="no answer"):
            stranger.set_params(max_force=1.0)
    wrong = tmp_path / "wrong.json5"
    wrong.write_text(open(files["viewer"]).read().replace("change-me-viewer", "guess"))
    with pytest.raises(zenoh.ZError):
        Client(None, config_file=str(wrong))
    r = run_cli("send-force", "0", "0.2", "0", "--zenoh-config", wrong)
    assert r.returncode == 3 and "no session with the server" in r.stderr and "Traceback" not in r.stderr
    r = run_cli("send-force", "0", "0.2", "0", "--connect", endpoint(port))
    assert r.returncode == 6 and "no answer" in r.stderr and "Traceback" not in r.stderr


def test_a_viewer_watches_but_cannot_command_nor_speak_for_the_device(secure_server):
    port, files = secure_server
    with Client(None, config_file=files["viewer"]) as viewer, Client(None, config_file=files["operator"]) as operator:
        assert viewer.wait_alive(5.0) and viewer.info()["device"]
        assert sum(1 for _ in zip(range(200), viewer.states(timeout=5.0))) == 200
        with pytest.raises(CommandRefused, match="no answer"):
            viewer.set_params(max_force=1.0)
        with pytest.raises(CommandRefused, match="no answer"):
            viewer.send_force([0.0, 0.3, 0.0], 0.2)
        # A viewer's fake state never reaches anyone: every state the operator gets is the server's.
        fake = wire.states(np.zeros(1, dtype=wire.STATE["record"]))
        got = []
        sub = operator.session.declare_subscriber(operator.key["state"], lambda s: got.append(bytes(s.payload)))
        for _ in range(200):
            viewer.session.put(operator.key["state"], b"spoofed")
            viewer.session.put(operator.key["state"], fake.tobytes())
            time.sleep(0.002)
        sub.undeclare()
        assert len(got) > 100 and b"spoofed" not in got and all(wire.decode_state(p)[0]["tick"] > 0 for p in got)


def test_an_operator_commands(secure_server):
    port, files = secure_server
    with Client(None, config_file=files["operator"]) as operator:
        assert operator.set_params(max_force=2.0)["max_force"] == 2.0
        assert operator.send_force([0.0, 0.2, 0.0], 0.1) is not None


def test_listening_beyond_loopback_without_a_login_is_named():
    open_conf = zenoh.Config()
    open_conf.insert_json5("listen/endpoints", '["tcp/0.0.0.0:7447", "tcp/127.0.0.1:7448"]')
    assert exposed_without_login(open_conf) == ["tcp/0.0.0.0:7447"]
    secured = zenoh.Config.from_file(str(SECURE / "server.json5"))
    secured.insert_json5("listen/endpoints", '["tcp/0.0.0.0:7447"]')
    assert exposed_without_login(secured) == []
