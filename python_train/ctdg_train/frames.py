"""Image frames of the contract (CONTRACT.md §1.3): PNG images on `/ctdg/frames` (observed) and
`/ctdg/counterfactual_frames` (generated), each a `foxglove.CompressedImage` message whose
`frame_id` is the decimal frame id that transitions name, so the files open in Foxglove.

The schema is the well-known Foxglove one, built here from its field list (it imports
`google/protobuf/timestamp.proto`, which protobuf ships), so no generated code is needed.
Pixels are uint8 [H, W, C] here; the models take float32 NCHW in [0, 1] (§2), which
`to_model`/`from_model` convert, rounding to the nearest PNG level.

    png = encode_png(render(env, 64))            # [64, 64, 3] uint8 -> PNG bytes
    message = compressed_image(7, png, log_time)  # frame id 7
"""

from __future__ import annotations

import io

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

FRAMES_TOPIC = "/ctdg/frames"
COUNTERFACTUAL_FRAMES_TOPIC = "/ctdg/counterfactual_frames"
SCHEMA_NAME = "foxglove.CompressedImage"


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    """foxglove/CompressedImage.proto: timestamp 1, data 2, format 3, frame_id 4."""
    f = descriptor_pb2.FileDescriptorProto(name="foxglove/CompressedImage.proto", package="foxglove",
                                           syntax="proto3", dependency=["google/protobuf/timestamp.proto"])
    m = f.message_type.add(name="CompressedImage")
    T = descriptor_pb2.FieldDescriptorProto
    m.field.add(name="timestamp", number=1, type=T.TYPE_MESSAGE, type_name=".google.protobuf.Timestamp",
                label=T.LABEL_OPTIONAL)
    m.field.add(name="data", number=2, type=T.TYPE_BYTES, label=T.LABEL_OPTIONAL)
    m.field.add(name="format", number=3, type=T.TYPE_STRING, label=T.LABEL_OPTIONAL)
    m.field.add(name="frame_id", number=4, type=T.TYPE_STRING, label=T.LABEL_OPTIONAL)
    return f


def _timestamp_descriptor() -> descriptor_pb2.FileDescriptorProto:
    file = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(file)
    return file


def schema_data() -> bytes:
    """A self-contained FileDescriptorSet: timestamp.proto, then CompressedImage.proto."""
    return descriptor_pb2.FileDescriptorSet(file=[_timestamp_descriptor(), _file_descriptor()]).SerializeToString()


_pool = descriptor_pool.DescriptorPool()
_pool.Add(_timestamp_descriptor())
_pool.Add(_file_descriptor())
CompressedImage = message_factory.GetMessageClass(_pool.FindMessageTypeByName(SCHEMA_NAME))


def compressed_image(frame_id: int, png: bytes, log_time: int):
    """The message of one frame; its timestamp is the record's `log_time`."""
    stamp = {"seconds": log_time // 1_000_000_000, "nanos": log_time % 1_000_000_000}
    return CompressedImage(timestamp=stamp, data=png, format="png", frame_id=str(frame_id))


def encode_png(pixels: np.ndarray) -> bytes:
    """uint8 [H, W, C] (C 1, 3 or 4) to PNG."""
    from PIL import Image

    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] not in (1, 3, 4):
        raise ValueError(f"a frame is uint8 [H, W, C] with C 1, 3 or 4, got {pixels.dtype} {pixels.shape}")
    image = Image.fromarray(pixels[:, :, 0] if pixels.shape[2] == 1 else pixels)
    out = io.BytesIO()
    image.save(out, format="png")
    return out.getvalue()


def decode_png(data: bytes, frame_id: int, shape: tuple[int, int, int]) -> np.ndarray:
    """PNG to uint8 [H, W, C], refusing one that does not decode or is not `shape` (C, H, W).

    A PNG's channels are its colour type's, 8 bits each (as ctdg-infer's frames module reads
    them): grey 1, grey and alpha 2, RGB 3, RGBA 4; a palette gives its colours' RGB, RGBA where
    it has a transparency chunk; grey of fewer bits is scaled to 8. A transparency chunk on a
    grey or RGB PNG (one colour keyed transparent) adds no channel."""
    from PIL import Image, UnidentifiedImageError

    c, h, w = shape
    undecodable = (UnidentifiedImageError, Image.DecompressionBombError, OSError, ValueError)
    try:
        image = Image.open(io.BytesIO(data))
    except undecodable as e:
        raise ValueError(f"frame {frame_id}: not a decodable PNG ({e})") from None
    # More than twice the shape's pixels: refused from the header, before the pixels are given
    # memory, as ctdg-infer's frames module refuses it.
    if image.size[0] * image.size[1] > 2 * h * w:
        raise ValueError(f"frame {frame_id}: {image.size[0]}x{image.size[1]} pixels, more than twice the dataset's "
                         f"image_shape {c},{h},{w}")
    try:
        image.load()
    except undecodable as e:
        raise ValueError(f"frame {frame_id}: not a decodable PNG ({e})") from None
    if image.format != "PNG":
        raise ValueError(f"frame {frame_id}: format {image.format}, the contract's frames are PNG")
    if image.mode in ("P", "PA"):  # a palette's indices are not pixels
        image = image.convert("RGBA" if image.mode == "PA" or "transparency" in image.info else "RGB")
    elif image.mode == "1":
        image = image.convert("L")
    pixels = np.asarray(image)
    pixels = pixels[:, :, None] if pixels.ndim == 2 else pixels
    if pixels.shape != (h, w, c) or pixels.dtype != np.uint8:
        raise ValueError(f"frame {frame_id}: {pixels.shape[1]}x{pixels.shape[0]} pixels of {pixels.shape[2]} "
                         f"channel(s), {pixels.dtype}; the dataset's image_shape is {c},{h},{w} (uint8)")
    return pixels


def render(env, size: int) -> np.ndarray:
    """The env's `rgb_array` render, resized to size x size (bilinear, as the thesis' frames)."""
    from PIL import Image

    pixels = env.render()
    if pixels.shape[:2] != (size, size):
        pixels = np.asarray(Image.fromarray(pixels).resize((size, size), Image.BILINEAR))
    return pixels


def to_model(pixels: np.ndarray) -> np.ndarray:
    """uint8 [..., H, W, C] to float32 [..., C, H, W] in [0, 1] (contract §2)."""
    return np.moveaxis(pixels, -1, -3).astype(np.float32) / 255.0


def from_model(values: np.ndarray) -> np.ndarray:
    """float32 [..., C, H, W] to uint8 [..., H, W, C], clipped to [0, 1] and rounded to the nearest level."""
    return np.moveaxis(np.rint(np.clip(values, 0.0, 1.0) * 255.0).astype(np.uint8), -3, -1)
