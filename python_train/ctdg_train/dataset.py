"""The contract's dataset (CONTRACT.md §1): one MCAP file of protobuf `ctdg.Transition` messages.

The writer makes exactly the layout of §1.1-§1.3. The reader accepts any file made by that
page: it walks every record in one pass (so it needs neither a summary section nor indexes,
and any chunking; compression none, zstd or lz4, of one frame or several), keeps
the `ctdg.dataset` metadata, the `/ctdg/transitions` messages and the generated ones of
`/ctdg/counterfactuals` (§1.4, written by `ctdg-infer augment`), on request the image frames
of `/ctdg/frames` and `/ctdg/counterfactual_frames` (§1.3, frames.py), and ignores everything else.
"""

from __future__ import annotations

import fcntl
import math
import os
import re
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import lz4.frame
import numpy as np
import zstandard
from google.protobuf import descriptor_pb2
from google.protobuf.message import DecodeError
from google.protobuf.unknown_fields import UnknownFieldSet
from mcap.exceptions import InvalidMagic, UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, DataEnd, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from . import FORMAT_VERSION
from . import ctdg_pb2, frames as framing

METADATA_NAME = "ctdg.dataset"
TRANSITIONS_TOPIC = "/ctdg/transitions"
COUNTERFACTUALS_TOPIC = "/ctdg/counterfactuals"
SCHEMA_NAME = "ctdg.Transition"
# The most floats one model row may hold (ctdg-infer's `contract::MAX_ROW_FLOATS`): the state's
# frames, the next frame, both actions, the reward and termination.
MAX_ROW_FLOATS = 2 ** 31
REQUIRED_KEYS = ("format_version", "env", "state_kind", "stack_len", "action_space", "noise", "dt")


# The datasets this process has read, as (device, inode): the sweep of stale temporary files
# (`remove_stale_partials`) keeps them whatever their name, as ctdg-infer keeps a run's inputs.
_READ: set[tuple[int, int]] = set()


# The metadata records python_train reads (minari_io reads `ctdg.minari`): a key twice in one is
# refused, as ctdg-infer refuses it, where either value would read a record the file does not state.
READ_METADATA = (METADATA_NAME, "ctdg.minari")


@dataclass
class _Metadata(Metadata):
    """A metadata record with its map's entries as the file holds them, a repeated key included."""

    entries: list[tuple[str, str]]


class _Reader(StreamReader):
    """The mcap library's stream reader, but for what it reads otherwise than ctdg-infer: a chunk
    of a compression it does not know, which it takes as uncompressed; a zstd or lz4 chunk of
    several frames (RFC 8878 and the LZ4 frame format allow them), which it cuts to its first;
    a metadata record's repeated key, whose first value it drops."""

    def __init__(self, f):
        super().__init__(f, validate_crcs=True)
        self._zstd = zstandard.ZstdDecompressor()

    def _read_record(self, opcode: int, length: int):
        if opcode == Opcode.METADATA:
            stream = self._stream
            name = stream.read_prefixed_string()
            size = stream.read4()
            end = stream.count + size
            entries = []
            while stream.count < end:
                entries.append((stream.read_prefixed_string(), stream.read_prefixed_string()))
            return _Metadata(name=name, metadata=dict(entries), entries=entries)
        record = super()._read_record(opcode, length)
        if isinstance(record, Chunk) and record.compression:
            # Decoded here; the library then checks the CRC of the records and splits them.
            return replace(record, compression="", data=self._decompress(record))
        return record

    def _decompress(self, chunk: Chunk) -> bytes:
        if chunk.compression == "zstd":
            with self._zstd.stream_reader(chunk.data, read_across_frames=True) as frames:
                data = frames.read()
        elif chunk.compression == "lz4":
            parts, at, compressed = [], 0, memoryview(chunk.data)
            while at < len(compressed):
                part, used = lz4.frame.decompress(compressed[at:], return_bytes_read=True)
                parts.append(part)
                at += used
            data = b"".join(parts)
        else:
            raise UnsupportedCompressionError(f"`{chunk.compression}`")
        if len(data) != chunk.uncompressed_size:
            raise ValueError(f"a {chunk.compression} chunk holds {len(data)} bytes, where its header says "
                             f"{chunk.uncompressed_size}")
        return data


def mcap_records(path, f):
    """The records of the MCAP file `f` (opened from `path`), every chunk's CRC checked; a
    truncated or damaged file is refused by name instead of surfacing as a parser's error, and so
    is a chunk of a compression other than MCAP's none (an empty name), zstd and lz4 (§1), and a
    key twice in a record of `READ_METADATA`."""
    try:
        st = os.fstat(f.fileno())
        _READ.add((st.st_dev, st.st_ino))
    except (AttributeError, OSError, ValueError):  # a stream of no file descriptor
        pass
    records = _Reader(f).records
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except (OSError, MemoryError):
            raise
        except InvalidMagic:
            raise ValueError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)") from None
        except UnsupportedCompressionError as e:
            raise ValueError(f"{path}: a chunk of {e}; the contract's chunks are uncompressed (compression ``, the "
                             f"empty string), zstd or lz4 (§1)") from None
        except Exception as e:  # the mcap library's, struct's and the decompressors' errors all mean damage here
            raise ValueError(f"{path}: truncated or damaged MCAP ({str(e) or 'it ends before its footer'})") from e
        if isinstance(record, _Metadata) and record.name in READ_METADATA:
            first: dict[str, str] = {}
            for key, value in record.entries:
                if key in first:
                    raise ValueError(f"{path}: metadata record `{record.name}` has the key `{key}` twice "
                                     f"(`{first[key]}`, `{value}`)")
                first[key] = value
        yield record


def check_one_definition(path, first: Schema | Channel | None, record: Schema | Channel) -> None:
    """Refuses a schema or channel record whose id an earlier one of other contents has, as
    ctdg-infer does: a chunk may repeat a record, but an id names one schema or channel. (The
    summary's copies of records already read are skipped before this, as in ctdg-infer.)"""
    if first is None:
        return
    if isinstance(record, Schema) and (first.name, first.encoding, first.data) != (record.name, record.encoding,
                                                                                   record.data):
        raise ValueError(f"{path}: two schema records of id {record.id} differ (`{first.name}` {first.encoding}, "
                         f"{len(first.data)} bytes of data; `{record.name}` {record.encoding}, {len(record.data)} "
                         f"bytes): an id names one schema")
    if isinstance(record, Channel) and (first.topic, first.schema_id, first.message_encoding) != (
            record.topic, record.schema_id, record.message_encoding):
        raise ValueError(f"{path}: two channel records of id {record.id} differ (`{first.topic}`, schema "
                         f"{first.schema_id}; `{record.topic}`, schema {record.schema_id}): an id names one channel")


