"""Device models and their nominal limits, and what a driver says of the device it opened.

The limits are those CHAI3D 3.3 uses for these devices (src/devices/CPhantomDevices.cpp); the
stiffness figures assume a 1 kHz servo loop. The continuous force is the makers' data sheets'
"continuous exertable force (24 hrs)", 0.88 N for both. Both models share the seed paper's arm geometry:
no public source gives the Touch's link lengths separately.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from .arm import OMNI, Arm


@dataclass(frozen=True)
class DeviceModel:
    """A haptic device's arm and its nominal safe limits (SI units)."""

    name: str
    label: str
    arm: Arm
    max_force: float  # N, peak
    max_stiffness: float  # N/m at 1 kHz
    max_damping: float  # N s/m
    workspace_radius: float  # m
    max_continuous_force: float  # N, sustained (the makers' 24-hour figure)


MODELS: dict[str, DeviceModel] = {
    "omni": DeviceModel("omni", "PHANTOM Omni", OMNI, 3.3, 700.0, 5.0, 0.10, 0.88),
    "touch": DeviceModel("touch", "Geomagic Touch", OMNI, 3.3, 400.0, 4.0, 0.075, 0.88),
}


#: The limits a device may report of itself, and the configuration's ``[device]`` table holds.
LIMITS = ("max_force", "max_continuous_force", "max_stiffness", "max_damping")


@dataclass(frozen=True)
class DeviceInfo:
    """What a device is and can do, as its driver reports it (CHAI3D's ``cHapticDeviceInfo``).

    A limit the device does not report is inf: the configuration alone bounds it then. The
    limits in force are this info ``within`` the configuration's ``[device]`` table."""

    max_force: float = math.inf  # N, peak
    max_continuous_force: float = math.inf  # N, sustained
    max_stiffness: float = math.inf  # N/m
    max_damping: float = math.inf  # N s/m
    workspace_radius: float = math.nan  # m; NaN: not reported
    orientation_sensed: bool = False  # the stylus' gimbal angles are measured
    buttons: int = 0  # stylus buttons
    actuated_axes: int = 3  # joints with a motor

    @classmethod
    def from_limits(cls, limits: dict, **capabilities) -> "DeviceInfo":
        """The info of a device that reported ``limits`` (LIMITS -> SI value; as a recording keeps them)."""
        return cls(**{key: float(limits[key]) for key in LIMITS if key in limits}, **capabilities)

    def limits(self) -> dict[str, float]:
        """The limits it reports, by name (those it does not, left out)."""
        return {key: getattr(self, key) for key in LIMITS if math.isfinite(getattr(self, key))}

    @property
    def reports_limits(self) -> bool:
        return bool(self.limits())

    @classmethod
    def configured(cls, device) -> "DeviceInfo":
        """The limits a ``[device]`` table (config.DeviceConfig) allows, with its model's workspace."""
        return cls(**{key: getattr(device, key) for key in LIMITS}, workspace_radius=device.device_model.workspace_radius)

    def within(self, configured: "DeviceInfo") -> "DeviceInfo":
        """The limits in force: each the lower of this device's and the ``configured`` ones, the
        capabilities this device's, its workspace the configured one where it reports none."""
        workspace = self.workspace_radius if math.isfinite(self.workspace_radius) else configured.workspace_radius
        return dataclasses.replace(self, **{key: min(getattr(self, key), getattr(configured, key)) for key in LIMITS},
                                   workspace_radius=workspace)  # fmt: skip
