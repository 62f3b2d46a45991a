"""Time-domain passivity observer and controller (Hannaford & Ryu 2002).

The observer integrates the energy the virtual environment has absorbed from the operator,
E(n) = E(n-1) - T F(n) . v(n), with F the force on the tip and v its velocity. A sampled wall
that is too stiff for the loop rate gives back more than it took: E < 0. The controller then adds
just enough damping, alpha = -E / (T |v|^2) (bounded by the device's damping limit), to dissipate
the excess in that tick, which keeps E >= 0 when the bound allows.
"""

from __future__ import annotations

from numba import njit

# state
PS_ENERGY = 0  # J
N_PASSIVITY_STATE = 1


@njit(cache=True, nogil=True)
def passivity_control(force, vel, dt, max_damping, state):
    """Observe this tick's energy and, if the environment has become active, add damping to
    ``force`` (3,) N in place. vel (3,) m/s, dt s. Returns the damping added (N s/m)."""
    e = state[PS_ENERGY] - dt * (force[0] * vel[0] + force[1] * vel[1] + force[2] * vel[2])
    v2 = vel[0] * vel[0] + vel[1] * vel[1] + vel[2] * vel[2]
    alpha = 0.0
    if e < 0.0 and v2 > 0.0:
        alpha = min(-e / (dt * v2), max_damping)
        for i in range(3):
            force[i] -= alpha * vel[i]
        e += dt * alpha * v2
    state[PS_ENERGY] = e
    return alpha
