"""The servo's parameters, from the configuration and the device's own limits: the recipes the
live server, re-simulation and playback share, so that live and re-simulated runs agree."""

from __future__ import annotations

import numpy as np

from ..config import Config
from ..device import DeviceInfo
from ..rendering.layout import limit_materials
from ..rendering.safety import SP, safety_params
from . import loop as L


#: In sleep mode the loop sleeps at least this share of each period: a SCHED_FIFO thread that
#: never sleeps is throttled by the kernel (sched_rt_runtime_us, 95 %) for 50 ms each second.
MIN_SLEEP_SHARE = 0.2

#: A real-time loop with no CPU of its own spins at most this long: its spin would take the CPU
#: from the server's own threads, which share it.
UNPINNED_SPIN_NS = 100_000


def spin_ns(c, period_ns: int, pinned: bool) -> int:
    """How long before each deadline the loop stops sleeping and spins (``servo`` settings ``c``;
    ``pinned``: the loop has a CPU of its own)."""
    if c.mode == "busy":
        return 2 * period_ns
    spin = int(min(c.spin_us * 1e3, (1.0 - MIN_SLEEP_SHARE) * period_ns))
    return spin if pinned or not c.realtime else min(spin, UNPINNED_SPIN_NS)


def servo_arrays(config: Config, pinned: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The loop's control words (servo/loop.py CONTROL) and safety parameters for ``config``
    (``pinned``: the loop will have a CPU of its own)."""
    c = config.servo
    period_ns = int(round(1e9 / c.rate_hz))
    ctl = L.CONTROL.new()
    ctl.i8[L.CT.max_ticks] = -1
    ctl.i8[L.CT.period_ns] = period_ns
    ctl.i8[L.CT.spin_ns] = spin_ns(c, period_ns, pinned)
    ctl.i8[L.CT.edge_timeout_ns] = c.edge_timeout_ms * 1e6
    ctl.i8[L.CT.overrun_streak] = c.overrun_streak
    ctl.i8[L.CT.passivity] = 1.0 if c.passivity else 0.0
    ctl.f8[L.CT.max_damping] = config.device.max_damping
    ctl.f8[L.CT.vel_alpha] = 1.0 - np.exp(-2 * np.pi * c.velocity_filter_hz / c.rate_hz)
    d = config.device
    return ctl, safety_params(d.max_force, c.max_velocity, c.ramp_in_s, c.ramp_out_s, period_ns * 1e-9, d.max_continuous_force,
                              d.thermal_time_s)  # fmt: skip


class ServoParams:
    """A loop's parameters for one device: its control words (servo/loop.py CONTROL) and safety
    parameters (rendering/safety.py PARAMS), held to ``limits``, the limits in force."""

    def __init__(self, config: Config, device: DeviceInfo, pinned: bool):
        self.control, self.safety = servo_arrays(config, pinned)
        self.configured = DeviceInfo.configured(config.device)
        self.hold_to(device)

    def hold_to(self, device: DeviceInfo) -> None:
        """Use the lower of ``device``'s own limits and the configuration's from now on."""
        self.device = device
        self.limits = device.within(self.configured)
        self.safety[SP.max_force], self.safety[SP.max_continuous] = self.limits.max_force, self.limits.max_continuous_force
        self.control.f8[L.CT.max_damping] = self.limits.max_damping

    @property
    def material_limits(self) -> tuple[float, float]:
        """The stiffness (N/m) and damping (N s/m) every scene is held to: the device's own. The
        configuration's are checked when a scene loads, where ``allow_unsafe_stiffness`` may lift them."""
        return self.device.max_stiffness, self.device.max_damping

    def materials(self, scene) -> np.ndarray:
        """``scene``'s material rows held to the device's limits."""
        return limit_materials(scene.materials, *self.material_limits)


def assemble(config: Config, device: DeviceInfo = DeviceInfo(), *, pinned: bool = True) -> ServoParams:
    """The one recipe of a loop's parameters, for a live server, a re-simulation and a playback
    alike, so that live and re-simulated runs agree: ``config`` held to ``device``'s own limits
    (``pinned``: the loop will have a CPU of its own)."""
    return ServoParams(config, device, pinned)
