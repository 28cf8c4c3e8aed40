"""Dataset layout (contract §1): writer and reader round trip, and files made by other writers."""

import fcntl
import os
import signal
import subprocess
import sys
import time
import zlib

import lz4.frame
import numpy as np
import pytest
import zstandard
from google.protobuf import descriptor_pb2
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Schema
from mcap.writer import CompressionType, Writer

from ctdg_train import ctdg_pb2, frames
from ctdg_train.dataset import DatasetWriter, check_output, read_dataset, schema_data
from ctdg_train.subset import read_records
from conftest import ctdg_infer

META = {"env": "Test-v0", "state_kind": "numeric", "state_dim": "3", "stack_len": "2",
        "action_space": "discrete:4", "noise": "observation:normal:0.01:1.0", "dt": "0.05"}


def transitions(n=7, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        a = int(rng.integers(4))
        cfs = [ctdg_pb2.Outcome(discrete_action=b, next_frame=rng.normal(size=3).astype(np.float32),
                                reward=float(rng.normal()), terminated=bool(b == 3))
               for b in range(4) if b != a and (i % 3 or b < 2)]  # varying counts, some rows fewer
        out.append(ctdg_pb2.Transition(
            index=i, episode=i // 4, step=i % 4, state=rng.normal(size=6).astype(np.float32),
            next_frame=rng.normal(size=3).astype(np.float32), discrete_action=a, reward=float(rng.normal()),
            terminated=i == 3, truncated=i == 6, noise=rng.normal(size=3).astype(np.float32),
            counterfactuals=cfs))
    return out


def check_matches(ds, msgs):
    assert len(ds) == len(msgs)
    for row, m in enumerate(msgs):
        assert ds.index[row] == m.index and ds.episode[row] == m.episode and ds.step[row] == m.step
        np.testing.assert_array_equal(ds.state[row], np.reshape(m.state, (2, 3)))
        np.testing.assert_array_equal(ds.next_frame[row], m.next_frame)
        np.testing.assert_array_equal(ds.noise[row], m.noise)
        assert ds.discrete_action[row] == m.discrete_action
        np.testing.assert_array_equal(ds.action[row], np.eye(4)[m.discrete_action])
        assert ds.reward[row] == np.float32(m.reward)
        assert ds.terminated[row] == m.terminated and ds.truncated[row] == m.truncated
        mine = np.flatnonzero(ds.cf_source == row)
        assert len(mine) == len(m.counterfactuals)
        for j, o in zip(mine, m.counterfactuals):
            assert ds.cf_discrete_action[j] == o.discrete_action
            np.testing.assert_array_equal(ds.cf_action[j], np.eye(4)[o.discrete_action])
            np.testing.assert_array_equal(ds.cf_next_frame[j], o.next_frame)
            assert ds.cf_reward[j] == np.float32(o.reward) and ds.cf_terminated[j] == o.terminated


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_round_trip(tmp_path, compression):
    msgs = transitions()
    with DatasetWriter(tmp_path / "d.mcap", META, compression=compression) as w:
        for m in msgs:
            w.write(m)
    ds = read_dataset(tmp_path / "d.mcap")
    assert ds.metadata == {"format_version": "1", **META}
    check_matches(ds, msgs)


def test_layout_seen_by_a_generic_reader(tmp_path):
    msgs = transitions()
    with DatasetWriter(tmp_path / "d.mcap", META) as w:
        for m in msgs:
            w.write(m)
    with open(tmp_path / "d.mcap", "rb") as f:
        reader = make_reader(f)
        assert {m.name: dict(m.metadata) for m in reader.iter_metadata()}["ctdg.dataset"]["dt"] == "0.05"
        seen = list(reader.iter_messages())
    assert all(ch.topic == "/ctdg/transitions" and ch.message_encoding == "protobuf" for _, ch, _ in seen)
    assert all(s.name == "ctdg.Transition" and s.encoding == "protobuf" and s.data == schema_data()
               for s, _, _ in seen)
    # log_time is the time of s_{t+1}: (index + 1) steps of dt = 0.05 s
    assert [m.log_time for _, _, m in seen] == [(i + 1) * 50_000_000 for i in range(len(msgs))]


def test_foreign_file_other_channels_unchunked_shuffled(tmp_path):
    """A third-party file: no chunks, extra channels and metadata, messages out of index order."""
    msgs = transitions(9, seed=1)
    with open(tmp_path / "f.mcap", "wb") as f:
        w = Writer(f, use_chunking=False, compression=CompressionType.NONE)
        w.start()
        w.add_metadata("something.else", {"a": "b"})
        other = w.register_channel("/other", "json", w.register_schema("x", "jsonschema", b"{}"))
        w.add_message(other, log_time=0, publish_time=0, data=b"{}")
        w.add_metadata("ctdg.dataset", {"format_version": "1", **META})
        ch = w.register_channel("/ctdg/transitions", "protobuf",
                                w.register_schema("ctdg.Transition", "protobuf", schema_data()))
        for m in [*msgs[4:], *msgs[:4]]:
            w.add_message(ch, log_time=m.index, publish_time=m.index, data=m.SerializeToString())
            w.add_message(other, log_time=m.index, publish_time=m.index, data=b"{}")
        w.finish()
    check_matches(read_dataset(tmp_path / "f.mcap"), msgs)


def test_rejects_bad_files(tmp_path):
    # Another version of the contract: refused by the reader, and never written by the writer.
    write_foreign(tmp_path / "v2.mcap", transitions(1), {**META, "format_version": "2"})
    with pytest.raises(ValueError, match="format_version '2'"):
        read_dataset(tmp_path / "v2.mcap")
    with pytest.raises(ValueError, match="format_version '2'"):
        DatasetWriter(tmp_path / "x.mcap", {**META, "format_version": "2"})
    with pytest.raises(ValueError, match="dense"):
        with DatasetWriter(tmp_path / "gap.mcap", META) as w:
            w.write(transitions(2)[1])
    with pytest.raises(ValueError, match="lacks"):
        DatasetWriter(tmp_path / "x.mcap", {k: v for k, v in META.items() if k != "dt"})
    # Nothing its reader (or ctdg-infer) would refuse: `dt` in seconds, observed experience OBSERVED.
    with pytest.raises(ValueError, match="`dt` = '0' is not a positive number of seconds between steps"):
        DatasetWriter(tmp_path / "x.mcap", {**META, "dt": "0"})
    with pytest.raises(ValueError, match="`image_shape` = '3,8,8' on numeric states, whose record has none"):
        DatasetWriter(tmp_path / "x.mcap", {**META, "image_shape": "3,8,8"})
    generated = transitions(1)[0]
    generated.origin = ctdg_pb2.COUNTERFACTUAL
    with pytest.raises(ValueError, match="transition 0 has origin 1; observed experience is OBSERVED"):
        with DatasetWriter(tmp_path / "origin.mcap", META) as w:
            w.write(generated)
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "origin.mcap").exists()


