"""Recordings played back: re-simulated through the servo kernel, republished over zenoh, and
recovered after the recorder was killed."""

import json
import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

from omni_server import faults
from omni_server.client import Client
from omni_server.config import load_config
from omni_server.drivers.sim import SimDriver
from omni_server.recording.reader import RecordingError, read
from omni_server.recording.writer import Recorder
from omni_server.server import Server
from omni_server.servo.loop import CT

from .conftest import ROOT, cli_command, run_cli
from .test_servo import wall
from .test_zenoh import endpoint, free_port


def wait_for_tick(server, tick):
    while server.control.i8[CT.ticks] < tick:
        time.sleep(0.001)


@pytest.fixture(scope="module")
def eventful(tmp_path_factory):
    """A 4 s press on a wall, with everything the environment can do to a tick: a driver error,
    a remote force, a stalled scene thread, and a cover so small (4.5 mm) that the loop renders on
    the near objects in free space and on every one in contact (2 mm deep plus the 3 mm slide)."""
    path = tmp_path_factory.mktemp("rec") / "eventful.mcap"
    config = load_config(None, ["driver.sim.script=press", "zenoh.enabled=false", "scene.local_radius=0.0045"])
    scene = wall(500.0)
    base = SimDriver.from_config(config, scene)
    driver = SimDriver(config.device.arm, base.table, base.initial_q(), error_tick=2500)
    server = Server(config, scene=scene, driver=driver)
    server.add_service(Recorder(server, path))
    server.start(duration_s=4.0)
    wait_for_tick(server, 1500)
    server.apply_force([0.0, 0.4, 0.0], ttl=0.3)
    wait_for_tick(server, 3000)
    server.feed.stall()
    time.sleep(0.3)
    server.feed.resume()
    assert server.wait(60)
    server.stop()
    return path


def test_the_eventful_recording_holds_what_it_should(eventful):
    records, _, _ = read(eventful)
    assert np.count_nonzero(records["object"] >= 0) > 1000, "in contact most of the run"
    assert np.any(records["flags"] & faults.DRIVER_ERROR)
    assert np.any(records["f_ext"][:, 1] == 0.4)
    wide = (records["flags"] & faults.ALL_OBJECTS) != 0
    assert 100 < np.count_nonzero(wide) < len(records) - 100, "both the near objects and every object served"
    assert not np.any(records["flags"] & faults.ZEROING & ~faults.DRIVER_ERROR)
    assert len(np.unique(records["geometry"])) > 1000, "the scene thread refreshed the geometry throughout"


def test_resimulation_reproduces_the_recorded_forces_bit_for_bit(eventful, tmp_path):
    out = tmp_path / "again.mcap"
    r = run_cli("replay", eventful, "--resimulate", "--record", out, timeout=600)
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout.splitlines()[-1])
    assert result["bit_exact"] is True and result["forces_identical"] == result["ticks"] > 4000
    assert "re-simulating" in r.stderr and "100%" in r.stderr  # the progress bar
    recorded, again = read(eventful)[0], read(out)[0]
    fields = [n for n in recorded.dtype.names if n != "compute_ns"]
    for name in fields:
        assert np.array_equal(recorded[name], again[name], equal_nan=True), name
    assert np.all(again["compute_ns"] == 0) and np.any(recorded["compute_ns"] > 0)
    # The re-simulation's own recording carries what it takes to re-simulate it again.
    r2 = run_cli("replay", out, "--resimulate", timeout=600)
    assert r2.returncode == 0 and json.loads(r2.stdout.splitlines()[-1])["bit_exact"] is True, r2.stderr


def test_resimulation_with_other_parameters_or_scene_shows_what_they_change(eventful):
    r = run_cli("replay", eventful, "--resimulate", "--set", "device.max_force=0.5", timeout=600)
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout.splitlines()[-1])
    assert result["bit_exact"] is False and result["first_difference_tick"] is not None
    assert result["real_time_factor"] > 1.0
    r = run_cli("replay", eventful, "--resimulate", "--scene", ROOT / "scenes" / "default.toml", timeout=600)
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout.splitlines()[-1])
    assert result["scene"] == "default" and result["bit_exact"] is False


