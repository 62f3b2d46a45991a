"""Time-domain passivity observer and controller (Hannaford & Ryu 2002).

The observer integrates the energy the virtual environment has absorbed from the operator. The
device holds each tick's force for the whole period, so over the period that ends now that energy
is exactly -F_applied . (x(n) - x(n-1)): E(n) = E(n-1) - F(n-1) . dx, with F the force sent to the
tip. A sampled wall too stiff for the loop rate gives back more than it took: E < 0. The
controller then adds damping, alpha = -E / (T |v|^2) (bounded by the device's damping limit), to
dissipate the excess over the next period; the observer sees what it really dissipated.
"""

from __future__ import annotations

from numba import njit

# state
PS_ENERGY = 0  # J
PS_X = 1  # (3,) tip position at the last tick (m)
PS_FORCE = 4  # (3,) force sent at the last tick (N)
PS_PRIMED = 7  # 1 once PS_X holds a position
N_PASSIVITY_STATE = 8


@njit(cache=True, nogil=True)
def passivity_control(force, x, vel, dt, max_damping, state):
    """Observe the energy of the period that just ended and, if the environment has become active,
    add damping to ``force`` (3,) N in place. x (3,) m, vel (3,) m/s, dt s. Returns the damping
    added (N s/m). Call ``passivity_applied`` with the force finally sent."""
    e = state[PS_ENERGY]
    if state[PS_PRIMED] != 0.0:
        for i in range(3):
            e -= state[PS_FORCE + i] * (x[i] - state[PS_X + i])
    state[PS_ENERGY] = e
    for i in range(3):
        state[PS_X + i] = x[i]
    state[PS_PRIMED] = 1.0
    v2 = vel[0] * vel[0] + vel[1] * vel[1] + vel[2] * vel[2]
    alpha = 0.0
    if e < 0.0 and v2 > 0.0:
        alpha = min(-e / (dt * v2), max_damping)
        for i in range(3):
            force[i] -= alpha * vel[i]
    return alpha


@njit(cache=True, nogil=True)
def passivity_applied(applied, state):
    """Remember the force actually sent this tick (after the safety kernel), for the observer."""
    for i in range(3):
        state[PS_FORCE + i] = applied[i]
