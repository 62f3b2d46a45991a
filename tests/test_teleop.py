"""Teleoperation in one server: a master and a slave device coupled in the servo tick
(rendering/coupling.py through servo/loop.py run_rig), live against the simulated devices."""

import numpy as np
import pytest

from omni_server import faults
from omni_server import kinematics as kin
from omni_server.config import DeviceEntry, TeleopConfig, config_from_table, load_config
from omni_server.drivers.sim import SimDriver
from omni_server.errors import ConfigError
from omni_server.rendering.coupling import ARCHITECTURES, N_COUPLING_STATE, coupling_params, coupling_state, couple, peer_link
from omni_server.rig import fault_groups
from omni_server.scene import load_scene_text
from omni_server.server import Server
from omni_server.servo import loop as L

from .conftest import ROOT, run_cli

Q0 = np.array([0.0, 0.6, 0.29])
START = kin.forward(Q0)  # both tips start here: (0, -28.1, -20.0) mm
WALL_BELOW = 0.010  # the slave's wall top, under its start (m)
WALL = """
[[object]]
name = "wall"
type = "box"
position = [0.0, {y!r}, -0.02]
size = [0.06, 0.02, 0.06]
[object.material]
stiffness = 500.0
damping = 0.0
"""
K, B = 150.0, 0.5
SECONDS = 6.0


def master_path() -> np.ndarray:
    """Rows (t, x, y, z, buttons) of the master's hand: still; one 15 mm sway in x (free
    motion, 0.5-2.5 s); 10 mm more in x with the white button held (the clutch, 2.5-3 s);
    released; then 30 mm down (3.3-3.8 s), 20 mm past where the slave meets its wall, held."""
    t = np.arange(0.0, SECONDS + 0.001, 0.01)
    x = np.where((t >= 0.5) & (t < 2.5), 0.015 * np.sin(np.pi * (t - 0.5)), 0.0)
    x = np.where(t >= 2.5, np.clip((t - 2.5) / 0.4, 0.0, 1.0) * 0.010, x)
    y = -np.clip((t - 3.3) / 0.5, 0.0, 1.0) * 0.030
    buttons = np.where((t >= 2.5) & (t < 3.0), 2, 0)
    return np.column_stack([t, START[0] + x, START[1] + y, np.full_like(t, START[2]), buttons])


def couple_run(architecture="position-position", damping=B, **master_faults):
    """Master (the scripted hand, its scene far below) and slave (limp, its wall 10 mm under its
    tip) coupled for SECONDS by ``run_rig``; returns (master records, slave records, limit N)."""
    config = load_config(None, ["zenoh.enabled=false", "servo.edge_timeout_ms=0"])
    arm = config.device.arm
    master = SimDriver(arm, master_path(), Q0, **master_faults)
    slave = SimDriver(arm, np.array([[0.0, *START, 0.0]]), Q0, hand_stiffness=0.0, hand_damping=0.0)  # no hand: "limp"
    scenes = [load_scene_text(WALL.format(y=-0.5), "<far>", ROOT), load_scene_text(WALL.format(y=float(START[1] - WALL_BELOW - 0.01)), "<wall>", ROOT)]
    servers = []
    for driver, scene in zip((master, slave), scenes):
        server = Server(config, scene=scene, driver=driver)
        server.feed.refresh()
        server.control.i8[L.CT.max_ticks] = int(SECONDS * 1000)
        servers.append(server)
    groups = fault_groups((DeviceEntry("m"), DeviceEntry("s")), TeleopConfig(master="m", slave="s"))
    assert groups[0] == groups[1], "a teleoperation pair stops together"
    params = coupling_params(0, 1, ARCHITECTURES[architecture], K, damping, 1.0, 1.0, 2)
    L.run_rig(tuple(s._args() for s in servers), groups, params, coupling_state(), peer_link())
    m, s = (server.ring.records[: server.ring.head[0]] for server in servers)
    n = min(len(m), len(s))
    return m[:n], s[:n], servers[0].safety[L.SP.max_force]


def window(records, t0, t1):
    return records[int(t0 * 1000) : int(t1 * 1000)]


