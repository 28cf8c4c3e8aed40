"""The two halves together: a dataset written by python_train is augmented by the Rust
`ctdg-infer`, and its output is read back by a generic MCAP protobuf decoder (mcap_protobuf,
from the schema embedded in the file), checked message by message, and compared with
onnxruntime-python run on the same inputs.

The binary comes from $CTDG_INFER (scripts/test.sh sets it) or the default cargo target (conftest.ctdg_infer).
"""

import pathlib
import subprocess

import numpy as np
import onnxruntime as ort
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from conftest import ctdg_infer

REPO = pathlib.Path(__file__).resolve().parents[2]
MODEL = REPO / "models/acrobot/s-ctdg.onnx"


def decoded(path):
    """Every message as (topic, log_time, publish_time, raw bytes, decoded message)."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(c.topic, m.log_time, m.publish_time, m.data, d) for _, c, m, d in reader.iter_decoded_messages(log_time_order=False)]


@pytest.mark.parametrize("backend", ["tract", "ort-cpu"])
def test_rust_augments_a_python_dataset_and_matches_onnxruntime(dataset_path, tmp_path, backend):
    out = tmp_path / "augmented.mcap"
    run = subprocess.run(
        [str(ctdg_infer()), "augment", str(MODEL), str(dataset_path), "-o", str(out),
         "--factor", "3", "--seed", "11", "--backend", backend],
        capture_output=True, text=True,
    )
    assert run.returncode == 0, run.stderr
    assert f"backend {backend}" in run.stdout

    before, after = decoded(dataset_path), decoded(out)
    kept = [m[:4] for m in after if m[0] != "/ctdg/counterfactuals"]
    assert kept == [m[:4] for m in before], "an input message was lost or changed"
    observed = {d.index: (t, d) for topic, t, _, _, d in before if topic == "/ctdg/transitions"}
    generated = [(t, d) for topic, t, _, _, d in after if topic == "/ctdg/counterfactuals"]
    assert len(generated) == 2 * len(observed)

    # The model's inputs, rebuilt from the decoded messages alone.
    sources = [observed[d.source_index][1] for _, d in generated]
    one_hot = np.eye(3, dtype=np.float32)
    inputs = {
        "state": np.array([s.state for s in sources], np.float32).reshape(-1, 2, 6),
        "next_state": np.array([s.next_frame for s in sources], np.float32),
        "action": one_hot[[s.discrete_action for s in sources]],
        "cf_action": one_hot[[d.discrete_action for _, d in generated]],
    }
    session = ort.InferenceSession(str(MODEL), providers=["CPUExecutionProvider"])
    cf_next_state, cf_reward = session.run(["cf_next_state", "cf_reward"], inputs)

    for i, ((log_time, cf), source) in enumerate(zip(generated, sources)):
        assert cf.index == i and cf.origin == 1  # COUNTERFACTUAL
        assert cf.discrete_action != source.discrete_action
        assert (cf.episode, cf.step, list(cf.state)) == (source.episode, source.step, list(source.state))
        assert log_time == observed[cf.source_index][0]
        assert cf.generator == session.get_modelmeta().custom_metadata_map["ctdg.model_id"]
    np.testing.assert_allclose([cf.next_frame for _, cf in generated], cf_next_state, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose([cf.reward for _, cf in generated], cf_reward[:, 0], rtol=1e-4, atol=1e-4)


def test_rust_refuses_a_model_of_another_stack_length(dataset_path, tmp_path, exported):
    """A model claiming stack_len 4 meets a dataset of stack_len 2: refused, nothing written."""
    import onnx
    model = onnx.load(str(exported[0]))
    for prop in model.metadata_props:
        if prop.key == "ctdg.stack_len":
            prop.value = "4"
    bad = tmp_path / "stack4.onnx"
    onnx.save(model, str(bad))
    out = tmp_path / "out.mcap"
    run = subprocess.run([str(ctdg_infer()), "augment", str(bad), str(dataset_path), "-o", str(out)],
                         capture_output=True, text=True)
    assert run.returncode != 0
    assert "stack_len: model `4`, dataset `2`" in run.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == [bad]


def test_policy_trains_on_a_rust_augmented_dataset(dataset_path, tmp_path):
    """ctdg-infer's `/ctdg/counterfactuals` as python_train reads it: every generated message,
    its s_{t+1} built from its source's state, and a D3QN run that takes them in."""
    from ctdg_train.__main__ import main as cli
    from ctdg_train.dataset import read_dataset
    from ctdg_train.offline import load_experience

    out = tmp_path / "augmented.mcap"
    run = subprocess.run([str(ctdg_infer()), "augment", str(MODEL), str(dataset_path), "-o", str(out),
                          "--factor", "2", "--seed", "5", "--backend", "tract"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    ds = read_dataset(out)
    generated = [d for topic, _, _, _, d in decoded(out) if topic == "/ctdg/counterfactuals"]
    g = ds.generated
    assert len(g) == len(generated) == len(ds)
    assert [m.source_index for m in generated] == g.source_index.tolist()
    np.testing.assert_array_equal(g.state, ds.state[g.source_index.astype(int)])
    np.testing.assert_array_equal(g.next_frame, np.array([m.next_frame for m in generated], np.float32))
    assert g.discrete_action.tolist() == [m.discrete_action for m in generated]
    assert (g.discrete_action != ds.discrete_action[g.source_index.astype(int)]).all()
    _, data, counts = load_experience([str(out)])
    assert counts == {"observed": len(ds), "generated": len(g)}
    np.testing.assert_array_equal(data["next_state"][len(ds):, -1].numpy(), g.next_frame)
    cli(["d3qn", "--data", str(out), "--out", str(tmp_path / "run"), "--steps", "5", "--eval-episodes", "1"])
    assert (tmp_path / "run" / "d3qn.pt").exists()



ACROBOT = {"format_version": "1", "env": "Acrobot-v1", "state_kind": "numeric", "state_dim": "6", "stack_len": "2",
           "action_space": "discrete:3", "noise": "none", "dt": "0.2"}


def test_rust_reads_the_schemas_and_channels_only_the_summary_holds(tmp_path):
    """The Python mcap writer leaves a channel registered after its last chunk is flushed, and
    every channel of a file of no messages, to the summary section alone: such a channel is
    copied through (contract §1), and an empty dataset is read."""
    import itertools

    from mcap.reader import make_reader
    from mcap.records import Channel, DataEnd
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer
    from ctdg_train import ctdg_pb2
    from ctdg_train.dataset import read_dataset, schema_data

    def write(path, n, extra=False):
        with open(path, "wb") as f:
            w = Writer(f, chunk_size=64)  # each message closes its chunk
            w.start()
            w.add_metadata("ctdg.dataset", ACROBOT)
            schema = w.register_schema("ctdg.Transition", "protobuf", schema_data())
            channel = w.register_channel("/ctdg/transitions", "protobuf", schema)
            for i in range(n):
                t = ctdg_pb2.Transition(index=i, step=i, state=[0.1 * i] * 12, next_frame=[0.2] * 6, discrete_action=i % 3)
                w.add_message(channel, log_time=i + 1, publish_time=i + 1, data=t.SerializeToString(), sequence=i)
            if extra:
                w.register_channel("/calib/info", "json", w.register_schema("calib.Info", "jsonschema", b"{}"), {"camera": "K"})
            w.finish()

    def channels(path, summary):
        """Topic -> (schema name, channel metadata) of the summary's channels, or the topics of
        the channel records before the summary."""
        with open(path, "rb") as f:
            if summary:
                s = make_reader(f).get_summary()
                return {c.topic: (s.schemas[c.schema_id].name, dict(c.metadata)) for c in s.channels.values()}
            records = StreamReader(f).records
            return {r.topic for r in itertools.takewhile(lambda r: not isinstance(r, DataEnd), records)
                    if isinstance(r, Channel)}

    write(tmp_path / "extra.mcap", 3, extra=True)
    write(tmp_path / "empty.mcap", 0)
    assert "/calib/info" in channels(tmp_path / "extra.mcap", True)
    assert "/calib/info" not in channels(tmp_path / "extra.mcap", False)  # the summary alone holds it
    assert "/ctdg/transitions" in channels(tmp_path / "extra.mcap", False)
    for name, n in (("extra", 3), ("empty", 0)):
        out = tmp_path / f"{name}.out.mcap"
        run = subprocess.run([str(ctdg_infer()), "augment", str(MODEL), str(tmp_path / f"{name}.mcap"), "-o", str(out),
                              "--backend", "tract"], capture_output=True, text=True)
        assert run.returncode == 0, run.stderr
        ds = read_dataset(out)
        assert (len(ds), len(ds.generated)) == (n, 3 * n)
    assert channels(tmp_path / "extra.out.mcap", True)["/calib/info"] == ("calib.Info", {"camera": "K"})