def test_interrupted_writer_leaves_the_previous_file(tmp_path):
    path = tmp_path / "d.mcap"
    with DatasetWriter(path, META) as w:
        for t in transitions(3):
            w.write(t)
    before = path.read_bytes()
    with pytest.raises(KeyboardInterrupt):
        with DatasetWriter(path, META) as w:
            w.write(transitions(1)[0])
            raise KeyboardInterrupt
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.mcap"]  # no partial file either
    assert len(read_dataset(path)) == 3


def test_writers_lock_their_partial_files_and_two_of_one_path_write_beside_each_other(tmp_path):
    """ctdg-infer removes a partial file beside its destination only when it can lock it, so a
    writer holds its lock until the rename; a second writer of the same path takes the next name."""
    path = tmp_path / "d.mcap"
    first, second = DatasetWriter(path, META), DatasetWriter(path, META)
    pid = os.getpid()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([f".d.mcap.{pid}.partial", f".d.mcap.{pid}-1.partial"])
    for partial in tmp_path.iterdir():
        with open(partial, "rb") as f, pytest.raises(BlockingIOError):
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    second.write(transitions(1)[0])
    second.close()
    for t in transitions(3):
        first.write(t)
    first.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.mcap"]
    assert len(read_dataset(path)) == 3


def test_a_writer_removes_the_partial_files_dead_writers_left_and_keeps_live_ones(tmp_path):
    """A killed run leaves its partial file unlocked, under the name the next run of the same
    process id (PID 1 in a container) would take: it is removed, as ctdg-infer removes it, while
    a file another writer holds locked stays, whatever its id."""
    path = tmp_path / "d.mcap"
    pid = os.getpid()
    dead = [tmp_path / f".d.mcap.{pid}.partial", tmp_path / f".d.mcap.{pid}-1.partial"]
    for p in dead:
        p.write_bytes(b"half a file")
    live = tmp_path / ".d.mcap.1.partial"
    live.write_bytes(b"being written")
    other = tmp_path / ".e.mcap.7.partial"
    other.write_bytes(b"another destination's")
    not_ours = tmp_path / ".d.mcap.\u0661\u0662.partial"  # digits, but not ASCII ones: no name ctdg gives
    not_ours.write_bytes(b"someone else's")
    with open(live, "r+b") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with DatasetWriter(path, META) as w:
            w.write(transitions(1)[0])
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["d.mcap", live.name, other.name, not_ours.name])
    with DatasetWriter(path, META) as w:
        w.write(transitions(1)[0])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["d.mcap", other.name, not_ours.name])


def test_run_files_are_written_as_datasets_are(tmp_path):
    """checkpoint.write_atomically (checkpoints, exported models, golden files): a locked
    temporary name of its own, a dead writer's swept and a live one's kept, and a failed write
    leaves the previous file and nothing else."""
    from ctdg_train.checkpoint import write_atomically

    out = tmp_path / "model.onnx"
    out.write_bytes(b"old")
    dead = tmp_path / f".model.onnx.{os.getpid()}.partial"
    dead.write_bytes(b"half a model")
    live = tmp_path / ".model.onnx.1.partial"
    live.write_bytes(b"being written")
    with open(live, "r+b") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        write_atomically(out, b"new")
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["model.onnx", live.name])
    live.unlink()
    with pytest.raises(TypeError):
        write_atomically(out, 12345)  # fails inside the write, after the temporary file is made
    assert [p.name for p in tmp_path.iterdir()] == ["model.onnx"] and out.read_bytes() == b"new"