def unchanneled(path, message: Message) -> ValueError:
    """The refusal of a message before any channel record of its id, in ctdg-infer's words:
    nothing says what its data is."""
    return ValueError(f"{path}: damaged MCAP: a message (sequence {message.sequence}) on channel "
                      f"{message.channel_id} that has no channel record before it")


def check_one_channel(path, topics: dict[int, str], channel: Channel) -> None:
    """Refuses `channel` where another of the channels read so far (id -> topic) has its topic, as
    ctdg-infer does: a second channel's messages would be taken unchecked by tools that read
    one. The summary section repeats a channel under its own id."""
    other = [i for i, t in topics.items() if t == channel.topic and i != channel.id]
    if other:
        raise ValueError(f"{path}: two channels (ids {other[0]} and {channel.id}) are on {channel.topic}; "
                         f"a ctdg dataset has one channel per topic (contract §1)")


# The numbers of the contract's text fields, read as ctdg-infer reads them: a count is ASCII
# digits, a real number Rust's float syntax (no spaces or underscores, which Python's allow).
_COUNT = re.compile(r"[0-9]+")
_REAL = re.compile(r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?|[+-]?(inf|infinity|nan)", re.IGNORECASE)


# What Rust's `str::trim` removes (Unicode White_Space), which Python's `str.strip` exceeds by
# U+001C to U+001F: values are trimmed by this set, as ctdg-infer trims them.
_WHITESPACE = "\t\n\x0b\x0c\r \x85\xa0\u1680" + "".join(map(chr, range(0x2000, 0x200B))) + "\u2028\u2029\u202f\u205f\u3000"


def _trim(text: str) -> str:
    return text.strip(_WHITESPACE)


def _count(text: str, below: int = 2 ** 64) -> int | None:
    """A count of the contract's text: ASCII digits alone, below `below`, as ctdg-infer reads
    them (64-bit counts and frame ids, a 32-bit number of discrete actions)."""
    n = int(text) if _COUNT.fullmatch(text) else None
    return n if n is not None and n < below else None


def _real(text: str, single: bool = False) -> float | None:
    """A number of the contract's text as ctdg-infer reads it: a 64-bit float, or with `single`
    the 32-bit one that box bounds and noise are (where 1e39 is infinite and 1e-50 is 0)."""
    if not _REAL.fullmatch(text):
        return None
    if not single:
        return float(text)
    with np.errstate(over="ignore"):
        return float(np.float32(float(text)))


def new_frame(path, topic: str, message: Message, held) -> tuple[int, framing.CompressedImage]:
    """A frame message (§1.3) and its id, which must be decimal and not among `held`'s keys."""
    image = decode_frame(path, topic, message.data)
    frame_id = _count(image.frame_id)
    if frame_id is None or frame_id in held:
        raise ValueError(f"{path}: {topic} has a frame whose frame_id {image.frame_id!r} is not a new decimal id")
    return frame_id, image


WIRE_TYPES = {0: "varint", 1: "64-bit", 2: "length-delimited", 3: "start-group", 4: "end-group", 5: "32-bit"}


def misread_field(message) -> str | None:
    """Why `message` holds a field, or holds a message with a field, whose wire type is not its
    type's. Protobuf's parser keeps such a field among the unknown ones and reads on;
    ctdg-infer's (prost) refuses the message, and so does this reader, so that both halves
    accept the same messages."""
    fields = message.DESCRIPTOR.fields_by_number
    for unknown in UnknownFieldSet(message):
        if unknown.field_number in fields:
            wire = WIRE_TYPES.get(unknown.wire_type, str(unknown.wire_type))
            return f"`{message.DESCRIPTOR.name}.{fields[unknown.field_number].name}` comes with wire type {wire}"
    for name, repeated in message_fields(message.DESCRIPTOR):
        if repeated or message.HasField(name):
            for inner in getattr(message, name) if repeated else [getattr(message, name)]:
                if why := misread_field(inner):
                    return why
    return None


_MESSAGE_FIELDS: dict[str, list[tuple[str, bool]]] = {}


def message_fields(descriptor) -> list[tuple[str, bool]]:
    """The fields of `descriptor`'s type that hold messages, as (name, repeated): looked up once
    per type, since a pass over a file asks for every transition (`ListFields` would build
    each of its arrays)."""
    if (fields := _MESSAGE_FIELDS.get(descriptor.full_name)) is None:
        fields = _MESSAGE_FIELDS[descriptor.full_name] = [
            (f.name, f.is_repeated) for f in descriptor.fields if f.message_type is not None]
    return fields


def decode_message(cls, data: bytes, where: str, section: str):
    """`data` as a `cls`, or a ValueError saying why the message `where` is none."""
    try:
        message = cls.FromString(data)
    except DecodeError as e:
        why = str(e)
    else:
        why = misread_field(message)
        if why is None:
            return message
    raise ValueError(f"{where} is not a {cls.DESCRIPTOR.full_name} ({why}) ({section})")


def decode_transition(path, topic: str, data: bytes, n: int) -> ctdg_pb2.Transition:
    """Message `n` (in file order, from 1) on either transition channel, which must decode and
    have that channel's `origin`, as ctdg-infer's check of a file requires (§1.2, §1.4)."""
    section = "§1.2" if topic == TRANSITIONS_TOPIC else "§1.4"
    m = decode_message(ctdg_pb2.Transition, data, f"{path}: message {n} on `{topic}` (in file order, from 1)", section)
    check_origin(path, topic, m)
    return m


def decode_frame(path, topic: str, data: bytes) -> framing.CompressedImage:
    """A message on either frame channel, which must decode and be a PNG whatever the states,
    as ctdg-infer's check of a file requires (§1.3)."""
    image = decode_message(framing.CompressedImage, data, f"{path}: a message on `{topic}`", "§1.3")
    if image.format != "png":
        raise ValueError(f"{path}: frame {image.frame_id!r} on `{topic}` has `format` {image.format!r}; the "
                         f"contract's frames are `png` (§1.3)")
    return image


def check_origin(path, topic: str, m: ctdg_pb2.Transition) -> None:
    """Refuses a transition whose `origin` is not its channel's, as ctdg-infer refuses an observed
    one: OBSERVED on `/ctdg/transitions` (§1.2), COUNTERFACTUAL on `/ctdg/counterfactuals` (§1.4)."""
    observed = topic == TRANSITIONS_TOPIC
    if m.origin != (ctdg_pb2.OBSERVED if observed else ctdg_pb2.COUNTERFACTUAL):
        name = ctdg_pb2.Origin.Name(m.origin) if m.origin in ctdg_pb2.Origin.values() else str(m.origin)
        if observed:
            raise ValueError(f"{path}: observed transition {m.index}: `origin` is {name}, on the channel of observed "
                             f"experience (§1.2); generated experience is on `{COUNTERFACTUALS_TOPIC}` (§1.4)")
        raise ValueError(f"{path}: counterfactual {m.index}: `origin` is {name}, on the channel of generated "
                         f"experience (§1.4)")


def check_schema_data(path, topic: str, schema: Schema) -> None:
    """Refuses schema data that is not what §1.2 asks for, by ctdg-infer's rule (its
    `check_descriptors`): a FileDescriptorSet that defines the message the schema names
    (`package.Message`), holds every file its files import, and defines every message or enum
    type its fields name, so that a generic decoder (Foxglove's) reads the messages from the
    file alone."""
    why = None
    if not schema.data:
        why = "it is empty"
    else:
        try:
            files = descriptor_pb2.FileDescriptorSet.FromString(schema.data).file
        except Exception as e:  # protobuf's DecodeError, and what its C++ parser raises instead
            why = f"it does not decode as one ({e})"
        else:
            why = _unreadable(files, schema.name)
    if why:
        section = "§1.2" if topic in (TRANSITIONS_TOPIC, COUNTERFACTUALS_TOPIC) else "§1.3"
        raise ValueError(f"{path}: the schema data of channel `{topic}` is not a self-contained FileDescriptorSet "
                         f"defining `{schema.name}` (contract {section}): {why}")


def _unreadable(files, full_name: str) -> str | None:
    """Why the descriptor `files` do not let a decoder read `full_name`, or None."""
    types: set[str] = set()  # every type by its fully qualified name, `.package.Outer.Inner`

    def define(scope: str, messages, enums) -> None:
        types.update(f"{scope}.{e.name}" for e in enums)
        for m in messages:
            define(f"{scope}.{m.name}", m.nested_type, m.enum_type)
            types.add(f"{scope}.{m.name}")

    scopes = [f".{f.package}" if f.package else "" for f in files]
    for f, scope in zip(files, scopes):
        define(scope, f.message_type, f.enum_type)
    if f".{full_name}" not in types:
        return f"none of its {len(files)} file(s) defines `{full_name}`"
    held = {f.name for f in files}
    missing = next(((f.name, d) for f in files for d in f.dependency if d not in held), None)
    if missing:
        return f"`{missing[0]}` imports `{missing[1]}`, which it does not hold"

    def resolves(scope: str, type_name: str) -> bool:
        # Fully qualified (a leading dot), or relative to the field's message and looked up
        # from the innermost scope outwards, as protobuf resolves it.
        if type_name.startswith("."):
            return type_name in types
        while True:
            if f"{scope}.{type_name}" in types:
                return True
            if "." not in scope:
                return False
            scope = scope[:scope.rindex(".")]

    def unresolved(scope: str, messages) -> str | None:
        for m in messages:
            name = f"{scope}.{m.name}"
            field = next((f for f in m.field if f.type_name and not resolves(name, f.type_name)), None)
            if field is not None:
                return f"field `{name[1:]}.{field.name}` is of type `{field.type_name}`, which it does not define"
            if why := unresolved(name, m.nested_type):
                return why
        return None

    return next((why for f, scope in zip(files, scopes) if (why := unresolved(scope, f.message_type))), None)


def check_metadata(path, metadata: dict[str, str]) -> dict[str, str]:
    """The `ctdg.dataset` record's keys and values (§1.1), each refused by name as ctdg-infer's
    contract module refuses it; returned with each value trimmed, as ctdg-infer reads them."""
    metadata = {k: _trim(v) for k, v in metadata.items()}
    if metadata.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: dataset format_version {metadata.get('format_version')!r}, "
                         f"this tool reads version {FORMAT_VERSION}")
    kind = metadata.get("state_kind")
    missing = [k for k in (*REQUIRED_KEYS, {"numeric": "state_dim", "image": "image_shape"}.get(kind))
               if k and k not in metadata]
    if missing:
        raise ValueError(f"{path}: `{METADATA_NAME}` lacks {missing}")

    def positive(key: str, value: str) -> None:
        if not _count(value):
            raise ValueError(f"{path}: `{key}` = {value!r} is not a positive integer")

    if kind not in ("numeric", "image"):
        raise ValueError(f"{path}: `state_kind` = {kind!r} is neither `numeric` nor `image`")
    step_seconds(metadata, f"{path}: ")
    positive("stack_len", metadata["stack_len"])
    if kind == "numeric":
        positive("state_dim", metadata["state_dim"])
    else:
        dims = _image_dims(metadata["image_shape"])
        if len(dims) != 3 or not all(dims) or not 1 <= dims[0] <= 4:
            raise ValueError(f"{path}: `image_shape` = {metadata['image_shape']!r} is not `C,H,W` with 1 to 4 "
                             f"channels (a PNG's)")
    try:
        _, action = parse_action_space(metadata["action_space"])
        parse_noise(metadata["noise"])
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    stack_len = int(metadata["stack_len"])
    frame = int(metadata["state_dim"]) if kind == "numeric" else math.prod(dims)
    if frame * (stack_len + 2) + 2 * action + 2 > MAX_ROW_FLOATS:
        raise ValueError(f"{path}: a model row of this experience ({stack_len} frames of state, the next frame, two "
                         f"actions of {action} values) holds more than {MAX_ROW_FLOATS} floats")
    return metadata


