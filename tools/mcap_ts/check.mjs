// Reads a dmarl recording with @mcap/core (the MCAP library of Foxglove's app) and
// protobufjs, knowing nothing of dmarl, and prints what it found as one JSON object:
// every chunk, attachment and the data section checked against their CRCs, every message
// decoded with the schema embedded in the file (and encoded again to the same length),
// Foxglove's well-known messages checked for what the app needs to show them.
// Exit 0: no problem found; 1: "problems" lists them (or the error that stopped the read).
//
//   npm ci --prefix tools/mcap_ts && node tools/mcap_ts/check.mjs FILE.mcap [--steps]
//
// --steps adds "steps": every dmarl.Step as decoded here (drone, episode, step, action,
// reward), for comparing with what dmarl's own reader says (tests/test_foxglove.py).
import { readFileSync } from "node:fs";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import protobuf from "protobufjs";
import "protobufjs/ext/descriptor.js";
import { decompress } from "fzstd";

const path = process.argv[2];
const withSteps = process.argv.includes("--steps");
const problems = [];
const steps = [];
process.on("uncaughtException", (e) => {
  console.log(JSON.stringify({ problems: [...problems, `read stopped: ${e.message}`] }));
  process.exit(1);
});
process.on("unhandledRejection", (e) => {
  console.log(JSON.stringify({ problems: [...problems, `read stopped: ${e?.message ?? e}`] }));
  process.exit(1);
});
const bytes = new Uint8Array(readFileSync(path));
const decompressHandlers = {
  zstd: (buf, size) => decompress(buf, new Uint8Array(Number(size))),
};

// CRC-32 (IEEE), written here so that the check does not trust any other library's.
const TABLE = new Uint32Array(256);
for (let n = 0; n < 256; n++) {
  let c = n;
  for (let k = 0; k < 8; k++) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
  TABLE[n] = c >>> 0;
}
function crc32(data) {
  let c = 0xffffffff;
  for (let i = 0; i < data.length; i++) c = TABLE[(c ^ data[i]) & 0xff] ^ (c >>> 8);
  return (c ^ 0xffffffff) >>> 0;
}

// 1. The whole file as a stream, every chunk CRC checked; it must end in a valid footer.
const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
stream.append(bytes);
const streamCounts = {};
let dataEnd;
let streamMessages = 0;
for (let rec; (rec = stream.nextRecord()); ) {
  if (rec.type === "Message") {
    streamMessages++;
    streamCounts[rec.channelId] = (streamCounts[rec.channelId] ?? 0) + 1;
  } else if (rec.type === "DataEnd") {
    dataEnd = rec;
  }
}
if (!stream.done()) problems.push("the stream reader did not reach a valid footer");

// 2. As Foxglove opens a local file: from the summary, through the indexes.
const readable = {
  size: async () => BigInt(bytes.length),
  read: async (offset, size) => bytes.subarray(Number(offset), Number(offset + size)),
};
const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
if (dataEnd && reader.dataEndOffset !== undefined) {
  const computed = crc32(bytes.subarray(0, Number(reader.dataEndOffset)));
  if (dataEnd.dataSectionCrc !== 0 && computed !== dataEnd.dataSectionCrc)
    problems.push(`data section CRC ${dataEnd.dataSectionCrc} != computed ${computed}`);
}

const types = new Map();
for (const [id, schema] of reader.schemasById) {
  if (schema.encoding !== "protobuf") problems.push(`schema ${schema.name}: encoding ${schema.encoding}`);
  const root = protobuf.Root.fromDescriptor(schema.data);
  types.set(id, root.lookupType(schema.name));
}

