#!/usr/bin/env node
// Independent reader for usview MCAP files with Foxglove's own JavaScript stack (used by
// tests/foxglove.rs): `@mcap/core` (stream and indexed readers, CRCs validated) and
// `@mcap/support` (zstd/lz4 decompression, protobuf types built from the embedded descriptors with
// protobufjs, as the Foxglove viewer does). No usview code.
//
// Prints one JSON object: message counts per topic from the stream reader, from the indexed
// reader and from the Statistics record; schema name / encoding / message encoding per topic;
// decode errors; protobuf messages whose `timestamp` (and, for /scene, the entities' and
// deletions' timestamps) differ from the log time; JSON messages with an integer literal beyond
// 2^53 (which JavaScript rounds); the seeds of /dataset/sample and /episode as read by JavaScript;
// /scene entity ids; the /us/labels_rgb encodings.
//
// Usage: read_mcap_node.cjs NODE_MODULES_DIR FILE.mcap
"use strict";
const fs = require("node:fs");
const path = require("node:path");
const { createRequire } = require("node:module");

async function main() {
  const [modulesDir, file] = process.argv.slice(2);
  if (!modulesDir || !file) {
    throw new Error("usage: read_mcap_node.cjs NODE_MODULES_DIR FILE.mcap");
  }
  const req = createRequire(path.join(path.resolve(modulesDir), "_"));
  const { McapIndexedReader, McapStreamReader } = req("@mcap/core");
  const { loadDecompressHandlers, protobufFromBinaryDescriptor } = req("@mcap/support");
  const decompressHandlers = await loadDecompressHandlers();
  const bytes = new Uint8Array(fs.readFileSync(file));

  const out = {
    counts: {},
    indexed_counts: {},
    statistics_counts: {},
    statistics_message_count: null,
    schemas: {},
    decode_errors: [],
    decoded: 0,
    timestamp_mismatches: [],
    unsafe_integer_messages: 0,
    seeds: { render_seed: [], phantom_seed: [], episode_render_seed: [] },
    seed_types: [],
    scene_entities: {},
    labels_rgb_encodings: [],
  };
  const seedTypes = new Set();
  const schemasById = new Map();
  const channelsById = new Map();
  const types = new Map();
  const bigintOf = (t) => BigInt(t.seconds ?? 0) * 1000000000n + BigInt(t.nanos ?? 0);
  const checkStamp = (topic, logTime, t, what) => {
    if (!t || bigintOf(t) !== logTime) {
      out.timestamp_mismatches.push(`${topic} ${what} at ${logTime}`);
    }
  };

  // Stream reader: every record in file order, chunk CRCs validated.
  const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  stream.append(bytes);
  for (let rec; (rec = stream.nextRecord()); ) {
    if (rec.type === "Schema") schemasById.set(rec.id, rec);
    if (rec.type === "Channel") {
      channelsById.set(rec.id, rec);
      const s = schemasById.get(rec.schemaId);
      out.schemas[rec.topic] = [s ? s.name : "", s ? s.encoding : "", rec.messageEncoding];
    }
    if (rec.type !== "Message") continue;
    const ch = channelsById.get(rec.channelId);
    const topic = ch.topic;
    out.counts[topic] = (out.counts[topic] ?? 0) + 1;
    const schema = schemasById.get(ch.schemaId);
    try {
      if (ch.messageEncoding === "json") {
        const text = new TextDecoder().decode(rec.data);
        if (/[:\[,]\s*-?\d{16,}/.test(text)) out.unsafe_integer_messages += 1;
        const v = JSON.parse(text);
        if (topic === "/dataset/sample" || topic === "/episode") {
          for (const k of ["render_seed", "phantom_seed"]) {
            if (k in v) seedTypes.add(`${topic}.${k}:${typeof v[k]}`);
          }
          if (topic === "/dataset/sample") {
            out.seeds.render_seed.push(v.render_seed);
            if ("phantom_seed" in v) out.seeds.phantom_seed.push(v.phantom_seed);
          } else {
            out.seeds.episode_render_seed.push(v.render_seed);
          }
        }
      } else if (ch.messageEncoding === "protobuf") {
        let type = types.get(schema.id);
        if (!type) {
          type = protobufFromBinaryDescriptor(schema.data).lookupType(schema.name);
          types.set(schema.id, type);
        }
        const m = type.toObject(type.decode(rec.data), { longs: String, defaults: true });
        if (topic === "/scene") {
          for (const e of m.entities) {
            out.scene_entities[e.id] = (out.scene_entities[e.id] ?? 0) + 1;
            checkStamp(topic, rec.logTime, e.timestamp, `entity ${e.id}`);
            for (const t of e.triangles) {
              if (t.colors.length > 0 && t.colors.length !== t.points.length) {
                out.decode_errors.push(`${topic}: ${t.colors.length} colours for ${t.points.length} points`);
              }
            }
          }
          for (const d of m.deletions) checkStamp(topic, rec.logTime, d.timestamp, "deletion");
        } else {
          checkStamp(topic, rec.logTime, m.timestamp, "message");
        }
        if (topic === "/us/labels_rgb" && !out.labels_rgb_encodings.includes(m.encoding)) {
          out.labels_rgb_encodings.push(m.encoding);
        }
      } else {
        throw new Error(`unknown message encoding ${ch.messageEncoding}`);
      }
      out.decoded += 1;
    } catch (e) {
      out.decode_errors.push(`${topic}: ${e.message}`);
    }
  }
  if (!stream.done()) out.decode_errors.push(`stream reader: ${stream.bytesRemaining()} bytes left over`);

  // Indexed reader (what the viewer uses on a whole file): summary, statistics, messages by index.
  const readable = {
    size: async () => BigInt(bytes.length),
    read: async (offset, length) => bytes.subarray(Number(offset), Number(offset + length)),
  };
  const indexed = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  for await (const m of indexed.readMessages({ validateCrcs: true })) {
    const topic = indexed.channelsById.get(m.channelId).topic;
    out.indexed_counts[topic] = (out.indexed_counts[topic] ?? 0) + 1;
  }
  if (indexed.statistics) {
    out.statistics_message_count = Number(indexed.statistics.messageCount);
    for (const [id, n] of indexed.statistics.channelMessageCounts) {
      out.statistics_counts[indexed.channelsById.get(id).topic] = Number(n);
    }
  }
  out.seed_types = [...seedTypes].sort();
  console.log(JSON.stringify(out));
}

main().catch((e) => {
  console.error(`read_mcap_node: ${e.stack || e}`);
  process.exit(1);
});
