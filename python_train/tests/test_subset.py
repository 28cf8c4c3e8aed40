"""`subset`: the first N observed transitions, records whole, the frames they name and everything
outside the contract copied through; `--oracle`: with the recorded ground-truth counterfactuals on
`/ctdg/counterfactuals`, read from the records and nothing else."""

import json
import subprocess

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from ctdg_train import ctdg_pb2, frames
from ctdg_train.__main__ import main as cli
from ctdg_train.dataset import DatasetWriter, read_dataset, schema_data
from ctdg_train.offline import load_experience
from conftest import REPO, ctdg_infer

N = 250


def decoded(path):
    """(topic, log_time, decoded message) of every message, by a generic decoder from the file's schema."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(c.topic, m.log_time, d) for _, c, m, d in reader.iter_decoded_messages(log_time_order=False)]


def metadata(path):
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


def raw_messages(path):
    """(topic, message record) of every message, in file order."""
    with open(path, "rb") as f:
        return [(c.topic, m) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]


def made_up_ground_truth(ds, path):
    """A copy of `ds` whose recorded counterfactuals no simulator would produce: transition i's
    j-th has next frame 100 i + j, reward 7 + j, terminated when i + j is a multiple of 5, and
    every third transition records one counterfactual only."""
    with DatasetWriter(path, {k: v for k, v in ds.metadata.items() if k != "format_version"}) as w:
        for i in range(len(ds)):
            others = [a for a in range(3) if a != ds.discrete_action[i]][: 1 if i % 3 == 0 else 2]
            cf = [ctdg_pb2.Outcome(discrete_action=a, next_frame=np.full(6, 100.0 * i + j, np.float32),
                                   reward=7.0 + j, terminated=(i + j) % 5 == 0) for j, a in enumerate(others)]
            w.write(ctdg_pb2.Transition(
                index=i, episode=int(ds.episode[i]), step=int(ds.step[i]), state=ds.state[i].ravel(),
                next_frame=ds.next_frame[i], discrete_action=int(ds.discrete_action[i]), reward=float(ds.reward[i]),
                terminated=bool(ds.terminated[i]), truncated=bool(ds.truncated[i]), noise=ds.noise[i],
                counterfactuals=cf))
    return path


def test_subset_keeps_the_first_records_whole(dataset_path, tmp_path):
    out = tmp_path / "subset.mcap"
    cli(["subset", "--data", str(dataset_path), "--transitions", str(N), "--out", str(out)])
    before, after = decoded(dataset_path), decoded(out)
    assert [topic for topic, _, _ in after] == ["/ctdg/transitions"] * N
    for (_, t0, m0), (_, t1, m1) in zip(before[:N], after):
        assert t0 == t1 and m0.SerializeToString() == m1.SerializeToString()
    src, dst = metadata(dataset_path), metadata(out)
    assert dst["ctdg.dataset"] == src["ctdg.dataset"] and dst["ctdg.collection"] == src["ctdg.collection"]
    assert dst["ctdg.subset"] == {"tool": "ctdg_train.subset", "transitions": str(N), "of": str(len(before)),
                                  "ground_truth_share": "1", "transitions_with_ground_truth": str(N), "seed": "0"}
    ds = read_dataset(out)
    assert len(ds) == N and len(ds.cf_source) == 2 * N and len(ds.generated) == 0


def test_oracle_writes_the_recorded_ground_truth_and_only_it(read, dataset_path, tmp_path):
    ds = read(dataset_path)
    source = made_up_ground_truth(ds, tmp_path / "made-up.mcap")
    out = tmp_path / "oracle.mcap"
    cli(["subset", "--data", str(source), "--transitions", str(N), "--oracle", "--out", str(out)])
    messages = decoded(out)
    observed = {m.index: (t, m) for topic, t, m in messages if topic == "/ctdg/transitions"}
    generated = [(t, m) for topic, t, m in messages if topic == "/ctdg/counterfactuals"]
    assert sorted(observed) == list(range(N))
    per_transition = [1 if i % 3 == 0 else 2 for i in range(N)]
    assert len(generated) == sum(per_transition)
    expected = [(i, j) for i in range(N) for j in range(per_transition[i])]
    for k, ((log_time, cf), (i, j)) in enumerate(zip(generated, expected)):
        t_src, src = observed[i]
        assert (cf.index, cf.origin, cf.source_index, cf.generator) == (k, ctdg_pb2.COUNTERFACTUAL, i, "ground-truth")
        assert (cf.episode, cf.step, list(cf.state), cf.truncated) == (src.episode, src.step, list(src.state), src.truncated)
        assert log_time == t_src
        recorded = src.counterfactuals[j]
        assert cf.discrete_action == recorded.discrete_action != src.discrete_action
        assert list(cf.next_frame) == [100.0 * i + j] * 6 and cf.reward == 7.0 + j
        assert cf.terminated == ((i + j) % 5 == 0)
    record = metadata(out)["ctdg.augmentation"]
    assert record["framework"] == "oracle" and record["model_id"] == "ground-truth"
    assert (record["observed"], record["counterfactuals"]) == (str(N), str(len(generated)))
    # what the learners read: the subset and its ground truth, their terminations included
    _, data, counts = load_experience([str(out)])
    assert counts == {"observed": N, "generated": len(generated)}
    assert data["terminated"][N:].sum().item() == sum((i + j) % 5 == 0 for i, j in expected)


def test_the_oracle_of_a_real_dataset_is_its_collectors_replay(read, dataset_path, tmp_path):
    """On collect's own data the oracle's transitions are the simulator outcomes that
    test_collect checks against an independent replay, and ctdg-infer reads the file."""
    out = tmp_path / "oracle.mcap"
    cli(["subset", "--data", str(dataset_path), "--transitions", str(N), "--oracle", "--out", str(out)])
    ds, oracle = read(dataset_path), read_dataset(out)
    keep = ds.cf_source < N
    g = oracle.generated
    np.testing.assert_array_equal(g.source_index, ds.cf_source[keep])
    np.testing.assert_array_equal(g.next_frame, ds.cf_next_frame[keep])
    np.testing.assert_array_equal(g.reward, ds.cf_reward[keep])
    np.testing.assert_array_equal(g.discrete_action, ds.cf_discrete_action[keep])
    np.testing.assert_array_equal(g.state, ds.state[ds.cf_source[keep]])
    # a contract-valid file: ctdg-infer takes the plain subset as input
    subset = tmp_path / "subset.mcap"
    cli(["subset", "--data", str(dataset_path), "--transitions", str(N), "--out", str(subset)])
    run = subprocess.run([str(ctdg_infer()), "augment", str(REPO / "models/acrobot/s-ctdg.onnx"), str(subset),
                          "-o", str(tmp_path / "augmented.mcap"), "--factor", "2", "--backend", "tract"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert len(read_dataset(tmp_path / "augmented.mcap").generated) == N


def test_a_ground_truth_share_keeps_it_for_that_share_of_transitions(read, dataset_path, tmp_path):
    ds = read(dataset_path)
    paths = {}
    for name, share, seed in (("a", "0.1", "0"), ("b", "0.1", "0"), ("c", "0.1", "1")):
        paths[name] = tmp_path / f"{name}.mcap"
        cli(["subset", "--data", str(dataset_path), "--transitions", str(N), "--ground-truth-share", share,
             "--seed", seed, "--out", str(paths[name])])
    a = read_dataset(paths["a"])
    rows = np.unique(a.cf_source)
    assert len(rows) == 25 and len(a) == N  # 10% of 250 transitions; every transition is still there
    assert metadata(paths["a"])["ctdg.subset"]["transitions_with_ground_truth"] == "25"
    # those keep their recorded outcomes exactly, the others none; the rest of every record is kept
    keep = np.isin(ds.cf_source, rows)
    np.testing.assert_array_equal(a.cf_next_frame, ds.cf_next_frame[keep])
    np.testing.assert_array_equal(a.cf_source, ds.cf_source[keep])
    np.testing.assert_array_equal(a.state, ds.state[:N])
    np.testing.assert_array_equal(a.noise, ds.noise[:N])
    assert rows.min() < N // 2 < rows.max()  # drawn across the subset, not its first rows
    # the draw is the seed's
    assert np.array_equal(np.unique(read_dataset(paths["b"]).cf_source), rows)
    assert not np.array_equal(np.unique(read_dataset(paths["c"]).cf_source), rows)
    with pytest.raises(ValueError, match="and 1 with --oracle"):
        cli(["subset", "--data", str(dataset_path), "--transitions", "10", "--ground-truth-share", "0.5",
             "--oracle", "--out", str(tmp_path / "d.mcap")])


def test_subset_copies_what_lies_outside_the_contract_through(dataset_path, tmp_path):
    """Contract §1: a file by a third party's plain MCAP writer, with a channel of its own schema,
    one with no schema, a schema no channel uses and an attachment, under a profile of its own;
    the subset holds them all as they were, its channels' messages among the kept transitions in
    time order."""
    transitions = [m for topic, m in raw_messages(dataset_path) if topic == "/ctdg/transitions"][:20]
    assert [m.log_time for m in transitions] == [(i + 1) * 200_000_000 for i in range(20)]
    source, out = tmp_path / "third-party.mcap", tmp_path / "subset.mcap"
    with open(source, "wb") as f:
        w = Writer(f)
        w.start(profile="robot-x", library="a third party")
        w.add_metadata("ctdg.dataset", metadata(dataset_path)["ctdg.dataset"])
        pose = w.register_schema("example.Pose", "jsonschema", b'{"type": "object"}')
        w.register_schema("example.Unused", "jsonschema", b'{"type": "array"}')
        channel = w.register_channel("/ctdg/transitions", "protobuf",
                                     w.register_schema("ctdg.Transition", "protobuf", schema_data()))
        poses = w.register_channel("/robot/pose", "json", pose, {"frame": "base"})
        log = w.register_channel("/log", "json", 0)
        w.add_attachment(create_time=5, log_time=6, name="calibration.yaml", media_type="application/yaml",
                         data=b"k: 1\n")
        # in file order, not time order; the kept transitions are 0..9, at 0.2 s .. 2 s
        for k, (c, t) in enumerate([(log, 3_000_000_000), (poses, 500_000_000), (log, 500_000_000),
                                    (poses, 200_000_000), (poses, 0), (log, 2_000_000_000),
                                    (poses, 2_000_000_001)]):
            w.add_message(c, log_time=t, publish_time=t + 7, sequence=100 + k, data=json.dumps({"k": k}).encode())
        for m in transitions:
            w.add_message(channel, log_time=m.log_time, publish_time=m.publish_time, sequence=m.sequence, data=m.data)
        w.finish()
    cli(["subset", "--data", str(source), "--transitions", "10", "--out", str(out)])
    written = raw_messages(out)
    kept = [("/ctdg/transitions", (i + 1) * 200_000_000) for i in range(10)]
    assert [(topic, m.log_time) for topic, m in written] == [
        ("/robot/pose", 0), ("/robot/pose", 200_000_000), *kept[:2], ("/robot/pose", 500_000_000),
        ("/log", 500_000_000), *kept[2:9], ("/log", 2_000_000_000), kept[9], ("/robot/pose", 2_000_000_001),
        ("/log", 3_000_000_000)]
    def others(messages):
        return [(m.log_time, m.publish_time, m.sequence, m.data)
                for topic, m in messages if topic != "/ctdg/transitions"]
    assert others(written) == sorted(others(raw_messages(source)), key=lambda m: m[0])  # stable, as written
    assert [m.data for topic, m in written if topic == "/ctdg/transitions"] == [m.data for m in transitions[:10]]
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "robot-x"
        summary = reader.get_summary()
        attachments = [(a.name, a.media_type, a.create_time, a.log_time, a.data) for a in reader.iter_attachments()]
    channels = {c.topic: c for c in summary.channels.values()}
    assert (channels["/robot/pose"].message_encoding, channels["/robot/pose"].metadata) == ("json", {"frame": "base"})
    schema = summary.schemas[channels["/robot/pose"].schema_id]
    assert (schema.name, schema.encoding, schema.data) == ("example.Pose", "jsonschema", b'{"type": "object"}')
    assert (channels["/log"].message_encoding, channels["/log"].schema_id) == ("json", 0)
    assert sorted(s.name for s in summary.schemas.values()) == ["ctdg.Transition", "example.Pose", "example.Unused"]
    assert attachments == [("calibration.yaml", "application/yaml", 5, 6, b"k: 1\n")]
    ds = read_dataset(out)
    assert len(ds) == 10 and ds.metadata == metadata(dataset_path)["ctdg.dataset"]


DEMO_IMAGES = REPO / "models/acrobot/demo-images.mcap"


def named_frames(t: ctdg_pb2.Transition) -> set[int]:
    return {*t.state_frames, t.next_frame_id, *(o.next_frame_id for o in t.counterfactuals)}


@pytest.mark.parametrize("share", ["1", "0"])
def test_an_image_subset_keeps_the_frames_its_transitions_name(share, tmp_path):
    """Contract §1.3: the frames the kept records name, their ground truth's only where it is
    kept, each before the first transition that names it, as the source holds them."""
    assert DEMO_IMAGES.exists()
    out = tmp_path / "images.mcap"
    cli(["subset", "--data", str(DEMO_IMAGES), "--transitions", "5", "--ground-truth-share", share,
         "--out", str(out)])
    source = read_dataset(DEMO_IMAGES, frames=True)
    times = {int(frames.CompressedImage.FromString(m.data).frame_id): m.log_time
             for topic, m in raw_messages(DEMO_IMAGES) if topic == "/ctdg/frames"}
    written, named = [], set()
    for topic, m in raw_messages(out):
        if topic == "/ctdg/frames":
            frame = int(frames.CompressedImage.FromString(m.data).frame_id)
            assert m.log_time == times[frame]
            written.append(frame)
        else:
            t = ctdg_pb2.Transition.FromString(m.data)
            assert named_frames(t) <= set(written), f"transition {t.index} comes before a frame it names"
            named |= named_frames(t)
    truth = source.cf_next_frame_id[source.cf_source < 5].tolist() if share == "1" else []
    assert named == {*source.state_frames[:5].ravel().tolist(), *source.next_frame_id[:5].tolist(), *truth}
    assert sorted(written) == sorted(named)  # those alone, once each
    assert len(truth) == (10 if share == "1" else 0)
    subset = read_dataset(out, frames=True)
    assert len(subset) == 5 and sorted(subset.frames) == sorted(named)
    for frame in named:
        np.testing.assert_array_equal(subset.frames[frame], source.frames[frame])


IMAGE_METADATA = {"env": "Acrobot-v1", "state_kind": "image", "image_shape": "3,4,4", "stack_len": "1",
                  "action_space": "discrete:3", "noise": "none", "dt": "0.2"}


def write_plain(path, dataset_record, records):
    """A file by the plain mcap writer alone: the `ctdg.dataset` record, then what `records`
    writes with the writer."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("ctdg.dataset", dict(dataset_record))
        records(w)
        w.finish()


