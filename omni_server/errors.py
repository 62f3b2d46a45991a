"""One exception root for the whole server, with a specific subclass per kind of failure.

Each class carries the process exit code the CLI uses for it, so a script driving
``omni-server`` can tell a bad config from an unreachable point from a driver fault.
"""

from __future__ import annotations


class OmniWarning(UserWarning):
    """What a user should know that does not stop the command (a config key that moved, faces
    dropped from a mesh); the CLI prints it as one line."""


class OmniError(Exception):
    """Root of every error omni_server raises on purpose."""

    exit_code = 1


class ConfigError(OmniError):
    """A config file or ``--set`` override is malformed: names the file, the dotted key and why."""

    exit_code = 3

    def __init__(self, source: str, key: str, reason: str):
        self.source = source
        self.key = key
        self.reason = reason
        where = f"{source}: {key}" if key else source
        super().__init__(f"{where}: {reason}")

    def __reduce__(self):  # picklable: raised in a child process, re-raised in the server
        return (type(self), (self.source, self.key, self.reason))


class UsageError(OmniError):
    """A command-line argument that cannot be used as given (an output that is a folder or a FIFO,
    a folder that cannot be made): names the argument, its value and why. Exit 2, as argparse's."""

    exit_code = 2

    def __init__(self, argument: str, value, reason: str):
        self.argument, self.value, self.reason = argument, str(value), reason
        super().__init__(f"{argument} {value}: {reason}")


class UnreachableError(OmniError):
    """A Cartesian point has no admissible joint configuration (inverse kinematics)."""

    exit_code = 4

    def __init__(self, point, reason: str):
        self.point = tuple(float(v) for v in point)
        self.reason = reason
        x, y, z = self.point
        super().__init__(f"point ({x:.6g}, {y:.6g}, {z:.6g}) m is unreachable: {reason}")


class SceneError(OmniError):
    """A scene file is malformed: names the file, the object, the dotted field and why.

    ``obj`` is the object's name, or its 1-based position among the ``[[object]]`` tables (an int)
    when it has no usable name; ``item`` says what kind of table it is ("object" or "effect").
    """

    exit_code = 5

    def __init__(self, source: str, obj: str | int | None, field: str | None, reason: str, item: str = "object"):
        self.source = source
        self.obj = obj
        self.field = field
        self.reason = reason
        self.item = item
        parts = [source]
        if obj is not None:
            parts.append(f"{item} #{obj}" if isinstance(obj, int) else f"{item} {obj!r}")
        if field:
            parts.append(f"field {field!r}")
        super().__init__(": ".join([*parts, reason]))

    def __reduce__(self):  # picklable: raised in a child process, re-raised in the server
        return (type(self), (self.source, self.obj, self.field, self.reason, self.item))


class DriverError(OmniError):
    """The device or its library failed: ``code`` is the driver's name for it (for OpenHaptics
    the HD error code name, e.g. HD_COMM_ERROR), ``hint`` says what to do about it."""

    exit_code = 8

    def __init__(self, code: str, message: str, hint: str = ""):
        self.code, self.hint = code, hint
        super().__init__(f"{code}: {message}" + (f" ({hint})" if hint else ""))


class ComponentError(OmniError):
    """A part of the running server failed (scene thread, edge, transport, recorder, the loop
    itself): the force was ramped out and the loop stopped. ``component`` names the part."""

    exit_code = 9

    def __init__(self, component: str, reason: str):
        self.component, self.reason = component, reason
        super().__init__(f"{component} failed: {reason}")


def describe(e: BaseException) -> str:
    """An exception as one line: its message, or its type where it has none."""
    text = " ".join(str(e).split())
    return text or type(e).__name__
