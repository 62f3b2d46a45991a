"""The driver interface.

A driver owns three float64 arrays that the nogil servo loop reads and writes through the
driver's numba kernels: ``state`` (changes every tick), ``params`` (set at open) and ``table``
(2-D, e.g. a scripted motion or a recording); the loop gets them as a ``DriverIO`` bundle. The
loop dispatches on ``kind``, a small integer (``dispatch.py``, the one place that knows every
driver's kernels), so every driver is compiled into the one loop and the loop stays cacheable.

Drivers in the table (``drivers.DRIVERS``) also provide ``from_config(config, scene)``.

A read returns a status: 0 for good data, otherwise a driver error code (the loop zeroes the
force in that tick and flags ``faults.DRIVER_ERROR``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from ..device import DeviceInfo

KIND_SIM = 1
KIND_REPLAY = 2
KIND_OPENHAPTICS = 3

READ_OK = 0
READ_ERROR = 1  # the device reported an error
READ_STALE = 2  # the device's frame counter stopped: a stuck encoder or a dead link


class DriverIO(NamedTuple):
    """A driver's arrays as the loop takes them; ``kind`` picks its kernels (``dispatch.py``)."""

    kind: int
    state: np.ndarray
    params: np.ndarray
    table: np.ndarray


class Driver:
    """Base class: subclasses fill the arrays and may override ``open``/``close``."""

    kind: int = 0
    name: str = ""
    #: True when the device's own scheduler runs the ticks (``run_scheduled(loop)``, with a
    #: servo/scheduled.py ScheduledLoop) instead of the server's loop thread.
    owns_clock: bool = False

    def __init__(self):
        self.state = np.zeros(1)
        self.params = np.zeros(1)
        self.table = np.zeros((1, 1))

    @property
    def io(self) -> DriverIO:
        return DriverIO(self.kind, self.state, self.params, self.table)

    def device_info(self) -> DeviceInfo:
        """What the device is and can do: its own limits are known once it is open."""
        from ..device import DeviceInfo  # here: the drivers' table loads no numba (config imports it)

        return DeviceInfo()

    def initial_q(self) -> np.ndarray:
        """Joint angles (rad) expected at the first tick, to start the proxy at the tip."""
        return np.zeros(3)

    def open(self) -> None:
        """Acquire the device; called once before the loop starts."""

    def close(self) -> None:
        """Release the device; called after the loop has stopped with zero force."""

    def take_error(self):
        """The device error that ended the run (an ``errors.DriverError``), if one did."""
        return None

    def describe(self) -> dict:
        return {"kind": self.name}
