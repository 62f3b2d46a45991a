"""Hardening: a servo that never outlives its server, telemetry that cannot take the force away,
and a recording that can fail without harming the servo. Each test attacks the real thing: the
CLI as a subprocess, a stuck zenoh subscriber in another process, a full disk."""

import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from omni_server import faults
from omni_server.cli import run_in_foreground
from omni_server.config import load_config
from omni_server.errors import ComponentError, DriverError
from omni_server.recording.reader import read
from omni_server.recording.writer import Recorder
from omni_server.server import Server
from omni_server.servo.loop import CT
from omni_server.transport.bridge import ZenohBridge

from .conftest import ROOT, cli_command, run_cli
from .test_servo import Collect
from .test_zenoh import endpoint, free_port


def one_line_without_traceback(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert "Traceback" not in stderr and len(lines) == 1, stderr
    return lines[0]


# --- 1. the servo never outlives its server ------------------------------------------------------


def test_a_recorder_that_cannot_start_stops_the_run_with_one_line_and_its_code(tmp_path):
    t0 = time.monotonic()
    r = run_cli("run", "--script", "press", "--record", "/etc/passwd/x.mcap", "--duration", "600", "--set", "zenoh.enabled=false",
                timeout=400)  # fmt: skip
    assert r.returncode == ComponentError.exit_code, r.stderr
    line = one_line_without_traceback(r.stderr)
    assert line.startswith("omni-server: error: recorder failed: could not start") and "/etc/passwd" in line
    assert time.monotonic() - t0 < 300  # it did not run its 600 s with nobody in charge


def test_a_port_in_use_is_one_line_with_the_config_code():
    import zenoh

    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints", f'["{endpoint(port)}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf):  # someone else holds the port
        r = run_cli("run", "--duration", "1", "--set", f'zenoh.listen=["{endpoint(port)}"]')
    assert r.returncode == 3, r.stderr
    line = one_line_without_traceback(r.stderr)
    assert "zenoh.listen" in line and "Address already in use" in line and ".rs:" not in line


def test_zenoh_settings_it_cannot_use_are_one_line_with_the_config_code():
    for setting, key in (("zenoh.config_file='/etc/passwd'", "zenoh.config_file"), ('zenoh.listen=["tcp/127.0.0.1:99999"]', "zenoh.listen")):
        r = run_cli("run", "--duration", "1", "--set", setting)
        assert r.returncode == 3, (setting, r.stderr)
        line = one_line_without_traceback(r.stderr)
        assert key in line and "zenoh" in line and ".rs:" not in line


class FailingClockDriver:
    """A sim device whose scheduler fails to start, as hdStartScheduler can."""

    def __new__(cls, config, scene):
        from omni_server.drivers.sim import SimDriver

        driver = SimDriver.from_config(config, scene)

        def run_scheduled(*rig):
            raise DriverError("HD_TIMER_ERROR", "the scheduler did not start")

        driver.owns_clock, driver.run_scheduled = True, run_scheduled
        return driver


def test_a_loop_that_dies_ends_the_run_with_its_error():
    config = load_config(None, ["zenoh.enabled=false"])
    server = Server(config)
    server.driver = FailingClockDriver(config, server.scene)
    summary = run_in_foreground(server, duration_s=30, out=lambda line: None)
    assert isinstance(server.failed, DriverError) and "HD_TIMER_ERROR" in summary["failed"]
    assert not server.running()


def test_a_dead_scene_thread_ramps_the_force_out_and_stops_the_run():
    config = load_config(None, ["zenoh.enabled=false", "driver.sim.script=press"])
    sink = Collect()
    server = Server(config, sinks=[sink])
    calls = [0]
    near = server.scene.broadphase.objects_near

    def dying(center, radius):
        calls[0] += 1
        if calls[0] > 1500:  # 3 s in, pressing with 1 N
            raise MemoryError("the scene thread ran out of memory")
        return near(center, radius)

    server.scene.broadphase.objects_near = dying
    t0 = time.monotonic()
    summary = run_in_foreground(server, duration_s=30, out=lambda line: None)
    assert time.monotonic() - t0 < 15
    assert isinstance(server.failed, ComponentError) and server.failed.component == "scene thread"
    assert "ran out of memory" in summary["failed"]
    rec = sink.records
    assert np.linalg.norm(rec["force"][rec["tick"] < 2500], axis=1).max() > 0.5  # it was pressing
    assert np.all(rec["force"][-1] == 0) and rec["flags"][-1] & faults.SHUTDOWN


