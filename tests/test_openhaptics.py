"""The OpenHaptics driver against a stand-in libHD (tests/hdstub), built here with gcc: the
daemon renders a wall through the HD scheduler callback, and errors, calibration, a missing
library and the GIL are put to it."""

import ctypes
import os
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from omni_server import faults
from omni_server import kinematics as kin
from omni_server.config import config_from_table, load_config
from omni_server.drivers.openhaptics import HD_CALIBRATION_NEEDS_UPDATE, OpenHapticsDriver, find_library
from omni_server.errors import ConfigError, DriverError
from omni_server.recording.reader import read
from omni_server.recording.resim import Resimulation, compare
from omni_server.recording.writer import Recorder
from omni_server.server import Server
from omni_server.rendering.layout import MAT
from omni_server.rendering.safety import SP
from omni_server.servo.loop import CT
from omni_server.servo.record import TICK_DTYPE
from omni_server.transport import wire

from .conftest import ROOT, run_cli
from .test_servo import run as run_servo
from .test_servo import REMOTE_WALL, WALL, wall

#: Tip about 2 mm above the wall's top (y = -0.03 m); the thigh swings it 3.6 mm into it and out.
MOTION = ([0.0, 0.6, 0.29], [0.0, 0.05, 0.0], 0.5)
GIMBAL = [0.1, -0.2, 0.3]
HD_EXCEEDED_MAX_FORCE = 0x0201


@pytest.fixture(scope="session")
def libhd(tmp_path_factory):
    path = tmp_path_factory.mktemp("hdstub") / "libHD.so"
    subprocess.run(["gcc", "-O2", "-Wall", "-shared", "-fPIC", "-o", str(path), str(ROOT / "tests" / "hdstub" / "hdstub.c"),
                    "-lpthread", "-lm"], check=True)  # fmt: skip
    return path


@pytest.fixture
def stub(libhd):
    """The stand-in's controls (the same library the driver loads), reset to its defaults."""
    lib = ctypes.CDLL(str(libhd))
    lib.stub_reset()
    for name in ("stub_torques", "stub_frame"):
        getattr(lib, name).restype = ctypes.c_long
    lib.stub_device_name.restype = ctypes.c_char_p
    lib.stub_set_motion((ctypes.c_double * 3)(*MOTION[0]), (ctypes.c_double * 3)(*MOTION[1]), ctypes.c_double(MOTION[2]))
    lib.stub_set_gimbal((ctypes.c_double * 3)(*GIMBAL))
    return lib


def torques_written(lib, n=1 << 16):
    out, frames = np.zeros((n, 3)), np.zeros(n, dtype=np.int64)
    k = lib.stub_torques(out.ctypes.data_as(ctypes.c_void_p), frames.ctypes.data_as(ctypes.c_void_p), ctypes.c_long(n))
    return out[:k], frames[:k]


def run(libhd, seconds, *overrides, during=None):
    """The daemon on the stand-in, touching a wall: (records, summary, server)."""
    config = ["zenoh.enabled=false", 'driver.kind="openhaptics"', f'driver.openhaptics.library="{libhd}"', *overrides]
    return run_servo(config, seconds, scene=wall(500.0), during=during)


def rotation(w, x, y, z):
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])  # fmt: skip


def test_the_daemon_renders_a_wall_through_the_hd_scheduler_and_writes_J_T_F_in_mNm(libhd, stub):
    stub.stub_set_buttons(2)
    records, summary, server = run(libhd, 3.0)
    assert np.all(records["buttons"] == 2)
    assert summary["exit"] == "duration reached" and summary["ticks"] >= 3000 and "driver_error" not in summary
    pressed = np.linalg.norm(records["force"], axis=1) > 0.5
    assert pressed.sum() > 300, "the wall pushed back"
    # tau = J^T F (eq. 19) against an independent einsum, and every torque written = 1000 tau, in order.
    J = kin.jacobian(records["q"], server.arm)
    assert np.allclose(records["tau"], np.einsum("nij,ni->nj", J, records["force"]), atol=1e-12)
    written, frames = torques_written(stub)
    assert len(written) == len(records) and np.array_equal(frames, records["tick"])
    assert np.array_equal(written, 1e3 * records["tau"])
    assert np.all(written[-1] == 0.0), "shutdown leaves the last torque at zero"
    assert not stub.stub_running() and not stub.stub_force_enabled(), "scheduler stopped, device released"
    assert stub.stub_device_name() == b"Default Device"
    # The angles map to the paper's as they are: the stand-in's own FK (in C, mm) agrees.
    assert not np.any(records["flags"] & faults.MODEL_MISMATCH)
    assert np.allclose(records["gimbal"], GIMBAL)
    ry, rx, rz = (np.array(m) for m in _rotations(*GIMBAL))
    for quaternion in records["orientation"][::500]:
        assert np.allclose(rotation(*quaternion), rz @ rx @ ry, atol=1e-12)
    poses = wire.poses(records)  # what the pose topic publishes
    assert np.all(poses["flags"] & wire.FLAG_ORIENTATION)
    assert np.array_equal(poses["orientation"], records["orientation"]) and np.array_equal(poses["gimbal"], records["gimbal"])