def test_the_slave_follows_the_master_and_the_master_feels_the_slaves_wall():
    m, s, limit = couple_run()
    free_m, free_s = window(m, 0.7, 2.5), window(s, 0.7, 2.5)
    error = np.linalg.norm(free_s["x"] - free_m["x"], axis=1)  # the offset is zero: both start at START
    assert np.sqrt(np.mean(error**2)) < 1e-3, "free motion: tracking within 1 mm RMS"
    assert np.ptp(free_s["x"][:, 0]) > 0.025, "the slave swayed with the master"
    hold_m, hold_s = window(m, 5.0, 6.0), window(s, 5.0, 6.0)
    assert np.all(hold_s["flags"] & faults.CONTACT), "the slave is on its wall"
    environment = hold_s["force"] - hold_s["f_ext"]  # the wall's push on the slave: its force less the coupling's
    assert environment[:, 1].min() > 0.5, "pushed into it"
    felt = hold_m["force"]
    gap = np.linalg.norm(felt - environment, axis=1) / np.linalg.norm(environment, axis=1)
    assert gap.max() < 0.10, f"the master feels the slave's wall within 10 %: {gap.max():.3f}"
    assert np.all(np.linalg.norm(m["force"], axis=1) <= limit) and np.all(np.linalg.norm(s["force"], axis=1) <= limit)
    assert not np.any((m["flags"] | s["flags"]) & faults.ZEROING)


def test_position_force_feels_the_environment_alone_and_on_a_stiff_wall_loses_it():
    """Why position-position is the default: position-force gives the master the slave's
    environment force alone (nothing in free motion), but on this stiff wall, with a limp slave
    and no damping of its own on the master's side, the loop through the wall rings up until the
    slave's velocity limit zeroes its force; position-position, on the same run, holds."""
    m, s, limit = couple_run("position-force")
    free_m, free_s = window(m, 0.7, 2.5), window(s, 0.7, 2.5)
    assert np.all(free_m["force"] == 0.0), "free motion: nothing to feel"
    assert np.sqrt(np.mean(np.linalg.norm(free_s["x"] - free_m["x"], axis=1) ** 2)) < 1e-3
    assert np.count_nonzero(s["flags"] & faults.VELOCITY_LIMIT) > 10
    assert np.all(np.linalg.norm(m["force"], axis=1) <= limit) and np.all(np.linalg.norm(s["force"], axis=1) <= limit)


def test_the_clutch_lets_the_hand_reposition_and_the_slave_never_jumps():
    m, s, _ = couple_run()
    clutched_m, clutched_s = window(m, 2.5, 3.0), window(s, 2.5, 3.0)
    assert np.ptp(clutched_m["x"][:, 0]) > 0.009, "the hand moved the master 10 mm"
    assert np.all(window(m, 2.51, 2.99)["f_ext"] == 0.0), "the master feels nothing (the button is read a tick late)"
    held = clutched_s["x"][100:] - clutched_s["x"][0]  # after the sway's last motion has been caught
    assert np.abs(held).max() < 1e-3 and np.ptp(clutched_s["x"][200:, 0]) < 5e-4, "the slave holds where it was, the master moving 10 mm"
    after = window(s, 3.0, 3.3)
    assert np.abs(after["x"] - after["x"][0]).max() < 5e-4, "released: the coupling came back from zero stretch, no jump"
    assert np.abs(np.diff(window(s, 2.4, 3.3)["x"], axis=0)).max() < 1e-4, "no tick about the clutch moves the slave 0.1 mm"


def test_a_fault_on_the_master_zeroes_the_slaves_force_too():
    at = 4500  # in contact
    m, s, _ = couple_run(nan_tick=at)
    assert m[at]["flags"] & faults.DRIVER_ERROR and np.all(m[at]["force"] == 0)
    assert s[at]["flags"] & faults.GROUP and np.all(s[at]["force"] == 0), "the slave ticks after the master: the same tick"


