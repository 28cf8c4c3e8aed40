"""Image states (contract §1.3): the collector's rendered frames checked against Gymnasium
rendering an independent replay, and the reader against files written from the contract alone,
with every refusal it owes (a missing frame, a frame of the wrong size, an undecodable PNG, a
frame of another format, a frame schema that is not self-contained)."""

import io

import gymnasium as gym
import numpy as np
import pytest
from google.protobuf import descriptor_pb2
from mcap.writer import Writer
from PIL import Image

from ctdg_train import ctdg_pb2, frames
from ctdg_train.__main__ import main as cli
from ctdg_train.dataset import SCHEMA_NAME, read_dataset, schema_data

SIZE, TRANSITIONS = 32, 60


@pytest.fixture(scope="module")
def image_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("frames") / "acrobot-images.mcap"
    cli(["collect", "--env", "acrobot", "--render", str(SIZE), "--transitions", str(TRANSITIONS), "--seed", "3",
         "--out", str(path)])
    return path


def gym_render(env) -> np.ndarray:
    pixels = env.render()
    return np.asarray(Image.fromarray(pixels).resize((SIZE, SIZE), Image.BILINEAR))


def test_metadata_and_frame_layout(image_path):
    ds = read_dataset(image_path, frames=True)
    assert ds.metadata["state_kind"] == "image" and ds.metadata["image_shape"] == f"3,{SIZE},{SIZE}"
    assert "state_dim" not in ds.metadata and ds.metadata["noise"] == "none"
    assert ds.state.shape == (TRANSITIONS, 2, 0) and ds.state_frames.shape == (TRANSITIONS, 2)
    # one frame per episode start, then per transition the factual one and both other actions'
    episodes = int(ds.episode.max()) + 1
    assert len(ds.frames) == episodes + 3 * TRANSITIONS
    assert all(f.shape == (SIZE, SIZE, 3) and f.dtype == np.uint8 for f in ds.frames.values())
    for row in range(1, TRANSITIONS):
        if ds.step[row]:  # the stack shifts by one frame id
            assert ds.state_frames[row][-1] == ds.next_frame_id[row - 1]
            assert ds.state_frames[row][0] == ds.state_frames[row - 1][1]