def test_writer_creates_the_output_folder(tmp_path):
    """`collect --out runs/images.mcap` on a fresh clone: the folder is made, not a FileNotFoundError."""
    path = tmp_path / "runs" / "deeper" / "d.mcap"
    with DatasetWriter(path, META) as w:
        for t in transitions(3):
            w.write(t)
    assert len(read_dataset(path)) == 3


def write_foreign(path, msgs, meta=None, schema=None, before=None, **options):
    """`msgs` and a `ctdg.dataset` record (`meta`, default META) by the plain mcap writer, the
    transitions' schema data `schema` (default the contract's), after what `before(writer)`
    writes."""
    with open(path, "wb") as f:
        w = Writer(f, **options)
        w.start()
        if before:
            before(w)
        w.add_metadata("ctdg.dataset", {"format_version": "1", **META} if meta is None else meta)
        schema_id = w.register_schema("ctdg.Transition", "protobuf", schema_data() if schema is None else schema)
        ch = w.register_channel("/ctdg/transitions", "protobuf", schema_id)
        for m in msgs:
            w.add_message(ch, log_time=m.index, publish_time=m.index, data=m.SerializeToString())
        w.finish()


def write_unchunked(path, msgs, edit, after=False):
    """`msgs` on the contract's channel, unchunked, and what `edit(writer, schema id, channel id)`
    writes before them (or `after` them)."""
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        w.add_metadata("ctdg.dataset", {"format_version": "1", **META})
        schema = w.register_schema("ctdg.Transition", "protobuf", schema_data())
        channel = w.register_channel("/ctdg/transitions", "protobuf", schema)
        if not after:
            edit(w, schema, channel)
        for m in msgs:
            w.add_message(channel, log_time=m.index, publish_time=m.index, data=m.SerializeToString())
        if after:
            edit(w, schema, channel)
        w.finish()


@pytest.mark.parametrize("key, value, message", [
    ("state_kind", "numerical", "`state_kind` = 'numerical' is neither `numeric` nor `image`"),
    ("state_dim", None, r"lacks \['state_dim'\]"),
    ("stack_len", "two", "`stack_len` = 'two' is not a positive integer"),
    ("state_dim", "0", "`state_dim` = '0' is not a positive integer"),
    ("action_space", "discrete:0", "action_space 'discrete:0' is neither"),
    ("action_space", "box:2:1:-1", "LOW < HIGH"),
    ("action_space", "box:6:-inf:inf", "both finite"),
    # Bounds and noise are 32-bit floats to ctdg-infer, N a 32-bit count: -1e39 is -inf, 1e-50 is 0.
    ("action_space", "box:3:-1e39:1", "both finite"),
    ("action_space", "box:3:0:1e-50", "LOW < HIGH"),
    ("action_space", "discrete:4294967296", "is neither"),
    ("noise", "process:normal:0:1e39", "is neither `none` nor"),
    # The numbers as ctdg-infer reads them: ASCII digits for counts, no spaces or underscores.
    ("stack_len", "\u0662", "is not a positive integer"),
    ("stack_len", "+2", "is not a positive integer"),
    ("stack_len", "2\x1f", "is not a positive integer"),  # not whitespace to Rust's trim, though to Python's strip
    ("action_space", "discrete:0_3", "is neither"),
    ("action_space", "discrete: 3", "is neither"),
    ("action_space", "box:3: -1:1", "is neither"),
    ("noise", "garbage", "noise 'garbage' is neither `none` nor"),
    ("noise", "sensor:normal:0:1", "is neither `none` nor"),
    ("noise", "observation:normal:0:-1", "STD >= 0"),
    # What §1.1 asks beyond the arrays' shape, as ctdg-infer refuses it: every key of the table,
    # `dt` a positive number of seconds, no shape key of the other kind of state.
    ("dt", None, r"lacks \['dt'\]"),
    ("env", None, r"lacks \['env'\]"),
    ("dt", "0", "`dt` = '0' is not a positive number of seconds between steps"),
    ("dt", "-0.05", "is not a positive number of seconds"),
    ("dt", "nan", "is not a positive number of seconds"),
    ("dt", "0.05s", "is not a positive number of seconds"),
    ("image_shape", "3,8,8", "`image_shape` = '3,8,8' on numeric states, whose record has none"),
    # One model row past 2^31 floats, as ctdg-infer's contract::MAX_ROW_FLOATS refuses it.
    ("state_dim", "715827882", "a model row of this experience .* holds more than 2147483648 floats"),
    ("action_space", "box:1073741824:-1:1", "holds more than 2147483648 floats"),
    ("action_space", "discrete:4294967295", "holds more than 2147483648 floats"),
])
def test_refuses_a_dataset_record_that_breaks_section_1_1(tmp_path, key, value, message):
    """As ctdg-infer's contract module refuses it, by the key, the value and the file."""
    meta = {"format_version": "1", **META, key: value}
    write_foreign(tmp_path / "m.mcap", transitions(3), {k: v for k, v in meta.items() if v is not None})
    with pytest.raises(ValueError, match=f"m.mcap: .*{message}"):
        read_dataset(tmp_path / "m.mcap")


