"""Remote commands as an attacker sends them (issue 22): payloads bounded before anything reads
them, refusals that quote little of what was sent, nothing on stderr outside the one-line format,
and scene loads that neither outlive their clients nor hold up a shutdown. A live CLI server and
its clients in other processes."""

import json
import re
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from omni_server import faults
from omni_server.config import load_config
from omni_server.errors import OmniError, SceneError
from omni_server.recording.reader import read
from omni_server.server import Server
from omni_server.transport import wire

from .conftest import ROOT, cli_command, descendants
from .test_zenoh import endpoint, free_port

#: What the server's own stderr lines start with: its refusals and its warnings and errors.
ONE_LINE = ("refused ", "failed ", "omni-server: ")


class LiveRun:
    """``omni-server run`` with remote control on, its output in files (never a full pipe)."""

    def __init__(self, folder, *args):
        self.port = free_port()
        self.out, self.err = folder / "out.txt", folder / "err.txt"
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.proc = subprocess.Popen(cli_command("run", *args, "--set", "control.allow_remote=true",
                                                     "--set", f'zenoh.listen=["{endpoint(self.port)}"]'),
                                         stdout=out, stderr=err, env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
        deadline = time.monotonic() + 240  # a first start compiles the kernels
        while "first tick" not in self.out.read_text():
            assert self.proc.poll() is None and time.monotonic() < deadline, self.err.read_text()
            time.sleep(0.1)

    def client(self, script: str, *args, **kw) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-c", CLIENT + textwrap.dedent(script), endpoint(self.port), *map(str, args)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)  # fmt: skip

    def interrupt(self) -> float:
        """SIGINT; the seconds until the run exited."""
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGINT)
        self.proc.wait(timeout=120)
        return time.monotonic() - t0

    def descendants(self) -> set[int]:
        return descendants(self.proc.pid)

    def stderr_lines(self) -> list[str]:
        return [line for line in self.err.read_text().splitlines() if line.strip()]

    def stats(self) -> dict:
        line = next(line for line in self.out.read_text().splitlines() if line.startswith("loop stats: "))
        return json.loads(line[len("loop stats: ") :])


CLIENT = textwrap.dedent(
    """
    import json, sys, time, zenoh
    import numpy as np
    from omni_server.client import Client

    def answer(reply):
        sample = reply.ok if reply.ok is not None else reply.err
        return {"ok": reply.ok is not None, "text": sample.payload.to_bytes().decode("utf-8", "replace")}

    def ask(c, name, payload, timeout=20.0, selector=""):
        t0 = time.monotonic_ns()
        answers = [answer(r) for r in c.session.get(c.key[name] + selector, payload=payload, timeout=timeout)]
        return {"name": name, "sent": len(payload), "t0": t0, "t1": time.monotonic_ns(), "answers": answers}

    def report(**kw):
        print(json.dumps(kw), flush=True)

    c = Client(sys.argv[1])
    assert c.wait_alive(60.0)
    """
)


def write_stl(path, tris) -> None:
    with open(path, "wb") as f:
        f.write(bytes(80) + struct.pack("<I", len(tris)))
        for t in tris:
            f.write(struct.pack("<12fH", 0.0, 0.0, 0.0, *np.ravel(t), 0))


def degenerate_meshes(folder) -> list[str]:
    """STL files of the kinds a scan or an exporter gets wrong, in ``folder``: every triangle on
    one line; the same beside one good triangle; slivers 1e-13 m high."""
    x = np.linspace(0.0, 0.05, 102)
    zero = np.zeros_like(x)
    line = np.stack([np.c_[x[:-2], zero[:-2], zero[:-2]], np.c_[x[1:-1], zero[1:-1], zero[1:-1]], np.c_[x[2:], zero[2:], zero[2:]]], axis=1)
    sliver = line.copy()
    sliver[:, 1, 1] = 1e-13
    good = np.array([[[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]]])
    meshes = {"collinear.stl": line, "mixed.stl": np.concatenate([good, line]), "sliver.stl": sliver}
    for name, tris in meshes.items():
        write_stl(folder / name, tris)
    return list(meshes)


# --- 1-3. one pressing run, attacked: oversized commands, long values, degenerate meshes ---------------