def test_the_coupling_kernel_against_its_formula_and_its_clutch():
    params = coupling_params(0, 1, ARCHITECTURES["position-position"], 100.0, 2.0, 2.0, 0.5, 1)
    state, out_m, out_s = np.zeros(N_COUPLING_STATE), np.zeros(3), np.zeros(3)
    xm, xs, vm, vs = np.array([0.01, 0.0, 0.0]), np.array([0.03, 0.01, 0.0]), np.array([0.1, 0.0, 0.0]), np.zeros(3)
    couple(params, state, xm, vm, 0, xs, vs, np.zeros(3), out_m, out_s)  # engages: the offset is today's stretch
    assert np.allclose(state[:3], xs - 2.0 * xm)
    xm2 = xm + [0.001, 0.0, 0.0]
    couple(params, state, xm2, vm, 0, xs, vs, np.zeros(3), out_m, out_s)
    e = xs - 2.0 * xm2 - (xs - 2.0 * xm)
    assert np.allclose(out_s, -100.0 * e - 2.0 * (vs - 2.0 * vm)) and np.allclose(out_m, -0.5 * out_s)
    couple(params, state, xm2 + 0.05, vm, 1, xs, vs, np.zeros(3), out_m, out_s)
    assert np.all(out_m == 0) and np.allclose(out_s, 0.0), "clutched: decoupled, the slave held where it is"
    couple(params, state, xm2 + 0.06, vm, 1, xs + [0.002, 0.0, 0.0], vs, np.zeros(3), out_m, out_s)
    assert np.all(out_m == 0) and np.allclose(out_s, [-100.0 * 0.002, 0.0, 0.0]), "pulled back to where it was held"
    couple(params, state, xm2 + 0.06, np.zeros(3), 0, xs + [0.002, 0.0, 0.0], vs, np.zeros(3), out_m, out_s)
    assert np.allclose(out_s, 0.0) and np.allclose(out_m, 0.0), "released where they are: zero stretch"


@pytest.mark.parametrize("teleop, key, reason", [
    ({"master": "left", "slave": "nobody"}, "teleop.slave", "names no device of [devices]"),
    ({"master": "left", "slave": "left"}, "teleop.slave", "cannot be its own slave"),
    ({"master": "left", "slave": "right", "stiffness": 900.0}, "teleop.stiffness", "exceeds the coupled devices' max_stiffness"),
])  # fmt: skip
def test_a_bad_coupling_names_the_key_and_the_reason(teleop, key, reason):
    with pytest.raises(ConfigError) as e:
        config_from_table({"devices": {"left": {}, "right": {}}, "teleop": teleop}, "hands.toml")
    assert e.value.source == "hands.toml" and e.value.key == key and reason in e.value.reason


def test_the_shipped_example_couples_two_devices_live_and_each_resimulates_bit_for_bit(tmp_path):
    """`omni-server --config scenes/teleop/config.toml run`: the hand on the master pushes the
    limp slave into its wall; the master feels the wall; the coupling force is in each device's
    record (f_ext), so each re-simulates bit for bit."""
    from omni_server.recording.reader import read
    from omni_server.recording.resim import Resimulation, compare

    recording = tmp_path / "teleop.mcap"
    r = run_cli("--config", ROOT / "scenes" / "teleop" / "config.toml", "run", "--duration", "5", "--set", "zenoh.enabled=false",
                "--record", recording, timeout=400)  # fmt: skip
    assert r.returncode == 0 and r.stderr == "", r.stderr
    master, slave = read(recording, "left")[0], read(recording, "right")[0]
    hold_m, hold_s = master[4000:4900], slave[4000:4900]
    assert np.all(hold_s["flags"] & faults.CONTACT) and not np.any(hold_m["flags"] & faults.CONTACT), "only the slave touches"
    environment = hold_s["force"] - hold_s["f_ext"]
    assert environment[:, 1].min() > 1.0, "pushed 20 mm past its wall's top"
    assert np.abs(np.linalg.norm(hold_m["force"], axis=1) / np.linalg.norm(environment, axis=1) - 1.0).max() < 0.1
    for name, records in (("left", master), ("right", slave)):
        assert compare(records, Resimulation(recording, device=name).run())["bit_exact"], name