def test_reads_metadata_values_trimmed_as_ctdg_infer_does(tmp_path):
    meta = {"format_version": " 1", **META, "state_kind": "numeric ", "action_space": f" {META['action_space']} "}
    write_foreign(tmp_path / "t.mcap", transitions(3), meta)
    ds = read_dataset(tmp_path / "t.mcap")
    assert (ds.metadata["format_version"], ds.metadata["state_kind"], ds.metadata["action_space"]) == ("1", "numeric", META["action_space"])


def test_refuses_what_breaks_the_channels_and_records(tmp_path):
    """As ctdg-infer refuses them: a second `ctdg.dataset` record, a schema of another encoding,
    no `/ctdg/transitions` channel."""
    def write(path, records):
        with open(path, "wb") as f:
            w = Writer(f)
            w.start()
            w.add_metadata("ctdg.dataset", {"format_version": "1", **META})
            records(w)
            w.finish()

    def observed(w, encoding="protobuf"):
        ch = w.register_channel("/ctdg/transitions", "protobuf", w.register_schema("ctdg.Transition", encoding, schema_data()))
        for m in transitions(2):
            w.add_message(ch, log_time=m.index, publish_time=m.index, data=m.SerializeToString())

    write(tmp_path / "two.mcap", lambda w: (observed(w), w.add_metadata("ctdg.dataset", {"format_version": "1", **META, "stack_len": "3"})))
    with pytest.raises(ValueError, match="more than one `ctdg.dataset` metadata record"):
        read_dataset(tmp_path / "two.mcap")
    write(tmp_path / "json.mcap", lambda w: observed(w, "jsonschema"))
    with pytest.raises(ValueError, match="must carry protobuf ctdg.Transition .*found protobuf messages of jsonschema"):
        read_dataset(tmp_path / "json.mcap")
    write(tmp_path / "none.mcap", lambda w: None)
    with pytest.raises(ValueError, match="no `/ctdg/transitions` channel"):
        read_dataset(tmp_path / "none.mcap")


