"""What a server's run came to: the failure that stops it, a recording that stopped early, and
the summary the CLI prints when it ends."""

from __future__ import annotations

from .errors import ComponentError, OmniError, describe
from .servo import loop as L
from .servo.edge import Feeder


def component(part) -> str:
    """What a part of the server calls itself in errors (its ``component``, else its class)."""
    return getattr(part, "component", type(part).__name__)


def failure(server) -> OmniError | None:
    """The first failed part of ``server`` that must stop the run, or None. The recorder is not
    one: a recording that stops leaves the servo running (``recording_stopped``)."""
    if (e := server.servo.error) is not None:
        return e if isinstance(e, OmniError) else ComponentError("servo loop", describe(e))
    if server.feed.error is not None:
        return ComponentError("scene thread", describe(server.feed.error))
    if server.edge.errors:
        return ComponentError("edge thread", server.edge.errors[0])
    for a in server.attachments:
        if getattr(a, "error", None) is not None and getattr(a, "critical", True):
            return ComponentError(component(a), describe(a.error))
    return None


def recording_stopped(server) -> str | None:
    """Why a recorder of ``server`` stopped early, or None."""
    for a in server.attachments:
        if getattr(a, "error", None) is not None and not getattr(a, "critical", True):
            return f"{component(a)} stopped: {describe(a.error)}"
    return None


def summary(server) -> dict:
    """The loop's statistics, what each part lost or saw, why the loop stopped, and what failed;
    the failure is kept in ``server.failed``."""
    s = server.stats.summary()
    s["dropped_records"] = server.dropped_records
    for a in server.attachments:
        if isinstance(a, Feeder):  # what a slow consumer lost to the ring, its own loss alone
            s.setdefault("dropped_by", {})[a.component] = a.missed
    s["scene_refreshes"] = server.feed.refreshes
    if server.servo.switches:
        s["servo_context_switches_per_s"] = server.servo.switches
    if (error := server.driver.take_error()) is not None:
        s["driver_error"] = str(error)
    s["exit"] = {L.EXIT_MAX_TICKS: "duration reached", L.EXIT_STOP: "stop requested"}.get(int(server.control.i8[L.CT.exit]), "not stopped")
    if server.edge.errors:
        s["edge_errors"] = server.edge.errors
    server.failed = server.failed or failure(server)
    if server.failed is not None:
        s["failed"] = str(server.failed)
    if (stopped := recording_stopped(server)) is not None:
        s["recording_stopped"] = stopped
    if server.warnings:
        s["warnings"] = server.warnings
    return s
