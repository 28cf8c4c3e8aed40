"""`subset`: the first N observed transitions, records whole; `--oracle`: with the recorded
ground-truth counterfactuals on `/ctdg/counterfactuals`, read from the records and nothing else."""

import subprocess

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from ctdg_train import ctdg_pb2
from ctdg_train.__main__ import main as cli
from ctdg_train.dataset import DatasetWriter, read_dataset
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
    assert not any((tmp_path / f"{x}.mcap").exists() for x in "abc")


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
