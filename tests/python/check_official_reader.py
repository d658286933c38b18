"""Reads an MCAP file written by LogWriter with the official Python reader and protobuf decoder.

Usage: check_official_reader.py FILE EXPECTED_TOTAL
Checks the summary statistics, that every message decodes, per-topic counts and sequences, log
time order via the index, and a few field values; prints per-topic counts as JSON.
"""

import json
import sys
from collections import Counter

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main() -> None:
    path, expected_total = sys.argv[1], int(sys.argv[2])
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, "no summary/statistics"
        assert summary.statistics.message_count == expected_total, summary.statistics
        assert summary.chunk_indexes, "no chunk indexes"
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        counts = Counter()
        last_time = -1
        seqs = {}
        first_pose = None
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            assert message.log_time >= last_time, "not in log-time order"
            last_time = message.log_time
            counts[channel.topic] += 1
            seqs.setdefault(channel.topic, []).append(message.sequence)
            if schema.name == "foxglove.PoseInFrame" and first_pose is None:
                first_pose = decoded
            if schema.name == "foxglove.CompressedImage":
                assert decoded.format == "jpeg", decoded.format
        assert sum(counts.values()) == expected_total, counts
        for topic, s in seqs.items():
            assert sorted(s) == list(range(len(s))), (topic, s)
        assert first_pose is not None
        assert first_pose.frame_id == "map", first_pose.frame_id
        assert abs(first_pose.pose.position.x - 1.5) < 1e-12, first_pose.pose.position
        print(json.dumps(dict(sorted(counts.items()))))


if __name__ == "__main__":
    main()