def test_subset_refuses_what_it_cannot_copy_faithfully(read, dataset_path, tmp_path):
    with pytest.raises(ValueError, match=f"--transitions 5000: .* has {len(read(dataset_path))} observed"):
        cli(["subset", "--data", str(dataset_path), "--transitions", "5000", "--out", str(tmp_path / "a.mcap")])
    augmented = tmp_path / "augmented.mcap"
    ds = read(dataset_path)
    with DatasetWriter(augmented, {k: v for k, v in ds.metadata.items() if k != "format_version"}) as w:
        w.write(ctdg_pb2.Transition(index=0, state=ds.state[0].ravel(), next_frame=ds.next_frame[0]))
        w.write_counterfactual(ctdg_pb2.Transition(index=0, state=ds.state[0].ravel(), next_frame=ds.next_frame[0],
                                                   origin=ctdg_pb2.COUNTERFACTUAL, discrete_action=1), log_time=1)
    with pytest.raises(ValueError, match="has messages on '/ctdg/counterfactuals'"):
        cli(["subset", "--data", str(augmented), "--transitions", "1", "--out", str(tmp_path / "b.mcap")])
    bare = tmp_path / "bare.mcap"
    with DatasetWriter(bare, {k: v for k, v in ds.metadata.items() if k != "format_version"}) as w:
        w.write(ctdg_pb2.Transition(index=0, state=ds.state[0].ravel(), next_frame=ds.next_frame[0]))
    with pytest.raises(ValueError, match="records no ground-truth counterfactuals"):
        cli(["subset", "--data", str(bare), "--transitions", "1", "--oracle", "--out", str(tmp_path / "c.mcap")])
    png = frames.encode_png(np.zeros((4, 4, 3), np.uint8))
    generated_frames = tmp_path / "generated-frames.mcap"
    with DatasetWriter(generated_frames, IMAGE_METADATA) as w:
        w.write_frame(0, png, 0)
        w.write_frame(1, png, 0, generated=True)
        w.write(ctdg_pb2.Transition(index=0, state_frames=[0], next_frame_id=0))
    with pytest.raises(ValueError, match="on '/ctdg/counterfactual_frames'.*subset first, then augment"):
        cli(["subset", "--data", str(generated_frames), "--transitions", "1", "--out", str(tmp_path / "d.mcap")])
    # a transition naming a frame that is not there (a plain writer checks nothing)
    holey = tmp_path / "holey.mcap"

    def holey_records(w):
        image = w.register_channel("/ctdg/frames", "protobuf",
                                   w.register_schema(frames.SCHEMA_NAME, "protobuf", frames.schema_data()))
        w.add_message(image, log_time=0, publish_time=0, data=frames.compressed_image(0, png, 0).SerializeToString())
        observed = w.register_channel("/ctdg/transitions", "protobuf",
                                      w.register_schema("ctdg.Transition", "protobuf", schema_data()))
        w.add_message(observed, log_time=1, publish_time=1,
                      data=ctdg_pb2.Transition(index=0, state_frames=[0], next_frame_id=7).SerializeToString())

    write_plain(holey, {"format_version": "1", **IMAGE_METADATA}, holey_records)
    with pytest.raises(ValueError, match="transition 0 names frame 7, which is not written before it"):
        cli(["subset", "--data", str(holey), "--transitions", "1", "--out", str(tmp_path / "e.mcap")])
    # two channels on /ctdg/transitions, which read_dataset and ctdg-infer refuse too
    two = tmp_path / "two.mcap"

    def two_channels(w):
        schema = w.register_schema("ctdg.Transition", "protobuf", schema_data())
        for i in range(2):
            channel = w.register_channel("/ctdg/transitions", "protobuf", schema)
            w.add_message(channel, log_time=i + 1, publish_time=i + 1, data=ctdg_pb2.Transition(
                index=i, state=ds.state[i].ravel(), next_frame=ds.next_frame[i]).SerializeToString())

    write_plain(two, ds.metadata, two_channels)
    with pytest.raises(ValueError, match=r"two channels \(ids 1 and 2\) are on /ctdg/transitions"):
        cli(["subset", "--data", str(two), "--transitions", "2", "--out", str(tmp_path / "f.mcap")])
    # what the contract asks of a source, checked as read_dataset checks it: a subset written
    # from a schemaless /ctdg/transitions, or a state of the wrong length, would pass it on
    schemaless, short = tmp_path / "schemaless.mcap", tmp_path / "short.mcap"

    def observed(schema_id, states):
        def records(w):
            channel = w.register_channel("/ctdg/transitions", "protobuf", schema_id(w))
            for i, state in enumerate(states):
                w.add_message(channel, log_time=i + 1, publish_time=i + 1, data=ctdg_pb2.Transition(
                    index=i, state=state, next_frame=ds.next_frame[i]).SerializeToString())
        return records

    protobuf = lambda w: w.register_schema("ctdg.Transition", "protobuf", schema_data())  # noqa: E731
    write_plain(schemaless, ds.metadata, observed(lambda w: 0, [ds.state[0].ravel()]))
    with pytest.raises(ValueError, match="must carry protobuf ctdg.Transition"):
        cli(["subset", "--data", str(schemaless), "--transitions", "1", "--out", str(tmp_path / "g.mcap")])
    write_plain(short, ds.metadata, observed(protobuf, [ds.state[0].ravel(), ds.state[1].ravel()[:-1]]))
    with pytest.raises(ValueError, match="short.mcap"):
        cli(["subset", "--data", str(short), "--transitions", "1", "--out", str(tmp_path / "h.mcap")])
    assert not any((tmp_path / f"{x}.mcap").exists() for x in "abcdefgh")


