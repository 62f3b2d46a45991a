"""The live view's front door: it listens on the view's port and hands every connection to the
SDK's server on a loopback port of its own, so that clients that offer only the protocol's older
name are served as well.

foxglove-sdk (0.30) accepts only the subprotocol ``foxglove.sdk.v1``: a client offering only
``foxglove.websocket.v1`` got HTTP 400. That is Foxglove's own ``@foxglove/ws-protocol`` client,
older Foxglove and Lichtblick releases and the tools built on them. The two names are one
protocol today (Foxglove's stance in github.com/orgs/foxglove/discussions/1131), so the front
renames the offer in the client's upgrade request and names the old protocol back in the SDK's
answer; the frames after the handshake pass unchanged. A client that offers the new name, or
neither, is passed on as it asked.

The relay reads a side only when the other has taken what it was last given, so a viewer that
stops reading fills the SDK's socket as before, and ``foxglove.Gate``'s limits (handshake
timeouts, most viewers, stalled viewers), which look at the SDK's sockets, still hold: when the
Gate shuts the SDK's side, the front ends the client's. It runs an asyncio loop on a thread of
its own (``omni-view-front``).
"""

from __future__ import annotations

import asyncio
import contextlib
import re
import socket
import threading

NEW, OLD = b"foxglove.sdk.v1", b"foxglove.websocket.v1"
CHUNK = 64 * 1024
# What the front holds of a viewer's data, in each of its sockets' kernel buffers (autotuned, they
# grew to megabytes): a viewer that stops reading must fill the SDK's socket within seconds, for
# the Gate's stall_timeout_s to see it.
RELAY_BYTES = 32 * 1024
_PROTOCOL = re.compile(rb"^(sec-websocket-protocol[ \t]*:)([^\r\n]*)", re.IGNORECASE | re.MULTILINE)


def offered(head: bytes) -> list[bytes]:
    """The subprotocols an upgrade request offers, in its order."""
    return [p.strip() for m in _PROTOCOL.finditer(head) for p in m.group(2).split(b",") if p.strip()]


def renamed(head: bytes, old: bytes, new: bytes) -> bytes:
    """``head`` with the subprotocol ``old`` named ``new`` in its Sec-WebSocket-Protocol headers."""

    def rename(m: re.Match) -> bytes:
        return m.group(1) + b" " + b", ".join(new if p.strip() == old else p.strip() for p in m.group(2).split(b","))

    return _PROTOCOL.sub(rename, head)


class ViewFront:
    """Listens on ``host:port`` (0: any free port, then ``port`` says which) from construction,
    so a port in use is an OSError here, before the servo starts; relays to the SDK's server at
    ``127.0.0.1:inner_port`` once ``start`` runs."""

    def __init__(self, host: str, port: int):
        self._listener = socket.create_server((host, port), family=socket.AF_INET6 if ":" in host else socket.AF_INET)
        self.port = self._listener.getsockname()[1]
        self._loop = asyncio.new_event_loop()
        self._thread: threading.Thread | None = None
        self._server: asyncio.Server | None = None
        self._relays: set[asyncio.Task] = set()

    def start(self, inner_port: int) -> None:
        ready = threading.Event()

        async def serve():
            self._server = await asyncio.start_server(lambda r, w: self._relay(r, w, inner_port), sock=self._listener)
            ready.set()

        def run():
            self._loop.run_until_complete(serve())
            self._loop.run_forever()

        self._thread = threading.Thread(target=run, name="omni-view-front", daemon=True)
        self._thread.start()
        ready.wait()

    def close(self) -> None:
        """Stop listening and end every relay; returns once the loop's thread has ended."""
        if self._thread is None:
            self._listener.close()
            return

        async def stop():
            self._server.close()
            for task in list(self._relays):
                task.cancel()
            await asyncio.gather(*self._relays, return_exceptions=True)
            self._loop.stop()

        asyncio.run_coroutine_threadsafe(stop(), self._loop)
        self._thread.join()
        self._loop.close()

    async def _relay(self, client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter, inner_port: int) -> None:
        task = asyncio.current_task()
        self._relays.add(task)
        sdk_w = None
        try:
            # Connected at once: a connection that never completes its handshake is then one the
            # Gate counts against max_clients, as if it had reached the SDK directly.
            sdk_r, sdk_w = await _connected(inner_port)
            _bounded(client_w)
            request = await self._request(client_r, sdk_r)
            old_only = OLD in offered(request) and NEW not in offered(request)
            sdk_w.write(renamed(request, OLD, NEW) if old_only else request)
            answer = await sdk_r.readuntil(b"\r\n\r\n")
            client_w.write(renamed(answer, NEW, OLD) if old_only else answer)
            upstream = asyncio.ensure_future(_pump(client_r, sdk_w))
            try:
                # The SDK's side decides the end: a client that half-closes is answered and then
                # closed by the SDK, and one the Gate shuts out is ended here at once.
                await _pump(sdk_r, client_w)
            finally:
                upstream.cancel()
                await asyncio.gather(upstream, return_exceptions=True)
        except (OSError, EOFError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, asyncio.CancelledError):
            pass  # either side went, the client sent no HTTP head, or the front closes: both are ended below
        finally:
            for w in (client_w, sdk_w):
                if w is not None:
                    w.close()
            self._relays.discard(task)

    @staticmethod
    async def _request(client_r: asyncio.StreamReader, sdk_r: asyncio.StreamReader) -> bytes:
        """The client's upgrade request, an HTTP head through its blank line within the stream's
        limit (64 KiB); EOFError when the SDK's side ends first: the Gate shut it, for taking
        longer than handshake_timeout_s or for being past max_clients."""
        head = asyncio.ensure_future(client_r.readuntil(b"\r\n\r\n"))
        shut = asyncio.ensure_future(sdk_r.read(1))  # the SDK sends nothing before the request
        try:
            done, _ = await asyncio.wait((head, shut), return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in (shut, head):  # a no-op on one that is done
                task.cancel()
            await asyncio.gather(shut, head, return_exceptions=True)  # sdk_r is free to read again
        if head not in done:
            raise EOFError
        return head.result()


async def _connected(port: int) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """A connection to the SDK's server whose receive window is RELAY_BYTES from its SYN on."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RELAY_BYTES)
    sock.setblocking(False)
    try:
        await asyncio.get_running_loop().sock_connect(sock, ("127.0.0.1", port))
    except OSError:
        sock.close()
        raise
    return await asyncio.open_connection(sock=sock)


def _bounded(writer: asyncio.StreamWriter) -> None:
    """Bound what ``writer`` holds for its peer to RELAY_BYTES, in its socket and in its transport."""
    writer.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, RELAY_BYTES)
    writer.transport.set_write_buffer_limits(high=RELAY_BYTES)


async def _pump(source: asyncio.StreamReader, sink: asyncio.StreamWriter) -> None:
    """Copy ``source`` to ``sink`` until ``source`` ends, then end ``sink``'s writing too; the next
    read waits for ``sink`` to drain."""
    with contextlib.suppress(OSError):
        while data := await source.read(CHUNK):
            sink.write(data)
            await sink.drain()
        sink.write_eof()
