"""The last word on the force sent to the device: it never exceeds the limit, and faults zero it.

Order each tick: a non-finite input or a fault from upstream zeroes the force and resets the
ramp; a tip faster than the velocity limit does too (OpenHaptics' software velocity limit);
otherwise the force ramps in (CHAI3D's force rise, OpenHaptics' HD_FORCE_RAMPING) and is clamped
to ``max_force`` keeping its direction. During shutdown the ramp runs backward to zero.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .. import faults

# params
SP_MAX_FORCE = 0  # N
SP_MAX_VELOCITY = 1  # m/s
SP_RAMP_IN = 2  # s from zero to full force after start or a fault (0: none)
SP_RAMP_OUT = 3  # s from full force to zero on shutdown (0: at once)
SP_DT = 4  # s, the servo period
N_SAFETY_PARAMS = 5

# state
SS_GAIN = 0  # ramp gain in [0, 1]
N_SAFETY_STATE = 1


def safety_params(max_force: float, max_velocity: float, ramp_in: float, ramp_out: float, dt: float) -> np.ndarray:
    p = np.empty(N_SAFETY_PARAMS)
    p[SP_MAX_FORCE], p[SP_MAX_VELOCITY], p[SP_RAMP_IN], p[SP_RAMP_OUT], p[SP_DT] = max_force, max_velocity, ramp_in, ramp_out, dt
    return p


@njit(cache=True, nogil=True)
def _finite3(a):
    return math.isfinite(a[0]) and math.isfinite(a[1]) and math.isfinite(a[2])


@njit(cache=True, nogil=True)
def _step(gain, seconds, dt, direction):
    if seconds <= 0.0:
        return 1.0 if direction > 0 else 0.0
    return min(1.0, max(0.0, gain + direction * dt / seconds))


@njit(cache=True, nogil=True)
def apply_safety(force, tip, vel, upstream_flags, params, state, out):
    """force, tip, vel: (3,) N, m, m/s. Writes the safe force (3,) N to ``out``; returns the flags."""
    flags = upstream_flags
    if not (_finite3(force) and _finite3(tip) and _finite3(vel)):
        flags |= faults.NONFINITE
    elif math.sqrt(vel[0] ** 2 + vel[1] ** 2 + vel[2] ** 2) > params[SP_MAX_VELOCITY]:
        flags |= faults.VELOCITY_LIMIT
    if flags & faults.ZEROING:
        state[SS_GAIN] = 0.0
        out[0] = out[1] = out[2] = 0.0
        return flags
    if flags & faults.SHUTDOWN:
        gain = _step(state[SS_GAIN], params[SP_RAMP_OUT], params[SP_DT], -1.0)
    else:
        gain = _step(state[SS_GAIN], params[SP_RAMP_IN], params[SP_DT], 1.0)
        if gain < 1.0:
            flags |= faults.RAMPING
    state[SS_GAIN] = gain
    limit = params[SP_MAX_FORCE]
    # Scale by the largest component first so that huge finite forces cannot overflow the norm.
    big = max(abs(force[0]), abs(force[1]), abs(force[2]))
    magnitude = 0.0 if big == 0.0 else big * math.sqrt((force[0] / big) ** 2 + (force[1] / big) ** 2 + (force[2] / big) ** 2)
    s = gain
    if magnitude * gain > limit:
        s = limit / magnitude * (1.0 - 1e-15)  # just inside the limit despite rounding
        flags |= faults.CLAMPED
    for i in range(3):
        out[i] = force[i] * s
    return flags