def _rotations(a, b, c):
    ry = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    rx = [[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]]
    rz = [[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]]
    return ry, rx, rz


def weaker_device(stub):
    stub.stub_set_nominal((ctypes.c_double * 4)(1.2, 0.3, 0.4, 0.002))  # N, N, N/mm, N s/mm


def test_the_lower_of_the_devices_and_the_configs_limits_holds(libhd, stub):
    weaker_device(stub)

    def later(server):
        """Parameters set and scenes loaded while it runs are held to the device's limits too."""
        while server.control.i8[CT.ticks] < 1000:
            time.sleep(0.001)
        with pytest.raises(ConfigError, match=r"max_force.*\(0, 1.2\] N \(the lower of the configuration's and the device's own"):
            server.set_params(max_force=2.0)  # under the config's 3.3 N, over the device's 1.2 N
        with pytest.raises(ConfigError, match=r"stiffness: 450 exceeds the device's max_stiffness 400 \(the lower of the conf"):
            server.set_params(materials={"wall": {"stiffness": 450.0}})
        server.load_scene_text(REMOTE_WALL.format(k=600.0), "<stiffer wall>")

    records, _, server = run(libhd, 3.0, "device.thermal_time_s=0.2", during=later)
    assert server.driver.device_info().limits() == {"max_force": 1.2, "max_continuous_force": 0.3, "max_stiffness": 400.0, "max_damping": 2.0}
    assert server.safety[SP.max_force] == 1.2 and server.safety[SP.max_continuous] == 0.3
    assert server.scene.materials[0, MAT.stiffness] == 600.0 and server.feed.materials[0, MAT.stiffness] == 400.0
    assert server.control.f8[CT.max_damping] == 2.0
    f = np.linalg.norm(records["force"], axis=1)
    assert f.max() <= 1.2 + 1e-12 and np.any(records["flags"] & faults.CLAMPED)
    heat, alpha = 0.0, 1e-3 / 0.2
    for v in f:
        heat += alpha * (v * v - heat)
        assert heat <= 0.3**2 * (1 + 1e-9)


def test_a_wrong_arm_model_is_flagged_against_the_devices_own_position(libhd, stub):
    records, _, _ = run(libhd, 1.0, "device.L1=0.145")
    assert np.all(records["flags"] & faults.MODEL_MISMATCH)


def test_a_recording_of_the_device_resimulates_with_its_stylus_pose_and_its_flags(libhd, stub, tmp_path):
    """The replay driver gives back what the device measured besides the angles. A model 0.5 mm
    off (against a 0.2 mm tolerance) sets model_mismatch on every tick; it must come back too.
    The device's own limits, lower than the configuration's, are kept and held to again."""
    weaker_device(stub)  # its limits, not the configuration's, made the forces: they must hold again
    path = tmp_path / "device.mcap"
    config = load_config(None, ["zenoh.enabled=false", 'driver.kind="openhaptics"', f'driver.openhaptics.library="{libhd}"',
                                "device.L1=0.1355", "driver.openhaptics.position_tolerance=0.0002", "device.thermal_time_s=0.2"])  # fmt: skip
    server = Server(config, scene=wall(500.0))
    server.add_service(Recorder(server, path))
    server.start(duration_s=2.0)
    assert server.wait(60)
    server.stop()
    recorded = read(path)[0]
    assert np.all(recorded["flags"] & faults.MODEL_MISMATCH) and np.allclose(recorded["gimbal"], GIMBAL)
    assert np.linalg.norm(recorded["force"], axis=1).max() > 0.5 and np.any(recorded["flags"] & faults.CLAMPED)
    again = Resimulation(path).run()
    assert compare(recorded, again)["bit_exact"]
    for name in recorded.dtype.names:
        if name != "compute_ns":
            assert np.array_equal(recorded[name], again[name], equal_nan=True), name


