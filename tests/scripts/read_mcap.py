#!/usr/bin/env python3
"""Reads a cel recording with the `mcap` package (PyPI), independently of our writer, and
prints what it found as JSON: per topic its schema, encoding and message count, whether the
file was complete (summary and footer), and the first camera image decoded through its
protobuf schema (`mcap-protobuf-support`), and the names of the attached files.

    python3 tests/scripts/read_mcap.py RUN.mcap

A file cut short (a recorder killed with SIGKILL) is read linearly up to its last whole chunk.
"""
import json
import sys

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory


def main(path):
    schemas, channels, counts = {}, {}, {}
    complete, error = False, None
    first_image = None
    attachments = []
    decoders = DecoderFactory()
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels[rec.channel_id]
                    counts[ch.topic] = counts.get(ch.topic, 0) + 1
                    if ch.topic == "/camera/image" and first_image is None:
                        schema = schemas[ch.schema_id]
                        decode = decoders.decoder_for(ch.message_encoding, schema)
                        img = decode(rec.data)
                        first_image = {
                            "width": img.width,
                            "height": img.height,
                            "encoding": img.encoding,
                            "step": img.step,
                            "bytes": len(img.data),
                            "nonzero": sum(1 for b in img.data[:: 97] if b),
                        }
                elif isinstance(rec, Attachment):
                    attachments.append(rec.name)
                elif type(rec).__name__ == "Footer":
                    complete = True
        except (McapError, EOFError, ValueError) as e:
            error = f"{type(e).__name__}: {e}"
    topics = {
        ch.topic: {
            "schema": schemas[ch.schema_id].name if ch.schema_id in schemas else None,
            "encoding": ch.message_encoding,
            "messages": counts.get(ch.topic, 0),
        }
        for ch in channels.values()
    }
    print(json.dumps({"complete": complete, "error": error, "topics": topics,
                      "first_image": first_image, "attachments": attachments}))


if __name__ == "__main__":
    main(sys.argv[1])