ATTACK = """
    scene_dir_meshes = sys.argv[2].split(",")
    wall = '[[object]]\\nname = "wall"\\ntype = "box"\\nsize = [0.1, 0.1, 0.01]\\nposition = [0.0, -0.05, -0.08]\\n'
    oversized = {"cmd/params": b" " * 1_000_000 + b'{"version": 2}',
                 "cmd/scene": b" " * 1_000_000 + wall.encode(),
                 "force_feedback": b" " * 1_000_000 + b'{"version": 2, "force": [0, 0, 0], "ttl": 0.1}'}
    for record, _ in c.states(timeout=60.0):  # the press is on before the attack begins
        if np.linalg.norm(record["force"]) > 0.9:
            break
    t0 = time.monotonic_ns()
    for _ in range(6):
        for name, payload in oversized.items():
            report(phase="oversized", big=ask(c, name, payload), next=ask(c, "cmd/params", b'{"version": 2}'))
    report(phase="window", t0=t0, t1=time.monotonic_ns())

    # Long values, each refused 1.2 s after the last, so that each refusal reaches stderr.
    long_force = json.dumps({"version": 2, "force": [0] * 300_000, "ttl": 0.1}).encode()
    time.sleep(1.2)
    c.session.put(c.key["force_feedback"], long_force, congestion_control=zenoh.CongestionControl.BLOCK)  # all of it, however busy
    time.sleep(1.2)
    long_values = [("force_feedback", long_force),
                   ("cmd/params", json.dumps({"version": 2, "max_force": [0] * 20_000}).encode()),
                   ("cmd/params", json.dumps({"version": 2, "x" * 60_000: 1}).encode()),
                   ("cmd/params", json.dumps({"version": 2, "materials": {"y" * 60_000: {"stiffness": 1}}}).encode()),
                   ("cmd/scene", ("z" * 60_000 + " = 1\\n").encode())]
    for name, payload in long_values:
        report(phase="long", asked=ask(c, name, payload))
        time.sleep(1.2)

    for mesh in scene_dir_meshes:
        text = f'[[object]]\\nname = "m"\\ntype = "mesh"\\nmesh = "{mesh}"\\nposition = [0.0, -0.12, 0.0]\\n'
        report(phase="degenerate", asked=ask(c, "cmd/scene", text.encode(), timeout=60.0))  # a busy machine loads slowly
        time.sleep(1.2)
    c.close()
"""


@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    """A pressing run, recorded, through every attack above; then ended with SIGINT."""
    folder = tmp_path_factory.mktemp("attacked")
    meshes = degenerate_meshes(folder)
    path = folder / "attacked.mcap"
    run = LiveRun(folder, "--script", "press", "--duration", "300", "--record", path, "--set", f"control.scene_dir={str(folder)!r}")
    try:
        client = run.client(ATTACK, ",".join(meshes))
        out, err = client.communicate(timeout=240)
        assert client.returncode == 0, err
        assert run.interrupt() < 60
    finally:
        run.proc.kill()
    assert run.proc.returncode == 0, run.err.read_text()[-3000:]
    reports = [json.loads(line) for line in out.splitlines()]
    return {phase: [r for r in reports if r["phase"] == phase] for phase in ("oversized", "window", "long", "degenerate")}, run, path


def only(asked: dict) -> dict:
    assert len(asked["answers"]) == 1, asked
    return asked["answers"][0]


def test_commands_past_their_size_are_refused_unread_and_the_press_goes_on(attacked):
    # Checking and parsing each of these 1 MB commands held the GIL 90 ms: 6 to 169 stale ticks
    # apiece, 1 N to 0. (Under the old 1 MiB bound, the params and the scene were even taken.)
    phases, run, path = attacked
    assert len(phases["oversized"]) == 18
    for r in phases["oversized"]:
        big, name = only(r["big"]), r["big"]["name"]
        assert not big["ok"]
        reason = json.loads(big["text"])["error"]
        assert reason == f"a {name} payload of {r['big']['sent']} bytes exceeds the limit of {wire.MAX_BYTES[name]} bytes"
        assert only(r["next"])["ok"], r["next"]  # the next command is answered as ever
    ticks, _, _ = read(path)
    window = phases["window"][0]
    during = ticks[(ticks["t_ns"] >= window["t0"]) & (ticks["t_ns"] <= window["t1"])]  # one clock: CLOCK_MONOTONIC
    assert len(during) >= 20  # the 36 commands took 50-150 ticks here: long enough to see a stall
    assert np.all(np.diff(during["tick"]) == 1)
    zeroed = int(np.bitwise_or.reduce(during["flags"])) & faults.ZEROING & ~faults.OVERRUN
    assert not zeroed, faults.describe(zeroed)
    assert np.linalg.norm(during["force"], axis=1).min() > 0.5, "the press held its force"


