"""A server's lifecycle, after ros2_control's hardware components: named states, and
transitions made of steps that are undone in reverse order.

    unconfigured --configure--> inactive --activate--> active
    active --deactivate--> inactive --shutdown--> finalized

A step that fails puts the lifecycle in ``error``: every step done so far, of this transition and
of those before it, is undone in reverse, and the failure names the step and the transition.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

from .errors import ComponentError, OmniError, describe

#: transition -> (the state it starts from, the state it ends in)
TRANSITIONS = {"configure": ("unconfigured", "inactive"), "activate": ("inactive", "active")}


class Step(NamedTuple):
    """One part of a transition: ``up`` does it, ``down`` (if any) undoes it. With
    ``undo_failed``, ``down`` also runs when ``up`` raised (``up`` may have done half)."""

    name: str
    up: Callable[[], None]
    down: Callable[[], None] | None = None
    undo_failed: bool = False


class Lifecycle:
    """The state, the steps done, and what went wrong while undoing them (``warnings``)."""

    def __init__(self):
        self.state = "unconfigured"
        self.warnings: list[str] = []
        self._done: list[tuple[str, Step]] = []

    def run(self, transition: str, steps) -> None:
        """Do ``steps`` in order. If one raises, undo everything done and raise: an OmniError as
        it is (it names its part), anything else as a ComponentError naming the step and
        the transition."""
        start, end = TRANSITIONS[transition]
        if self.state != start:
            raise RuntimeError(f"cannot {transition} a lifecycle that is {self.state}")
        for step in steps:
            try:
                step.up()
            except BaseException as e:
                self.state = "error"
                if step.undo_failed:
                    self._done.append((transition, step))
                self._undo(TRANSITIONS)
                self.state = "finalized"
                if isinstance(e, OmniError):
                    raise
                raise ComponentError(step.name, f"could not start ({transition}): {describe(e)}") from None
            self._done.append((transition, step))
        self.state = end

    def deactivate(self) -> None:
        """Undo the activation: active -> inactive."""
        self._undo(("activate",))
        if self.state == "active":
            self.state = "inactive"

    def shutdown(self) -> None:
        """Undo everything still done: -> finalized. Safe to call again, and in any state."""
        self._undo(TRANSITIONS)
        self.state = "finalized"

    def _undo(self, transitions) -> None:
        while self._done and self._done[-1][0] in transitions:
            _, step = self._done.pop()
            if step.down is not None:
                try:
                    step.down()
                except Exception as e:  # one part's failure must not keep the others open
                    self.warnings.append(f"{step.name} did not close cleanly: {describe(e)}")
