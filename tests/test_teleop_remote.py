"""Teleoperation across two servers: the channel's passivity kernel (rendering/tdpa.py), the
remote coupling (rendering/coupling.py remote_couple), the wire (transport/teleop.py), and two
real ``omni-server run`` processes coupled through a zenoh router and the delay relay
(bench/teleop.py Pair), live."""

import math
import struct
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from omni_server import faults
from omni_server.bench import teleop as tb
from omni_server.config import config_from_table
from omni_server.errors import ConfigError
from omni_server.rendering.coupling import (CS, IN_USE, INBOX, MASTER, PEER_DOWN, PEER_ENGAGED, PS, SLAVE, coupling_params, coupling_state,
                                            peer_link, remote_couple)  # fmt: skip
from omni_server.rendering.tdpa import N_PORT, PT, port_passivity
from omni_server.servo.loop import take_peer
from omni_server.transport import teleop as wire
from omni_server.words import Words

from .conftest import ROOT

DT = 1e-3


def ledger_run(forces, velocities, control, max_damping=math.inf):
    """A port driven through ``forces`` (n, 3) N asked for, the tip moving at ``velocities``
    (n, 3) m/s (x advances by v dt, as the ledger's own model), with no energy from the peer
    beyond what this port's input would be worth: returns (W after each tick, forces sent)."""
    port, x = np.zeros(N_PORT), np.zeros(3)
    w, sent = [], []
    for f, v in zip(forces, velocities):
        f = f.copy()
        port_passivity(f, x, v, DT, 0.0, 1.0, control, 1.0, max_damping, port)
        sent.append(f)
        x = x + v * DT
        w.append(-port[PT.e_out])  # the peer put nothing in: W = -E_out
    port_passivity(np.zeros(3), x, np.zeros(3), DT, 0.0, 1.0, control, 1.0, max_damping, port)  # the last tick's work
    w.append(-port[PT.e_out])
    return np.array(w), np.array(sent)


vectors = st.lists(st.tuples(*[st.floats(-2.0, 2.0)] * 3), min_size=5, max_size=60)


@settings(max_examples=60, deadline=None)
@given(vectors, vectors)
def test_a_controlled_port_never_gives_out_what_the_peer_did_not_put_in(fs, vs):
    n = min(len(fs), len(vs))
    forces, velocities = np.array(fs[:n]), np.array(vs[:n]) * 0.2
    w, sent = ledger_run(forces, velocities, control=True)
    assert w.min() >= -1e-12, "with an unbounded damper the ledger never goes into debt"
    # The damper only ever takes out what the port would have given: along v, and no more.
    taken = forces - sent
    assert np.all(np.sum(taken * velocities, axis=1) >= -1e-12)
    w_off, sent_off = ledger_run(forces, velocities, control=False)
    np.testing.assert_array_equal(sent_off, forces)
    # The observer alone counts the same work a slow reference does: sum of max(F . v dt, 0).
    assert -w_off[-1] == pytest.approx(np.sum(np.maximum(np.sum(forces * velocities, axis=1) * DT, 0.0)), rel=1e-9, abs=1e-15)