def step_seconds(metadata: dict[str, str], where: str) -> float:
    """`dt`, in seconds, of a `ctdg.dataset` record whose `state_kind` is known, held to what §1.1
    asks of a dataset beyond its arrays, as ctdg-infer's `Spec::from_dataset_record` holds it: no
    shape key of the other kind of state, and `dt` a positive number. `where` begins a refusal."""
    kind = metadata["state_kind"]
    other = {"numeric": "image_shape", "image": "state_dim"}.get(kind)
    if other in metadata:
        raise ValueError(f"{where}`{other}` = {metadata[other]!r} on {kind} states, whose record has none "
                         f"(contract §1.1)")
    dt = _real(_trim(str(metadata["dt"])))
    if dt is None or not math.isfinite(dt) or dt <= 0:
        raise ValueError(f"{where}`dt` = {metadata['dt']!r} is not a positive number of seconds between steps "
                         f"(contract §1.1)")
    return dt


def parse_noise(spec: str) -> tuple[str, str, float, float] | None:
    """`observation:normal:0.01:1.0` -> ("observation", "normal", 0.01, 1.0); `none` -> None.
    Any law is read (§1.1 names none); MEAN and STD finite, STD >= 0, as in ctdg-infer."""
    if spec == "none":
        return None
    parts = spec.split(":")
    if len(parts) == 4 and parts[0] in ("observation", "process") and parts[1]:
        mean, std = _real(parts[2], single=True), _real(parts[3], single=True)
        if mean is not None and std is not None and math.isfinite(mean) and math.isfinite(std) and std >= 0:
            return parts[0], parts[1], mean, std
    raise ValueError(f"noise {spec!r} is neither `none` nor `observation|process:LAW:MEAN:STD` (MEAN and STD "
                     f"finite, STD >= 0)")


