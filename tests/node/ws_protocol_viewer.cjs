// A viewer built on Foxglove's own client library, @foxglove/ws-protocol, which offers only the
// protocol's older name (its FoxgloveClient.SUPPORTED_SUBPROTOCOL): `node ws_protocol_viewer.cjs
// PORT SECONDS`. It subscribes to every channel advertised and, when the server ends the
// connection or SECONDS have passed, prints one JSON line: the subprotocol the server chose, its
// serverInfo, the channels, and every message as [channel id, log time ns, base64 payload].
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [port, seconds] = process.argv.slice(2);
const ws = new WebSocket(`ws://127.0.0.1:${port}`, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const got = { offered: FoxgloveClient.SUPPORTED_SUBPROTOCOL, channels: {}, messages: [], errors: [] };
const channelOf = new Map();

client.on("open", () => { got.subprotocol = ws.protocol; });
client.on("serverInfo", (info) => { got.info = info; });
client.on("advertise", (channels) => {
  for (const c of channels) {
    got.channels[c.id] = c;
    channelOf.set(client.subscribe(c.id), c.id);
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const payload = Buffer.from(data.buffer, data.byteOffset, data.byteLength).toString("base64");
  got.messages.push([channelOf.get(subscriptionId), timestamp.toString(), payload]);
});
client.on("error", (e) => { got.errors.push(String((e && e.message) || e)); });
client.on("close", () => {
  process.stdout.write(JSON.stringify(got) + "\n", () => process.exit(0));  // exit once it is all out
});
setTimeout(() => client.close(), Number(seconds) * 1000);
