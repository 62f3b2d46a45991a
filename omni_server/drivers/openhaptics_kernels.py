"""The OpenHaptics driver's numba kernels: what the servo tick reads from and writes to the
HD frame the scheduler callback fetched (``drivers/openhaptics.py``).

Angles: HD_CURRENT_JOINT_ANGLES are the paper's theta1..theta3 as they are, in rad: turret left
+ (theta1), thigh up + (theta2), shin up + (theta3, measured from the base like the paper's, not
from the thigh; the ROS drivers' URDF elbow is theta3 - theta2). The paper's frame is the
device's (x right, y up, z toward the user), in m where HD uses mm. Torques go out as
HD_CURRENT_JOINT_TORQUE in mN m.
"""

from __future__ import annotations

import math

from numba import njit

from .. import faults
from .. import kinematics as kin
from ..words import Layout, f8
from .base import READ_ERROR, READ_OK

#: State words, filled by the callback from the HD frame (and the torque it sends back).
STATE = Layout("HDState",
               f8("q", "rad, HD_CURRENT_JOINT_ANGLES", 3),
               f8("gimbal", "rad, HD_CURRENT_GIMBAL_ANGLES", 3),
               f8("position", "mm, HD_CURRENT_POSITION", 3),
               f8("transform", "column-major, HD_CURRENT_TRANSFORM", 16),
               f8("buttons", "HD_CURRENT_BUTTONS"),
               f8("error", "HD error code of this frame's reads (0: none)"),
               f8("tau", "mN m, HD_CURRENT_JOINT_TORQUE to send", 3),
               f8("first_error", "the first HD error of the run, latched for the shell"),
               f8("first_error_tick", "the tick of first_error"),
               f8("internal_error", "first_error's internal code"),
               f8("pending_error", "an error seen after the frame closed: it fails the next tick"),
               f8("frames", "frames served so far: the tick of the next one"),
               f8("done", "1 once the device's loop is done: its frames stop"),
               f8("spread", "1: its last tick had a fault that zeroes its group's force"))  # fmt: skip
S = STATE.at
N_STATE = STATE.size

PARAMS = Layout("HDParams",
                f8("tolerance", "m, see driver.openhaptics.position_tolerance"),
                f8("arm", "kinematics.Arm.params", kin.N_PARAMS))  # fmt: skip
P = PARAMS.at
N_PARAMS = PARAMS.size


@njit(cache=True, nogil=True)
def _quaternion(m, out, at):
    """The rotation of a column-major 4x4 as a unit quaternion (w, x, y, z) into out[at:at+4]."""
    r00, r10, r20 = m[0], m[1], m[2]
    r01, r11, r21 = m[4], m[5], m[6]
    r02, r12, r22 = m[8], m[9], m[10]
    trace = r00 + r11 + r22
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    out[at], out[at + 1], out[at + 2], out[at + 3] = w / n, x / n, y / n, z / n


@njit(cache=True, nogil=True)
def openhaptics_read(state, params, table, tick, q_out, pose_out):
    """The frame's joint angles into q_out (3,) rad, the gimbal angles and stylus quaternion into
    pose_out (7,). Returns (status, buttons, flags): an HD error fails the read; the device's own
    position beyond the tolerance from eq. 2 of these angles raises MODEL_MISMATCH."""
    for i in range(3):
        q_out[i] = state[S.q + i]
        pose_out[i] = state[S.gimbal + i]
    _quaternion(state[S.transform : S.transform + 16], pose_out, 3)
    x = kin.fk_tuple(q_out, params[P.arm:])
    off = 0.0
    for i in range(3):
        off += (x[i] - 1e-3 * state[S.position + i]) ** 2
    flags = faults.MODEL_MISMATCH if math.sqrt(off) > params[P.tolerance] else 0
    status = READ_ERROR if state[S.error] != 0.0 else READ_OK
    return status, int(state[S.buttons]), flags


@njit(cache=True, nogil=True)
def openhaptics_write(state, params, table, tau, dt):
    """tau (3,) N m -> the frame's HD_CURRENT_JOINT_TORQUE, mN m."""
    for i in range(3):
        state[S.tau + i] = 1e3 * tau[i]
