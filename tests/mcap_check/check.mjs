// An independent check of an afcbench recording with Foxglove's TypeScript MCAP reader.
//
//   node tests/mcap_check/check.mjs FILE.mcap
//
// Reads the file twice — indexed (summary, chunk indexes, CRCs of every chunk) and as a
// stream (every record, the data-section CRC) — checks that both agree, that every
// channel has a JSON Schema and JSON messages, and prints what it found as one JSON
// object. Exit code 1, with the reason on stderr, if anything is wrong.
import { open, readFile } from "node:fs/promises";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";

function fail(message) {
  process.stderr.write(`mcap check: ${message}\n`);
  process.exit(1);
}

const path = process.argv[2];
if (!path) fail("usage: check.mjs FILE.mcap");

const decompressHandlers = await loadDecompressHandlers();
const handle = await open(path, "r");
const readable = {
  size: async () => BigInt((await handle.stat()).size),
  read: async (offset, size) => {
    const buffer = new Uint8Array(Number(size));
    const { bytesRead } = await handle.read(buffer, 0, buffer.length, Number(offset));
    if (bytesRead !== buffer.length) throw new Error(`short read at ${offset}`);
    return buffer;
  },
};

let reader;
try {
  reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
} catch (error) {
  fail(`not a valid indexed MCAP file: ${error.message}`);
}
const schemas = {};
const channelMetadata = {};
for (const channel of reader.channelsById.values()) {
  const schema = reader.schemasById.get(channel.schemaId);
  if (!schema) fail(`channel ${channel.topic} has no schema`);
  if (schema.encoding !== "jsonschema") fail(`${channel.topic}: schema encoding ${schema.encoding}`);
  if (channel.messageEncoding !== "json") fail(`${channel.topic}: message encoding ${channel.messageEncoding}`);
  JSON.parse(new TextDecoder().decode(schema.data));
  schemas[channel.topic] = schema.name;
  channelMetadata[channel.topic] ??= Object.fromEntries(channel.metadata);
}

const decoder = new TextDecoder();
const messages = {};
let firstLogTime;
let previous = -1n;
for await (const message of reader.readMessages({ validateCrcs: true })) {
  const topic = reader.channelsById.get(message.channelId).topic;
  JSON.parse(decoder.decode(message.data));
  messages[topic] = (messages[topic] ?? 0) + 1;
  if (message.logTime < previous) fail("messages out of log-time order");
  previous = message.logTime;
  firstLogTime ??= message.logTime;
}
const metadata = [];
for await (const record of reader.readMetadata()) metadata.push(record.name);
await handle.close();

// The same file as a stream: every record, with the data-section CRC checked.
const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
stream.append(await readFile(path));
let streamed = 0;
for (let record; (record = stream.nextRecord()); ) {
  if (record.type === "Message") streamed += 1;
}
if (!stream.done()) fail("the stream reader did not reach the end of the file");
const total = Object.values(messages).reduce((a, b) => a + b, 0);
if (streamed !== total) fail(`indexed reader saw ${total} messages, stream reader ${streamed}`);
if (reader.statistics && Number(reader.statistics.messageCount) !== total)
  fail(`statistics say ${reader.statistics.messageCount} messages, the chunks hold ${total}`);

process.stdout.write(
  JSON.stringify({
    messages,
    schemas,
    channelMetadata,
    metadata: metadata.sort(),
    firstLogTime: firstLogTime === undefined ? null : firstLogTime.toString(),
    chunkCompression: [...new Set(reader.chunkIndexes.map((c) => c.compression))],
    library: reader.header.library,
  }) + "\n",
);