def schema_data() -> bytes:
    """A serialized FileDescriptorSet holding ctdg.proto alone (it imports nothing)."""
    file = descriptor_pb2.FileDescriptorProto()
    ctdg_pb2.DESCRIPTOR.CopyToProto(file)
    return descriptor_pb2.FileDescriptorSet(file=[file]).SerializeToString()


def parse_action_space(spec: str) -> tuple[str, int]:
    """`discrete:3` -> ("discrete", 3); `box:6:-1:1` -> ("box", 6). The width of one action vector."""
    kind, width, *_ = action_space_value(spec)
    return kind, width


# The keys by which a tool refuses a model that disagrees with a dataset (§2.3).
_SHAPE_KEYS = ("state_kind", "state_dim", "image_shape", "stack_len", "action_space")


def check_model(model_meta: dict[str, str], data_meta: dict[str, str]) -> None:
    """Contract §2.3: refuse a model of another contract version, or whose shape of experience
    disagrees with the dataset's (a checked `ctdg.dataset` record), naming every key that differs
    with both values, as ctdg-infer's `Spec::check_model` compares them: trimmed, counts as
    numbers, the action space parsed (`box:6:-1.0:1.0` and `box:6:-1:1` are one space)."""
    version = model_meta.get("ctdg.format_version")
    if version is None or _trim(version) != FORMAT_VERSION:
        raise ValueError(f"model ctdg.format_version is {version!r}, this tool reads version {FORMAT_VERSION!r}")
    model, data = _shape_values(model_meta, "ctdg."), _shape_values(data_meta, "")
    differences = [f"model ctdg.{key} is {model_meta.get(f'ctdg.{key}')!r} but the dataset's {key} is "
                   f"{data_meta.get(key)!r}" for key in _SHAPE_KEYS if model[key] != data[key]]
    if differences:
        raise ValueError("; ".join(differences))


def _shape_values(metadata: dict[str, str], prefix: str) -> dict[str, object]:
    """`_SHAPE_KEYS` of a record or of a model's metadata (`prefix` "ctdg."), each read as a value;
    one that does not parse stays its text, and an absent key is None."""
    def value(key: str, text: str | None):
        if text is None:
            return None
        text = _trim(text)
        if key in ("state_dim", "stack_len"):
            parsed = _count(text)
        elif key == "image_shape":
            dims = _image_dims(text)
            parsed = None if None in dims else tuple(dims)
        elif key == "action_space":
            try:
                parsed = action_space_value(text)
            except ValueError:
                parsed = None
        else:
            parsed = text
        return text if parsed is None else parsed

    return {key: value(key, metadata.get(prefix + key)) for key in _SHAPE_KEYS}


def _image_dims(text: str) -> list[int | None]:
    """The counts of an `image_shape`'s comma-separated fields, None for one that is no count."""
    return [_count(_trim(d)) for d in text.split(",")]


def action_space_value(spec: str) -> tuple:
    """The action space as ctdg-infer compares two: `discrete:3` -> ("discrete", 3), `box:6:-1:1`
    -> ("box", 6, -1.0, 1.0), its bounds 32-bit floats, so that `box:6:-1.0:1.0` is the same space."""
    parts = _trim(spec).split(":")
    if parts[0] == "discrete" and len(parts) == 2 and (n := _count(parts[1], 2 ** 32)):
        return "discrete", n
    if parts[0] == "box" and len(parts) == 4:
        dim, low, high = _count(parts[1]), _real(parts[2], single=True), _real(parts[3], single=True)
        if dim and low is not None and high is not None and math.isfinite(low) and math.isfinite(high) and low < high:
            return "box", dim, low, high
    raise ValueError(f"action_space {spec!r} is neither `discrete:N` nor `box:DIM:LOW:HIGH` (N, DIM > 0, LOW < HIGH, "
                     f"both finite)")


def _partial_names(path: Path) -> re.Pattern:
    """The temporary names of `path` that `open_partial` (and ctdg-infer) give, of any process."""
    return re.compile(rf"\.{re.escape(path.name)}\.[0-9]+(-[0-9]+)?\.partial")  # ASCII digits, as in Rust


def _locked(f) -> bool | None:
    """Takes an exclusive `flock` on `f` without waiting: False where another open file holds
    one, None where the file system has no such locks."""
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError:
        return None


class _Folder:
    """An open descriptor of a folder, which `flock` locks as it locks a file's."""

    def __init__(self, folder) -> None:
        self._fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)

    def fileno(self) -> int:
        return self._fd

    def close(self) -> None:
        os.close(self._fd)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _same_file(path: Path, f) -> bool:
    try:
        here, held = os.stat(path), os.fstat(f.fileno())
    except FileNotFoundError:
        return False
    return (here.st_dev, here.st_ino) == (held.st_dev, held.st_ino)


