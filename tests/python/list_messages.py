"""Lists every message of an MCAP file with the official Python reader, decoding each with
the protobuf decoder (or, for dmdflow's own JSON topics, `json`), as JSON lines: topic,
schema name, log time, sequence.

Usage: list_messages.py FILE
"""

import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


class JsonDecoderFactory:
    """The reader ships no JSON decoder; a message that is not JSON still fails here."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def main() -> None:
    with open(sys.argv[1], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            print(json.dumps({
                "topic": channel.topic,
                "schema": schema.name,
                "log_time": message.log_time,
                "sequence": message.sequence,
                "frame_id": getattr(decoded, "frame_id", ""),
            }))


if __name__ == "__main__":
    main()