def test_a_refusal_quotes_little_of_what_was_sent_in_its_reply_the_recording_and_stderr(attacked):
    # The 300,000-element force list came back whole: 900 kB in the reply, in the recording's log
    # and in one stderr line.
    phases, run, path = attacked
    answers = [only(r["asked"]) for r in phases["long"]]
    assert len(answers) == 5 and not any(a["ok"] for a in answers)
    assert all(len(a["text"]) < 1000 for a in answers), [len(a["text"]) for a in answers]
    reasons = [json.loads(a["text"])["error"] for a in answers]
    assert reasons[0].startswith("a force_feedback payload of") and "exceeds the limit" in reasons[0]
    assert reasons[1].startswith("max_force must be a finite number, got [0, 0, ")
    assert reasons[2].startswith("unknown field(s) xxx") and "(expected: materials, max_force, version)" in reasons[2]
    assert "no object 'yyy" in reasons[3]
    assert "unknown key" in reasons[4]
    lines = run.stderr_lines()
    assert all(len(line) < 1000 for line in lines), max(map(len, lines))
    assert any(line.startswith("refused a put: a force_feedback payload of 900037 bytes exceeds the limit of 512 bytes") for line in lines), lines
    assert sum("max_force must be a finite number" in line for line in lines) == 1, lines
    with AnyReader([path]) as bag:
        logs = [bag.deserialize(raw, c.msgtype).msg for c, _, raw in bag.messages([c for c in bag.connections if c.topic == "/rosout"])]
    assert all(len(log) < 1000 for log in logs), max(map(len, logs))
    assert any("refused a put: a force_feedback payload of 900037 bytes" in log for log in logs), logs
    assert any("max_force must be a finite number" in log for log in logs), logs


def test_remote_scenes_of_degenerate_meshes_say_one_line_at_most_on_stderr(attacked):
    phases, run, _ = attacked
    answers = [only(r["asked"]) for r in phases["degenerate"]]
    assert [a["ok"] for a in answers] == [False, True, True], answers  # all collinear; one good triangle; slivers
    assert "every face of the mesh 'collinear.stl' is degenerate" in answers[0]["text"]
    stray = [line for line in run.stderr_lines() if not line.startswith(ONE_LINE)]
    assert stray == [], stray


@pytest.mark.parametrize("scene, refusal", [
    ('size = [1e200, 1e200, 1e200]', "field 'size': must be within 100 m of 0, got 1e+200"),
    ('size = [1, 1, 1]\nposition = [0, -1e154, 0]', "field 'position': must be within 100 m of 0, got -1e+154"),
    ('size = [50, 50, 50]\nscale = 1e4', "field 'scale': the box reaches 2.5e+05 m from the origin, past 100 m"),
])  # fmt: skip
def test_a_remote_scene_far_larger_than_any_workspace_is_refused_without_a_stray_line(capfd, tmp_path, scene, refusal):
    # FCL printed 'eigen: too many iterations in Jacobi transform.' on fd 2 for a box ~1e154 m across,
    # and numpy an overflow warning.
    server = Server(load_config(None, ["zenoh.enabled=false", f"control.scene_dir={str(tmp_path)!r}"]))
    capfd.readouterr()
    with pytest.raises(SceneError, match=re.escape(refusal)):
        server.load_scene_text(f'[[object]]\nname = "b"\ntype = "box"\n{scene}\n')
    assert capfd.readouterr().err == ""


# --- 4. scene loads that wait: dropped when their clients stop waiting, cancelled by a shutdown -------

QUEUE = """
    slow, quick = open(sys.argv[2]).read().encode(), open(sys.argv[3]).read().encode()
    key = c.key["cmd/scene"]
    sent = time.monotonic()
    first = c.session.get(key + "?timeout=120", payload=slow, timeout=120.0)  # however busy the machine
    time.sleep(0.5)  # the slow load is under way; this one waits behind it, for 1 s
    report(late=ask(c, "cmd/scene", quick, timeout=1.0, selector="?timeout=1"))
    report(first=[answer(r) for r in first])
    slow_s = time.monotonic() - sent
    time.sleep(3.0)  # time enough for the late, quick load, were it carried out
    report(scene=c.info(timeout=20.0)["scene"]["name"])
    try:  # the server is told how long this client waits, and drops the load when it has gone
        c.load_scene(slow.decode().replace('name = "dense_mesh"', 'name = "given_up"'), timeout=1.0)
        report(given_up="loaded")
    except Exception as e:
        report(given_up=str(e))
    time.sleep(1.5 * slow_s + 1.0)  # time enough for it, were it carried out
    report(after_giving_up=c.info(timeout=20.0)["scene"]["name"])
    c.load_scene(quick.decode(), timeout=120.0)  # answered once every earlier load has left the queue
    gets = [c.session.get(key, payload=slow, timeout=120.0) for _ in range(8)]
    report(sent=True)
    report(queued=[[answer(r) for r in g] for g in gets])
"""


