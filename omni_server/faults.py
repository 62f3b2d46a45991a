"""Fault and safety flags: one bit each, shared by the rendering kernels and the servo loop.

A tick's ``flags`` word says why its force is what it is. Any bit in ``ZEROING`` forced the force
to zero in that tick.
"""

NONE = 0
#: The rendered force, tip position or velocity was NaN or Inf.
NONFINITE = 1 << 0
#: The tip moved faster than the software velocity limit.
VELOCITY_LIMIT = 1 << 1
#: Recordings of earlier versions only: a free proxy reached the edge of the scene thread's cover.
#: The loop now renders on every object past it (ALL_OBJECTS).
GEOMETRY_EXHAUSTED = 1 << 2
#: Recordings of earlier versions only: the scene thread did not refresh in time. The loop no
#: longer waits on it; a re-simulation of such a recording still zeroes these ticks.
GEOMETRY_STALE = 1 << 3
#: The driver reported an error, or returned non-finite joint angles.
DRIVER_ERROR = 1 << 4
#: Too many consecutive ticks overran their deadline.
OVERRUN = 1 << 5
#: The edge thread (publishing, recording) stopped draining the ring.
EDGE_DEAD = 1 << 6
#: Shutdown was requested: the force ramps out, then the loop stops.
SHUTDOWN = 1 << 7
#: The force was clamped to the device's limit (informational, does not zero the force).
CLAMPED = 1 << 8
#: The force is ramping in after start or after a fault (informational).
RAMPING = 1 << 9
#: The passivity controller added damping this tick (informational).
PASSIVITY = 1 << 10
#: The stylus is in contact with a surface (informational).
CONTACT = 1 << 11
#: The device's own tip position disagreed with the forward kinematics of its joint angles by
#: more than ``driver.openhaptics.position_tolerance`` (informational: tau = J^T F depends on the angles only).
MODEL_MISMATCH = 1 << 12
#: The loop rendered on every object of the scene: the scene thread's cover did not hold the
#: proxy's reach this tick (the thread was late, or the hand outran it). Informational: the
#: force is the same as on the near objects.
ALL_OBJECTS = 1 << 13

#: Another device of this one's fault group (``devices.<name>.group``) had a fault that zeroed
#: its force last tick: a teleoperation pair stops together.
GROUP = 1 << 14
#: Remote teleoperation: no sample from the peer for ``teleop.timeout_ms``, or the peer says its
#: device is down; the coupling ramps out (informational: the scene's own force goes on).
TELEOP_LINK = 1 << 15
#: Remote teleoperation: the channel's passivity controller damped the coupling this tick, so this
#: side gave out no more energy than the peer put in (informational).
TDPA = 1 << 16

ZEROING = NONFINITE | VELOCITY_LIMIT | GEOMETRY_EXHAUSTED | GEOMETRY_STALE | DRIVER_ERROR | OVERRUN | EDGE_DEAD | GROUP
#: What a device's fault passes on to the others of its group: its own faults, not theirs.
GROUP_SPREAD = ZEROING & ~GROUP

#: bit -> lower-case name, from the single-bit constants above.
NAMES = {v: k.lower() for k, v in dict(globals()).items() if k.isupper() and isinstance(v, int) and v and not v & (v - 1)}


def describe(flags: int) -> list[str]:
    """The names of the bits set in ``flags``."""
    return [name for bit, name in NAMES.items() if flags & bit]