def test_replay_republishes_the_recording_over_zenoh_with_its_timing_and_the_replay_flag(eventful):
    recorded = read(eventful)[0]
    port = free_port()
    speed = 2.0
    proc = subprocess.Popen(cli_command("replay", eventful, "--speed", speed, "--loop", "--set", f'zenoh.listen=["{endpoint(port)}"]'),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        with Client(endpoint(port)) as client:
            assert client.wait_alive(60.0), "the replay never came up"
            info = client.info()
            assert info["replay"] is True and info["driver"]["kind"] == "replay" and info["remote_control"] is False
            got, stamps = [], []
            for record, replay in client.states(timeout=5.0):
                assert replay is True
                got.append(record)
                stamps.append(time.monotonic())
                if len(got) > 3 * len(recorded):
                    break
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
    got = np.array(got)
    # One whole pass: from a tick 0 to the last tick before the next tick 0.
    starts = np.flatnonzero(got["tick"] == 0)
    assert len(starts) >= 2, "never saw a whole pass"
    one_pass = got[starts[0] : starts[1]]
    assert one_pass.astype(recorded.dtype).tobytes() == recorded.tobytes()
    # With the original timing, scaled: a pass cannot come faster than the recording over speed.
    span = (recorded["t_ns"][-1] - recorded["t_ns"][0]) * 1e-9 / speed
    assert stamps[starts[1] - 1] - stamps[starts[0]] >= 0.9 * span


def test_replay_from_to_publishes_only_that_stretch(eventful):
    recorded = read(eventful)[0]
    t = (recorded["t_ns"] - recorded["t_ns"][0]) * 1e-9
    r = run_cli("replay", eventful, "--from", "1", "--to", "1.5", "--speed", "5", "--set", f'zenoh.listen=["{endpoint(free_port())}"]',
                timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.splitlines()[-1])["published"] == np.count_nonzero((t >= 1) & (t <= 1.5))


def test_a_killed_recorder_leaves_all_but_the_last_second_and_recover_makes_it_whole(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(cli_command("run", "--record", path, "--set", "zenoh.enabled=false"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    deadline = time.monotonic() + 240
    while not any(line.startswith("first tick") for line in lines):
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
        time.sleep(0.05)
    time.sleep(6.0)
    killed_at = time.monotonic_ns()  # CLOCK_MONOTONIC, the clock of the records' t_ns
    proc.kill()
    proc.wait(timeout=30)
    with pytest.raises(RecordingError, match="omni-server recover"):
        read(path)
    out = tmp_path / "whole.mcap"
    r = run_cli("recover", path, "--out", out, timeout=300)
    assert r.returncode == 0, r.stderr
    records, counts, metadata = read(out)
    assert np.array_equal(records["tick"], np.arange(len(records)))
    assert killed_at - records["t_ns"][-1] <= 1e9, f"lost {(killed_at - records['t_ns'][-1]) / 1e9:.2f} s"
    assert {"config", "scene", "omni_server"} <= set(metadata) and counts["/tf"] > 0
    # The recovered file is a whole recording: it re-simulates bit for bit up to where it ends.
    r = run_cli("replay", out, "--resimulate", timeout=600)
    assert r.returncode == 0 and json.loads(r.stdout.splitlines()[-1])["bit_exact"] is True, r.stderr


def test_a_recording_whose_meshes_have_moved_says_so_in_its_own_name(tmp_path):
    # The error named the scene file the recording was made from, as though that had been asked for.
    from omni_server.recording.resim import recorded_scene

    text = '[[object]]\nname = "m"\ntype = "mesh"\nmesh = "gone.stl"\n'
    metadata = {"scene": {"toml": text, "source": str(tmp_path / "lab" / "scene.toml")}}
    with pytest.raises(RecordingError, match=r"^old\.mcap: its scene cannot be rebuilt: .*scene\.toml: object 'm': field 'mesh': .*not found"):
        recorded_scene(metadata, "old.mcap", load_config(None))
    with pytest.raises(RecordingError, match=r"^old\.mcap: holds no scene metadata"):
        recorded_scene({"scene": "edited"}, "old.mcap", load_config(None))