def test_the_ledger_counts_the_force_sent_over_the_displacement_and_a_debt_is_paid_back():
    port = np.zeros(N_PORT)
    f = np.array([1.0, 0.0, 0.0])
    # Tick 0 at x = 0 asks 1 N along +x with the tip still: nothing to pay for yet.
    port_passivity(f.copy(), np.zeros(3), np.zeros(3), DT, 0.0, 1.0, False, 1.0, 5.0, port)
    # The tip moved 2 mm under it, half of the force sent (the safety kernel's ramp): 1 mJ out.
    port_passivity(np.zeros(3), np.array([0.002, 0.0, 0.0]), np.zeros(3), DT, 0.0, 1.0, False, 0.5, 5.0, port)
    assert port[PT.e_out] == pytest.approx(1e-3) and port[PT.e_in] == 0.0
    # In debt by 1 mJ, a port moving at 1 m/s and asked for nothing is braked: the damper pays
    # the debt back over this tick (alpha = 1 mJ / (1 m^2/s^2 * 1 ms) = 1 N s/m).
    g = np.zeros(3)
    alpha = port_passivity(g, np.array([0.002, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), DT, 0.0, 1.0, True, 1.0, 5.0, port)
    assert alpha == pytest.approx(1.0) and g[0] == pytest.approx(-1.0)
    # Bounded by the device's damping.
    assert port_passivity(np.zeros(3), np.array([0.002, 0.0, 0.0]), np.array([0.1, 0.0, 0.0]), DT, 0.0, 1.0, True, 1.0, 5.0, port) == 5.0


def test_a_tip_coming_to_rest_never_divides_by_zero():
    """|v|^2 of a tip at rest is a denormal, and times dt it is 0: both passivity controllers
    must leave it alone rather than raise (it stopped a live slave's loop)."""
    from omni_server.rendering.passivity import N_PASSIVITY_STATE, passivity_control

    v = np.array([2e-161, 0.0, 0.0])
    assert (v @ v) * DT == 0.0 < v @ v
    port = np.zeros(N_PORT)
    port[PT.e_out] = 1.0  # in debt
    assert port_passivity(np.array([1.0, 0.0, 0.0]), np.zeros(3), v, DT, 0.0, 1.0, True, 1.0, 5.0, port) == 0.0
    state = np.zeros(N_PASSIVITY_STATE)
    state[0] = -1.0  # the scene gave out energy
    assert passivity_control(np.array([1.0, 0.0, 0.0]), np.zeros(3), v, DT, 5.0, state) == 0.0


def peer(link, seq, x, *, flags=PEER_ENGAGED, offset=(0.0, 0.0, 0.0), buttons=0, e_in=1.0, received_ns=0, epoch=1):
    s = wire.Sample(MASTER, flags, 7, seq, seq * 1_000_000, buttons, tuple(x), (0.0, 0.0, 0.0), tuple(offset), (0.0,) * 3, (0.0,) * 3,
                    (0.0,) * 3, e_in, 0.0, 0.0, -1, 0)  # fmt: skip
    wire.take(link, s, received_ns, epoch)
    take_peer(link)


def slave_tick(params, state, link, now_ns, x):
    out = np.zeros(3)
    flags = remote_couple(params, state, Words(link.f8[IN_USE], link.i8[IN_USE]), now_ns, DT, np.array(x), np.zeros(3), 0,
                          np.zeros(3), 1.0, out, np.zeros(6))  # fmt: skip
    return out, flags


def test_a_quiet_link_ramps_the_coupling_out_and_a_returning_one_ramps_it_back_in():
    params = coupling_params(-1, 0, stiffness=100.0, damping=0.0, role=SLAVE, timeout=0.1, ramp=0.5, tdpa=False)
    state, link = coupling_state(), peer_link()
    out, flags = slave_tick(params, state, link, 0, [0.0, 0.0, 0.0])
    assert flags & faults.TELEOP_LINK and not out.any(), "no sample yet: nothing, and the faults say why"
    master_at = [0.01, 0.0, 0.0]  # the master 10 mm off: 1 N once the ramp is through
    forces = []
    for k in range(2200):
        now = k * 1_000_000
        if k < 800 or k >= 1500:  # the link goes quiet from 0.8 s to 1.5 s
            peer(link, k, master_at, received_ns=now)
        out, flags = slave_tick(params, state, link, now, [0.0, 0.0, 0.0])
        forces.append((out[0], bool(flags & faults.TELEOP_LINK)))
    f = np.array([v for v, _ in forces])
    quiet = np.array([q for _, q in forces])
    assert f[499] == pytest.approx(1.0) and f[300] == pytest.approx(0.6, abs=0.01), "ramped in over 0.5 s"
    assert not quiet[1:900].any() and quiet[900:1500].all(), "quiet once no sample came for more than 100 ms"
    assert f[899] == pytest.approx(1.0) and f[1399] == pytest.approx(0.0, abs=1e-9), "then ramped out over 0.5 s"
    assert np.abs(np.diff(f)).max() <= 1.0 * DT / 0.5 + 1e-9, "never a jump: at most the ramp's step"
    assert f[-1] == pytest.approx(1.0), "back in once samples came again"


def test_a_debt_left_when_the_link_went_quiet_is_paid_back_as_the_coupling_ramps_in_not_at_once():
    """The slave's port owes 50 mJ when samples come again, and its tip is moving at 0.1 m/s: at
    the device's 5 N s/m the damper alone would brake with 0.5 N on the first tick. It ramps in
    with the coupling instead (it was a 0.095 N step on a live slave)."""
    params = coupling_params(-1, 0, stiffness=100.0, damping=0.0, role=SLAVE, ramp=0.5, tdpa=True, max_damping=5.0)
    state, link = coupling_state(), peer_link()
    state[CS.epoch] = 1.0  # the peer's session, as before the link went quiet: the ledger goes on
    state[CS.port + PT.e_out] = 0.05  # in debt: the peer's E_in is 0 below
    v, forces = np.array([0.1, 0.0, 0.0]), []
    for k in range(600):
        x = v * k * DT
        peer(link, k, x, e_in=0.0, received_ns=k * 1_000_000)  # the master right on the slave: no stretch
        out = np.zeros(3)
        remote_couple(params, state, Words(link.f8[IN_USE], link.i8[IN_USE]), k * 1_000_000, DT, x, v, 0, np.zeros(3), 1.0, out, np.zeros(6))
        forces.append(out[0])
    f = np.array(forces)
    assert f[-1] == pytest.approx(-0.5), "once in, the damper brakes at its bound: the debt is being paid"
    assert abs(f[0]) <= 0.5 * DT / 0.5 + 1e-12, "the first tick brakes with one ramp step of it"
    assert np.abs(np.diff(f)).max() <= 0.5 * DT / 0.5 + 1e-12, "and every tick after by no more"


def test_a_peer_whose_device_is_down_takes_the_coupling_out_on_this_side_too():
    params = coupling_params(-1, 0, stiffness=100.0, damping=0.0, role=SLAVE, ramp=0.1, tdpa=False)
    state, link = coupling_state(), peer_link()
    for k in range(300):
        peer(link, k, [0.01, 0.0, 0.0], flags=PEER_ENGAGED | (PEER_DOWN if k >= 150 else 0), received_ns=k * 1_000_000)
        out, flags = slave_tick(params, state, link, k * 1_000_000, [0.0, 0.0, 0.0])
        if k == 149:
            assert out[0] == pytest.approx(1.0) and not flags & faults.TELEOP_LINK
    assert out[0] == 0.0 and flags & faults.TELEOP_LINK, "a fault on either side stops the coupling on both"


VALID = wire.encode(wire.Sample(MASTER, PEER_ENGAGED, 1, 2, 3, 0, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3,
                                 0.0, 0.0, 0.0, -1, 0))  # fmt: skip
mutated = st.lists(st.tuples(st.integers(0, len(VALID) - 1), st.integers(0, 255)), max_size=8).map(
    lambda edits: bytes(b if all(i != k for k, _ in edits) else next(v for k, v in edits if k == i) for i, b in enumerate(VALID)))


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(min_size=0, max_size=300), mutated))
def test_any_bytes_on_the_link_are_a_sample_or_a_refusal(data):
    try:
        s = wire.decode(data)
    except ValueError:
        return
    assert wire.encode(s) == data


