// Reads an MCAP file with @mcap/core (the official TypeScript reader: CRCs validated) and decodes
// every protobuf message with protobufjs from the file's own FileDescriptorSet, as Foxglove does.
// Prints JSON: message counts per topic, and the decoded messages of the first `limit` states.
// Usage: node read_mcap.cjs FILE [limit]
"use strict";
const fs = require("fs");
const { McapIndexedReader } = require("@mcap/core");
const { decompress } = require("fzstd");
const protobuf = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");

async function main() {
  const [file, limitArg] = process.argv.slice(2);
  const limit = Number(limitArg || 3);
  const bytes = fs.readFileSync(file);
  const readable = {
    size: async () => BigInt(bytes.length),
    read: async (offset, length) => bytes.subarray(Number(offset), Number(offset + length)),
  };
  const reader = await McapIndexedReader.Initialize({
    readable,
    decompressHandlers: { zstd: (data, size) => decompress(data, new Uint8Array(Number(size))) },
  });
  const types = new Map();
  for (const [id, schema] of reader.schemasById) {
    if (schema.encoding !== "protobuf") throw new Error(`schema ${schema.name}: ${schema.encoding}`);
    const set = descriptor.FileDescriptorSet.decode(schema.data);
    types.set(id, protobuf.Root.fromDescriptor(set).lookupType(schema.name));
  }
  const counts = {};
  const first = [];
  for await (const msg of reader.readMessages({ validateCrcs: true })) {
    const channel = reader.channelsById.get(msg.channelId);
    const type = types.get(channel.schemaId);
    const decoded = type.toObject(type.decode(msg.data), { longs: Number, bytes: String, defaults: true });
    counts[channel.topic] = (counts[channel.topic] || 0) + 1;
    if (first.length < 5 * limit) first.push({ topic: channel.topic, schema: type.fullName, logTime: Number(msg.logTime), message: decoded });
  }
  process.stdout.write(JSON.stringify({ counts, first }));
}

main().catch((err) => { console.error(err); process.exit(1); });