@pytest.mark.parametrize("inject", ["error", "comm_loss"])
def test_an_hd_error_zeroes_the_torque_in_that_tick_names_its_code_and_stops_cleanly(libhd, stub, inject):
    at = 1700
    if inject == "error":
        stub.stub_inject_error(ctypes.c_long(at), ctypes.c_uint(HD_EXCEEDED_MAX_FORCE))
    else:
        stub.stub_comm_loss(ctypes.c_long(at))
    records, summary, server = run(libhd, 4.0, "servo.ramp_in_s=0.2")
    tick = records[records["tick"] == at][0]
    before = records[records["tick"] == at - 1][0]
    assert np.linalg.norm(before["force"]) > 0.1 and not before["flags"] & faults.DRIVER_ERROR
    assert tick["flags"] & faults.DRIVER_ERROR and np.all(tick["force"] == 0) and np.all(tick["tau"] == 0)
    written, frames = torques_written(stub)
    assert np.all(written[frames == at] == 0.0) and np.all(written[-1] == 0.0)
    assert summary["exit"] == "stop requested" and len(records) < 2000, "a clean stop soon after"
    error = server.driver.take_error()
    name = "HD_EXCEEDED_MAX_FORCE" if inject == "error" else "HD_COMM_ERROR"
    assert isinstance(error, DriverError) and error.code == name and f"at tick {at}" in str(error) and error.hint
    assert not stub.stub_running()


def test_the_cli_reports_an_hd_error_by_name_with_its_exit_code(libhd):
    r = run_cli("run", "--driver", "openhaptics", "--duration", "4", "--set", f'driver.openhaptics.library="{libhd}"', "--set", "zenoh.enabled=false",
                timeout=400, env={**os.environ, "HDSTUB_ERROR": f"1200 {0x0302}"})  # fmt: skip
    assert r.returncode == 8, r.stderr
    assert "HD_COMM_ERROR" in r.stderr and "at tick 1200" in r.stderr and "loop stats" in r.stdout


def test_an_uncalibrated_device_refuses_to_render_and_says_how_to_fix_it(libhd, stub):
    stub.stub_set_calibration(ctypes.c_uint(HD_CALIBRATION_NEEDS_UPDATE))
    config = load_config(None, ["zenoh.enabled=false", 'driver.kind="openhaptics"', f'driver.openhaptics.library="{libhd}"'])
    server = Server(config, scene=wall(500.0))
    with pytest.raises(DriverError, match="inkwell") as e:
        server.start(duration_s=1.0)
    assert e.value.code == "HD_CALIBRATION" and not stub.stub_force_enabled() and not stub.stub_running()


def test_a_missing_library_says_where_it_looked_and_how_to_point_at_it(tmp_path):
    with pytest.raises(DriverError, match=r"driver.openhaptics.library = .*does not exist"):
        find_library(str(tmp_path / "nope" / "libHD.so"))
    r = run_cli("run", "--driver", "openhaptics", "--duration", "1", "--set", 'driver.openhaptics.library="/nonexistent/libHD.so"', timeout=120)
    assert r.returncode == 8 and "HD_LIBRARY_MISSING" in r.stderr and "[driver.openhaptics] library" in r.stderr, r.stderr
    if not any(Path(p).exists() for p in ("/usr/lib/libHD.so", "/usr/lib64/libHD.so")):
        with pytest.raises(DriverError, match="OH_SDK_BASE") as e:
            OpenHapticsDriver(kin.OMNI)
        assert "Running on a real device" in e.value.hint