def test_a_remote_master_in_position_force_feels_the_slaves_environment_force_scaled():
    params = coupling_params(0, -1, architecture=1, stiffness=100.0, damping=0.0, force_scale=0.5, role=MASTER, ramp=0.0, tdpa=False)
    state, link = coupling_state(), peer_link()
    s = wire.Sample(SLAVE, 0, 3, 1, 0, 0, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0, 0.8, 0.0), (0.0,) * 3, (0.0,) * 3, 0.0, 0.0, 0.0, -1, 0)
    wire.take(link, s, 0, 1)
    take_peer(link)
    out = np.zeros(3)
    remote_couple(params, state, Words(link.f8[IN_USE], link.i8[IN_USE]), 0, DT, np.array([0.0, 0.01, 0.0]), np.zeros(3), 0, np.zeros(3), 1.0,
                  out, np.zeros(6))  # fmt: skip
    np.testing.assert_allclose(out, [0.0, 0.4, 0.0], err_msg="b F_env, whatever the stretch")
    assert state[CS.engaged] == 1.0, "and the master keeps the pair's offset"


def test_the_slave_takes_the_masters_offset_and_a_new_peer_session_restarts_the_ledger():
    params = coupling_params(-1, 0, stiffness=100.0, damping=0.0, role=SLAVE, ramp=0.0, tdpa=True, max_damping=5.0)
    state, link = coupling_state(), peer_link()
    peer(link, 1, [0.0, 0.0, 0.0], offset=(0.002, 0.0, 0.0), e_in=0.5)
    out, _ = slave_tick(params, state, link, 0, [0.0, 0.0, 0.0])
    assert out[0] == pytest.approx(0.2), "e = x_s - x_m - o = -2 mm: 0.2 N"
    state[CS.port + PT.e_out] = 0.4
    peer(link, 0, [0.0, 0.0, 0.0], e_in=0.0, epoch=2)  # the master restarted: its ticks and energy from zero
    slave_tick(params, state, link, 0, [0.0, 0.0, 0.0])
    assert state[CS.port + PT.e_out] == 0.0 and state[CS.epoch] == 2.0