def remove_stale_partials(path: Path) -> None:
    """Removes the temporary files that dead writers left for `path`: a writer holds the lock
    on its file until the rename, and the kernel drops it with the writer, so a file whose lock
    can be taken is stale, whichever process id or PID namespace wrote it (ctdg-infer's rule).
    A dataset this process has read (`mcap_records`) is kept whatever its name."""
    names = _partial_names(path)
    try:
        entries = list(os.scandir(path.parent))
    except OSError:  # a folder that cannot be listed: nothing is swept, as in Rust
        return
    for entry in entries:
        if not names.fullmatch(entry.name):
            continue
        if entry.is_dir(follow_symlinks=False):  # a staged folder (open_partial_folder)
            try:
                folder = _Folder(entry.path)
            except OSError:
                continue
            with folder:
                if _locked(folder) and _same_file(Path(entry.path), folder):
                    shutil.rmtree(entry.path, ignore_errors=True)
            continue
        if not entry.is_file(follow_symlinks=False):
            continue
        try:
            # For writing where it may be, as NFS takes an exclusive lock only on such a file;
            # read-only otherwise (a commit killed after giving the file a read-only mode).
            f = open(entry.path, "r+b")
        except OSError:
            try:
                f = open(entry.path, "rb")
            except OSError:
                continue
        with f:
            st = os.fstat(f.fileno())
            if (st.st_dev, st.st_ino) not in _READ and _locked(f) and _same_file(Path(entry.path), f):
                try:
                    os.unlink(entry.path)  # still locked, so no writer takes the name meanwhile
                except OSError:  # another user's file in a sticky folder, say: left, as in Rust
                    pass


