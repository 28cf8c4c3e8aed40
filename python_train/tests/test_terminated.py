"""S-CTDG's opt-in termination head: learnt from the ground truth's `terminated`, exported as the
contract's optional `cf_terminated` output (§2.1), and read by `ctdg-infer augment` (§1.4)."""

import subprocess

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from ctdg_train import ctdg_pb2
from ctdg_train.__main__ import main as cli
from ctdg_train.dataset import DatasetWriter, read_dataset
from ctdg_train.s_ctdg import SCTDG, Outcomes, counterfactual_pairs, load_checkpoint
from conftest import ctdg_infer

INPUTS = ["state", "next_state", "action", "cf_action"]
OUTPUTS = ["cf_next_state", "cf_reward", "cf_terminated"]
THRESHOLD = 1.5  # an outcome 'terminates' when its frame's first feature exceeds it


def with_terminations(ds, path):
    """A copy of `ds` whose outcomes, observed and ground-truth, terminate when their new
    frame's first feature > THRESHOLD (random Acrobot never reaches the real goal)."""
    with DatasetWriter(path, {k: v for k, v in ds.metadata.items() if k != "format_version"}) as w:
        for row in range(len(ds)):
            cf = [ctdg_pb2.Outcome(discrete_action=int(ds.cf_discrete_action[j]), next_frame=ds.cf_next_frame[j],
                                   reward=float(ds.cf_reward[j]), terminated=bool(ds.cf_next_frame[j, 0] > THRESHOLD))
                  for j in np.flatnonzero(ds.cf_source == row)]
            w.write(ctdg_pb2.Transition(
                index=row, episode=int(ds.episode[row]), step=int(ds.step[row]), state=ds.state[row].ravel(),
                next_frame=ds.next_frame[row], discrete_action=int(ds.discrete_action[row]),
                reward=float(ds.reward[row]), terminated=bool(ds.next_frame[row, 0] > THRESHOLD),
                truncated=bool(ds.truncated[row]), noise=ds.noise[row], counterfactuals=cf))
    return path


@pytest.fixture(scope="module")
def terminating(tmp_path_factory, read, dataset_path):
    out = tmp_path_factory.mktemp("terminated")
    data = with_terminations(read(dataset_path), out / "data.mcap")
    run = out / "run"
    cli(["train", "--data", str(data), "--out", str(run), "--iterations", "400", "--eval-every", "100",
         "--val-fraction", "0.3", "--lr", "1e-3", "--terminated-head"])
    cli(["export", "--run", str(run), "--out", str(out / "s-ctdg.onnx"), "--golden", str(out / "golden.json")])
    return data, run, out / "s-ctdg.onnx"


def test_the_head_is_opt_in_and_leaves_the_other_layers_alone():
    torch.manual_seed(0)
    plain = SCTDG(2, 6, 3, hidden=(16, 16))
    torch.manual_seed(0)
    headed = SCTDG(2, 6, 3, hidden=(16, 16), terminated_head=True)
    extra = set(headed.state_dict()) - set(plain.state_dict())
    assert extra == {"terminated_head.weight", "terminated_head.bias"}
    for name, tensor in plain.state_dict().items():
        torch.testing.assert_close(headed.state_dict()[name], tensor, rtol=0, atol=0)
    inputs = (torch.randn(5, 2, 6), torch.randn(5, 6), torch.eye(3)[[0, 1, 2, 0, 1]], torch.eye(3)[[1, 2, 0, 2, 0]])
    with torch.no_grad():
        assert len(plain(*inputs)) == 2
        s, r, p = headed(*inputs)
        for a, b in zip(plain(*inputs), (s, r)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert p.shape == (5, 1) and ((p > 0) & (p < 1)).all()


def test_the_head_learns_the_ground_truths_terminations(terminating, read):
    data, run, _ = terminating
    model, ckpt = load_checkpoint(run)
    assert ckpt["config"]["terminated_head"] is True
    pairs = {k: torch.from_numpy(v) for k, v in counterfactual_pairs(read(data)).items()}
    truth = pairs["cf_terminated"][:, 0] > 0.5
    assert 0.1 < truth.float().mean() < 0.5
    with torch.no_grad():
        p = model(*(pairs[k] for k in INPUTS))[2][:, 0]
    assert p[truth].mean() > p[~truth].mean() + 0.3
    assert ckpt["val"]["terminated_error"] < 0.3
    header = open(run / "log.csv").readline().strip().split(",")
    assert header[-1] == "val_terminated_error"


def test_all_pairs_carry_the_outcomes_terminations(terminating, read):
    ds = read(terminating[0])
    batch = Outcomes(ds, np.arange(len(ds))).sample(2000)
    # each pair's counterfactual is one of the transition's outcomes: its termination follows the rule
    want = (batch["cf_next_state"][:, 0] > THRESHOLD).float()
    torch.testing.assert_close(batch["cf_terminated"][:, 0], want)


def test_export_has_the_optional_output_and_matches_torch(terminating, read, dataset_path):
    data, run, model_path = terminating
    model = onnx.load(model_path)
    assert [o.name for o in model.graph.output] == OUTPUTS
    assert [d.dim_param or d.dim_value for d in model.graph.output[2].type.tensor_type.shape.dim] == ["batch", 1]
    pairs = counterfactual_pairs(read(data))
    inputs = {k: pairs[k][:200] for k in INPUTS}
    got = ort.InferenceSession(str(model_path)).run(OUTPUTS, inputs)
    net, _ = load_checkpoint(run)
    with torch.no_grad():
        want = net(*(torch.from_numpy(inputs[k]) for k in INPUTS))
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w.numpy(), atol=1e-4, rtol=0)


def test_ctdg_infer_takes_termination_from_the_model(terminating, read, dataset_path, tmp_path):
    """On the original data, where nothing terminates: generated terminations come from the model."""
    _, _, model_path = terminating
    out = tmp_path / "augmented.mcap"
    run = subprocess.run([str(ctdg_infer()), "augment", str(model_path), str(dataset_path), "-o", str(out),
                          "--factor", "2", "--seed", "1", "--backend", "tract"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    src, g = read(dataset_path), read_dataset(out).generated
    rows = g.source_index.astype(int)
    inputs = {"state": src.state[rows], "next_state": src.next_frame[rows], "action": src.action[rows],
              "cf_action": g.action}
    (p,) = ort.InferenceSession(str(model_path)).run(["cf_terminated"], inputs)
    decided = np.abs(p[:, 0] - 0.5) > 1e-3
    np.testing.assert_array_equal(g.terminated[decided], p[decided, 0] > 0.5)
    assert not src.terminated.any() and g.terminated.any()
