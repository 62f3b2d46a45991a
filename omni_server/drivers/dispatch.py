"""The drivers' kernels behind one door: the loop calls ``driver_read`` and ``driver_write`` with a
``DriverIO`` and they pick the driver's kernels by its kind. This if-chain is the only place
that lists every driver's kernels; a new driver adds one branch to each function (see
docs/new-driver.md)."""

from __future__ import annotations

from numba import njit

from .base import KIND_OPENHAPTICS, KIND_REPLAY, KIND_SIM, READ_ERROR
from .openhaptics_kernels import openhaptics_read, openhaptics_write
from .replay import replay_read, replay_write
from .sim import sim_read, sim_write


@njit(cache=True, nogil=True, inline="always")
def driver_read(io, tick, q, pose):
    """Read tick ``tick`` into ``q`` (3,) rad and, where the driver measures them, ``pose`` (7,)
    (gimbal angles rad, stylus quaternion). Returns (status, buttons, flags the driver adds)."""
    if io.kind == KIND_SIM:
        return sim_read(io.state, io.params, io.table, tick, q, pose)
    if io.kind == KIND_OPENHAPTICS:
        return openhaptics_read(io.state, io.params, io.table, tick, q, pose)
    if io.kind == KIND_REPLAY:
        return replay_read(io.state, io.params, io.table, tick, q, pose)
    return READ_ERROR, 0, 0


@njit(cache=True, nogil=True, inline="always")
def driver_write(io, tau, dt):
    """Send the joint torques ``tau`` (3,) N m, to be held for ``dt`` s."""
    if io.kind == KIND_SIM:
        sim_write(io.state, io.params, io.table, tau, dt)
    elif io.kind == KIND_OPENHAPTICS:
        openhaptics_write(io.state, io.params, io.table, tau, dt)
    elif io.kind == KIND_REPLAY:
        replay_write(io.state, io.params, io.table, tau, dt)