# --- 2. a slow subscriber cannot take the force away -----------------------------------------


STUCK = textwrap.dedent(
    """
    import sys, threading, time, zenoh
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", '["%s"]' % sys.argv[1])
    conf.insert_json5("scouting/multicast/enabled", "false")
    s = zenoh.open(conf)
    got = threading.Event()
    def never_returns(sample):
        got.set()
        time.sleep(3600)  # a consumer that stops reading: its queue fills, its socket backs up
    sub = s.declare_subscriber("omni/omni0/state", never_returns)
    got.wait(30)
    print("stuck", flush=True)
    time.sleep(3600)
    """
)


def test_a_subscriber_that_never_reads_takes_no_force_away_and_the_recording_stays_complete(tmp_path):
    port = free_port()
    config = load_config(None, [f'zenoh.listen=["{endpoint(port)}"]', "driver.sim.script=press"])
    sink = Collect()
    server = Server(config, sinks=[sink])
    server.attach(ZenohBridge(server, config.zenoh))
    path = tmp_path / "stuck.mcap"
    server.add_service(Recorder(server, path))
    # On the old design (the publisher on the edge thread) the stuck subscriber's queues filled
    # after about 13 s here, and edge_dead zeroed the press for 3 s: so this runs 22 s.
    server.start(duration_s=22.0)
    stuck = subprocess.Popen([sys.executable, "-c", STUCK, endpoint(port)], stdout=subprocess.PIPE, text=True)
    try:
        assert stuck.stdout.readline().strip() == "stuck"
        assert server.wait(60)
        summary = server.stop()
    finally:
        stuck.kill()
    rec = sink.records
    pressing = rec[(rec["tick"] > 3000) & (rec["flags"] & faults.SHUTDOWN == 0)]
    assert not np.any(rec["flags"] & faults.EDGE_DEAD), "telemetry took the force away"
    # Pressing with 1 N throughout (a loaded machine may preempt a tick or two: overrun, not telemetry).
    assert np.mean(np.linalg.norm(pressing["force"], axis=1) > 0.5) > 0.99
    assert summary["dropped_records"] == 0 and "failed" not in summary and "zenoh transport" in summary["dropped_by"]
    ticks, _, _ = read(path)
    assert len(ticks) == len(rec) and np.array_equal(ticks["tick"], rec["tick"])


# --- 3. a full disk stops the recording, not the servo ----------------------------------------


def test_a_full_disk_stops_only_the_recording_and_says_so():
    r = run_cli("run", "--script", "press", "--record", "/dev/full", "--duration", "3", "--set", "zenoh.enabled=false")
    assert r.returncode == 10, r.stderr
    warning = one_line_without_traceback(r.stderr)
    assert warning.startswith("omni-server: warning: recorder stopped") and "No space left on device" in warning
    assert "recorder stopped: [Errno 28] No space left on device" in r.stdout  # the status line said it
    stats = [line for line in r.stdout.splitlines() if line.startswith("loop stats: ")][0]
    summary = __import__("json").loads(stats[len("loop stats: "):])
    assert summary["ticks"] == 3050 and summary["last_force_n"] == [0.0, 0.0, 0.0] and "failed" not in summary


def test_the_status_line_taking_its_window_races_nothing_on_the_edge_thread():
    # The edge thread's append and the status line's take ran unlocked: a take between the
    # append and the trim emptied the window under it (IndexError: deque index out of range),
    # which failed the edge thread and ended a run with exit 9, seen with two runs side by side.
    from omni_server.servo.edge import Stats
    from omni_server.servo.record import TICK_DTYPE

    stats, taken, errors = Stats(1_000_000), [], []
    batches = 20_000  # 20 ticks each: 400,000 ticks
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as the interpreter can

    def edge():
        try:
            for k in range(batches):
                batch = np.zeros(20, dtype=TICK_DTYPE)
                batch["tick"] = np.arange(k * 20, (k + 1) * 20)
                stats(batch)
        except Exception as e:
            errors.append(e)

    thread = threading.Thread(target=edge)
    try:
        thread.start()
        while thread.is_alive():
            taken.append(stats.take_window())
        thread.join()
    finally:
        sys.setswitchinterval(old)
    taken.append(stats.take_window())
    assert errors == []
    ticks = np.concatenate([w["tick"] for w in taken])
    assert np.all(np.diff(ticks) > 0), "each record taken once, in order"
    assert all(len(w) <= Stats.WINDOW + 20 for w in taken)
    assert stats.ticks == 20 * batches