def test_subset_copies_every_metadata_record_of_a_name(read, dataset_path, tmp_path):
    """§1: other metadata records go through untouched, two of one name included."""
    ds = read(dataset_path)
    source, out = tmp_path / "source.mcap", tmp_path / "out.mcap"

    def records(w):
        w.add_metadata("other", {"a": "b"})
        w.add_metadata("other", {"c": "d"})
        channel = w.register_channel("/ctdg/transitions", "protobuf", w.register_schema("ctdg.Transition", "protobuf", schema_data()))
        w.add_message(channel, log_time=1, publish_time=1, data=ctdg_pb2.Transition(
            index=0, state=ds.state[0].ravel(), next_frame=ds.next_frame[0]).SerializeToString())

    write_plain(source, ds.metadata, records)
    cli(["subset", "--data", str(source), "--transitions", "1", "--out", str(out)])
    with open(out, "rb") as f:
        others = [dict(m.metadata) for m in make_reader(f).iter_metadata() if m.name == "other"]
    assert others == [{"a": "b"}, {"c": "d"}]


def test_the_writer_keeps_generated_indices_dense_and_after_their_source(tmp_path):
    meta = {"env": "Acrobot-v1", "state_kind": "numeric", "state_dim": "6", "stack_len": "1",
            "action_space": "discrete:3", "noise": "none", "dt": "0.2"}
    w = DatasetWriter(tmp_path / "x.mcap", meta)
    w.write(ctdg_pb2.Transition(index=0))
    cf = dict(origin=ctdg_pb2.COUNTERFACTUAL)
    with pytest.raises(ValueError, match="expected index 0"):
        w.write_counterfactual(ctdg_pb2.Transition(index=1, **cf), log_time=1)
    with pytest.raises(ValueError, match="origin COUNTERFACTUAL"):
        w.write_counterfactual(ctdg_pb2.Transition(index=0), log_time=1)
    with pytest.raises(ValueError, match="transition 1, which is not written yet"):
        w.write_counterfactual(ctdg_pb2.Transition(index=0, source_index=1, **cf), log_time=1)
    w.abort()