def test_the_wire_round_trips_and_refuses_what_is_not_a_sample():
    s = wire.Sample(SLAVE, PEER_ENGAGED, 2**63 + 5, 12, 34, 2, (0.1, 0.2, 0.3), (1.0, 2.0, 3.0), (0.0, 0.0, 0.001), (0.5, 0.0, 0.0),
                    (0.0, -0.5, 0.0), (0.0, 0.0, 3.3), 1.5, 0.25, 1.0, 11, 33)  # fmt: skip
    payload = wire.encode(s)
    assert len(payload) == wire.MESSAGE.size == 224
    assert wire.decode(payload) == s
    for bad, reason in ((payload[:-1], "bytes, not"), (b"XXXX" + payload[4:], "magic"), (payload[:4] + bytes([2]) + payload[5:], "version"),
                        (wire.encode(s._replace(role=3)), "role"), (wire.encode(s._replace(e_in=math.nan)), "finite")):  # fmt: skip
        with pytest.raises(ValueError, match=reason):
            wire.decode(bad)


def test_the_wire_format_doc_gives_the_samples_offsets():
    doc = (ROOT / "docs" / "wire-format.md").read_text()
    assert f"### `OMTL` teleoperation sample ({wire.MESSAGE.size} bytes)" in doc
    codes = ["4s", "B", "B", "H", "Q", "q", "q", "q", *["3d"] * 6, "d", "d", "d", "q", "q"]
    names = ["magic", "version", "role", "flags", "session", "seq", "t_ns", "buttons", "x", "v", "offset", "f_env", "f_coupling", "f_sent",
             "e_in", "e_out", "e_peer", "peer_seq", "peer_t_ns"]  # fmt: skip
    assert struct.Struct("<" + "".join(codes)).size == wire.MESSAGE.size
    offset = 0
    for code, name in zip(codes, names):
        row = next(line for line in doc.splitlines() if line.startswith(f"| {offset} |") and name in line)
        assert row, name
        offset += struct.calcsize("<" + code)
    assert offset == wire.MESSAGE.size


class _Server:
    """What the link reads and writes of a server."""

    def __init__(self, device):
        self.config = config_from_table({"zenoh": {"device": device}, "teleop": {"role": "slave", "peer": "master", "connect": ["tcp/127.0.0.1:1"]}}, "teleop.toml")
        self.link, self.coupling_state = peer_link(), coupling_state()


class _Payload:
    def __init__(self, data):
        self.payload = self
        self.data = data

    def to_bytes(self):
        return self.data


