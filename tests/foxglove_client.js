// Foxglove's own WebSocket client (@foxglove/ws-protocol, on the `ws` package) for the tests:
//   node foxglove_client.js URL COUNT TIMEOUT_S [--count-only] TOPIC...
// subscribes to each TOPIC once the server advertises it, and prints one JSON line per
// advertised channel ({"channel": ...}) and per message received ({"message": ...}: its topic,
// the receive time and the payload as text) until COUNT messages of every topic have come
// (exit 0) or TIMEOUT_S has passed (exit 1). With --count-only it prints no messages, only
// their counts ({"received": ...}) when it ends or is terminated (the benches' client).
"use strict";
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const { WebSocket } = require("ws");

// The subprotocol the Foxglove SDK's server speaks (and the Foxglove app asks for); the
// library's default, "foxglove.websocket.v1", is the older name, which the SDK refuses.
const SUBPROTOCOL = "foxglove.sdk.v1";

const [url, count, timeoutS, ...rest] = process.argv.slice(2);
const countOnly = rest[0] === "--count-only";
const topics = countOnly ? rest.slice(1) : rest;
const wanted = Number(count);
const received = new Map(topics.map((topic) => [topic, 0]));
const topicOf = new Map(); // subscription id -> topic
const client = new FoxgloveClient({
  ws: new WebSocket(url, [SUBPROTOCOL]),
});
const decoder = new TextDecoder();

function print(line) {
  process.stdout.write(JSON.stringify(line) + "\n");
}

// Ends by closing the connection, not process.exit(): output to a pipe is written
// asynchronously, and exit() would drop what is still buffered.
let done = false;
function finish(code) {
  if (countOnly) {
    print({ received: Object.fromEntries(received) });
  }
  done = true;
  clearTimeout(timer);
  process.exitCode = code;
  client.close();
}
const timer = setTimeout(() => {
  print({ timeout: Object.fromEntries(received) });
  finish(1);
}, Number(timeoutS) * 1000);

process.on("SIGTERM", () => finish(0));

client.on("error", (error) => {
  print({ error: String(error) });
  finish(2);
});
client.on("advertise", (channels) => {
  for (const channel of channels) {
    print({ channel });
    if (received.has(channel.topic)) {
      topicOf.set(client.subscribe(channel.id), channel.topic);
    }
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  if (done) {
    return;
  }
  const topic = topicOf.get(subscriptionId);
  received.set(topic, received.get(topic) + 1);
  if (!countOnly) {
    const text = decoder.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
    print({ message: { topic, log_time: String(timestamp), received_ms: Date.now(), text } });
  }
  if ([...received.values()].every((n) => n >= wanted)) {
    finish(0);
  }
});
