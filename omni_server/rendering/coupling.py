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
"""

from __future__ import annotations

from numba import njit

from ..words import Layout, f8

POSITION_POSITION, POSITION_FORCE = 0, 1
ARCHITECTURES = {"position-position": POSITION_POSITION, "position-force": POSITION_FORCE}

PARAMS = Layout("CouplingParams",
                f8("master", "the master's index among the devices (-1: no coupling)"),
                f8("slave", "the slave's index"),
                f8("architecture", "POSITION_POSITION or POSITION_FORCE"),
                f8("stiffness", "K (N/m)"),
                f8("damping", "B (N s/m)"),
                f8("position_scale", "a: slave motion per master motion"),
                f8("force_scale", "b: master force per slave force"),
                f8("clutch", "the master's buttons that decouple (bit mask; 0: none)"))  # fmt: skip
CP = PARAMS.at
N_COUPLING_PARAMS = PARAMS.size

STATE = Layout("CouplingState",
               f8("offset", "o (m)", 3),
               f8("engaged", "1 once the offset is set"),
               f8("clutched", "1 while the clutch is held"),
               f8("hold", "where the slave holds while clutched (m)", 3))  # fmt: skip
CS = STATE.at
N_COUPLING_STATE = STATE.size


def coupling_params(master: int = -1, slave: int = -1, architecture: int = POSITION_POSITION, stiffness: float = 0.0,
                    damping: float = 0.0, position_scale: float = 1.0, force_scale: float = 1.0, clutch: int = 0):  # fmt: skip
    """(N_COUPLING_PARAMS,) the coupling's parameters; by default none."""
    p = PARAMS.new()
    p[CP.master], p[CP.slave], p[CP.architecture] = master, slave, architecture
    p[CP.stiffness], p[CP.damping], p[CP.position_scale], p[CP.force_scale], p[CP.clutch] = (stiffness, damping, position_scale,
                                                                                           force_scale, clutch)  # fmt: skip
    return p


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