# --- 9. memory that does not grow with the run ----------------------------------------------


def test_the_statistics_hold_a_day_of_ticks_in_fixed_memory_and_agree_with_numpy():
    from omni_server.servo.edge import Stats
    from omni_server.servo.record import TICK_DTYPE

    rng = np.random.default_rng(1)
    stats = Stats(1_000_000)
    kept = []
    for k in range(200):  # 200 batches of 500 ticks; the status line never asks for its window
        batch = np.zeros(500, dtype=TICK_DTYPE)
        batch["tick"] = np.arange(k * 500, (k + 1) * 500)
        batch["t_ns"] = batch["tick"] * 1_000_000
        batch["period_error_ns"] = rng.exponential(2_000, 500).astype(np.int64) + (rng.random(500) < 0.001) * 3_000_000
        batch["compute_ns"] = rng.normal(8_000, 1_000, 500).astype(np.int64)
        stats(batch)
        kept.append(batch)
        if k == 10:
            held = stats.period_errors.counts.nbytes + stats.compute.counts.nbytes
    assert stats.period_errors.counts.nbytes + stats.compute.counts.nbytes == held  # nothing grows per tick
    assert sum(len(b) for b in stats.window) <= Stats.WINDOW + 500
    every = np.concatenate(kept)
    s = stats.summary()
    for name, q in (("p50", 50), ("p99", 99), ("p99.9", 99.9)):
        assert s["period_error_us"][name] == pytest.approx(np.percentile(every["period_error_ns"], q) / 1e3, rel=0.02)
    assert s["period_error_us"]["max"] == every["period_error_ns"].max() / 1e3
    assert s["compute_us"]["p99"] == pytest.approx(np.percentile(every["compute_ns"], 99) / 1e3, rel=0.02)
    from omni_server.servo.clock import missed_deadlines

    assert s["missed_deadlines"] == missed_deadlines(every["period_error_ns"], 1_000_000) > 0


LEAVING_CLIENTS = textwrap.dedent(
    """
    import sys, zenoh
    # Plain zenoh peers, shared memory on as zenoh's defaults have it: each sends four 200 kB
    # commands, gets its answers and leaves.
    for _ in range(16):
        c = zenoh.Config()
        c.insert_json5("connect/endpoints", '["' + sys.argv[1] + '"]')
        c.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(c) as s:
            for key in ("info", "cmd/params", "cmd/scene", "force_feedback"):
                assert list(s.get("omni/omni0/" + key, payload=bytes(200_000), timeout=10))
    """
)


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


