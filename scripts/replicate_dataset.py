#!/usr/bin/env python3
"""Writes a large ctdg dataset by replicating a shipped one, for end-to-end timings on a
machine where a file of a million transitions is too large to carry (the GPU check).

Copy k of the source's transitions gets `index + k * n`, `episode + k * (max episode + 1)` and
`log_time + k * (time span + dt)`, so the result keeps the contract's dense indices, distinct
episodes and time order; every other field is kept byte for byte. The source's schema, channel
and metadata records are copied, plus a `ctdg.replication` record saying how it was made.

Needs only the `mcap` package (and `zstandard` for zstd chunks, as the shipped files use): the
protobuf messages are edited on the wire, so no protobuf runtime of a given version is needed.
Numeric states only: image datasets name frames by id and would need their frames renumbered.

Usage: replicate_dataset.py SOURCE.mcap OUTPUT.mcap --transitions N
"""
import argparse
import os
import sys
import time

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

TRANSITIONS = "/ctdg/transitions"


def varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def read_varint(data: bytes, pos: int):
    value = shift = 0
    while True:
        if pos >= len(data):
            raise ValueError("truncated varint")
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, pos
        shift += 7


def split_transition(data: bytes):
    """(index, episode, the other fields' bytes) of one encoded ctdg.Transition."""
    index = episode = 0
    rest = bytearray()
    pos = 0
    while pos < len(data):
        start = pos
        key, pos = read_varint(data, pos)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = read_varint(data, pos)
        elif wire == 1:
            pos += 8
        elif wire == 2:
            length, pos = read_varint(data, pos)
            pos += length
        elif wire == 5:
            pos += 4
        else:
            raise ValueError(f"wire type {wire} of field {field} is not in ctdg.Transition")
        if pos > len(data):
            raise ValueError("truncated field")
        if field == 1 and wire == 0:
            index = value
        elif field == 2 and wire == 0:
            episode = value
        elif field in (6, 7):  # state_frames, next_frame_id
            raise SystemExit("image datasets are not supported: their frame ids would need renumbering")
        else:
            rest += data[start:pos]
    return index, episode, bytes(rest)


def field_varint(field: int, value: int) -> bytes:
    # proto3 leaves zeros off the wire.
    return varint(field << 3) + varint(value) if value else b""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source")
    parser.add_argument("output")
    parser.add_argument("--transitions", type=int, default=1_000_000, help="at least this many (whole copies)")
    args = parser.parse_args()
    began = time.monotonic()

    with open(args.source, "rb") as f:
        reader = make_reader(f)
        profile = reader.get_header().profile
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        f.seek(0)
        reader = make_reader(f)
        rows = []
        schema = channel = None
        for s, c, m in reader.iter_messages():
            if c.topic != TRANSITIONS:
                raise SystemExit(f"{args.source}: a message on `{c.topic}`; only `{TRANSITIONS}` is replicated")
            schema, channel = s, c
            index, episode, rest = split_transition(m.data)
            rows.append((m.log_time, m.publish_time, index, episode, rest))
    if not rows:
        raise SystemExit(f"{args.source}: no `{TRANSITIONS}` messages")
    record = dict(metadata).get("ctdg.dataset", {})
    dt_ns = int(float(record.get("dt", "0")) * 1e9)
    n = len(rows)
    copies = -(-args.transitions // n)
    episodes = max(r[3] for r in rows) + 1
    t0, t1 = min(r[0] for r in rows), max(r[0] for r in rows)
    period = t1 - t0 + max(dt_ns, 1)

    partial = args.output + ".partial"
    with open(partial, "wb") as out:
        writer = Writer(out, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        writer.start(profile=profile, library="ctdg replicate_dataset.py")
        schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
        channel_id = writer.register_channel(TRANSITIONS, channel.message_encoding, schema_id, dict(channel.metadata))
        sequence = 0
        for k in range(copies):
            shift = k * period
            for log_time, publish_time, index, episode, rest in rows:
                data = field_varint(1, index + k * n) + field_varint(2, episode + k * episodes) + rest
                writer.add_message(channel_id, log_time + shift, data, publish_time + shift, sequence)
                sequence += 1
        for name, values in metadata:
            writer.add_metadata(name, values)
        writer.add_metadata(
            "ctdg.replication",
            {"source": os.path.basename(args.source), "copies": str(copies), "transitions": str(copies * n)},
        )
        writer.finish()
    os.replace(partial, args.output)
    print(
        f"wrote {args.output}: {copies * n} transitions ({copies} copies of {n} from {args.source}), "
        f"{os.path.getsize(args.output) / 1e6:.1f} MB in {time.monotonic() - began:.1f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