def test_the_receiver_drops_a_late_sample_and_counts_a_restarted_peer_as_a_new_epoch():
    server = _Server("slave")
    link = wire.TeleopLink.__new__(wire.TeleopLink)  # its receiving half, without a session
    link.server, link.peer_role = server, MASTER
    link.received = link.late = link.refused = 0
    link._peer_session, link._last_seq, link._epoch = None, -1, 0
    link._lock = threading.Lock()
    sample = wire.Sample(MASTER, PEER_ENGAGED, 9, 5, 0, 0, (0.01, 0.0, 0.0), (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3,
                         0.0, 0.0, 0.0, -1, 0)  # fmt: skip
    link._on_sample(_Payload(wire.encode(sample)))
    link._on_sample(_Payload(wire.encode(sample._replace(seq=4, x=(0.5, 0.0, 0.0)))))  # older: reordered or repeated
    link._on_sample(_Payload(wire.encode(sample._replace(role=SLAVE))))  # a second slave
    assert (link.received, link.late, link.refused) == (1, 1, 1)
    assert server.link.f8[INBOX, PS.x] == 0.01 and server.link.i8[INBOX, PS.epoch] == 1
    link._on_sample(_Payload(wire.encode(sample._replace(session=10, seq=0))))  # the master restarted
    assert server.link.i8[INBOX, PS.seq] == 0 and server.link.i8[INBOX, PS.epoch] == 2


@pytest.mark.parametrize(("table", "key", "reason"), [
    ({"teleop": {"role": "slave"}}, "teleop.peer", "must name the other side's device"),
    ({"teleop": {"role": "slave", "peer": "omni0", "connect": ["tcp/127.0.0.1:7460"]}}, "teleop.peer", "not this one"),
    ({"teleop": {"role": "slave", "peer": "master"}}, "teleop.connect", "needs an endpoint"),
    ({"teleop": {"role": "master", "peer": "s", "connect": ["tcp/127.0.0.1:1"], "stiffness": 900.0}}, "teleop.stiffness", "exceeds the device's"),
    ({"teleop": {"peer": "master"}}, "teleop.peer", "set teleop.role too"),
    ({"teleop": {"role": "master", "peer": "s", "connect": ["tcp/127.0.0.1:1"]}, "devices": {"a": {}, "b": {}}}, "teleop.role", "not with [devices]"),
])  # fmt: skip
def test_a_bad_remote_side_names_the_key_and_the_reason(table, key, reason):
    with pytest.raises(ConfigError) as e:
        config_from_table(table, "teleop.toml")
    assert e.value.key == key and reason in e.value.reason


# --- live: two servers, a router and the delay relay ------------------------------------------


@pytest.fixture(scope="module")
def pair():
    with tb.pair() as p:
        yield p


def test_live_at_50_ms_tdpa_keeps_the_contact_still_and_without_it_the_pair_oscillates(pair):
    on, off = (tb.figures(*pair.run(50, tdpa), 50, pair.max_force) for tdpa in (True, False))
    assert on["observer_min_mJ"]["master"] > -10.0 and on["observer_min_mJ"]["slave"] > -10.0
    assert on["hold_oscillation_rms_N"] < 0.1, on
    assert on["force_ratio"] == pytest.approx(1.0, abs=0.1), "the master feels the slave's wall"
    assert off["hold_oscillation_rms_N"] > 5 * on["hold_oscillation_rms_N"], off
    assert min(off["observer_min_mJ"].values()) < -100.0, "without TDPA the channel makes energy"
    for run in (on, off):
        assert run["peak_force_N"] <= pair.max_force + 1e-9


def test_live_a_link_that_dies_mid_contact_ramps_out_on_both_sides_and_back_in_without_a_jump(pair):
    kill, back, clutch = 5.5, 6.5, (9.0, 10.0)
    rows = tb.hand(pair.start_gap + tb.PAST_WALL_M, clutch=clutch, clutch_move_m=0.01)
    master, slave = pair.run(50, True, rows=rows, seconds=11.5, record=True, events=[(kill, pair.kill_relay), (back, lambda: pair.start_relay(50))])
    kill, back = pair.done_at  # the relay dead, and back: as they happened
    t0 = master.t_ns[0] - master.seq[0] * 1_000_000
    for side in (master, slave):
        r = side.records  # the server's own record: the observer hears nothing of the master meanwhile
        t, f = (r["t_ns"] - t0) * 1e-9, np.linalg.norm(r["f_ext"], axis=1)
        quiet = (r["flags"] & faults.TELEOP_LINK) != 0
        assert f[(t > kill - 0.5) & (t < kill)].mean() > 0.3, "in contact before the link died"
        gone = np.flatnonzero(quiet & (t > kill))[0]
        assert t[gone] - kill < 0.1 + 0.05, "the faults say the link is quiet within the timeout"
        assert f[(t > t[gone] + 0.5) & (t < back)].max() < 1e-9, "and the coupling ramped out"
        returned = np.flatnonzero(~quiet & (t > back))[0]
        assert t[returned] < back + 1.5, "the link came back soon after the relay"
        assert f[returned : returned + 50].max() < 0.15, "and the coupling ramps back in from nothing"
        assert f[(t > t[returned] + 0.6) & (t < clutch[0])].mean() > 0.3, "to the contact it had"
        moved = np.linalg.norm(np.diff(r["x"][returned - 100 : returned + 600], axis=0), axis=1).max()
        assert moved < 2e-4, f"no jump: the tip moved {moved * 1e3:.2f} mm in one tick"
    # The clutch: the white button held while the hand moves 10 mm; the slave holds, and on
    # release it does not jump.
    held = slave.window(clutch[0] + 0.1, clutch[1])
    assert np.ptp(slave.x[held], axis=0).max() < 1e-3
    after = slave.window(clutch[1], clutch[1] + 0.3)
    assert np.abs(np.diff(slave.x[after], axis=0)).max() < 2e-4, "no jump on release"