const topics = {};
let messages = 0;
let lastTime = -1n;
for await (const msg of reader.readMessages({ validateCrcs: true })) {
  messages++;
  const channel = reader.channelsById.get(msg.channelId);
  const schema = reader.schemasById.get(channel.schemaId);
  if (channel.messageEncoding !== "protobuf") problems.push(`${channel.topic}: encoding ${channel.messageEncoding}`);
  if (msg.logTime < lastTime) problems.push(`${channel.topic}: log time goes back`);
  lastTime = msg.logTime;
  const type = types.get(channel.schemaId);
  const decoded = type.decode(msg.data);
  const again = type.encode(decoded).finish();
  if (again.length !== msg.data.length) problems.push(`${channel.topic}: re-encoded ${again.length} != ${msg.data.length} bytes`);
  const t = (topics[channel.topic] ??= { schema: schema.name, count: 0 });
  t.count++;
  const o = type.toObject(decoded, { longs: String, defaults: true });
  const stamp = o.timestamp ? BigInt(o.timestamp.seconds) * 1000000000n + BigInt(o.timestamp.nanos) : null;
  if (schema.name.startsWith("foxglove.") && stamp !== msg.logTime)
    problems.push(`${channel.topic}: timestamp ${stamp} != log time ${msg.logTime}`);
  if (withSteps && schema.name === "dmarl.Step")
    steps.push({ drone: channel.topic.split("/")[1], episode: Number(o.episode), step: Number(o.step), action: Number(o.action), reward: o.reward });
  if (schema.name === "foxglove.CompressedImage") {
    const d = decoded.data;
    if (o.format !== "jpeg" || d[0] !== 0xff || d[1] !== 0xd8 || d[d.length - 2] !== 0xff || d[d.length - 1] !== 0xd9)
      problems.push(`${channel.topic}: not a whole JPEG (format ${o.format})`);
    t.frame_id = o.frame_id;
  } else if (schema.name === "foxglove.CameraCalibration") {
    if (o.K.length !== 9 || o.P.length !== 12 || o.R.length !== 9 || !(o.width > 0 && o.height > 0))
      problems.push(`${channel.topic}: calibration K ${o.K.length} P ${o.P.length} R ${o.R.length} ${o.width}x${o.height}`);
    t.size = `${o.width}x${o.height}`;
  } else if (schema.name === "foxglove.PoseInFrame" || schema.name === "foxglove.FrameTransform") {
    const q = schema.name === "foxglove.PoseInFrame" ? o.pose.orientation : o.rotation;
    const norm = Math.hypot(q.x, q.y, q.z, q.w);
    if (Math.abs(norm - 1) > 1e-9) problems.push(`${channel.topic}: quaternion norm ${norm}`);
    if (schema.name === "foxglove.FrameTransform") t.frames = `${o.parent_frame_id} -> ${o.child_frame_id}`;
  } else if (schema.name === "foxglove.Grid") {
    const rows = o.data.length / o.row_stride;
    if (!Number.isInteger(rows) || o.column_count * o.cell_stride > o.row_stride || o.fields.length === 0)
      problems.push(`${channel.topic}: grid of ${o.data.length} bytes, row stride ${o.row_stride}`);
    for (const f of o.fields)
      if (f.offset + 4 > o.cell_stride) problems.push(`${channel.topic}: field ${f.name} at ${f.offset} past the cell`);
    t.grid = `${rows}x${o.column_count}, fields ${o.fields.map((f) => `${f.name}@${f.offset}`).join(" ")}, frame ${o.frame_id}`;
  }
}

const stats = reader.statistics;
if (stats && BigInt(messages) !== stats.messageCount) problems.push(`read ${messages} messages, statistics say ${stats.messageCount}`);
if (messages !== streamMessages) problems.push(`indexed read ${messages} messages, stream read ${streamMessages}`);
if (stats) {
  for (const [id, n] of stats.channelMessageCounts) {
    if (BigInt(streamCounts[id] ?? 0) !== n) problems.push(`channel ${id}: statistics ${n}, stream ${streamCounts[id] ?? 0}`);
  }
}
const metadata = [];
for await (const m of reader.readMetadata()) metadata.push({ name: m.name, keys: [...m.metadata.keys()].sort() });
const attachments = [];
for await (const a of reader.readAttachments({ validateCrcs: true }))
  attachments.push({ name: a.name, mediaType: a.mediaType, bytes: a.data.length });

const out = { library: reader.header.library, messages, topics, metadata, attachments, problems };
if (withSteps) out.steps = steps;
console.log(JSON.stringify(out, null, 1));
process.exitCode = problems.length ? 1 : 0;