def sync_folder(folder: Path) -> None:
    """Makes a rename in `folder` durable, as ctdg-infer's commit does. Best effort: a file
    system that cannot sync a folder has already made the rename what it can."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def open_partial(path: Path):
    """A new temporary file beside `path` and its open handle, locked (`flock`) for as long as
    the handle is open: `.NAME.PID.partial`, or `.NAME.PID-K.partial` where a writer of the same
    process id (in another PID namespace sharing the folder) has the first, as ctdg-infer names
    its own. Stale ones of dead writers are removed first (`remove_stale_partials`). Keep the
    handle open until the file is renamed over `path` or removed."""
    return _new_partial(path, lambda tmp: open(tmp, "xb"))


def open_partial_folder(path: Path):
    """A new temporary folder beside `path` and an open descriptor of it (`fileno`, `close`,
    a context manager), locked for as long as it is open, named and swept as `open_partial`'s
    files are: a writer that builds a folder (a Minari dataset) stages it there. Keep it open
    until the folder is renamed over `path` or removed."""
    def make(tmp: Path) -> _Folder:
        tmp.mkdir()
        return _Folder(tmp)

    return _new_partial(path, make)


def _new_partial(path: Path, make):
    remove_stale_partials(path)
    for attempt in range(64):
        token = f"{os.getpid()}-{attempt}" if attempt else str(os.getpid())
        tmp = path.with_name(f".{path.name}.{token}.partial")
        try:
            held = make(tmp)
        except FileExistsError:  # a live writer's
            continue
        # A sweep may have opened the new file as stale before the lock was taken, and removed
        # it; a file system without locks leaves it unlocked, and no sweep removes any there.
        if _locked(held) is not False and _same_file(tmp, held):
            return tmp, held
        held.close()
    raise FileExistsError(f"{path}: 64 other writers hold temporary files for it beside it")


def check_output(out: str | os.PathLike, *inputs: str | os.PathLike) -> None:
    """Refuses, before any work, an output path that is a directory, one of `inputs` (the same
    file, through a link or another spelling), or inside an input that is a folder: the output
    replaces its path only once written, so an input there would be lost. ctdg-infer's
    `dataset::check_destination` refuses the same."""
    out = Path(out)
    if out.is_dir():
        raise ValueError(f"cannot write {out}: it is a directory; choose a file path")
    for given in map(Path, inputs):
        if given.is_dir() and out.resolve().is_relative_to(given.resolve()):
            raise ValueError(f"cannot write {out}: it is inside the input {given}; choose another path")
        if out.exists() and given.exists() and os.path.samefile(out, given):
            raise ValueError(f"cannot write {out}: it is the input {given}; choose another path")


class DatasetWriter:
    """Writes observed transitions in time order (`log_time` derived from `index` and `dt`
    unless given) and, for augmented files, generated ones on `/ctdg/counterfactuals`.

    The file is built under a temporary name beside `path` and renamed over it only when the
    writer closes cleanly: an interrupted collection (an exception, Ctrl-C, a full disk) leaves
    no dataset that looks complete but is not, and never replaces a previous one."""

    def __init__(self, path: str | os.PathLike, metadata: dict[str, str],
                 compression: CompressionType = CompressionType.ZSTD, profile: str = ""):
        metadata = {"format_version": FORMAT_VERSION, **{k: str(v) for k, v in metadata.items()}}
        # Held to §1.1 as the readers hold it, so that no file is written that they refuse.
        dt = step_seconds(check_metadata(f"dataset metadata for {path}", metadata), "")
        self._dt_ns = round(dt * 1e9)
        if self._dt_ns < 1:  # the simulated clock below would stand still
            raise ValueError(f"dataset metadata for {path}: `dt` = {dt} s is below the nanosecond that log_time counts")
        self._next_index = 0
        self._path = Path(path)
        self._path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp, self._file = open_partial(self._path)
        self._mcap = Writer(self._file, compression=compression)
        self._mcap.start(profile=profile, library="ctdg_train")
        self._mcap.add_metadata(METADATA_NAME, metadata)
        schema_id = self._mcap.register_schema(SCHEMA_NAME, "protobuf", schema_data())
        self._channel = self._mcap.register_channel(TRANSITIONS_TOPIC, "protobuf", schema_id)
        self._schema_id = schema_id
        self._cf_channel = None  # /ctdg/counterfactuals, registered by the first write_counterfactual
        self._next_cf_index = 0
        self._image = metadata["state_kind"] == "image"
        self._frame_channels: dict[str, int] = {}  # frame topic -> channel, registered by the first frame
        self._frames: set[int] = set()  # ids written, which transitions may name

    def write_frame(self, frame_id: int, png: bytes, log_time: int, generated: bool = False) -> None:
        """One PNG frame on `/ctdg/frames` (or `/ctdg/counterfactual_frames`), before the first
        transition that names it (§1.3); ids are unique across both channels."""
        if not self._image:
            raise ValueError("a numeric dataset has no frames (state_kind is numeric)")
        if frame_id in self._frames:
            raise ValueError(f"frame {frame_id} is written already")
        topic = framing.COUNTERFACTUAL_FRAMES_TOPIC if generated else framing.FRAMES_TOPIC
        if topic not in self._frame_channels:
            if not self._frame_channels:
                self._frame_schema = self._mcap.register_schema(framing.SCHEMA_NAME, "protobuf", framing.schema_data())
            self._frame_channels[topic] = self._mcap.register_channel(topic, "protobuf", self._frame_schema)
        self._frames.add(frame_id)
        message = framing.compressed_image(frame_id, png, log_time)
        self._mcap.add_message(self._frame_channels[topic], log_time=log_time, publish_time=log_time,
                               data=message.SerializeToString(), sequence=frame_id & 0xFFFFFFFF)

    def _check_frames(self, transition: ctdg_pb2.Transition) -> None:
        named = [*transition.state_frames, transition.next_frame_id,
                 *(o.next_frame_id for o in transition.counterfactuals)]
        missing = [i for i in named if i not in self._frames]
        if missing:
            raise ValueError(f"transition {transition.index} names frame {missing[0]}, which is not written yet")

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._mcap.add_metadata(name, data)

    # Another file's records, copied through untouched (§1: a tool that rewrites a file keeps
    # its other channels, schemas and attachments).
    def copy_schema(self, schema: Schema) -> int:
        """Registers `schema` as it is; the id its channels go under here."""
        return self._mcap.register_schema(schema.name, schema.encoding, schema.data)

    def copy_channel(self, channel: Channel, schema_id: int) -> int:
        """Registers `channel` as it is under `schema_id` here (0: no schema); the id its messages go under."""
        return self._mcap.register_channel(channel.topic, channel.message_encoding, schema_id, dict(channel.metadata))

    def copy_message(self, channel_id: int, message: Message) -> None:
        self._mcap.add_message(channel_id, log_time=message.log_time, publish_time=message.publish_time,
                               data=message.data, sequence=message.sequence)

    def copy_attachment(self, attachment: Attachment) -> None:
        self._mcap.add_attachment(attachment.create_time, attachment.log_time, attachment.name,
                                  attachment.media_type, attachment.data)

    def write(self, transition: ctdg_pb2.Transition, log_time: int | None = None) -> None:
        """An observed transition; `log_time` (ns) defaults to the simulated clock below, a copy
        of a recorded file passes the recorded one."""
        if transition.index != self._next_index:
            raise ValueError(f"transition index {transition.index}, expected {self._next_index} (dense from 0)")
        if transition.origin != ctdg_pb2.OBSERVED:
            raise ValueError(f"transition {transition.index} has origin {transition.origin}; observed experience is "
                             f"OBSERVED (§1.2), generated goes through write_counterfactual")
        if self._image:
            self._check_frames(transition)
        self._next_index += 1
        # The contract's log_time is the time of s_{t+1}. Simulations have no clock, so we count
        # environment steps over the whole recording: s_0 is at 0, and transition i ends at
        # (i + 1) * dt. This stays increasing across episode resets, as time order requires.
        t = (transition.index + 1) * self._dt_ns if log_time is None else log_time
        if not 0 <= t < 2 ** 64:
            raise ValueError(f"transition {transition.index}: log_time {t} ns is past MCAP's 64 bits (a `dt` of "
                             f"{self._dt_ns} ns)")
        self._mcap.add_message(self._channel, log_time=t, publish_time=t,
                               data=transition.SerializeToString(), sequence=transition.index)

    def write_counterfactual(self, transition: ctdg_pb2.Transition, log_time: int) -> None:
        """A generated transition on `/ctdg/counterfactuals` (contract §1.4), at its source's `log_time`."""
        if transition.index != self._next_cf_index or transition.origin != ctdg_pb2.COUNTERFACTUAL:
            raise ValueError(f"counterfactual index {transition.index} origin {transition.origin}, expected "
                             f"index {self._next_cf_index} (dense from 0) and origin COUNTERFACTUAL")
        if transition.source_index >= self._next_index:
            raise ValueError(f"counterfactual of transition {transition.source_index}, which is not written yet")
        if self._image:
            self._check_frames(transition)
        if self._cf_channel is None:
            self._cf_channel = self._mcap.register_channel(COUNTERFACTUALS_TOPIC, "protobuf", self._schema_id)
        self._next_cf_index += 1
        self._mcap.add_message(self._cf_channel, log_time=log_time, publish_time=log_time,
                               data=transition.SerializeToString(), sequence=transition.index)

    def close(self) -> None:
        """Finishes the file and moves it to its name."""
        try:
            self._mcap.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            os.replace(self._tmp, self._path)  # locked until renamed, so no sweep removes it
            self._file.close()
        except BaseException:
            self.abort()
            raise
        sync_folder(self._path.parent)

    def abort(self) -> None:
        """Drops the file being written; `path` is left as it was."""
        try:
            self._tmp.unlink(missing_ok=True)  # before the lock goes with the handle
        finally:
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, kind, value, traceback):
        if kind is None:
            self.close()
        else:
            self.abort()


@dataclass
class Generated:
    """Generated experience from `/ctdg/counterfactuals` (contract §1.4), K rows in `index` order.

    A row carries its source's episode, step and s_t, and its own action, next frame, reward and
    termination; its s_{t+1} is `state` shifted by one frame plus `next_frame`, as for observed
    transitions. Array layouts are those of `Dataset`.
    """

    index: np.ndarray            # [K] uint64
    source_index: np.ndarray     # [K] uint64: `index` of the observed transition it was made from
    generator: list[str]         # [K] the generating model's ctdg.model_id
    episode: np.ndarray          # [K] uint64
    step: np.ndarray             # [K] uint32
    state: np.ndarray            # [K, N_S, D] float32
    next_frame: np.ndarray       # [K, D] float32
    state_frames: np.ndarray     # [K, N_S] uint64
    next_frame_id: np.ndarray    # [K] uint64
    discrete_action: np.ndarray  # [K] int64
    action: np.ndarray           # [K, A] float32
    reward: np.ndarray           # [K] float32
    terminated: np.ndarray       # [K] bool
    truncated: np.ndarray        # [K] bool

    def __len__(self) -> int:
        return len(self.index)


