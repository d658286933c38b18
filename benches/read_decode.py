"""Read + decode baseline for benches/read_decode.rs: every JPEG on a topic of an MCAP file,
read with the official Python `mcap` reader and decoded to RGB with Pillow.

Also Pillow's decode alone (libjpeg-turbo), over the same JPEGs read beforehand: the codec
the peer's read + decode is bounded by.

Usage: read_decode.py FILE TOPIC REPEATS  -> prints frames per second as JSON
"""

import io
import json
import sys
import time

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image


def main() -> None:
    path, topic, repeats = sys.argv[1], sys.argv[2], int(sys.argv[3])
    frames = 0
    started = time.perf_counter()
    for _ in range(repeats):
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, _, _, decoded in reader.iter_decoded_messages(topics=[topic], log_time_order=True):
                image = Image.open(io.BytesIO(decoded.data)).convert("RGB")
                image.load()
                frames += 1
    elapsed = time.perf_counter() - started
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        jpegs = [d.data for _, _, _, d in reader.iter_decoded_messages(topics=[topic])]
    started = time.perf_counter()
    for _ in range(repeats):
        for data in jpegs:
            Image.open(io.BytesIO(data)).convert("RGB").load()
    decode_elapsed = time.perf_counter() - started
    print(
        json.dumps(
            {
                "frames": frames,
                "seconds": elapsed,
                "fps": frames / elapsed,
                "decode_fps": repeats * len(jpegs) / decode_elapsed,
            }
        )
    )


if __name__ == "__main__":
    main()