def test_clients_that_send_commands_and_leave_cost_the_server_no_memory():
    # Such clients cost the server for good while its session mapped their
    # shared-memory pools: 55 MB for these 16 (12 MB a client with 50 kB commands).
    port = free_port()
    proc = subprocess.Popen(cli_command("run", "--duration", "120", "--set", f'zenoh.listen=["{endpoint(port)}"]'),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while not proc.stdout.readline().startswith("first tick"):
            assert time.monotonic() < deadline and proc.poll() is None, proc.stderr.read()
        time.sleep(2.0)
        before = rss_mb(proc.pid)
        clients = subprocess.run([sys.executable, "-c", LEAVING_CLIENTS, endpoint(port)], capture_output=True, text=True, timeout=120)
        assert clients.returncode == 0, clients.stderr
        time.sleep(1.0)
        grown = rss_mb(proc.pid) - before
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert grown < 20.0, f"the server grew {grown:.1f} MB"


# --- 5-8. bad input: bounded parsing, limits on accepted values, no race, clear messages ----------


def test_deep_or_huge_toml_in_a_config_or_a_scene_file_is_one_line_with_its_code(tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 2000 + "]" * 2000 + "\n")
    huge = tmp_path / "huge.toml"
    huge.write_text("[device]\nmax_force = " + "9" * 5000 + "\n")
    for path, code in ((deep, 3), (huge, 3)):
        r = run_cli("info", "--config", path, "nothing.mcap")
        assert r.returncode == code, r.stderr
        assert "not accepted as TOML" in one_line_without_traceback(r.stderr)
    r = run_cli("run", "--scene", deep, "--duration", "1")
    assert r.returncode == 5 and "nested more than 32 deep" in one_line_without_traceback(r.stderr)


def test_values_past_the_limits_are_refused_wherever_they_come_from(tmp_path):
    from omni_server.errors import ConfigError, SceneError
    from omni_server.scene import load_scene_text

    config = load_config(None, ["zenoh.enabled=false"])
    server = Server(config)
    for materials in ({"box": {"damping": 1e9}}, {"floor": {"damping": 1e308}}, {"box": {"static_friction": 1e308}},
                      {"box": {"stiffness": 701.0}}):  # fmt: skip
        with pytest.raises(ConfigError, match=r"exceeds the device's max_|must be at most 5"):
            server.set_params(materials=materials)
    with pytest.raises(ConfigError, match="max_force"):
        server.set_params(max_force=True)
    base = '[[object]]\nname = "b"\ntype = "box"\nsize = [0.01, 0.01, 0.01]\n'
    for text, why in ((base + "scale = 1e300\n", "scale"), (base + "quaternion = [1e308, 1e308, 0, 0]\n", None),
                      (base + "[object.material]\ndamping = 1e9\n", "max_damping"),
                      (base + "[object.material]\nstatic_friction = 1e308\n", "at most 5")):  # fmt: skip
        if why is None:  # a huge quaternion is a rotation like any other, not the identity
            q = load_scene_text(text, "<t>", tmp_path).objects[0].mesh.vertices
            assert not np.allclose(q, load_scene_text(base, "<t>", tmp_path).objects[0].mesh.vertices)
            continue
        with pytest.raises(SceneError, match=why):
            load_scene_text(text, "<t>", tmp_path)
    unsafe = "[scene]\nallow_unsafe_stiffness = true\n" + base + "[object.material]\nstiffness = 1e12\n"
    with pytest.raises(SceneError, match="allow_unsafe_scenes"):
        server.load_scene_text(unsafe)
    lifted = Server(load_config(None, ["zenoh.enabled=false", "control.allow_unsafe_scenes=true"]))
    assert lifted.load_scene_text(unsafe).materials[0, 0] == 1e12
    from omni_server.transport import wire

    flagged = bytearray(wire.encode_force([0.1, 0.0, 0.0], 0.1))
    flagged[6] = 1
    with pytest.raises(wire.WireError, match="no flags"):
        wire.decode_force(bytes(flagged), 3.3, 1.0)


def test_parameters_set_while_scenes_swap_never_race_and_every_scene_is_recorded(tmp_path):
    from omni_server.errors import ConfigError

    config = load_config(None, ["zenoh.enabled=false"])
    server = Server(config)
    path = tmp_path / "swaps.mcap"
    server.add_service(Recorder(server, path))
    server.start(duration_s=8.0)
    errors = []
    texts = [f'[[object]]\nname = "o{i}"\ntype = "box"\nsize = [0.02, 0.02, 0.02]\nposition = [0, -0.05, -0.02]\n' for i in range(6)]

    def load_then_set(i):
        try:
            scene = server.load_scene_text(texts[i], f"<scene {i}>")
            try:
                server.set_params(materials={scene.objects[0].name: {"damping": 1.0}})
            except ConfigError:
                pass  # another thread's scene came in between: refused with a reason, not a crash
        except Exception as e:
            errors.append(repr(e))

    import threading

    threads = [threading.Thread(target=load_then_set, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert server.wait(30)
    server.stop()
    assert errors == []
    _, _, metadata = read(path)
    assert len([k for k in metadata if k.startswith("scene.")]) == 6


def test_a_folder_or_junk_named_as_a_mesh_says_so(tmp_path):
    from omni_server.errors import SceneError
    from omni_server.scene import load_scene_text

    (tmp_path / "dir.stl").mkdir()
    (tmp_path / "junk.stl").write_bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    for name, why in (("dir.stl", "is a folder"), ("junk.stl", "cannot read")):
        with pytest.raises(SceneError, match=why) as e:
            load_scene_text(f'[[object]]\nname = "m"\ntype = "mesh"\nmesh = "{name}"\n', "<t>", tmp_path)
        assert "charset_normalizer" not in str(e.value)


# --- 4 and 11. what a scene may cost, and what a remote scene may read ------------------------


def test_a_remote_scene_reads_meshes_only_inside_the_scene_folder_and_says_little(tmp_path):
    from omni_server.errors import SceneError

    folder = tmp_path / "scenes"
    folder.mkdir()
    rock = (ROOT / "scenes" / "meshes" / "dense_rock.stl").read_bytes()
    (folder / "ok.stl").write_bytes(rock[:80] + (200).to_bytes(4, "little") + rock[84 : 84 + 50 * 200])  # its first 200 triangles
    (folder / "link.stl").symlink_to("/etc/shadow")
    (tmp_path / "outside.stl").write_bytes((folder / "ok.stl").read_bytes())
    server = Server(load_config(None, ["zenoh.enabled=false", f"control.scene_dir={str(folder)!r}"]))
    mesh = '[[object]]\nname = "m"\ntype = "mesh"\nmesh = "{}"\nscale = 0.001\nposition = [0, -0.02, -0.02]\n'
    for name in ("/etc/passwd", "../outside.stl", "link.stl"):
        with pytest.raises(SceneError, match="outside the scene folder") as e:
            server.load_scene_text(mesh.format(name))
        assert str(tmp_path) not in str(e.value) and "root:" not in str(e.value)
    with pytest.raises(SceneError, match="'missing.stl' not found") as e:
        server.load_scene_text(mesh.format("missing.stl"))
    assert str(folder) not in str(e.value)
    assert server.load_scene_text(mesh.format("ok.stl")).summary()["triangles"] == 200


def test_what_a_scene_may_cost_is_checked_before_the_work(tmp_path):
    import os

    from omni_server.errors import SceneError

    config = load_config(None, ["zenoh.enabled=false", f"control.scene_dir={str(tmp_path)!r}", "scene.max_mesh_mb=1"])
    server = Server(config)
    big = tmp_path / "sparse.stl"
    with open(big, "wb") as f:  # 10 GB that takes no disk: read whole, it would take minutes and gigabytes
        f.truncate(10 << 30)
    t0 = time.monotonic()
    with pytest.raises(SceneError, match="more than the 1 MB a mesh may be"):
        server.load_scene_text('[[object]]\nname = "m"\ntype = "mesh"\nmesh = "sparse.stl"\n')
    spheres = "".join(f'[[object]]\nname = "s{i}"\ntype = "sphere"\nradius = 0.001\n' for i in range(2000))
    with pytest.raises(SceneError, match="2000 objects: at most 64"):
        server.load_scene_text(spheres)
    assert time.monotonic() - t0 < 20.0  # two refusals, each before any mesh is read
    os.remove(big)
    few = Server(load_config(None, ["zenoh.enabled=false", "scene.max_triangles=1000"]))
    boxes = "".join(f'[[object]]\nname = "s{i}"\ntype = "sphere"\nradius = 0.001\n' for i in range(3))  # 1,280 triangles each
    with pytest.raises(SceneError, match="at most 1000 fit this server"):
        few.load_scene_text(boxes)


def test_a_large_scene_loads_apart_without_starving_the_servo_and_a_refused_one_costs_nothing():
    from omni_server.bench.soak import rss_mb
    from omni_server.errors import SceneError

    scenes = ROOT / "scenes"
    config = load_config(None, ["zenoh.enabled=false", "driver.sim.script=press", f"control.scene_dir={str(scenes)!r}",
                                "scene.max_triangles=100000"])  # fmt: skip
    sink = Collect()
    server = Server(config, sinks=[sink])
    server.start(duration_s=15.0)
    while server.control.i8[CT.ticks] < 2500:
        time.sleep(0.01)
    rock = (scenes / "dense_mesh.toml").read_text()
    began = int(server.control.i8[CT.ticks])
    assert server.load_scene_text(rock, "<rock>").summary()["triangles"] == 81920
    loaded = int(server.control.i8[CT.ticks])
    while server.feed.version < 2 or server.control.i8[CT.ticks] < loaded + 500:
        time.sleep(0.01)  # swapped in: the arena's pages for it are touched before the measurement
    two_rocks = rock + rock[rock.index("[[object]]"):].replace('name = "rock"', 'name = "rock2"')
    before = rss_mb()
    for _ in range(2):  # refused at the second mesh, whose 81,920 triangles pass the 18,080 left
        with pytest.raises(SceneError, match="more than the 18080 left of scene.max_triangles"):
            server.load_scene_text(two_rocks, "<two rocks>")
    grown = rss_mb() - before
    server.wait(60)
    server.stop()
    rec = sink.records
    during = rec[(rec["tick"] >= began) & (rec["tick"] <= loaded + 1000)]
    assert not np.any(during["flags"] & (faults.GEOMETRY_STALE | faults.EDGE_DEAD)), faults.describe(int(np.bitwise_or.reduce(during["flags"])))
    assert grown < 10.0, grown  # the child did the work, and took its memory with it (in process: hundreds of MB)