def test_what_the_contract_asks_beyond_the_shape_is_refused_as_ctdg_infer_refuses_it(tmp_path):
    """tests/cli.rs: a_dataset_breaking_the_contract_beyond_its_shape_is_refused_by_name. Observed
    experience on the observed channel, generated on its own (§1.2, §1.4), and schema data that a
    generic decoder reads (§1.2)."""
    msgs = transitions(6)
    msgs[3].origin = ctdg_pb2.COUNTERFACTUAL
    write_foreign(tmp_path / "origin.mcap", msgs)
    with pytest.raises(ValueError, match="observed transition 3: `origin` is COUNTERFACTUAL, on the channel of "
                                         "observed experience"):
        read_dataset(tmp_path / "origin.mcap")
    msgs[3].origin = 7
    write_foreign(tmp_path / "unknown.mcap", msgs)
    with pytest.raises(ValueError, match="observed transition 3: `origin` is 7"):
        read_dataset(tmp_path / "unknown.mcap")
    source = transitions(2)
    generated = ctdg_pb2.Transition(index=0, state=source[0].state, next_frame=source[0].next_frame, source_index=0)
    with open(tmp_path / "generated.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("ctdg.dataset", {"format_version": "1", **META})
        schema = w.register_schema("ctdg.Transition", "protobuf", schema_data())
        for topic, messages in [("/ctdg/transitions", source), ("/ctdg/counterfactuals", [generated])]:
            ch = w.register_channel(topic, "protobuf", schema)
            for m in messages:
                w.add_message(ch, log_time=m.index, publish_time=m.index, data=m.SerializeToString())
        w.finish()
    with pytest.raises(ValueError, match="counterfactual 0: `origin` is OBSERVED, on the channel of generated"):
        read_dataset(tmp_path / "generated.mcap")

    lacking = descriptor_pb2.FileDescriptorSet.FromString(schema_data())
    lacking.file[0].message_type.remove(next(m for m in lacking.file[0].message_type if m.name == "Outcome"))
    without_outcome = lacking.SerializeToString()
    unreadable = ("the schema data of channel `/ctdg/transitions` is not a self-contained FileDescriptorSet defining "
                  "`ctdg.Transition` \\(contract §1.2\\): ")
    for name, data, why in [("empty", b"", "it is empty"), ("garbage", b"\xff\xff\xff", "it does not decode as one"),
                            ("frame", frames.schema_data(), "none of its 2 file\\(s\\) defines `ctdg.Transition`"),
                            ("no-outcome", without_outcome, "field `ctdg.Transition.counterfactuals` is of type "
                                                            "`.ctdg.Outcome`, which it does not define")]:
        write_foreign(tmp_path / f"{name}.mcap", transitions(2), schema=data)
        with pytest.raises(ValueError, match=unreadable + why):
            read_dataset(tmp_path / f"{name}.mcap")


def test_a_numeric_dataset_s_frame_is_held_to_the_contract_as_ctdg_infer_holds_it(tmp_path):
    """tests/cli.rs: frames_that_break_the_contract_are_refused_before_the_work. A frame that no
    reader of numeric states would decode is still refused: of another format, or no frame."""
    webp = frames.CompressedImage(data=b"not read", format="webp", frame_id="3").SerializeToString()
    for name, data, message in [("webp", webp, "frame '3' on `/ctdg/counterfactual_frames` has `format` 'webp'"),
                                ("garbage", b"\x0a\x02\xff\xff", "a message on `/ctdg/counterfactual_frames` is not a "
                                                                 "foxglove.CompressedImage")]:
        def frame(w, data=data):
            schema = w.register_schema("foxglove.CompressedImage", "protobuf", frames.schema_data())
            w.add_message(w.register_channel("/ctdg/counterfactual_frames", "protobuf", schema), log_time=0,
                          publish_time=0, data=data)

        write_foreign(tmp_path / f"{name}.mcap", transitions(2), before=frame)
        with pytest.raises(ValueError, match=message):
            read_dataset(tmp_path / f"{name}.mcap")


def test_refuses_a_schema_or_channel_id_given_to_two_different_records(tmp_path):
    """tests/cli.rs: a_schema_or_channel_id_given_to_two_different_records_is_refused. The mcap
    writer gives each record an id of its own, so the second is written by its record builder."""
    def twice(path, second):
        write_unchunked(path, transitions(3), lambda w, schema, channel: second(schema, channel).write(
            w._Writer__record_builder))

    twice(tmp_path / "schema.mcap", lambda schema, _: Schema(id=schema, name="ctdg.Transition", encoding="jsonschema",
                                                               data=b"{}"))
    with pytest.raises(ValueError, match=f"two schema records of id 1 differ \\(`ctdg.Transition` protobuf, "
                                         f"{len(schema_data())} bytes of data; `ctdg.Transition` jsonschema, 2 bytes\\)"):
        read_dataset(tmp_path / "schema.mcap")
    twice(tmp_path / "channel.mcap", lambda schema, channel: Channel(id=channel, schema_id=schema, topic="/other",
                                                                      message_encoding="protobuf", metadata={}))
    with pytest.raises(ValueError, match="two channel records of id 1 differ \\(`/ctdg/transitions`, schema 1; "
                                         "`/other`, schema 1\\): an id names one channel"):
        read_dataset(tmp_path / "channel.mcap")


def test_the_summary_s_copies_of_records_already_read_are_skipped_by_both_halves(tmp_path):
    """A differing copy in the summary section alone is no second definition: the summary
    repeats what the data section defined, and both halves read the data section's. The file
    is written with a second schema, whose summary copy is then renumbered to the first's id."""
    path = tmp_path / "summary.mcap"
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        w.add_metadata("ctdg.dataset", {"format_version": "1", **META})
        schema = w.register_schema("ctdg.Transition", "protobuf", schema_data())
        other = w.register_schema("ctdg.Transition", "jsonschema", b"{}")
        channel = w.register_channel("/ctdg/transitions", "protobuf", schema)
        for m in transitions(3):
            w.add_message(channel, log_time=m.index, publish_time=m.index, data=m.SerializeToString())
        w.finish()
    data = bytearray(path.read_bytes())
    second = other.to_bytes(2, "little") + (15).to_bytes(4, "little") + b"ctdg.Transition"
    at = data.rindex(second)
    assert data.index(second) < at, "the summary repeats the schema"
    data[at:at + 2] = schema.to_bytes(2, "little")
    data[-12:-8] = bytes(4)  # the footer's summary CRC, 0: not computed
    path.write_bytes(bytes(data))
    assert len(read_dataset(path)) == 3
    run = subprocess.run([ctdg_infer(), "inspect", path], capture_output=True, text=True)
    assert run.returncode == 0 and "observed transitions: 3" in run.stdout, run.stderr


def test_both_halves_refuse_a_message_that_is_no_record_of_its_channel_s(tmp_path):
    """Each file is refused by read_dataset and by `ctdg-infer inspect` for the same reason. A
    message that does not decode, or whose field comes with a wire type other than its type's
    (protobuf keeps that field as an unknown one, ctdg-infer's prost refuses it), whether in a
    transition, in one of its outcomes or in a frame; a counterfactual of the observed origin;
    a message before its channel (as when only the summary declares the channel), a channel
    naming a schema not written, a schema of id 0."""
    good = transitions(3)
    outcome = ctdg_pb2.Outcome(discrete_action=1, next_frame=[0.0] * 3, reward=0.5).SerializeToString()
    wrong_outcome = good[2].SerializeToString() + b"\x72" + bytes([len(outcome) + 2]) + outcome + b"\x28\x01"
    frame = frames.CompressedImage(data=b"png", format="png", frame_id="1").SerializeToString()

    def with_message(data, topic="/ctdg/transitions"):
        def write(w, schema, channel):
            if topic == "/ctdg/frames":
                image = w.register_schema("foxglove.CompressedImage", "protobuf", frames.schema_data())
                channel = w.register_channel(topic, "protobuf", image)
            elif topic != "/ctdg/transitions":
                channel = w.register_channel(topic, "protobuf", schema)
            w.add_message(channel, log_time=9, publish_time=9, data=data)
        return write

    def late_channel(w, schema, channel):
        w.add_message(channel + 1, log_time=9, publish_time=9, data=good[0].SerializeToString())
        w.register_channel("/ctdg/counterfactuals", "protobuf", schema)

    generated = ctdg_pb2.Transition(index=0, state=good[0].state, next_frame=good[0].next_frame, source_index=0)
    cases = [
        ("garbage", with_message(b"\xff\xff\xff"),
         ["message 4 on `/ctdg/transitions` (in file order, from 1) is not a ctdg.Transition (", "(§1.2)"]),
        ("wire-type", with_message(b"\x0a\x01\x00" + good[2].SerializeToString()),
         ["message 4 on `/ctdg/transitions` (in file order, from 1) is not a ctdg.Transition (", "Transition.index"]),
        ("outcome-wire-type", with_message(wrong_outcome), ["is not a ctdg.Transition (", "Outcome.reward"]),
        ("frame-wire-type", with_message(frame + b"\x11" + bytes(8), "/ctdg/frames"),
         ["a message on `/ctdg/frames` is not a foxglove.CompressedImage (", "CompressedImage.data", "(§1.3)"]),
        ("observed-counterfactual", with_message(generated.SerializeToString(), "/ctdg/counterfactuals"),
         ["counterfactual 0: `origin` is OBSERVED, on the channel of generated experience (§1.4)"]),
        ("late-channel", late_channel, ["damaged MCAP: a message (sequence 0) on channel 2 that has no channel record before it"]),
        ("no-schema", lambda w, *_: w.register_channel("/other", "json", 7),
         ["damaged MCAP: channel", "names schema 7 before any schema record of that id"]),
        ("schema-0", lambda w, *_: Schema(id=0, name="other", encoding="json", data=b"{}").write(
            w._Writer__record_builder), ["damaged MCAP: a schema record has id 0"]),
    ]
    for name, after, needles in cases:
        path = tmp_path / f"{name}.mcap"
        write_unchunked(path, good, after, after=True)
        with pytest.raises(ValueError) as refused:
            read_dataset(path)
        run = subprocess.run([ctdg_infer(), "inspect", path], capture_output=True, text=True)
        assert run.returncode == 1, f"{name}: {run.stdout}"
        for needle in needles:
            assert needle in str(refused.value), f"{name}: {refused.value}"
            assert needle in run.stderr, f"{name}: {run.stderr}"


def test_refuses_an_image_shape_that_is_not_a_png_s(tmp_path):
    meta = {k: v for k, v in META.items() if k != "state_dim"}
    write_foreign(tmp_path / "i.mcap", [], {"format_version": "1", **meta, "state_kind": "image", "image_shape": "5,8,8"})
    with pytest.raises(ValueError, match="`image_shape` = '5,8,8' is not `C,H,W` with 1 to 4 channels"):
        read_dataset(tmp_path / "i.mcap")


@pytest.mark.parametrize("field, row", [("state", 2), ("reward", 4), ("noise", 5), ("counterfactuals", 6)])
def test_refuses_a_non_finite_value_naming_the_transition(tmp_path, field, row):
    """Training would take a NaN in silently; the reader names where it is."""
    msgs = transitions(7)
    m = msgs[row]
    if field == "state":
        m.state[3] = float("nan")
    elif field == "reward":
        m.reward = float("inf")
    elif field == "noise":
        m.noise[0] = float("-inf")
    else:
        m.counterfactuals[0].reward = float("nan")
    write_foreign(tmp_path / "n.mcap", msgs)
    named = (f"the recorded counterfactual of observed transition {row}: `reward`" if field == "counterfactuals"
             else f"observed transition {row}: `{field}`")
    with pytest.raises(ValueError, match=f"n.mcap: {named} holds the non-finite value"):
        read_dataset(tmp_path / "n.mcap")


def test_refuses_a_truncated_or_damaged_file_by_name(tmp_path):
    path = tmp_path / "d.mcap"
    write_foreign(path, transitions(7), compression=CompressionType.NONE)
    data = path.read_bytes()
    for cut in (20, len(data) // 2, len(data) - 10):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        with pytest.raises(ValueError, match="cut.mcap: truncated or damaged MCAP"):
            read_dataset(tmp_path / "cut.mcap")
    # One bit of a state flipped inside the uncompressed chunk: its CRC no longer matches.
    state = np.asarray(transitions(7)[3].state, np.float32).tobytes()
    at = data.index(state) + 1
    (tmp_path / "flip.mcap").write_bytes(data[:at] + bytes([data[at] ^ 0x40]) + data[at + 1:])
    with pytest.raises(ValueError, match="flip.mcap: truncated or damaged MCAP .*crc"):
        read_dataset(tmp_path / "flip.mcap")


MCAP_MAGIC = b"\x89MCAP0\r\n"


def write_chunked(path, compression="", compress=bytes, entries=None):
    """`transitions(7)` as a bare MCAP file of one chunk, written record by record as a third
    party might: the chunk's records `compress`ed and labelled `compression`, and the
    `ctdg.dataset` record's map `entries` as given (default META's), a repeated key kept. No
    summary; the data section's CRC 0 (not computed)."""
    inner = RecordBuilder()
    Schema(id=1, name="ctdg.Transition", encoding="protobuf", data=schema_data()).write(inner)
    Channel(id=1, schema_id=1, topic="/ctdg/transitions", message_encoding="protobuf", metadata={}).write(inner)
    for m in transitions(7):
        Message(channel_id=1, sequence=m.index, log_time=m.index, publish_time=m.index,
                data=m.SerializeToString()).write(inner)
    records = inner.end()
    out = RecordBuilder()
    Header(profile="", library="test").write(out)
    out.start_record(Opcode.METADATA)
    out.write_prefixed_string("ctdg.dataset")
    body = RecordBuilder()
    for text in (t for entry in (entries or [("format_version", "1"), *META.items()]) for t in entry):
        body.write_prefixed_string(text)
    body = body.end()
    out.write4(len(body))
    out.write(body)
    out.finish_record()
    Chunk(compression=compression, data=compress(records), message_start_time=0, message_end_time=6,
          uncompressed_crc=zlib.crc32(records), uncompressed_size=len(records)).write(out)
    DataEnd(data_section_crc=0).write(out)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(out)
    path.write_bytes(MCAP_MAGIC + out.end() + MCAP_MAGIC)


def frames_of(compress, *cuts):
    """`compress` applied to each piece of the records between `cuts` (byte offsets), the frames
    concatenated."""
    return lambda data: b"".join(compress(data[a:b]) for a, b in zip((0, *cuts), (*cuts, len(data))))


def test_chunks_of_several_zstd_or_lz4_frames_are_read_whole_by_both_halves(tmp_path):
    """RFC 8878 and the LZ4 frame format let a stream be several frames, and ctdg-infer reads them
    all; the mcap library decodes the first alone (and then calls the chunk's CRC wrong)."""
    unsized = zstandard.ZstdCompressor(write_content_size=False).compress
    cases = [("zstd", frames_of(zstandard.ZstdCompressor().compress, 100, 1000)),
             ("zstd", frames_of(unsized, 500)), ("lz4", frames_of(lz4.frame.compress, 100, 1000))]
    for i, (compression, compress) in enumerate(cases):
        path = tmp_path / f"frames-{i}.mcap"
        write_chunked(path, compression, compress)
        check_matches(read_dataset(path), transitions(7))
        run = subprocess.run([ctdg_infer(), "inspect", path], capture_output=True, text=True)
        assert run.returncode == 0 and "observed transitions: 7" in run.stdout, run.stderr
    # Frames that hold fewer bytes than the chunk's header says, or other bytes than its CRC's.
    zstd = zstandard.ZstdCompressor().compress
    write_chunked(tmp_path / "short.mcap", "zstd", lambda data: zstd(data[:-10]))
    with pytest.raises(ValueError, match="short.mcap: truncated or damaged MCAP .*a zstd chunk holds .* bytes, "
                                         "where its header says"):
        read_dataset(tmp_path / "short.mcap")
    write_chunked(tmp_path / "crc.mcap", "lz4", lambda data: lz4.frame.compress(data[:-1] + bytes([data[-1] ^ 1])))
    with pytest.raises(ValueError, match="crc.mcap: truncated or damaged MCAP .*crc"):
        read_dataset(tmp_path / "crc.mcap")


@pytest.mark.parametrize("compression", ["none", "bz2", "ZSTD"])
def test_refuses_a_chunk_of_a_compression_the_contract_does_not_name(tmp_path, compression):
    """MCAP names no compression by the empty string, and the contract allows none, zstd and lz4
    (§1): the mcap library reads any other name's chunk as uncompressed, ctdg-infer refuses it."""
    path = tmp_path / "c.mcap"
    write_chunked(path, compression)
    with pytest.raises(ValueError, match=f"c.mcap: a chunk of unsupported compression type `{compression}`; the "
                                         f"contract's chunks are uncompressed"):
        read_dataset(path)
    run = subprocess.run([ctdg_infer(), "inspect", path], capture_output=True, text=True)
    assert run.returncode == 1 and f"`{compression}`" in run.stderr, run.stderr


def test_refuses_a_key_twice_in_the_dataset_record(tmp_path):
    """Either value would read a record the file does not state; the mcap library keeps the
    last, ctdg-infer refuses the file. So do the readers of python_train and its commands."""
    path = tmp_path / "twice.mcap"
    write_chunked(path, entries=[("format_version", "1"), *META.items(), ("stack_len", "3")])
    message = "twice.mcap: metadata record `ctdg.dataset` has the key `stack_len` twice (`2`, `3`)"
    for read in (read_dataset, read_records):
        with pytest.raises(ValueError) as refused:
            read(path)
        assert message in str(refused.value)
    run = subprocess.run([sys.executable, "-m", "ctdg_train", "subset", "--data", str(path), "--transitions", "2",
                          "--out", str(tmp_path / "out.mcap")], capture_output=True, text=True)
    assert run.returncode == 1 and run.stderr == f"error: {path.parent}/{message}\n", run.stderr
    assert not (tmp_path / "out.mcap").exists()
    run = subprocess.run([ctdg_infer(), "inspect", path], capture_output=True, text=True)
    assert run.returncode == 1, run.stdout


def test_reads_an_empty_dataset(tmp_path):
    write_foreign(tmp_path / "e.mcap", [])
    ds = read_dataset(tmp_path / "e.mcap")
    assert len(ds) == 0 and ds.state.shape == (0, 2, 3)


def test_a_field_of_the_wrong_length_is_refused_naming_the_file(tmp_path):
    msgs = transitions(3)
    del msgs[1].state[2:]
    write_foreign(tmp_path / "short.mcap", msgs)
    with pytest.raises(ValueError, match=r"short.mcap: `state` has differing lengths \[2, 6\]"):
        read_dataset(tmp_path / "short.mcap")


def test_refuses_a_second_channel_on_a_contract_topic(tmp_path):
    """As ctdg-infer refuses it: tools that read one channel would pass the other's unchecked."""
    with open(tmp_path / "two.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("ctdg.dataset", {"format_version": "1", **META})
        schema = w.register_schema("ctdg.Transition", "protobuf", schema_data())
        for m, channel in zip(transitions(2), [w.register_channel("/ctdg/transitions", "protobuf", schema) for _ in range(2)]):
            w.add_message(channel, log_time=m.index, publish_time=m.index, data=m.SerializeToString())
        w.finish()
    with pytest.raises(ValueError, match=r"two.mcap: two channels \(ids 1 and 2\) are on /ctdg/transitions"):
        read_dataset(tmp_path / "two.mcap")


def test_refuses_a_file_that_is_not_mcap_by_name(tmp_path):
    (tmp_path / "notes.mcap").write_text("just some text, not MCAP\n")
    with pytest.raises(ValueError, match="notes.mcap: not an MCAP file"):
        read_dataset(tmp_path / "notes.mcap")


def test_a_dataset_read_is_kept_by_the_sweep_of_stale_temporary_files(tmp_path):
    """Named as a dead writer's temporary file of the output, a dataset the process has read is
    the user's, as ctdg-infer keeps a run's inputs; an unread one of that name is swept."""
    read, unread = tmp_path / ".out.mcap.1.partial", tmp_path / ".out.mcap.2.partial"
    for path in (read, unread):
        with DatasetWriter(tmp_path / "d.mcap", META):
            pass
        os.replace(tmp_path / "d.mcap", path)
    read_dataset(read)
    with DatasetWriter(tmp_path / "out.mcap", META):
        pass
    assert sorted(p.name for p in tmp_path.iterdir()) == [".out.mcap.1.partial", "out.mcap"]


def test_an_output_that_is_its_input_is_refused_before_any_work(dataset_path, tmp_path):
    """As ctdg-infer refuses it: the same file by another name, a link to it, a file in an input
    folder, or a directory; the command names it in one line, with no traceback, and exits 1."""
    data = tmp_path / "data.mcap"
    data.write_bytes(dataset_path.read_bytes())
    os.symlink(data, tmp_path / "link.mcap")
    os.link(data, tmp_path / "hard.mcap")
    before = data.read_bytes()
    for out, why in [(data, "it is the input"), (tmp_path / "link.mcap", "it is the input"),
                     (tmp_path / "hard.mcap", "it is the input"), (tmp_path, "it is a directory")]:
        with pytest.raises(ValueError, match=why):
            check_output(out, data)
        # collect reads no dataset: only the directory is refused it, before its collection
        commands = [["subset", "--data", str(data), "--transitions", "10"]] + [["collect", "--transitions", "10"]] * out.is_dir()
        for argv in commands:
            run = subprocess.run([sys.executable, "-m", "ctdg_train", *argv, "--out", str(out)], capture_output=True,
                                 text=True)
            assert run.returncode == 1 and run.stderr.startswith("error: cannot write") and "Traceback" not in run.stderr, \
                run.stderr
    with pytest.raises(ValueError, match="it is inside the input"):
        check_output(tmp_path / "sub/x.mcap", tmp_path)
    check_output(tmp_path / "new.mcap", data)
    assert data.read_bytes() == before


@pytest.mark.parametrize("key, value, message", [
    ("noise", "observation:normal:0.01:nan", "is neither `none` nor"),
    ("stack_len", "0", "`stack_len` = '0' is not a positive integer"),
    ("action_space", "discrete:0", "is neither `discrete:N`"),
    ("state_dim", None, r"lacks \['state_dim'\]"),
])
def test_the_writer_refuses_a_record_the_readers_would_refuse(tmp_path, key, value, message):
    """The writer holds the `ctdg.dataset` record to §1.1 as read_dataset does, before any file."""
    meta = {k: v for k, v in {**META, key: value}.items() if v is not None}
    with pytest.raises(ValueError, match=f"dataset metadata for .*w.mcap: .*{message}"):
        DatasetWriter(tmp_path / "w.mcap", meta)
    assert list(tmp_path.iterdir()) == []


def test_sigterm_ends_a_command_as_ctrl_c_does_and_leaves_no_temporary_file(tmp_path):
    """The command line turns SIGTERM into the exit that runs the writers' clean-up."""
    out = tmp_path / "big.mcap"
    run = subprocess.Popen([sys.executable, "-m", "ctdg_train", "collect", "--transitions", "200000", "--out", str(out)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not any(p.name.endswith(".partial") and p.stat().st_size > 0 for p in tmp_path.iterdir()):
        assert run.poll() is None and time.monotonic() < deadline, "no temporary file was written"
        time.sleep(0.05)
    run.send_signal(signal.SIGTERM)
    _, stderr = run.communicate(timeout=60)
    assert run.returncode == 128 + signal.SIGTERM, stderr
    assert list(tmp_path.iterdir()) == [] and "Traceback" not in stderr, stderr
