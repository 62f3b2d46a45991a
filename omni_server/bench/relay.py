"""A delay relay: a TCP forwarder that holds each direction's bytes for a set delay.

This kernel has no netem, so a teleoperation bench or test puts this between two zenoh sessions
to give their link a round trip. Each chunk read on one side is written on the other ``delay``
later, give or take a ``jitter`` drawn for it; a chunk never leaves before the one read before it,
so the jitter never reorders the stream (TCP could not carry that anyway).

    python -m omni_server.bench.relay --listen 7461 --to 127.0.0.1:7460 --delay-ms 25 --jitter-ms 2

gives 50 ms of round trip between whatever connects to port 7461 and what listens on 7460. It
runs in a process of its own, so its timing is not the bench's GIL's, and killing it cuts every
connection through it at once (a link that dies).
"""

from __future__ import annotations

import argparse
import asyncio
import random
import socket
import time

CHUNK = 65536


class Relay:
    """Forward ``listen_port`` on 127.0.0.1 to ``target`` (host, port), ``delay_s`` each way."""

    def __init__(self, listen_port: int, target: tuple[str, int], delay_s: float, jitter_s: float = 0.0, seed: int = 0):
        self.listen_port, self.target, self.delay_s, self.jitter_s = listen_port, target, delay_s, jitter_s
        self.random = random.Random(seed)

    def _release(self, last: float) -> float:
        """When a chunk read now leaves: its delay and jitter, and never before the last one."""
        held = max(0.0, self.delay_s + self.random.uniform(-self.jitter_s, self.jitter_s))
        return max(last, time.monotonic() + held)

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        queue: asyncio.Queue = asyncio.Queue()

        async def send() -> None:
            while (item := await queue.get()) is not None:
                release, data = item
                await asyncio.sleep(max(0.0, release - time.monotonic()))
                writer.write(data)
                await writer.drain()
            writer.close()

        sender = asyncio.create_task(send())
        last = 0.0
        try:
            while data := await reader.read(CHUNK):
                last = self._release(last)
                queue.put_nowait((last, data))
        finally:
            queue.put_nowait(None)
            await sender

    async def _serve(self, down_r: asyncio.StreamReader, down_w: asyncio.StreamWriter) -> None:
        try:
            up_r, up_w = await asyncio.open_connection(*self.target)
        except OSError:
            down_w.close()
            return
        for w in (down_w, up_w):
            w.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        await asyncio.gather(self._pump(down_r, up_w), self._pump(up_r, down_w), return_exceptions=True)

    async def run(self) -> None:
        server = await asyncio.start_server(self._serve, "127.0.0.1", self.listen_port)
        async with server:
            await server.serve_forever()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m omni_server.bench.relay", description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", type=int, required=True, help="the port on 127.0.0.1 to accept on")
    p.add_argument("--to", required=True, help="HOST:PORT to forward to")
    p.add_argument("--delay-ms", type=float, default=0.0, help="held this long each way (ms)")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="give or take up to this much, order kept (ms)")
    a = p.parse_args(argv)
    host, _, port = a.to.rpartition(":")
    try:
        asyncio.run(Relay(a.listen, (host, int(port)), a.delay_ms * 1e-3, a.jitter_ms * 1e-3).run())
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
