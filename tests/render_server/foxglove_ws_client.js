// The official Foxglove client library against relief's live view: FoxgloveClient from
// @foxglove/ws-protocol (subprotocol foxglove.websocket.v1) over the `ws` package.
// Usage: node foxglove_ws_client.js PORT SECONDS   (NODE_PATH: where both are installed)
// Subscribes to every advertised channel and prints one JSON line: the subprotocol the
// server chose, each topic's schema, message count and bytes over SECONDS after the first
// message, and the first 16 bytes of the last /points message.
"use strict";
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [port, seconds] = [Number(process.argv[2]), Number(process.argv[3] || "2")];
const ws = new WebSocket(`ws://127.0.0.1:${port}`, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const topics = new Map();   // subscription id -> topic
const out = { subprotocol: null, schemas: {}, counts: {}, bytes: {} };
let started = null;

function finish(code) {
  process.stdout.write(JSON.stringify(out) + "\n");
  client.close();
  process.exit(code);
}

client.on("open", () => { out.subprotocol = ws.protocol; });
client.on("error", (err) => { out.error = String(err && err.message || err); finish(1); });
client.on("close", () => { if (started === null) { out.error = "closed"; finish(1); } });
client.on("advertise", (channels) => {
  for (const ch of channels) {
    out.schemas[ch.topic] = ch.schemaName;
    topics.set(client.subscribe(ch.id), ch.topic);
  }
});
client.on("message", ({ subscriptionId, data }) => {
  const topic = topics.get(subscriptionId);
  if (started === null) {
    started = Date.now();
    setTimeout(() => finish(0), seconds * 1000);
  }
  out.counts[topic] = (out.counts[topic] || 0) + 1;
  out.bytes[topic] = (out.bytes[topic] || 0) + data.byteLength;
});
setTimeout(() => { out.error = "no message within 30 s"; finish(1); }, 30000 + seconds * 1000);