def test_frames_are_gymnasium_renders_of_an_independent_replay(image_path, monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    ds = read_dataset(image_path, frames=True)
    env = gym.make("Acrobot-v1", render_mode="rgb_array")
    other = gym.make("Acrobot-v1", render_mode="rgb_array")
    env.reset(seed=3)
    other.reset(seed=4)
    np.testing.assert_array_equal(ds.frames[int(ds.state_frames[0][0])], gym_render(env))
    for row in range(len(ds)):
        assert ds.step[row] == row, "a random Acrobot episode outlasts the 60 transitions"
        for j in np.flatnonzero(ds.cf_source == row):
            other.unwrapped.state = np.array(env.unwrapped.state, copy=True)
            _, reward, terminated, _, _ = other.step(int(ds.cf_discrete_action[j]))
            np.testing.assert_array_equal(ds.frames[int(ds.cf_next_frame_id[j])], gym_render(other))
            assert ds.cf_reward[j] == reward and ds.cf_terminated[j] == terminated
        env.step(int(ds.discrete_action[row]))
        np.testing.assert_array_equal(ds.frames[int(ds.next_frame_id[row])], gym_render(env))


def png(pixels) -> bytes:
    out = io.BytesIO()
    Image.fromarray(np.asarray(pixels, dtype=np.uint8)).save(out, format="png")
    return out.getvalue()


def contract_file(path, frame_data: dict[int, bytes], named: list[int], formats: dict[int, str] | None = None,
                  frame_schema: bytes | None = None) -> None:
    """One image transition naming frames `named`, with the frames `frame_data` before it,
    written with the mcap library from the contract's text alone (not DatasetWriter); a frame's
    `format` is `png` unless `formats` gives another, and the frames' schema data is
    `frame_schema` where given."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("ctdg.dataset", {"format_version": "1", "env": "Acrobot-v1", "state_kind": "image",
                                        "image_shape": "3,4,4", "stack_len": "2", "action_space": "discrete:3",
                                        "noise": "none", "dt": "0.2"})
        image_schema = w.register_schema("foxglove.CompressedImage", "protobuf",
                                         frames.schema_data() if frame_schema is None else frame_schema)
        frame_channel = w.register_channel("/ctdg/frames", "protobuf", image_schema)
        for i, data in frame_data.items():
            message = frames.CompressedImage(data=data, format=(formats or {}).get(i, "png"), frame_id=str(i))
            w.add_message(frame_channel, log_time=0, publish_time=0, data=message.SerializeToString())
        channel = w.register_channel("/ctdg/transitions", "protobuf", w.register_schema(SCHEMA_NAME, "protobuf", schema_data()))
        t = ctdg_pb2.Transition(index=0, state_frames=named[:2], next_frame_id=named[2], discrete_action=1)
        w.add_message(channel, log_time=1, publish_time=1, data=t.SerializeToString())
        w.finish()


def test_reads_a_file_written_from_the_contract_alone(tmp_path):
    pixels = {i: np.full((4, 4, 3), 40 * i) for i in range(3)}
    contract_file(tmp_path / "ok.mcap", {i: png(p) for i, p in pixels.items()}, [0, 1, 2])
    ds = read_dataset(tmp_path / "ok.mcap", frames=True)
    assert ds.state_frames.tolist() == [[0, 1]] and ds.next_frame_id.tolist() == [2]
    for i, p in pixels.items():
        np.testing.assert_array_equal(ds.frames[i], p)
    # without frames=True the reader leaves the frames alone
    assert read_dataset(tmp_path / "ok.mcap").frames is None


@pytest.mark.parametrize("frame_data, named, message", [
    ({0: None, 1: None}, [0, 1, 7], "transition 0 names frame 7, which is not written before it"),
    ({0: np.zeros((4, 5, 3)), 1: None, 2: None}, [0, 1, 2], "frame 0: 5x4 pixels of 3 channel(s), uint8; the dataset's image_shape is 3,4,4"),
    ({1: np.zeros((4, 4)), 0: None, 2: None}, [0, 1, 2], "frame 1: 4x4 pixels of 1 channel(s)"),
    ({0: b"\x89PNG not really", 1: None, 2: None}, [0, 1, 2], "frame 0: not a decodable PNG"),
])
def test_refusals_name_the_frame(tmp_path, frame_data, named, message):
    data = {i: png(np.zeros((4, 4, 3))) if v is None else v if isinstance(v, bytes) else png(v)
            for i, v in frame_data.items()}
    contract_file(tmp_path / "bad.mcap", data, named)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_dataset(tmp_path / "bad.mcap", frames=True)


@pytest.mark.parametrize("side, message", [
    (8_000, "frame 5: 8000x8000 pixels, more than twice the dataset's image_shape 3,64,64"),
    # Past Pillow's own bound on a decompression bomb, which it raises at the header.
    (100_000, "frame 5: not a decodable PNG .*decompression bomb"),
])
def test_a_png_declaring_far_more_pixels_than_the_shape_is_refused_from_its_header(side, message):
    """As ctdg-infer's frames module refuses it, before its pixels (8 000 x 8 000 RGB: 192 MB)."""
    import struct
    import zlib
    data = bytearray(png(np.zeros((1, 2, 3))))
    data[16:24] = struct.pack(">II", side, side)  # IHDR's width and height
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    with pytest.raises(ValueError, match=message):
        frames.decode_png(bytes(data), 5, (3, 64, 64))


def test_a_frame_in_another_format_or_a_schema_lacking_an_import_is_refused_as_ctdg_infer_refuses_it(tmp_path):
    # tests/cli.rs: frames_that_break_the_contract_are_refused_before_the_work
    data = {i: png(np.zeros((4, 4, 3))) for i in range(3)}
    contract_file(tmp_path / "jpeg.mcap", data, [0, 1, 2], formats={1: "jpeg"})
    for frames_too in (True, False):
        with pytest.raises(ValueError, match="frame '1' on `/ctdg/frames` has `format` 'jpeg'; the contract's "
                                             "frames are `png`"):
            read_dataset(tmp_path / "jpeg.mcap", frames=frames_too)
    # CompressedImage.proto imports timestamp.proto: a set without it is not self-contained.
    lacking = descriptor_pb2.FileDescriptorSet.FromString(frames.schema_data())
    del lacking.file[0]
    contract_file(tmp_path / "lacking.mcap", data, [0, 1, 2], frame_schema=lacking.SerializeToString())
    with pytest.raises(ValueError, match="the schema data of channel `/ctdg/frames` is not a self-contained "
                                         "FileDescriptorSet defining `foxglove.CompressedImage` \\(contract §1.3\\): "
                                         "`foxglove/CompressedImage.proto` imports `google/protobuf/timestamp.proto`"):
        read_dataset(tmp_path / "lacking.mcap", frames=True)
    with pytest.raises(ValueError, match="the schema data of channel `/ctdg/frames` is not a self-contained"):
        read_dataset(tmp_path / "lacking.mcap")  # checked without the frames too, as ctdg-infer checks it


def test_model_pixels_round_trip_within_one_level():
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, 256, size=(2, 5, 6, 3), dtype=np.uint8)
    values = frames.to_model(pixels)
    assert values.shape == (2, 3, 5, 6) and values.dtype == np.float32 and 0 <= values.min() <= values.max() <= 1
    np.testing.assert_array_equal(frames.from_model(values), pixels)
    noisy = values + rng.uniform(-0.49, 0.49, size=values.shape).astype(np.float32) / 255
    assert np.abs(frames.from_model(noisy).astype(int) - pixels).max() <= 1


