#!/usr/bin/env python3
"""Independent reader for usview acquisition runs (used by tests/acquire.rs).

Decodes a run MCAP with the PyPI `mcap` reader and `mcap-protobuf-support` (no usview code) and
prints one JSON object: message counts and schema names per topic, the `usview` metadata
record's keys and command, per-episode frame counts from /rl/step, the decoded /episode records,
the first /rl/step record, the number of /seg/annotations outlines, the /scene entity ids and
heart triangle counts, the /tf frame pairs, and whether the sequence numbers of each frame agree
across topics.

Usage: read_run.py RUN.mcap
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
    steps_per_episode = Counter()
    episodes = []
    first_step = None
    outlines = 0
    scene_ids = set()
    heart_triangles = 0
    tf_pairs = set()
    image_sizes = set()
    frames_by_topic = defaultdict(set)
    actions = Counter()
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            topic = channel.topic
            counts[topic] += 1
            schemas[topic] = schema.name if schema else ""
            frames_by_topic[topic].add(message.sequence)
            if topic == "/us/image":
                px = np.frombuffer(decoded.data, dtype=np.uint8)
                assert px.size == decoded.step * decoded.height
                image_sizes.add((decoded.width, decoded.height, decoded.encoding))
            elif topic == "/rl/step":
                steps_per_episode[decoded["episode"]] += 1
                actions[str(decoded.get("action"))] += 1  # absent on the stop frame
                assert decoded["frame"] == message.sequence, (decoded["frame"], message.sequence)
                assert len(decoded["q_values"]) in (0, 7)
                if first_step is None:
                    first_step = decoded
            elif topic == "/episode":
                episodes.append(decoded)
            elif topic == "/seg/annotations":
                outlines += len(decoded.points)
            elif topic == "/scene":
                for e in decoded.entities:
                    scene_ids.add(e.id)
                    if e.id == "heart":
                        heart_triangles += sum(len(t.indices) // 3 for t in e.triangles)
            elif topic == "/tf":
                tf_pairs.add((decoded.parent_frame_id, decoded.child_frame_id))
    usview = metadata.get("usview", {})
    per_frame = ["/us/image", "/us/labels", "/seg/annotations", "/anatomy/features", "/rl/step", "/probe/pose"]
    aligned = all(frames_by_topic[t] == frames_by_topic["/us/image"] for t in per_frame if t in counts)
    print(
        json.dumps(
            {
                "counts": counts,
                "schemas": schemas,
                "metadata_keys": sorted(usview.keys()),
                "command": usview.get("command"),
                "config": json.loads(usview.get("config", "null")),
                "steps_per_episode": {str(k): v for k, v in sorted(steps_per_episode.items())},
                "episodes": episodes,
                "first_step": first_step,
                "outlines": outlines,
                "scene_ids": sorted(scene_ids),
                "heart_triangles": heart_triangles,
                "tf_pairs": sorted(list(p) for p in tf_pairs),
                "image_sizes": sorted(list(s) for s in image_sizes),
                "frames_aligned": aligned,
                "actions": actions,
            }
        )
    )


if __name__ == "__main__":
    main(sys.argv[1])
