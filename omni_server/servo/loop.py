"""The servo loop: one nopython, nogil numba call that owns the timing and never needs the GIL.

Each tick, at an absolute deadline (busy-wait, or sleep then spin):
  1. driver read          (q, buttons, status)
  2. kinematics           x = f(q) (eq. 2), J (eq. 15), xdot = J qdot (eq. 14), |det J| (eq. 20)
  3. rendering            proxy and penalty force on the current local geometry
  4. safety               remote force, passivity, faults -> zero, ramps, clamp to the limit
  5. tau = J^T F          (eq. 19)
  6. driver write
  7. a tick record into the ring

The shell talks to the loop through arrays only: ``control`` (below), the geometry exchange,
the safety parameters and ``feedback`` (tip and proxy, for the scene thread).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .. import faults
from .. import kinematics as kin
from ..drivers.base import KIND_REPLAY, KIND_SIM, READ_OK
from ..drivers.replay import replay_read, replay_write
from ..drivers.sim import sim_read, sim_write
from ..rendering import force as rf
from ..rendering.passivity import N_PASSIVITY_STATE, passivity_applied, passivity_control
from ..rendering.safety import N_SAFETY_STATE, SS_GAIN, apply_safety
from . import record as R
from .clock import monotonic_ns, next_deadline, wait_until
from ..rendering.layout import N_COVER
from .shared import GM_COUNT, GM_COVER, GM_N_EFFECTS, GM_STAMP_NS, GM_VERSION, ring_publish, take_geometry

# control: written by the shell (commands) ...
CT_STOP = 0  # 1: ramp the force out, then stop
CT_MAX_TICKS = 1  # stop after this many ticks (-1: run until told)
CT_PERIOD_NS = 2
CT_SPIN_NS = 3  # sleep mode: busy-wait this long before each deadline; >= period: pure busy-wait
CT_EDGE_HEARTBEAT_NS = 4  # the edge thread's last sign of life
CT_EDGE_TIMEOUT_NS = 5  # 0: not watched
CT_STALE_NS = 6  # local geometry older than this is stale
CT_OVERRUN_STREAK = 7  # this many late ticks in a row is a fault
CT_PASSIVITY = 8  # 1: passivity controller on
CT_MAX_DAMPING = 9  # N s/m, bound of the passivity controller
CT_EXT_FORCE = 10  # (3,) N, a remote client's force ...
CT_EXT_EXPIRY_NS = 13  # ... valid until this time
CT_VEL_ALPHA = 14  # velocity filter coefficient in (0, 1]
# ... and by the loop (status).
CT_RUNNING = 16  # 1 while the loop runs
CT_TICKS = 17  # ticks run so far
CT_MISSED = 18  # deadlines missed (see clock.missed_deadlines)
CT_LAST_FLAGS = 19
CT_EXIT = 20  # why the loop stopped: 1 max ticks, 2 stop request
CT_START_NS = 21
N_CONTROL = 22

EXIT_MAX_TICKS = 1
EXIT_STOP = 2

# feedback: the loop's latest tip and proxy (m), for the scene thread's queries.
FB_TIP, FB_PROXY, FB_T_NS = 0, 3, 6
N_FEEDBACK = 7


@njit(cache=True, nogil=True)
def _driver_read(kind, dstate, dparams, dtable, tick, q):
    if kind == KIND_SIM:
        return sim_read(dstate, dparams, dtable, tick, q)
    if kind == KIND_REPLAY:
        return replay_read(dstate, dparams, dtable, tick, q)
    return -1, 0


@njit(cache=True, nogil=True)
def _driver_write(kind, dstate, dparams, dtable, tau, dt):
    if kind == KIND_SIM:
        sim_write(dstate, dparams, dtable, tau, dt)
    elif kind == KIND_REPLAY:
        replay_write(dstate, dparams, dtable, tau, dt)


@njit(cache=True, nogil=True)
def run_loop(kind, dstate, dparams, dtable, arm, control, safety, feedback,
             g_meta, g_tris, g_normals, g_obj, g_two, g_mat, g_eff,
             p_meta, p_tris, p_normals, p_obj, p_two, p_mat, p_eff,
             ring_f8, ring_i8, head):  # fmt: skip
    """Run ticks until ``control[CT_STOP]`` has ramped the force out or CT_MAX_TICKS is reached.

    Returns the number of ticks run. Never raises: every failure becomes a flag in the record.
    """
    ts = np.zeros(2, dtype=np.int64)
    period = int(control[CT_PERIOD_NS])
    dt = period * 1e-9
    capacity = ring_f8.shape[0]
    q, q_last, qdot = np.zeros(3), np.zeros(3), np.zeros(3)
    x, xdot, J, tau, force, safe_force = np.zeros(3), np.zeros(3), np.zeros((3, 3)), np.zeros(3), np.zeros(3), np.zeros(3)
    rstate, rout = np.zeros(rf.N_STATE), np.zeros(rf.N_OUT)
    sstate, pstate = np.zeros(N_SAFETY_STATE), np.zeros(N_PASSIVITY_STATE)
    active, version = 0, -1.0
    streak, missed, tick = 0, 0, 0
    good_q = False
    control[CT_RUNNING] = 1.0
    start = monotonic_ns(ts)
    control[CT_START_NS] = start
    deadline = start
    while True:
        now = wait_until(deadline, int(control[CT_SPIN_NS]), ts)
        t_start = now
        late_by = t_start - deadline
        if late_by > period:
            missed += late_by // period
            streak += 1
        else:
            streak = 0
        flags = 0

        # 1. driver read
        status, buttons = _driver_read(kind, dstate, dparams, dtable, tick, q)
        finite = math.isfinite(q[0]) and math.isfinite(q[1]) and math.isfinite(q[2])
        if status != READ_OK or not finite:
            flags |= faults.DRIVER_ERROR
            q[:] = q_last  # keep rendering from the last good reading; the force is zero anyway
        elif good_q:
            for i in range(3):
                qdot[i] += control[CT_VEL_ALPHA] * ((q[i] - q_last[i]) / dt - qdot[i])
        if status == READ_OK and finite:
            q_last[:] = q
            good_q = True

        # 2. kinematics
        kin.fk_into(q, arm, x)
        kin.jacobian_into(q, arm, J)
        for i in range(3):
            xdot[i] = J[i, 0] * qdot[0] + J[i, 1] * qdot[1] + J[i, 2] * qdot[2]
        manip = abs(J[0, 0] * (J[1, 1] * J[2, 2] - J[1, 2] * J[2, 1]) - J[0, 1] * (J[1, 0] * J[2, 2] - J[1, 2] * J[2, 0])
                    + J[0, 2] * (J[1, 0] * J[2, 1] - J[1, 1] * J[2, 0]))  # fmt: skip
        if tick == 0:
            rstate[rf.ST_PROXY : rf.ST_PROXY + 3] = x

        # 3. rendering on the freshest untorn local geometry
        active = take_geometry(g_meta, g_tris, g_normals, g_obj, g_two, g_mat, g_eff,
                               p_meta, p_tris, p_normals, p_obj, p_two, p_mat, p_eff, active)  # fmt: skip
        meta = p_meta[active]
        if meta[GM_VERSION] != version:
            # A new scene: restart the proxy at the tip and ramp the force in, never a kick.
            version = meta[GM_VERSION]
            rstate[:] = 0.0
            rstate[rf.ST_PROXY : rf.ST_PROXY + 3] = x
            sstate[SS_GAIN] = 0.0
        stamp = meta[GM_STAMP_NS]
        if stamp == 0.0 or t_start - stamp > control[CT_STALE_NS]:
            flags |= faults.GEOMETRY_STALE
            rout[:] = 0.0
            rout[rf.OUT_OBJECT] = -1.0
            rout[rf.OUT_PROXY : rf.OUT_PROXY + 3] = rstate[rf.ST_PROXY : rf.ST_PROXY + 3]
        else:
            rf.render(x, xdot, p_tris[active], p_normals[active], p_obj[active], p_two[active], int(meta[GM_COUNT]),
                      meta[GM_COVER : GM_COVER + N_COVER], p_mat[active], p_eff[active], int(meta[GM_N_EFFECTS]),
                      rstate, rout)  # fmt: skip
            flags |= int(rout[rf.OUT_FLAGS])
        for i in range(3):
            force[i] = rout[rf.OUT_FORCE + i]

        # 4. safety: remote force, passivity, watchdogs, then the safety kernel
        if t_start < control[CT_EXT_EXPIRY_NS]:
            for i in range(3):
                force[i] += control[CT_EXT_FORCE + i]
        if control[CT_PASSIVITY] != 0.0 and passivity_control(force, x, xdot, dt, control[CT_MAX_DAMPING], pstate) > 0.0:
            flags |= faults.PASSIVITY
        if control[CT_EDGE_TIMEOUT_NS] > 0.0 and t_start - control[CT_EDGE_HEARTBEAT_NS] > control[CT_EDGE_TIMEOUT_NS]:
            flags |= faults.EDGE_DEAD
        if streak >= control[CT_OVERRUN_STREAK]:
            flags |= faults.OVERRUN
        if control[CT_STOP] != 0.0 or (control[CT_MAX_TICKS] >= 0 and tick >= control[CT_MAX_TICKS]):
            flags |= faults.SHUTDOWN
        flags = apply_safety(force, x, xdot, flags, safety, sstate, safe_force)
        passivity_applied(safe_force, pstate)

        # 5-6. torques to the driver
        kin.torques_into(J, safe_force, tau)
        _driver_write(kind, dstate, dparams, dtable, tau, dt)
        compute = monotonic_ns(ts) - t_start

        # 7. the record
        row = head[0] % capacity
        ring_i8[row, R.C_TICK], ring_i8[row, R.C_T] = tick, t_start
        for i in range(3):
            ring_f8[row, R.C_Q + i], ring_f8[row, R.C_QDOT + i] = q[i], qdot[i]
            ring_f8[row, R.C_X + i], ring_f8[row, R.C_XDOT + i] = x[i], xdot[i]
            ring_f8[row, R.C_PROXY + i] = rout[rf.OUT_PROXY + i]
            ring_f8[row, R.C_FORCE + i], ring_f8[row, R.C_TAU + i] = safe_force[i], tau[i]
            ring_f8[row, R.C_NORMAL + i] = rout[rf.OUT_NORMAL + i]
        ring_f8[row, R.C_DEPTH] = rout[rf.OUT_DEPTH]
        ring_i8[row, R.C_OBJECT] = int(rout[rf.OUT_OBJECT])
        ring_i8[row, R.C_BUTTONS] = buttons
        ring_f8[row, R.C_MANIP] = manip
        ring_i8[row, R.C_FLAGS] = flags
        ring_i8[row, R.C_PERIOD_ERR], ring_i8[row, R.C_COMPUTE] = late_by, compute
        ring_publish(head)
        feedback[FB_TIP : FB_TIP + 3] = x
        feedback[FB_PROXY : FB_PROXY + 3] = rout[rf.OUT_PROXY : rf.OUT_PROXY + 3]
        feedback[FB_T_NS] = t_start

        tick += 1
        control[CT_TICKS], control[CT_MISSED], control[CT_LAST_FLAGS] = tick, missed, flags
        if flags & faults.SHUTDOWN and sstate[SS_GAIN] == 0.0:
            control[CT_EXIT] = EXIT_STOP if control[CT_STOP] != 0.0 else EXIT_MAX_TICKS
            break
        # One preemption is one late tick; a streak means the loop itself cannot keep up.
        deadline = next_deadline(deadline, now, period)
    control[CT_RUNNING] = 0.0
    return tick