def _png(color_type: int, depth: int, rows: bytes, palette: bytes = b"", trns: bytes = b"") -> bytes:
    """A 2x1 PNG built chunk by chunk, so that each colour type and bit depth is the one named."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 1, depth, color_type, 0, 0, 0))
    png += (chunk(b"PLTE", palette) if palette else b"") + (chunk(b"tRNS", trns) if trns else b"")
    return png + chunk(b"IDAT", zlib.compress(b"\x00" + rows)) + chunk(b"IEND", b"")


@pytest.mark.parametrize("png, channels, pixels", [
    # a palette: its colours; with a transparency chunk, RGBA
    (_png(3, 8, bytes([1, 0]), palette=bytes([10, 20, 30, 200, 210, 220])), 3, [[200, 210, 220], [10, 20, 30]]),
    (_png(3, 8, bytes([1, 0]), palette=bytes([10, 20, 30, 200, 210, 220]), trns=bytes([255, 0])), 4,
     [[200, 210, 220, 0], [10, 20, 30, 255]]),
    # a colour keyed transparent on RGB or grey adds no channel
    (_png(2, 8, bytes([1, 2, 3, 4, 5, 6]), trns=bytes([0, 1, 0, 2, 0, 3])), 3, [[1, 2, 3], [4, 5, 6]]),
    (_png(0, 8, bytes([7, 9]), trns=bytes([0, 7])), 1, [[7], [9]]),
    # one bit of grey, and four, scaled to 8
    (_png(0, 1, bytes([0b1000_0000])), 1, [[255], [0]]),
    (_png(0, 4, bytes([0xF3])), 1, [[255], [51]]),
], ids=["palette", "palette-transparent", "rgb-keyed", "grey-keyed", "grey-1-bit", "grey-4-bit"])
def test_every_colour_type_gives_its_colour_channels(png, channels, pixels):
    """The rule ctdg-infer's frames module holds (its test of the same name): both halves read
    the same pixels from any PNG the contract allows."""
    np.testing.assert_array_equal(frames.decode_png(png, 1, (channels, 1, 2)), np.array([pixels], np.uint8))


def test_sixteen_bit_channels_are_refused():
    with pytest.raises(ValueError, match="frame 1: "):
        frames.decode_png(_png(0, 16, bytes([1, 0, 2, 0])), 1, (1, 1, 2))
