"""The dynamics baseline: trained on observed transitions only, exported with the counterfactual
interface (contract §2.1) that ignores the factual outcome, and run by `ctdg-infer augment`."""

import subprocess

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from ctdg_train import ctdg_pb2, dynamics
from ctdg_train.__main__ import main as cli
from ctdg_train.dataset import DatasetWriter, read_dataset
from ctdg_train.export import model_id
from ctdg_train.s_ctdg import counterfactual_pairs
from conftest import ctdg_infer

INPUTS = ["state", "next_state", "action", "cf_action"]
OUTPUTS = ["cf_next_state", "cf_reward", "cf_terminated"]
FLAGS = ["--iterations", "300", "--eval-every", "100", "--val-fraction", "0.3", "--lr", "1e-3"]


def goal_when_first_feature_high(ds, path, with_ground_truth: bool):
    """A copy of `ds` whose `terminated` is 'the newest frame's first feature > 1.5' (a rule of
    s_t the model can learn; random Acrobot never reaches the real goal), with or without its
    ground-truth counterfactuals."""
    with DatasetWriter(path, {k: v for k, v in ds.metadata.items() if k != "format_version"}) as w:
        for row in range(len(ds)):
            cf = [ctdg_pb2.Outcome(discrete_action=int(ds.cf_discrete_action[j]), next_frame=ds.cf_next_frame[j],
                                   reward=float(ds.cf_reward[j]), terminated=bool(ds.cf_terminated[j]))
                  for j in np.flatnonzero(ds.cf_source == row)] if with_ground_truth else []
            w.write(ctdg_pb2.Transition(
                index=row, episode=int(ds.episode[row]), step=int(ds.step[row]), state=ds.state[row].ravel(),
                next_frame=ds.next_frame[row], discrete_action=int(ds.discrete_action[row]),
                reward=float(ds.reward[row]), terminated=bool(ds.state[row, -1, 0] > 1.5),
                truncated=bool(ds.truncated[row]), noise=ds.noise[row], counterfactuals=cf))
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory, read, dataset_path):
    """The same training on the same observed transitions, with and without ground truth, and
    the first exported."""
    out = tmp_path_factory.mktemp("dynamics")
    ds = read(dataset_path)
    paths = {}
    for gt in (True, False):
        data = goal_when_first_feature_high(ds, out / f"data-{gt}.mcap", gt)
        cli(["dynamics", "--data", str(data), "--out", str(out / f"run-{gt}"), *FLAGS])
        paths[gt] = data, out / f"run-{gt}"
    cli(["export", "--run", str(paths[True][1]), "--out", str(out / "dynamics.onnx"),
         "--golden", str(out / "dynamics.golden.json")])
    return paths, out / "dynamics.onnx"


def test_it_learns_from_observed_transitions_only(runs):
    """The ground-truth counterfactuals change nothing in the trained model (they only score it)."""
    paths, _ = runs
    (with_gt, ckpt_gt), (without, ckpt) = (dynamics.load_checkpoint(paths[gt][1]) for gt in (True, False))
    assert model_id(with_gt) == model_id(without)
    assert ckpt_gt["val"]["iteration"] == ckpt["val"]["iteration"]
    assert ckpt_gt["val"]["obs_mae_state"] == ckpt["val"]["obs_mae_state"]
    assert "copy_mae_state" in ckpt_gt["val"] and "copy_mae_state" not in ckpt["val"]


def test_interface_and_metadata(runs):
    paths, model_path = runs
    model = onnx.load(model_path)
    onnx.checker.check_model(model, full_check=True)
    shapes = {v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in [*model.graph.input, *model.graph.output]}
    assert shapes == {"state": ["batch", 2, 6], "next_state": ["batch", 6], "action": ["batch", 3],
                      "cf_action": ["batch", 3], "cf_next_state": ["batch", 6], "cf_reward": ["batch", 1],
                      "cf_terminated": ["batch", 1]}
    assert [v.name for v in model.graph.input] == INPUTS
    net, ckpt = dynamics.load_checkpoint(paths[True][1])
    props = {p.key: p.value for p in model.metadata_props}
    assert props["ctdg.kind"] == "counterfactual" and props["ctdg.framework"] == "dynamics"
    assert props["ctdg.model_id"] == model_id(net) and props["ctdg.stack_len"] == "2"
    assert float(props["ctdg.val_mae_state"]) == ckpt["val"]["mae_state"]
    assert ckpt["config"]["hidden"] == [512, 512, 512, 256]  # S-CTDG's size


def test_export_ignores_the_factual_outcome_and_matches_torch(runs, read, dataset_path):
    paths, model_path = runs
    pairs = counterfactual_pairs(read(dataset_path))
    inputs = {k: pairs[k][:300] for k in INPUTS}
    session = ort.InferenceSession(str(model_path))
    got = session.run(OUTPUTS, inputs)
    net, _ = dynamics.load_checkpoint(paths[True][1])
    with torch.no_grad():
        want = net(*(torch.from_numpy(inputs[k]) for k in INPUTS))
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w.numpy(), atol=1e-4, rtol=0)
    assert ((got[2] >= 0) & (got[2] <= 1)).all()
    rng = np.random.default_rng(0)
    altered = {**inputs, "next_state": inputs["next_state"] + rng.normal(0, 5, inputs["next_state"].shape).astype(np.float32),
               "action": inputs["action"][::-1].copy()}
    for g, a in zip(got, session.run(OUTPUTS, altered)):
        np.testing.assert_array_equal(g, a)
    # while the counterfactual action does matter
    other = session.run(OUTPUTS, {**inputs, "cf_action": inputs["cf_action"][:, [1, 2, 0]].copy()})
    assert np.abs(other[0] - got[0]).max() > 1e-3


def test_termination_head_learns_the_observed_terminations(runs, read):
    paths, model_path = runs
    ds = read(paths[True][0])
    session = ort.InferenceSession(str(model_path))
    (p,) = session.run(["cf_terminated"], {"state": ds.state, "next_state": ds.next_frame, "action": ds.action,
                                           "cf_action": ds.action})
    assert 0.05 < ds.terminated.mean() < 0.5
    assert p[ds.terminated].mean() > p[~ds.terminated].mean() + 0.3


def test_ctdg_infer_augments_with_it(runs, read, dataset_path, tmp_path):
    """On the original data, where no transition terminates: the generated ones that do can
    only have it from the model's cf_terminated."""
    _, model_path = runs
    data = dataset_path
    out = tmp_path / "augmented.mcap"
    run = subprocess.run([str(ctdg_infer()), "augment", str(model_path), str(data), "-o", str(out),
                          "--factor", "2", "--seed", "3", "--backend", "tract"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    src, aug = read(data), read_dataset(out)
    g = aug.generated
    assert len(g) == len(src)
    rows = g.source_index.astype(int)
    inputs = {"state": src.state[rows], "next_state": src.next_frame[rows], "action": src.action[rows],
              "cf_action": g.action}
    cf_next, cf_reward, cf_terminated = ort.InferenceSession(str(model_path)).run(OUTPUTS, inputs)
    np.testing.assert_allclose(g.next_frame, cf_next, atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(g.reward, cf_reward[:, 0], atol=1e-4, rtol=1e-4)
    # `terminated` comes from the model's cf_terminated (contract §1.4), not from the source
    decided = np.abs(cf_terminated[:, 0] - 0.5) > 1e-3
    np.testing.assert_array_equal(g.terminated[decided], cf_terminated[decided, 0] > 0.5)
    assert not src.terminated.any() and g.terminated.any()
