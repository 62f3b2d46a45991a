"""What a viewer is shown of a run, as ROS 2 messages (``ros2.py``): the display channels at
display rate, and a log line when a fault that zeroes the force rises or clears. A recording
and the live Foxglove view show the same, from this.

Times: ``t_ns`` is the loop's clock (CLOCK_MONOTONIC); the messages' stamps add the run's
``clock_offset_ns``, so viewers show wall-clock time.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .. import faults
from ..kinematics import Arm
from . import ros2, ticks

DISPLAY_HZ = 60.0


class Shown(NamedTuple):
    """One device as a recording or a view shows it: its name (its topics ``/<name>/...``), its
    arm (drawn on the display channels), its frames (ros2.Frames) and what starts its log lines."""

    name: str
    arm: Arm
    frames: ros2.Frames = ros2.Frames()
    label: str = ""


def place(config, several: bool = False) -> tuple | None:
    """Where a device's base is shown in ``world``, the scene's frame: (position m, yaw rad) if it
    is placed by a base pose or one of ``several``; None for one device at the scene's origin,
    whose base is the scene's frame."""
    base = config.base
    return (base.position, base.yaw) if several or base.placed else None


def shown(config, several: bool = False) -> Shown:
    """A device of a run (its configuration) as shown: one device in its own frames, as always;
    one placed by a base pose, or one of ``several``, with its base placed in ``world``, and one of
    several under its name."""
    name = config.zenoh.device
    return Shown(name, config.device.arm, ros2.Frames(name if several else "", place(config, several)), f"{name}: " if several else "")


#: Flags logged when they rise and when they clear: the ones that zero the force, and shutdown.
LOGGED_FAULTS = faults.ZEROING | faults.SHUTDOWN

#: (channel, t_ns on the loop's clock, CDR message)
Message = tuple[str, int, bytes]
#: The channels of the views, at the first tick of each display period.
VIEWS = ("tf", "joint_states", "pose", "wrench", "haptics")


def channels(device: str) -> dict[str, tuple[str, str, bytes]]:
    """Every channel a viewer is shown, the tick channel first: name -> (topic, ROS 2 type, its
    message definition). Each is a ros2msg schema with CDR messages."""
    return {"ticks": (f"/{device}/ticks", ticks.SCHEMA_NAME, ticks.schema())} | {
        channel: (ros2.topic(channel, device), typename, ros2.schema(typename)) for channel, (_, typename) in ros2.CHANNELS.items()}


class Display:
    """Turns batches of tick records into display messages, in tick order across batches."""

    def __init__(self, arm: Arm, clock_offset_ns: int, display_hz: float = DISPLAY_HZ, frames: ros2.Frames = ros2.Frames(),
                 label: str = ""):  # fmt: skip
        """``frames``: the device's (ros2.Frames); ``label``: what starts its log lines (the
        device's name, among several)."""
        self.arm, self.offset, self.display_ns = arm, int(clock_offset_ns), int(round(1e9 / display_hz))
        self.frames, self.label = frames, label
        self._slot: int | None = None  # the display period of the last tick seen
        self._t0: int | None = None
        self._flags = 0

    def log(self, t_ns: int, level: str, text: str) -> Message:
        return "log", t_ns, ros2.serialize(ros2.log(t_ns + self.offset, level, self.label + text))

    def scene(self, t_ns: int, scene) -> Message:
        return "scene", t_ns, ros2.scene_meshes(t_ns + self.offset, scene, self.frames.scene)

    def messages(self, batch: np.ndarray, views: bool = True) -> list[Message]:
        """The display channels at the first tick of each display period (unless ``views`` is
        False: nobody is watching them), then the fault logs."""
        if not len(batch):
            return []
        return (self._views(batch) if views else []) + self._fault_edges(batch)

    def _views(self, batch: np.ndarray) -> list[Message]:
        t = batch["t_ns"].astype(np.int64)
        if self._t0 is None:
            self._t0 = int(t[0])
        slot = (t - self._t0) // self.display_ns
        previous = np.concatenate([[-1 if self._slot is None else self._slot], slot[:-1]])
        out = []
        for i in np.flatnonzero(slot != previous):
            rec, t_ns = batch[i], int(t[i])
            wall, frames = t_ns + self.offset, self.frames
            for channel, message in (("tf", ros2.frame_transforms(wall, rec, frames)), ("joint_states", ros2.joint_states(wall, rec)),
                                     ("pose", ros2.pose(wall, rec, frames)), ("wrench", ros2.wrench(wall, rec, frames)),
                                     ("haptics", ros2.haptics(wall, rec, 2 * self.display_ns, self.arm, frames))):  # fmt: skip
                out.append((channel, t_ns, ros2.serialize(message)))
        self._slot = int(slot[-1])
        return out

    def _fault_edges(self, batch: np.ndarray) -> list[Message]:
        """A warning when a logged fault rises, a note when it clears."""
        bits = batch["flags"].astype(np.int64) & LOGGED_FAULTS
        previous = np.concatenate([[self._flags], bits[:-1]])
        out = []
        for bit, name in faults.NAMES.items():
            if not bit & LOGGED_FAULTS:
                continue
            rising = np.flatnonzero(bits & bit & ~previous)
            falling = np.flatnonzero(previous & bit & ~bits)
            if len(rising):
                i = rising[0]
                more = f" ({len(rising)} times in {len(batch)} ticks)" if len(rising) > 1 else ""
                level = "info" if bit == faults.SHUTDOWN else "warning"
                out.append(self.log(int(batch["t_ns"][i]), level, f"{name} at tick {int(batch['tick'][i])}: force to zero{more}"))
            if len(falling) and not bits[-1] & bit:
                i = falling[-1]
                out.append(self.log(int(batch["t_ns"][i]), "info", f"{name} cleared at tick {int(batch['tick'][i])}"))
        self._flags = int(bits[-1])
        return out
