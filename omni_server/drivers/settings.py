"""Each driver's own settings: the ``[driver.<name>]`` table of the config file.

One frozen dataclass per driver, declared with ``setting`` like every config section, and named
by the driver's entry in ``drivers.DRIVERS``. ``config`` loads them as ``config.driver.<name>``
(``config.driver.sim.script``); the driver reads its own in ``from_config``. The table is read
whichever driver ``[driver] kind`` selects, so a typo in an unused driver's table is still caught.

This module is light on purpose (``config`` imports it): no numba, no ctypes, no driver code. A
driver's kernels and its device library load only when the driver itself is imported.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..setting import setting

#: The simulated operator's scripts (``drivers.scripts.build``).
SCRIPTS = ("demo", "idle", "press", "cylinder", "labyrinth", "file", "limp")
#: The simulated operator's hands: ``impaired`` adds tremor and hesitations to the traces.
OPERATORS = ("healthy", "impaired")


@dataclass(frozen=True)
class SimSettings:
    """``[driver.sim]``: the simulated device's operator, a scripted spring-damper hand."""

    script: str = setting("demo", choices=SCRIPTS, doc="the operator's script")
    operator: str = setting("healthy", choices=OPERATORS, doc="the operator's hand")
    script_file: str = setting("", doc="CSV of t, x, y, z for script = file")
    press_force: float = setting(1.0, gt=0.0, le=3.3, doc="force of the press script (N)")
    hand_stiffness: float = setting(200.0, gt=0.0, le=2000.0, doc="operator hand stiffness (N/m)")
    hand_damping: float = setting(0.5, ge=0.0, le=50.0, doc="operator hand damping (N s/m)")


@dataclass(frozen=True)
class OpenHapticsSettings:
    """``[driver.openhaptics]``: a real device through OpenHaptics' HDAPI."""

    library: str = setting("", doc="path of libHD.so; empty: search the usual places")
    device_name: str = setting("Default Device", doc="device name from Touch_Setup; empty: HD_DEFAULT_DEVICE")
    position_tolerance: float = setting(0.005, gt=0.0, le=0.1, doc="flag the device's position beyond this from FK (m)")