@dataclass
class Dataset:
    """Observed transitions (N rows), their ground-truth counterfactuals (M rows), as arrays, and
    the generated transitions of an augmented file (`generated`, K rows, empty when absent).

    Numeric states fill `state`/`next_frame`; image states fill `state_frames`/`next_frame_id`
    (frame ids; the frames themselves, observed and generated, are in `frames` when the reader
    was asked for them: id -> uint8 [H, W, C]).
    Actions are always given both ways: `discrete_action` (index) and `action` (float vector:
    one-hot for discrete spaces, the raw vector for box spaces), which is what the models take.
    """

    metadata: dict[str, str]
    index: np.ndarray            # [N] uint64
    episode: np.ndarray          # [N] uint64
    step: np.ndarray             # [N] uint32
    state: np.ndarray            # [N, N_S, D] float32
    next_frame: np.ndarray       # [N, D] float32
    state_frames: np.ndarray     # [N, N_S] uint64
    next_frame_id: np.ndarray    # [N] uint64
    discrete_action: np.ndarray  # [N] int64
    action: np.ndarray           # [N, A] float32
    reward: np.ndarray           # [N] float32
    terminated: np.ndarray       # [N] bool
    truncated: np.ndarray        # [N] bool
    noise: np.ndarray            # [N, U] float32, U = 0 when the collector did not know it
    cf_source: np.ndarray        # [M] int64: row of the observed transition
    cf_discrete_action: np.ndarray  # [M] int64
    cf_action: np.ndarray        # [M, A] float32
    cf_next_frame: np.ndarray    # [M, D] float32
    cf_next_frame_id: np.ndarray  # [M] uint64
    cf_reward: np.ndarray        # [M] float32
    cf_terminated: np.ndarray    # [M] bool
    generated: Generated
    frames: dict[int, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.index)

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """C, H, W of one frame of an image dataset."""
        c, h, w = (int(v) for v in self.metadata["image_shape"].split(","))
        return c, h, w

    @property
    def stack_len(self) -> int:
        return int(self.metadata["stack_len"])

    @property
    def state_dim(self) -> int:
        return int(self.metadata["state_dim"])


def _rows(values: list, width: int, dtype, what: str) -> np.ndarray:
    lengths = {len(v) for v in values}
    if len(lengths) > 1:
        raise ValueError(f"`{what}` has differing lengths {sorted(lengths)} across messages")
    if lengths and lengths != {width}:
        raise ValueError(f"`{what}` has {lengths.pop()} values per message, metadata says {width}")
    return np.asarray(values, dtype=dtype).reshape(len(values), width)


def _action_vectors(kind: str, width: int, index: list[int], box: list) -> np.ndarray:
    if kind == "discrete":
        index = np.asarray(index, dtype=np.int64)
        if len(index) and index.max() >= width:
            raise ValueError(f"discrete action {index.max()} outside action_space discrete:{width}")
        return np.eye(width, dtype=np.float32)[index]
    return _rows(box, width, np.float32, "action")


def _dense(messages: list[ctdg_pb2.Transition], path, what: str) -> list[ctdg_pb2.Transition]:
    messages = sorted(messages, key=lambda m: m.index)
    if [m.index for m in messages] != list(range(len(messages))):
        raise ValueError(f"{path}: {what} indices are not dense from 0")
    return messages


def _transition_fields(messages: list[ctdg_pb2.Transition], metadata: dict[str, str]) -> dict[str, np.ndarray]:
    """The per-transition arrays that observed and generated transitions share."""
    n_s = int(metadata["stack_len"])
    numeric = metadata["state_kind"] == "numeric"
    d = int(metadata["state_dim"]) if numeric else 0
    kind, a = parse_action_space(metadata["action_space"])
    return dict(
        index=np.array([m.index for m in messages], dtype=np.uint64),
        episode=np.array([m.episode for m in messages], dtype=np.uint64),
        step=np.array([m.step for m in messages], dtype=np.uint32),
        state=_rows([m.state for m in messages], n_s * d, np.float32, "state").reshape(len(messages), n_s, d),
        next_frame=_rows([m.next_frame for m in messages], d, np.float32, "next_frame"),
        state_frames=_rows([m.state_frames for m in messages], 0 if numeric else n_s, np.uint64, "state_frames"),
        next_frame_id=np.array([m.next_frame_id for m in messages], dtype=np.uint64),
        discrete_action=np.array([m.discrete_action for m in messages], dtype=np.int64),
        action=_action_vectors(kind, a, [m.discrete_action for m in messages], [m.action for m in messages]),
        reward=np.array([m.reward for m in messages], dtype=np.float32),
        terminated=np.array([m.terminated for m in messages], dtype=bool),
        truncated=np.array([m.truncated for m in messages], dtype=bool),
    )


FRAME_TOPICS = (framing.FRAMES_TOPIC, framing.COUNTERFACTUAL_FRAMES_TOPIC)


