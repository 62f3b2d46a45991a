"""What the zenoh bridge needs of whatever it serves: a live ``Server`` or a ``Playback``."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from ..device import DeviceInfo


@runtime_checkable
class BridgeHost(Protocol):
    """The bridge publishes the host's ticks and answers for it: ``config`` (config.Config),
    ``scene`` (scene.Scene), ``limits`` (device.DeviceInfo: the limits in force and the device's capabilities), ``safety`` (the loop's safety
    parameters, for the force limit in force), ``period_ns``, ``dropped_records``, ``notes``
    (notes.Notes, what ``note`` posts), ``clock_offset_ns`` (the ticks' clock to wall-clock time)
    and ``zenoh_session`` and ``view_server``: the zenoh session and the Foxglove view's server to
    share (the devices of one server share the first's), or None, and the bridge or the view
    opens one and puts it there; ``several``: whether it is one of several devices of one server
    (a view shows it under its name). Commands raise an ``OmniError`` (or
    wire.WireError) to refuse."""

    config: object
    scene: object
    limits: DeviceInfo
    safety: np.ndarray
    period_ns: int
    notes: object
    clock_offset_ns: int
    zenoh_session: object
    view_server: object
    several: bool

    @property
    def dropped_records(self) -> int: ...

    def driver_description(self) -> dict: ...

    def note(self, kind: str, level: str, text: str, data: dict | None = None) -> None: ...

    def apply_force(self, force, ttl: float) -> None: ...

    def load_scene_text(self, text: str, source: str = "<remote scene>"): ...

    def set_params(self, max_force: float | None = None, materials: dict | None = None) -> dict: ...
