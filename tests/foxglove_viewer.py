"""A Foxglove viewer in its own process, speaking the WebSocket protocol with the `websockets`
package: ``python foxglove_viewer.py PORT SECONDS OUT [stuck]``.

It connects with the subprotocol the SDK requires, reads serverInfo and the advertised
channels, subscribes to every one and keeps what arrives for SECONDS or until the server goes; then it pickles to OUT
the serverInfo, the advertisements and every message as (channel id, log time ns, payload).
It prints "subscribed" once it has; with ``stuck`` it prints "stuck" instead and never reads again.
"""

import asyncio
import json
import pickle
import struct
import sys
import time

import websockets

MESSAGE_DATA = 0x01  # binary opcode: u8 op, u32 subscription id, u64 log time, payload


async def view(port: int, seconds: float, out: str, stuck: bool) -> None:
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=None,
                                  max_queue=4 if stuck else None) as ws:  # fmt: skip
        assert ws.subprotocol == "foxglove.sdk.v1", ws.subprotocol
        info = json.loads(await ws.recv())
        channels = {}
        while not channels:
            op = json.loads(await ws.recv())
            if op["op"] == "advertise":
                channels = {c["id"]: c for c in op["channels"]}
        # Subscription ids chosen apart from the channel ids, to check the server uses ours.
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1000 + c, "channelId": c} for c in channels]}))
        if stuck:
            print("stuck", flush=True)
            await asyncio.sleep(3600)
        print("subscribed", flush=True)
        messages, texts = [], []
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                frame = await asyncio.wait_for(ws.recv(), left)
            except (asyncio.TimeoutError, websockets.ConnectionClosed):  # the run ended
                break
            if isinstance(frame, str):
                texts.append(json.loads(frame))
                continue
            assert frame[0] == MESSAGE_DATA, frame[0]
            subscription, log_time = struct.unpack_from("<IQ", frame, 1)
            messages.append((subscription - 1000, log_time, bytes(frame[13:])))
    with open(out, "wb") as f:
        pickle.dump({"info": info, "channels": channels, "messages": messages, "texts": texts}, f)


if __name__ == "__main__":
    asyncio.run(view(int(sys.argv[1]), float(sys.argv[2]), sys.argv[3], len(sys.argv) > 4 and sys.argv[4] == "stuck"))