def read_dataset(path: str | os.PathLike, frames: bool = False) -> Dataset:
    """The dataset at `path`; with `frames`, its image frames decoded too (and every frame id a
    transition names checked to be there)."""
    metadata = None
    schemas: dict[int, Schema] = {}
    topics: dict[int, str] = {}  # channel id -> one of our topics
    messages: dict[str, list[ctdg_pb2.Transition]] = {TRANSITIONS_TOPIC: [], COUNTERFACTUALS_TOPIC: []}
    # Every contract channel's schema is checked, as ctdg-infer checks it; frames are read on request.
    wanted = {TRANSITIONS_TOPIC: SCHEMA_NAME, COUNTERFACTUALS_TOPIC: SCHEMA_NAME,
              **{t: framing.SCHEMA_NAME for t in FRAME_TOPICS}}
    pngs: dict[int, bytes] = {}
    unwritten = None  # the first (transition, frame) naming a frame not written before it
    channels: dict[int, Channel] = {}
    summary = False  # past the data section, whose schemas and channels the summary repeats
    with open(path, "rb") as f:
        for record in mcap_records(path, f):
            if isinstance(record, DataEnd):
                summary = True
            elif summary and not isinstance(record, (Schema, Channel)):
                continue  # what the summary holds beyond them indexes the data section, as in ctdg-infer
            elif isinstance(record, (Schema, Channel)):
                seen = schemas if isinstance(record, Schema) else channels
                if summary and record.id in seen:
                    continue
                if isinstance(record, Schema) and record.id == 0:
                    raise ValueError(f"{path}: damaged MCAP: a schema record has id 0")
                if isinstance(record, Channel) and record.schema_id and record.schema_id not in schemas:
                    raise ValueError(f"{path}: damaged MCAP: channel {record.topic!r} names schema {record.schema_id} "
                                     f"before any schema record of that id")
                check_one_definition(path, seen.get(record.id), record)
                seen[record.id] = record
            if isinstance(record, Metadata) and record.name == METADATA_NAME:
                if metadata is not None:
                    raise ValueError(f"{path}: more than one `{METADATA_NAME}` metadata record")
                metadata = dict(record.metadata)
            elif isinstance(record, Channel) and record.topic in wanted:
                schema, name = schemas.get(record.schema_id), wanted[record.topic]
                if (record.message_encoding != "protobuf" or schema is None or schema.name != name
                        or schema.encoding != "protobuf"):
                    found = f"{schema.encoding} {schema.name}" if schema else "no schema"
                    raise ValueError(f"{path}: {record.topic} must carry protobuf {name} (schema encoding protobuf), "
                                     f"found {record.message_encoding} messages of {found}")
                check_one_channel(path, topics, record)
                check_schema_data(path, record.topic, schema)
                topics[record.id] = record.topic
            elif isinstance(record, Message) and record.channel_id not in channels:
                raise unchanneled(path, record)
            elif isinstance(record, Message) and record.channel_id in topics:
                topic = topics[record.channel_id]
                if topic in messages:
                    m = decode_transition(path, topic, record.data, len(messages[topic]) + 1)
                    if frames and unwritten is None:  # §1.3: a frame comes before the first transition naming it
                        named = [*m.state_frames, m.next_frame_id, *(o.next_frame_id for o in m.counterfactuals)]
                        unwritten = next(((m.index, i) for i in named if i not in pngs), None)
                    messages[topic].append(m)
                    continue
                if not frames:
                    decode_frame(path, topic, record.data)
                    continue
                frame_id, image = new_frame(path, topic, record, pngs)
                pngs[frame_id] = image.data
    if metadata is None:
        raise ValueError(f"{path}: no `{METADATA_NAME}` metadata record")
    metadata = check_metadata(path, metadata)
    if TRANSITIONS_TOPIC not in topics.values():
        raise ValueError(f"{path}: no `{TRANSITIONS_TOPIC}` channel (contract §1.2)")

    observed = _dense(messages[TRANSITIONS_TOPIC], path, "transition")
    generated = _dense(messages[COUNTERFACTUALS_TOPIC], path, "counterfactual")
    numeric = metadata["state_kind"] == "numeric"
    d = int(metadata["state_dim"]) if numeric else 0
    kind, a = parse_action_space(metadata["action_space"])
    source_index = np.array([m.source_index for m in generated], dtype=np.uint64)
    if len(source_index) and source_index.max() >= len(observed):
        raise ValueError(f"{path}: a counterfactual names source_index {source_index.max()}, "
                         f"but there are {len(observed)} observed transitions")
    outcomes = [(row, o) for row, m in enumerate(observed) for o in m.counterfactuals]
    noise = [list(m.noise) for m in observed]
    decoded = None
    if frames and not numeric:
        shape = tuple(int(v) for v in metadata["image_shape"].split(","))
        if unwritten is not None:
            raise ValueError(f"{path}: transition {unwritten[0]} names frame {unwritten[1]}, which is not written "
                             f"before it (contract §1.3)")
        decoded = {i: framing.decode_png(data, i, shape) for i, data in pngs.items()}
    try:
        ds = Dataset(
            frames=decoded,
            metadata=metadata,
            **_transition_fields(observed, metadata),
            noise=_rows(noise, len(noise[0]) if noise else 0, np.float32, "noise"),
            cf_source=np.array([row for row, _ in outcomes], dtype=np.int64),
            cf_discrete_action=np.array([o.discrete_action for _, o in outcomes], dtype=np.int64),
            cf_action=_action_vectors(kind, a, [o.discrete_action for _, o in outcomes], [o.action for _, o in outcomes]),
            cf_next_frame=_rows([o.next_frame for _, o in outcomes], d, np.float32, "counterfactual next_frame"),
            cf_next_frame_id=np.array([o.next_frame_id for _, o in outcomes], dtype=np.uint64),
            cf_reward=np.array([o.reward for _, o in outcomes], dtype=np.float32),
            cf_terminated=np.array([o.terminated for _, o in outcomes], dtype=bool),
            generated=Generated(source_index=source_index, generator=[m.generator for m in generated],
                                **_transition_fields(generated, metadata)),
        )
    except ValueError as e:  # a field of the wrong length, which names the field but not the file
        raise ValueError(f"{path}: {e}") from None
    _check_finite(path, ds)
    return ds


def _check_finite(path, ds: Dataset) -> None:
    """Refuses a NaN or infinity anywhere a model or policy would learn from it, naming the
    transition: training would take it in silently (a NaN loss keeps no checkpoint better)."""
    g = ds.generated
    groups = [
        ("observed transition", ds.index, dict(state=ds.state, next_frame=ds.next_frame, action=ds.action,
                                               reward=ds.reward, noise=ds.noise)),
        ("the recorded counterfactual of observed transition", ds.index[ds.cf_source],
         dict(action=ds.cf_action, next_frame=ds.cf_next_frame, reward=ds.cf_reward)),
        ("counterfactual", g.index, dict(state=g.state, next_frame=g.next_frame, action=g.action, reward=g.reward)),
    ]
    for what, index, fields in groups:
        for name, values in fields.items():
            if not len(values):
                continue
            rows = values.reshape(len(values), -1)
            bad = ~np.isfinite(rows).all(axis=1)
            if bad.any():
                row = int(np.argmax(bad))
                value = rows[row]
                raise ValueError(f"{path}: {what} {index[row]}: `{name}` holds the non-finite value "
                                 f"{value[~np.isfinite(value)][0]}")