def test_the_callback_runs_without_the_gil(libhd, stub):
    """A Python thread holds the GIL for 50 ms (a C call through ctypes.PyDLL keeps it); the HD
    scheduler's callback keeps ticking all the while."""
    held = {}
    pydll = ctypes.PyDLL(str(libhd))
    pydll.stub_busy_ms.argtypes = [ctypes.c_double]

    def hold(server):
        while server.control.i8[CT.ticks] < 1500:
            time.sleep(0.001)
        held["from"] = time.monotonic_ns()
        worker = threading.Thread(target=pydll.stub_busy_ms, args=(50.0,))
        worker.start()
        worker.join()
        held["to"] = time.monotonic_ns()

    records, _, _ = run(libhd, 3.0, during=hold)
    assert held["to"] - held["from"] >= 50e6
    inside = records[(records["t_ns"] > held["from"]) & (records["t_ns"] < held["to"])]
    assert len(inside) >= 40, f"only {len(inside)} ticks while the GIL was held for 50 ms"


def test_without_a_measured_orientation_the_pose_says_so():
    records = np.zeros(3, dtype=TICK_DTYPE)
    records["orientation"] = records["gimbal"] = np.nan
    records["orientation"][1] = [1.0, 0.0, 0.0, 0.0]
    assert (wire.poses(records)["flags"] & wire.FLAG_ORIENTATION).tolist() == [0, wire.FLAG_ORIENTATION, 0]


def test_two_devices_run_in_the_schedulers_one_callback_each_in_its_own_frame_with_its_own_force(libhd, stub, tmp_path):
    """Two devices opened by their names, ticked in one HD callback: each made current for its
    own frame (the stand-in refuses a frame of another), reading its own angles and buttons and
    getting its own torques; an HD error on one zeroes its force and stops it, the other goes on."""
    from omni_server.drivers import openhaptics
    from omni_server.rig import Rig
    from omni_server.servo import scheduled

    assert (openhaptics.TICK_DONE, openhaptics.TICK_SPREAD) == (scheduled.TICK_DONE, scheduled.TICK_SPREAD)
    (tmp_path / "wall.toml").write_text(WALL.format(k=500.0))
    for k in (0, 1):  # both press the wall; each shows its own buttons
        stub.stub_select(k)
        stub.stub_set_motion((ctypes.c_double * 3)(*MOTION[0]), (ctypes.c_double * 3)(*MOTION[1]), ctypes.c_double(MOTION[2]))
        stub.stub_set_buttons(k + 1)
    at = 1700
    stub.stub_select(0)  # the first opened: the rig opens its followers first, so "right"
    stub.stub_inject_error(ctypes.c_long(at), ctypes.c_uint(HD_EXCEEDED_MAX_FORCE))
    devices = {name: {"driver": {"kind": "openhaptics", "openhaptics": {"library": str(libhd), "device_name": name}}} for name in ("left", "right")}
    config = config_from_table({"zenoh": {"enabled": False}, "scene": {"path": str(tmp_path / "wall.toml")}, "devices": devices}, "<two>")
    rig = Rig(config)
    rig.start(duration_s=3.0)
    assert rig.wait(60.0)
    summary = rig.stop()["devices"]
    slots = {}
    for k in (0, 1):
        stub.stub_select(k)
        slots[stub.stub_device_name().decode()] = (k, torques_written(stub))
    assert set(slots) == {"left", "right"} and slots["right"][0] == 0
    records = {name: s.ring.records[: s.ring.head[0]] for name, s in zip(rig.names, rig.servers)}
    for name, recs in records.items():
        k, (written, frames) = slots[name]
        assert np.all(recs["buttons"] == k + 1), f"{name} reads its own device"
        assert len(written) == len(recs) and np.array_equal(frames, recs["tick"]) and np.array_equal(written, 1e3 * recs["tau"])
        assert not np.any(recs["flags"] & faults.MODEL_MISMATCH)
    left, right = records["left"], records["right"]
    failed = right[right["tick"] == at][0]
    assert failed["flags"] & faults.DRIVER_ERROR and np.all(failed["force"] == 0), "the error zeroes its own device's force"
    assert len(right) < 2000 and summary["right"]["exit"] == "stop requested"
    assert summary["left"]["ticks"] >= 3000 and summary["left"]["exit"] == "duration reached"
    assert np.linalg.norm(left["force"][at : at + 1000], axis=1).max() > 0.5 and not np.any(left["flags"] & faults.GROUP), "the other goes on"
    error = rig.servers[1].driver.take_error()
    assert error.code == "HD_EXCEEDED_MAX_FORCE" and rig.take_error() is not None
    assert not stub.stub_running() and not stub.stub_force_enabled()
