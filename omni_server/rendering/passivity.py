"""Time-domain passivity observer and controller (Hannaford & Ryu 2002).

The observer integrates the energy the virtual environment has absorbed from the operator. The
device holds each tick's force for the whole period, so over the period that ends now that energy
is exactly -F_applied . (x(n) - x(n-1)): E(n) = E(n-1) - F(n-1) . dx, with F the force sent to the
tip. A sampled wall too stiff for the loop rate gives back more than it took: E < 0. The
controller then adds damping, alpha = -E / (T |v|^2) (bounded by the device's damping limit), to
dissipate the excess over the next period; the observer sees what it really dissipated.

It watches the scene's force alone: a remote client's force and a teleoperation coupling
(``ext``) are not the scene's, and the coupling's channel has its own controller
(rendering/tdpa.py). The safety kernel scales the whole force it is given, so the scene's share
of what was sent is its own force times that scale.
"""

from __future__ import annotations

import math

from numba import njit

from ..words import Layout, f8

STATE = Layout("PassivityState",
               f8("energy", "J"),
               f8("x", "tip position at the last tick (m)", 3),
               f8("force", "force sent at the last tick (N)", 3),
               f8("primed", "1 once x holds a position"))  # fmt: skip
PS = STATE.at
N_PASSIVITY_STATE = STATE.size


@njit(cache=True, nogil=True)
def passivity_control(force, x, vel, dt, max_damping, state):
    """Observe the energy of the period that just ended and, if the environment has become active,
    add damping to ``force`` (3,) N in place. x (3,) m, vel (3,) m/s, dt s. Returns the damping
    added (N s/m). Call ``passivity_applied`` with the force finally sent."""
    e = state[PS.energy]
    if state[PS.primed] != 0.0:
        for i in range(3):
            e -= state[PS.force + i] * (x[i] - state[PS.x + i])
    state[PS.energy] = e
    for i in range(3):
        state[PS.x + i] = x[i]
    state[PS.primed] = 1.0
    # dt |v|^2 itself, not |v|^2, must be above zero: a tip coming to rest has a velocity whose
    # square is a denormal, and times dt that is 0 (a ZeroDivisionError stopped the loop).
    period_v2 = dt * (vel[0] * vel[0] + vel[1] * vel[1] + vel[2] * vel[2])
    alpha = 0.0
    if e < 0.0 and period_v2 > 0.0:
        alpha = min(-e / period_v2, max_damping)
        for i in range(3):
            force[i] -= alpha * vel[i]
    return alpha


@njit(cache=True, nogil=True)
def passivity_scene(scene, state):
    """Remember the scene's force this tick (after the controller), before anything joins it."""
    for i in range(3):
        state[PS.force + i] = scene[i]


@njit(cache=True, nogil=True)
def passivity_applied(asked, sent, state):
    """Turn the remembered scene force into its share of ``sent`` (3,) N, what the safety kernel
    made of ``asked`` (3,) N, the scene's force and whatever joined it: for the observer."""
    alone = state[PS.force] == asked[0] and state[PS.force + 1] == asked[1] and state[PS.force + 2] == asked[2]
    if alone:  # nothing joined it: the force sent is the scene's
        for i in range(3):
            state[PS.force + i] = sent[i]
        return
    a = math.sqrt(asked[0] ** 2 + asked[1] ** 2 + asked[2] ** 2)
    share = math.sqrt(sent[0] ** 2 + sent[1] ** 2 + sent[2] ** 2) / a if a > 0.0 else 0.0
    for i in range(3):
        state[PS.force + i] *= share
