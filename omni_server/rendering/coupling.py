"""Bilateral coupling of two devices: a master the hand holds and a slave it moves.

Position-position (the default): a virtual spring-damper between the slave's tip and the
master's, scaled, pulls each toward the other; the master feels what holds the slave back, its
environment and its inertia alike, and nothing needs a force sensor. Position-force: the slave is
pulled the same way, and the master feels the slave's environment force alone (scaled), which is
crisper in contact and feels nothing of the slave's own dynamics in free motion.

With the master's tip x_m, the slave's x_s (m, each in its scene's frame), position scale a and
the offset o kept since the coupling last engaged: e = x_s - a x_m - o, and

    F_s = -K e - B (v_s - a v_m)
    F_m = -b F_s              (position-position)
    F_m =  b F_env            (position-force; F_env the slave's rendered contact force)

with b the force scale. Both go through each device's own safety kernel, so neither exceeds
its device's limits. The clutch (a master button) decouples them: while it is held the master
feels nothing and the slave holds where it was when the clutch closed (the same spring-damper,
to that point), and the offset follows the hand, so on release the coupling comes back from
zero stretch: no jump.

Remote (``remote_couple``): the two devices are in two servers, each side coupled to the other's
latest sample over the network (transport/teleop.py), so each sees the other late by the link's
delay. The master keeps the pair's offset (it has the clutch) and sends it; each side computes
its own force from the formulas above, with the peer's tip, velocity (and, in position-force, its
environment force) as they arrived. The coupling ramps in once samples come and out when they
stop for ``timeout`` or the peer says its device is down (faults.TELEOP_LINK). The slave then
goes limp: nothing drives it from stale samples, and its own scene's forces go on. When samples
come back the coupling ramps in again, over ``ramp``, with the offset kept, so the slave is eased
back to the master. Each port is held passive by rendering/tdpa.py while the coupling is in
(its damper never brakes a device the coupling has let go of, and its bound ramps with the
coupling: a debt left when the link went quiet is paid back as the coupling comes in, never as
a jump).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .. import faults
from ..words import Layout, f8, i8
from .tdpa import N_PORT, PT, port_passivity

POSITION_POSITION, POSITION_FORCE = 0, 1
ARCHITECTURES = {"position-position": POSITION_POSITION, "position-force": POSITION_FORCE}
#: Where the pair is: both devices in this server, or this server's device is one side and its
#: peer is in another server.
LOCAL, MASTER, SLAVE = 0, 1, 2
ROLES = {"master": MASTER, "slave": SLAVE}

PARAMS = Layout("CouplingParams",
                f8("master", "the master's index among the devices (-1: no coupling)"),
                f8("slave", "the slave's index"),
                f8("architecture", "POSITION_POSITION or POSITION_FORCE"),
                f8("stiffness", "K (N/m)"),
                f8("damping", "B (N s/m)"),
                f8("position_scale", "a: slave motion per master motion"),
                f8("force_scale", "b: master force per slave force"),
                f8("clutch", "the master's buttons that decouple (bit mask; 0: none)"),
                f8("role", "LOCAL, or this device's side of a remote pair: MASTER, SLAVE"),
                f8("timeout", "remote: no sample for this long and the link is quiet (s)"),
                f8("ramp", "remote: the coupling ramps in and out over this long (s)"),
                f8("tdpa", "remote: 1, the channel's passivity controller is on (rendering/tdpa.py)"),
                f8("max_damping", "remote: its damper's bound, the device's max_damping (N s/m)"))  # fmt: skip
CP = PARAMS.at
N_COUPLING_PARAMS = PARAMS.size

STATE = Layout("CouplingState",
               f8("offset", "o (m)", 3),
               f8("engaged", "1 once the offset is set"),
               f8("clutched", "1 while the clutch is held"),
               f8("hold", "where the slave holds while clutched (m)", 3),
               f8("gain", "remote: the coupling's ramp, 0 to 1"),
               f8("port", "remote: this side's port of the channel (rendering/tdpa.py PORT; J in the slave's units)", N_PORT),
               f8("e_peer", "remote: the peer's E_in as this side last used it (J)"),
               f8("w_min", "remote: the lowest the passivity observer read, E_in,peer - E_out (J)"),
               f8("alpha", "remote: the channel damper this tick (N s/m)"),
               f8("force", "remote: the coupling force this tick (N)", 3),
               f8("epoch", "remote: the peer's session the ledger counts"))  # fmt: skip
CS = STATE.at
N_COUPLING_STATE = STATE.size


def coupling_params(master: int = -1, slave: int = -1, architecture: int = POSITION_POSITION, stiffness: float = 0.0,
                    damping: float = 0.0, position_scale: float = 1.0, force_scale: float = 1.0, clutch: int = 0, *,
                    role: int = LOCAL, timeout: float = 0.1, ramp: float = 0.5, tdpa: bool = True, max_damping: float = 0.0):  # fmt: skip
    """(N_COUPLING_PARAMS,) the coupling's parameters; by default none. A remote side (``role``
    MASTER or SLAVE) names its own device as ``master`` or ``slave``, and -1 for the other."""
    p = PARAMS.new()
    p[CP.master], p[CP.slave], p[CP.architecture] = master, slave, architecture
    p[CP.stiffness], p[CP.damping], p[CP.position_scale], p[CP.force_scale], p[CP.clutch] = (stiffness, damping, position_scale,
                                                                                           force_scale, clutch)  # fmt: skip
    p[CP.role], p[CP.timeout], p[CP.ramp], p[CP.tdpa], p[CP.max_damping] = role, timeout, ramp, float(tdpa), max_damping
    return p


def coupling_state() -> np.ndarray:
    """(N_COUPLING_STATE,) a coupling that has not engaged."""
    state = STATE.new()
    state[CS.w_min] = np.inf
    return state


#: The peer's sample, as the remote side's tick takes it (transport/teleop.py fills it from the
#: wire, under ``lock``).
PEER = Layout("PeerSample",
              i8("lock", "even: whole; odd: being written"),
              i8("seq", "the peer's tick (-1: none came yet)"),
              i8("t_ns", "when the peer ticked (its CLOCK_MONOTONIC)"),
              i8("received_ns", "when it arrived (this machine's CLOCK_MONOTONIC)"),
              i8("buttons", "the peer's stylus buttons"),
              i8("flags", "PEER_ENGAGED | PEER_DOWN"),
              i8("epoch", "counts the peer's sessions: a new one (a restarted server) restarts the ledger"),
              f8("x", "its tip (m, its scene's frame)", 3),
              f8("v", "its tip velocity (m/s)", 3),
              f8("offset", "the pair's offset, from the master (m)", 3),
              f8("f_env", "its rendered environment force (N)", 3),
              f8("e_in", "energy its device put into the channel (J)"),
              f8("e_out", "energy the channel gave its device (J)"))  # fmt: skip
PS = PEER.at
#: The sender's offset is the pair's (the master's, once engaged).
PEER_ENGAGED = 1
#: The sender's device is down: a fault zeroed its force, or it is stopping.
PEER_DOWN = 2


#: A link's rows: what the transport writes, the copy the loop ticks with, the loop's scratch.
INBOX, IN_USE, SCRATCH = 0, 1, 2


def peer_link():
    """(3, PEER) Words, INBOX, IN_USE and SCRATCH, before any sample came."""
    link = PEER.new((3,))
    link.i8[:, PS.seq] = -1
    return link


@njit(cache=True, nogil=True)
def couple(params, state, x_m, v_m, buttons_m, x_s, v_s, f_env, out_m, out_s):
    """The coupling forces (3,) N into ``out_m`` (the master's) and ``out_s`` (the slave's), from
    both tips x (3,) m and velocities v (3,) m/s, the master's buttons and the slave's rendered
    environment force ``f_env`` (3,) N; ``state`` (STATE) carries the offset and the clutch."""
    a = params[CP.position_scale]
    k, b, scale = params[CP.stiffness], params[CP.damping], params[CP.force_scale]
    clutched = (int(buttons_m) & int(params[CP.clutch])) != 0
    if clutched and state[CS.clutched] == 0.0:
        for i in range(3):
            state[CS.hold + i] = x_s[i]
    if clutched or state[CS.engaged] == 0.0:
        # While decoupled the offset follows the hand: the coupling re-engages at zero stretch.
        for i in range(3):
            state[CS.offset + i] = x_s[i] - a * x_m[i]
        state[CS.engaged] = 1.0
    state[CS.clutched] = 1.0 if clutched else 0.0
    if clutched:
        for i in range(3):
            out_m[i] = 0.0
            out_s[i] = -k * (x_s[i] - state[CS.hold + i]) - b * v_s[i]
        return
    for i in range(3):
        e = x_s[i] - a * x_m[i] - state[CS.offset + i]
        out_s[i] = -k * e - b * (v_s[i] - a * v_m[i])
        out_m[i] = -scale * out_s[i] if params[CP.architecture] == POSITION_POSITION else scale * f_env[i]


@njit(cache=True, nogil=True)
def remote_couple(params, state, peer, now_ns, dt, x, v, buttons, f_env, held, out, spare):
    """This side's coupling force (3,) N into ``out``, with its device's tip x (3,) m, velocity
    v (3,) m/s, buttons and rendered environment force f_env (3,) N, against ``peer`` (PEER, a
    whole copy) at ``now_ns`` (CLOCK_MONOTONIC); ``dt`` s the period; ``held``: the share of its
    last force the device's safety kernel let through; ``spare`` (6,) scratch: the peer's
    velocity as taken (zeros), then the other side's force, unused. Ramps, clutch and the channel's passivity as the module says.
    Returns faults.TELEOP_LINK while the link is quiet or the peer down, | faults.TDPA when the
    channel damper acted."""
    pi, pf = peer.i8, peer.f8
    seen = pi[PS.seq] >= 0
    alive = seen and now_ns - pi[PS.received_ns] <= params[CP.timeout] * 1e9 and (pi[PS.flags] & PEER_DOWN) == 0
    if seen and pi[PS.epoch] != state[CS.epoch]:
        # A new session of the peer counts its energy from zero: so does this side, and the
        # coupling engages again, from zero stretch.
        state[CS.epoch] = pi[PS.epoch]
        state[CS.port : CS.port + N_PORT] = 0.0
        state[CS.w_min] = np.inf
        state[CS.engaged] = 0.0
    step = dt / params[CP.ramp] if params[CP.ramp] > 0.0 else 1.0
    gain = min(state[CS.gain] + step, 1.0) if alive else max(state[CS.gain] - step, 0.0)
    state[CS.gain] = gain
    flags = 0 if alive else faults.TELEOP_LINK
    if not seen:
        for i in range(3):
            out[i] = state[CS.force + i] = 0.0
        return flags
    # The damper acts on this side's own velocity only: the peer's, late by the delay, would
    # push as often as it damps: it is taken as zero.
    px, pe = pf[PS.x : PS.x + 3], pf[PS.f_env : PS.f_env + 3]
    for i in range(3):
        spare[i] = 0.0
    pv, other = spare[:3], spare[3:6]
    scale = 1.0
    if params[CP.role] == MASTER:
        couple(params, state, x, v, buttons, px, pv, pe, out, other)
        if params[CP.force_scale] > 0.0:
            scale = params[CP.position_scale] / params[CP.force_scale]
    else:
        if pi[PS.flags] & PEER_ENGAGED:  # the master's offset is the pair's
            for i in range(3):
                state[CS.offset + i] = pf[PS.offset + i]
            state[CS.engaged] = 1.0
        couple(params, state, px, pv, pi[PS.buttons], x, v, f_env, other, out)
    for i in range(3):
        out[i] *= gain
    alpha = port_passivity(out, x, v, dt, pf[PS.e_in], scale, params[CP.tdpa] != 0.0 and gain > 0.0, held,
                           params[CP.max_damping] * gain, state[CS.port : CS.port + N_PORT])  # fmt: skip
    state[CS.alpha], state[CS.e_peer] = alpha, pf[PS.e_in]
    state[CS.w_min] = min(state[CS.w_min], pf[PS.e_in] - state[CS.port + PT.e_out])
    for i in range(3):
        state[CS.force + i] = out[i]
    return flags | (faults.TDPA if alpha > 0.0 else 0)
