// Reads an MCAP file written by swabd with the independent TypeScript implementation
// (@mcap/core, @mcap/nodejs, @mcap/support) and checks it: message counts per channel against
// the statistics, log times in order (indexed reader and raw file order), every message valid
// JSON that validates against its channel's JSON Schema (ajv, draft 2020-12), metadata names.
// Usage: node tests/node/read.mjs FILE.mcap   -> prints a JSON summary; exit code 1 on errors.
import { open, readFile } from "node:fs/promises";

import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import Ajv2020 from "ajv/dist/2020.js";

const file = process.argv[2];
if (!file) {
  console.error("usage: node read.mjs FILE.mcap");
  process.exit(2);
}

const errors = [];
const fail = (text) => {
  if (errors.length < 20) errors.push(text);
};
const decompressHandlers = await loadDecompressHandlers();
const decoder = new TextDecoder();

// 1. The indexed reader (summary, chunk and message indexes).
const handle = await open(file, "r");
const reader = await McapIndexedReader.Initialize({
  readable: new FileHandleReadable(handle),
  decompressHandlers,
});

const ajv = new Ajv2020({ strict: false, allErrors: true });
const validators = new Map();
for (const [id, schema] of reader.schemasById) {
  if (schema.encoding !== "jsonschema") {
    fail(`schema ${schema.name}: encoding ${schema.encoding}, expected jsonschema`);
    continue;
  }
  try {
    validators.set(id, ajv.compile(JSON.parse(decoder.decode(schema.data))));
  } catch (err) {
    fail(`schema ${schema.name}: does not compile: ${err.message}`);
  }
}

const channels = {};
for (const channel of reader.channelsById.values()) {
  const schema = reader.schemasById.get(channel.schemaId);
  channels[channel.topic] = {
    id: channel.id,
    schema: schema ? schema.name : "",
    message_encoding: channel.messageEncoding,
    count: 0,
    invalid: 0,
    first_log_time: null,
    last_log_time: null,
  };
  if (channel.messageEncoding !== "json") {
    fail(`${channel.topic}: message encoding ${channel.messageEncoding}, expected json`);
  }
}
const byId = new Map(Object.values(channels).map((c) => [c.id, c]));

let messages = 0;
let previous = -1n;
let ordered = true;
for await (const message of reader.readMessages({ validateCrcs: true })) {
  messages += 1;
  const entry = byId.get(message.channelId);
  const topic = reader.channelsById.get(message.channelId).topic;
  entry.count += 1;
  if (message.logTime < previous) {
    ordered = false;
    fail(`${topic}: log time ${message.logTime} after ${previous}`);
  }
  previous = message.logTime;
  entry.first_log_time ??= message.logTime.toString();
  entry.last_log_time = message.logTime.toString();
  let value;
  try {
    value = JSON.parse(decoder.decode(message.data));
  } catch (err) {
    entry.invalid += 1;
    fail(`${topic} seq ${message.sequence}: not JSON: ${err.message}`);
    continue;
  }
  const validate = validators.get(reader.channelsById.get(message.channelId).schemaId);
  if (validate && !validate(value)) {
    entry.invalid += 1;
    fail(`${topic} seq ${message.sequence}: ${ajv.errorsText(validate.errors)}`);
  }
}

const statistics = reader.statistics;
let statisticsMatch = statistics !== undefined && statistics.messageCount === BigInt(messages);
if (statistics) {
  for (const [id, count] of statistics.channelMessageCounts) {
    if (byId.get(id)?.count !== Number(count)) statisticsMatch = false;
  }
}
if (!statisticsMatch) fail("message counts differ from the statistics record");

const metadata = [];
for await (const record of reader.readMetadata()) metadata.push(record.name);
await handle.close();

// 2. A plain sequential pass over the bytes: the file order of the log times.
let fileOrderSorted = true;
let streamMessages = 0;
let last = -1n;
const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
stream.append(await readFile(file));
for (let record; (record = stream.nextRecord()); ) {
  if (record.type === "Message") {
    streamMessages += 1;
    if (record.logTime < last) fileOrderSorted = false;
    last = record.logTime;
  }
}
if (!stream.done()) fail("stream reader: file does not end with a footer");
if (streamMessages !== messages) fail(`stream reader read ${streamMessages} messages`);

const summary = {
  file,
  library: reader.header.library,
  messages,
  stream_messages: streamMessages,
  chunks: reader.chunkIndexes.length,
  log_time_ordered: ordered,
  file_order_sorted: fileOrderSorted,
  statistics_match: statisticsMatch,
  metadata,
  channels,
  errors,
  ok: errors.length === 0,
};
console.log(JSON.stringify(summary, null, 2));
process.exit(errors.length === 0 ? 0 : 1);
