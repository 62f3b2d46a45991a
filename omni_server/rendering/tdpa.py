"""Time-domain passivity of a delayed teleoperation channel: one port's observer and controller.

The channel between a master and a slave in two servers is a two-port network with a delay in
it (Artigas, Ryu, Preusche and Hirzinger, IROS 2011). At each port the power the coupling gives
the device, P = F . v, is split by sign: what the device puts into the channel (P < 0) adds to
its port's E_in, what the channel gives it (P > 0) to E_out. Each side sends its E_in with every
sample. The channel stays passive if no port gives out more than the other has put in:

    W(k) = E_in,peer(k - delay) - E_out(k) >= 0      (the passivity observer, Ryu and Hannaford)

The ledger counts each tick's work as the force the device was really sent over it (its safety
kernel may ramp, clamp or zero the coupling's) times the tip's displacement, F(k-1) . (x(k) -
x(k-1)): the energy a zero-order hold passes. (Counting F . v instead, with a filtered velocity
that lags, credited a port with energy a bouncing arm never put in, and the channel spent it.)

When this tick's force would give more than the budget W holds, or W is already in debt, the
controller, a variable damper in series with the port, takes the difference out, as Ryu and
Hannaford's controller does on a one-port:

    F <- F - alpha v,    alpha = (F . v dt - W) / (|v|^2 dt),    0 <= alpha <= max_damping

bounded by the device's damping limit. Within that bound a debt is paid back in the next tick;
at it, over several: W dips below zero by what one tick's motion differs from the velocity the
damper was sized on, and by what the bound leaves unpaid (the bench reports the lowest W).
Energies are cumulative sums, so a lost or late sample only leaves an older, smaller
E_in,peer in use: the budget errs low, never high. The device's own passivity controller
(rendering/passivity.py) keeps its scene passive; this one, the channel.

Energies are in the slave's units: the master's port power is scaled by a / b (position and force
scales), which is 1 when both are.
"""

from __future__ import annotations

from numba import njit

from ..words import Layout, f8

PORT = Layout("Port",
              f8("e_in", "energy the device put into the channel (J, the channel's units)"),
              f8("e_out", "energy the channel gave the device (J)"),
              f8("x", "the tip at the last tick (m)", 3),
              f8("force", "the force held since the last tick (N)", 3),
              f8("primed", "1 once a tick has been seen"))  # fmt: skip
PT = PORT.at
N_PORT = PORT.size


@njit(cache=True, nogil=True)
def port_passivity(force, x, v, dt, available, scale, control, held, max_damping, port):
    """One tick at one port: ``force`` (3,) N, the coupling force on the device, corrected in
    place; ``x`` (3,) m and ``v`` (3,) m/s the device's tip and velocity; ``dt`` s;
    ``available`` J the peer's E_in as last received; ``scale`` the port's power scale to the
    channel's units; ``control`` False only observes; ``held`` the share (0 to 1) of the last
    tick's force the device was sent (its safety kernel may have ramped, clamped or zeroed it).
    ``port`` (PORT) is updated: the work the force sent did over the last tick joins the ledger,
    then this tick's force is kept for the next. Returns the damper's alpha (N s/m; 0 when it did
    nothing)."""
    if port[PT.primed] != 0.0:
        work = 0.0
        for i in range(3):
            work += held * port[PT.force + i] * (x[i] - port[PT.x + i])
        if work > 0.0:
            port[PT.e_out] += work * scale
        else:
            port[PT.e_in] -= work * scale
    power = (force[0] * v[0] + force[1] * v[1] + force[2] * v[2]) * scale
    # The product, not |v|^2, above zero: a tip at rest squares to a denormal (rendering/passivity.py).
    period_v2 = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) * dt * scale
    budget = available - port[PT.e_out]  # J; below zero: a debt, paid back now
    alpha = 0.0
    if control and power * dt > budget and period_v2 > 0.0:
        alpha = min((power * dt - budget) / period_v2, max_damping)
        for i in range(3):
            force[i] -= alpha * v[i]
    for i in range(3):
        port[PT.x + i], port[PT.force + i] = x[i], force[i]
    port[PT.primed] = 1.0
    return alpha