@pytest.fixture(scope="module")
def queued(tmp_path_factory):
    """A run given a slow scene load, one that waits behind it for 1 s only, then 8 slow loads at
    once, and SIGINT a second later."""
    folder = tmp_path_factory.mktemp("queued")
    run = LiveRun(folder, "--script", "press", "--duration", "600", "--set", f"control.scene_dir={str(ROOT / 'scenes')!r}")
    loaders, outlived = set(), set()
    try:
        # The rock's 81,920 triangles take seconds to load.
        client = run.client(QUEUE, ROOT / "scenes" / "dense_mesh.toml", ROOT / "scenes" / "thin_plate.toml")
        reports = {}
        while "sent" not in reports:
            line = client.stdout.readline()
            assert line, client.stderr.read()
            reports |= json.loads(line)
        time.sleep(1.0)
        loaders = run.descendants()
        exit_s = run.interrupt()
        outlived = {pid for pid in loaders if Path(f"/proc/{pid}").exists()}
        out, err = client.communicate(timeout=120)
        assert client.returncode == 0, err
        reports |= json.loads(out)
    finally:
        run.proc.kill()
        for pid in outlived:  # the loader of the load in progress, if it outlived the run
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    return reports, run, exit_s, loaders, outlived


def test_a_load_in_progress_is_killed_once_nobody_waits_for_it():
    # A load in progress went on to its end, up to 600 s, after its client or the server had gone.
    server = Server(load_config(None, ["zenoh.enabled=false", f"control.scene_dir={str(ROOT / 'scenes')!r}"]))
    before, loaders, asked = descendants(os.getpid()), set(), []

    def going():
        loaders.update(descendants(os.getpid()) - before)
        asked.append(time.monotonic())
        if len(asked) == 3:
            raise OmniError("scene not loaded: the server is shutting down")

    with pytest.raises(OmniError, match="shutting down"):
        server.load_scene_text((ROOT / "scenes" / "dense_mesh.toml").read_text(), "<rock>", going)
    assert len(loaders) == 1, loaders
    assert not Path(f"/proc/{loaders.pop()}").exists(), "the loader was killed and reaped"
    assert server.scene.name == "default"


def test_a_scene_load_whose_client_stopped_waiting_is_never_carried_out(queued):
    # Each load used to be carried out when its turn came, however long its client had been gone.
    reports, run, *_ = queued
    assert reports["late"]["answers"] == [{"ok": False, "text": "Timeout"}], "its client was told Timeout"
    assert [a["ok"] for a in reports["first"]] == [True]
    assert reports["scene"] == "dense_mesh", "the late scene was never swapped in"
    assert reports["given_up"] == "scene not loaded: its client stopped waiting after 1 s", "told before its own timeout"
    assert reports["after_giving_up"] == "dense_mesh", "Client.load_scene's timeout reached the server"
    assert any(line.startswith("refused omni/omni0/cmd/scene: scene not loaded: its client stopped waiting after 1 s")
               for line in run.stderr_lines()), run.stderr_lines()  # fmt: skip


def test_sigint_ends_a_run_at_once_with_scene_loads_queued(queued):
    # It ended after its 8 queued loads had run, each allowed up to 600 s.
    reports, run, exit_s, loaders, outlived = queued
    assert run.proc.returncode == 0, run.err.read_text()[-3000:]
    assert exit_s < 10.0, exit_s
    assert loaders and not outlived, "the load in progress was killed with the run, not left to finish alone"
    reasons = sorted(json.loads(g[0]["text"])["error"] for g in reports["queued"])
    busy = "scene not loaded: busy, 2 loads already wait behind the one in progress; try again later"
    assert reasons == [busy] * 5 + ["scene not loaded: the server is shutting down"] * 3, reasons  # sorted
    assert "failed" not in run.stats()
