#!/usr/bin/env python3
"""Independent reader for usview MCAP files (used by tests/mcap_python.rs).

Decodes a file with the PyPI `mcap` reader and `mcap-protobuf-support` (no usview code) and
prints one JSON object: message counts per topic, schema names and encodings per topic, the image
sizes and encodings seen, the sequence (frame index) and log_time ranges, the decoded first
/probe/pose and /dataset/sample, and the `usview` metadata record.

Usage: read_mcap.py FILE.mcap
"""
import json
import sys
from collections import Counter, defaultdict

import numpy as np
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


class JsonDecoderFactory(McapDecoderFactory):
    """Decodes channels with message encoding `json`."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding == "json":
            return lambda data: json.loads(data)
        return None


def main(path: str) -> None:
    counts = Counter()
    schemas = {}
    image_sizes = defaultdict(set)
    sequences = defaultdict(set)
    log_times = []
    first = {}
    label_values = set()
    timestamps_match = True
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            topic = channel.topic
            counts[topic] += 1
            schemas[topic] = [schema.name if schema else "", schema.encoding if schema else "", channel.message_encoding]
            sequences[topic].add(message.sequence)
            log_times.append(message.log_time)
            if topic in ("/us/image", "/us/labels"):
                px = np.frombuffer(decoded.data, dtype=np.uint8)
                assert px.size == decoded.step * decoded.height, (px.size, decoded.step, decoded.height)
                image_sizes[topic].add((decoded.width, decoded.height, decoded.encoding))
                if topic == "/us/labels":
                    label_values.update(int(v) for v in np.unique(px))
            if hasattr(decoded, "timestamp") and not isinstance(decoded, dict):
                ts = decoded.timestamp.seconds * 1_000_000_000 + decoded.timestamp.nanos
                timestamps_match &= ts == message.log_time
            if topic not in first:
                if topic == "/probe/pose":
                    p = decoded.pose
                    first[topic] = {
                        "frame_id": decoded.frame_id,
                        "position": [p.position.x, p.position.y, p.position.z],
                        "orientation": [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w],
                    }
                elif topic == "/tf":
                    first[topic] = {"parent": decoded.parent_frame_id, "child": decoded.child_frame_id}
                elif isinstance(decoded, dict):
                    first[topic] = decoded
    out = {
        "counts": dict(counts),
        "schemas": schemas,
        "image_sizes": {t: sorted(list(s)) for t, s in image_sizes.items()},
        "frames": {t: [min(s), max(s), len(s)] for t, s in sequences.items()},
        "log_time_range": [min(log_times), max(log_times)] if log_times else None,
        "timestamps_match_log_time": timestamps_match,
        "label_values": sorted(label_values),
        "first": first,
        "metadata": metadata,
    }
    print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: read_mcap.py FILE.mcap")
    main(sys.argv[1])
