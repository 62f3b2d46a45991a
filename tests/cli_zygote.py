"""A process that has done the CLI's imports once and forks one child per command the tests run.

Each child is a process of its own: it takes the test's three pipes and working folder, runs the
console script's entry point (``launch.main``) with the command's arguments and ends as the
script does (SystemExit out of the interpreter: non-daemon threads joined, atexit run). All it
shares with the others is the imports, 0.5-2 s of every ``omni-server`` process's start on this
machine, which the suite's few hundred CLI runs would otherwise pay each time.

Protocol, on a Unix socket: the test sends the command as JSON with its stdin, stdout and stderr
(SCM_RIGHTS); this answers ``{"pid": n}`` at once and ``{"returncode": n}`` when the child is gone.
The loop stays single-threaded, so a fork copies no other thread's locks: children are reaped
through pidfds in the same select loop that accepts commands.
"""

import json
import os
import selectors
import socket
import sys

from omni_server import launch

# What the commands import: done here once, before any fork (first_start and cli's own imports
# come with launch.main's first use in each child, from what is already in sys.modules).
import omni_server.analysis.recording  # noqa: F401, E402
import omni_server.cli  # noqa: F401, E402
import omni_server.recording.playback  # noqa: F401, E402
import omni_server.recording.recover  # noqa: F401, E402
import omni_server.recording.resim  # noqa: F401, E402
import omni_server.rig  # noqa: F401, E402
import omni_server.server  # noqa: F401, E402


def serve(path: str) -> None:
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(64)
    events = selectors.DefaultSelector()
    events.register(listener, selectors.EVENT_READ)
    waiting: dict[int, tuple[int, socket.socket]] = {}  # pidfd -> (pid, its test's connection)
    print("ready", flush=True)
    while True:
        for key, _ in events.select():
            if key.fileobj is listener:
                conn, _ = listener.accept()
                message, fds, _, _ = socket.recv_fds(conn, 1 << 20, 3)
                request = json.loads(message)
                pid = os.fork()
                if pid == 0:
                    child(request, fds, [listener, conn, *(c for _, c in waiting.values())], list(waiting))
                for fd in fds:
                    os.close(fd)
                pidfd = os.pidfd_open(pid)
                waiting[pidfd] = (pid, conn)
                events.register(pidfd, selectors.EVENT_READ)
                conn.sendall(json.dumps({"pid": pid}).encode() + b"\n")
            else:
                pidfd = key.fd
                pid, conn = waiting.pop(pidfd)
                events.unregister(pidfd)
                os.close(pidfd)
                _, status = os.waitpid(pid, 0)
                try:
                    conn.sendall(json.dumps({"returncode": os.waitstatus_to_exitcode(status)}).encode() + b"\n")
                except OSError:
                    pass  # the test stopped waiting (its timeout killed the child)
                conn.close()


def child(request: dict, fds: list[int], sockets: list[socket.socket], pidfds: list[int]) -> None:
    """In the forked child: become the command, then leave the interpreter as the script does."""
    for s in sockets:
        s.close()
    for fd in pidfds:
        os.close(fd)
    for target, fd in enumerate(fds):
        os.dup2(fd, target)
        os.close(fd)
    os.chdir(request["cwd"])
    sys.argv = ["omni-server", *request["args"]]
    raise SystemExit(launch.main())


if __name__ == "__main__":
    serve(sys.argv[1])
