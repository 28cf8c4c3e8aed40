"""The offline-RL baselines TD3+BC and CQL: their losses on hand-made batches, what each
regulariser does to a short run, and tiny end-to-end runs exported per contract §2.2-§2.3."""

import math

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from ctdg_train import cql, ctdg_pb2, td3bc
from ctdg_train.__main__ import main as cli
from ctdg_train.dataset import DatasetWriter
from ctdg_train.evaluate import returns
from ctdg_train.export import model_id
from conftest import train_and_export


def test_td3bc_actor_loss_by_hand():
    q = torch.tensor([1.0, -3.0], requires_grad=True)  # mean |Q| = 2, so lambda = 2.5 / 2 = 1.25
    pi = torch.tensor([[0.5, 0.0], [1.0, -1.0]])
    a = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    loss = td3bc.actor_loss(q, pi, a, alpha=2.5)
    # -lambda mean Q = -1.25 * (-1) = 1.25; mean squared error (0.25 + 0 + 0 + 4) / 4 = 1.0625
    assert loss.item() == pytest.approx(1.25 + 1.0625)
    loss.backward()
    # lambda is a constant of the step: dL/dQ_i = -lambda / N, nothing through mean |Q|
    torch.testing.assert_close(q.grad, torch.tensor([-0.625, -0.625]))


def test_td3bc_behaviour_cloning_gradient_by_hand():
    pi = torch.tensor([[0.5, 0.0], [1.0, -1.0]], requires_grad=True)
    td3bc.actor_loss(torch.tensor([2.0, 2.0]), pi, torch.tensor([[0.0, 0.0], [1.0, 1.0]]), alpha=0.0).backward()
    # d/dpi of mean (pi - a)^2 over 4 entries = 2 (pi - a) / 4
    torch.testing.assert_close(pi.grad, torch.tensor([[0.25, 0.0], [0.0, -1.0]]))


def test_cql_loss_by_hand():
    q = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]], requires_grad=True)
    action, target = torch.tensor([2, 0]), torch.tensor([3.5, 2.0])
    # Huber: |3 - 3.5| = 0.5 < 1 -> 0.5 * 0.25 = 0.125; |0 - 2| = 2 -> 2 - 0.5 = 1.5
    td = (0.125 + 1.5) / 2
    # CQL(H): logsumexp(1, 2, 3) - 3 and logsumexp(0, 0, 0) - 0 = log 3
    penalty = (math.log(math.exp(1) + math.exp(2) + math.exp(3)) - 3 + math.log(3)) / 2
    loss = cql.cql_loss(q, action, target, alpha=2.0)
    assert loss.item() == pytest.approx(td + 2.0 * penalty, rel=1e-6)
    loss.backward()
    # d/dQ: the penalty's softmax / B everywhere, minus (alpha - Huber slope) / B at the data's action
    soft = torch.softmax(q.detach(), 1)
    want = 2.0 * soft / 2
    want[0, 2] += (-0.5 - 2.0) / 2  # Huber slope (3 - 3.5) = -0.5
    want[1, 0] += (-1.0 - 2.0) / 2  # Huber slope clipped at -1
    torch.testing.assert_close(q.grad, want)
    assert cql.cql_loss(q, action, target, alpha=0.0).item() == pytest.approx(td)


def test_each_refuses_the_other_action_space(dataset_path, mujoco_path, tmp_path):
    with pytest.raises(ValueError, match="CQL needs a discrete action space, the data has box:6:-1:1; use td3bc"):
        cli(["cql", "--data", str(mujoco_path("halfcheetah")), "--out", str(tmp_path / "a")])
    with pytest.raises(ValueError, match="TD3\\+BC needs a box action space, the data has discrete:3; use cql"):
        cli(["td3bc", "--data", str(dataset_path), "--out", str(tmp_path / "b")])


def relabelled(ds, path, **fields):
    """A copy of `ds`'s observed transitions (no ground truth) with `fields(row)` overriding each message."""
    with DatasetWriter(path, {k: v for k, v in ds.metadata.items() if k != "format_version"}) as w:
        for row in range(len(ds)):
            msg = dict(index=row, episode=int(ds.episode[row]), step=int(ds.step[row]), state=ds.state[row].ravel(),
                       next_frame=ds.next_frame[row], reward=float(ds.reward[row]),
                       terminated=bool(ds.terminated[row]), truncated=bool(ds.truncated[row]))
            msg.update({k: f(row) for k, f in fields.items()})
            w.write(ctdg_pb2.Transition(**msg))
    return path


def test_cql_keeps_to_the_datas_action_where_d3qn_need_not(read, dataset_path, tmp_path):
    """Acrobot states where the data only ever took action 1 (all rewards -1): CQL's penalty
    must push the other two actions' values under it, so the greedy policy takes action 1
    everywhere. The same run with alpha 0 is the plain D3QN, which has no reason to."""
    ds = read(dataset_path)
    path = relabelled(ds, tmp_path / "one-action.mcap", discrete_action=lambda row: 1)
    states = torch.from_numpy(ds.state)
    for alpha in (0.0, 5.0):
        run = tmp_path / f"alpha{alpha}"
        cli(["cql", "--data", str(path), "--out", str(run), "--alpha", str(alpha), "--lr", "1e-3",
             "--steps", "200", "--eval-every", "200", "--eval-episodes", "1"])
        q, _ = cql.load_checkpoint(run)
        with torch.no_grad():
            share = (q(states).argmax(1) == 1).float().mean().item()
        if alpha:
            assert share == 1.0
        else:
            assert share < 0.9, share


def test_td3bc_without_q_clones_the_behaviour(read, mujoco_path, tmp_path):
    """alpha 0 leaves only the behaviour-cloning term: on data whose every action is the same
    vector c, the actor must come to output c (a sign or scaling error in the term would not)."""
    ds = read(mujoco_path("halfcheetah"))
    c = np.array([0.6, -0.6, 0.3, -0.3, 0.0, 0.9], np.float32)
    path = relabelled(ds, tmp_path / "constant.mcap", action=lambda row: c)
    cli(["td3bc", "--data", str(path), "--out", str(tmp_path / "run"), "--alpha", "0", "--lr", "1e-3",
         "--steps", "300", "--eval-every", "300", "--eval-episodes", "1"])
    actor, _ = td3bc.load_checkpoint(tmp_path / "run")
    with torch.no_grad():
        actions = actor(torch.from_numpy(ds.state)).numpy()
    np.testing.assert_allclose(actions.mean(0), c, atol=0.05)


@pytest.fixture(scope="module")
def acrobot_cql(tmp_path_factory, dataset_path):
    return train_and_export(tmp_path_factory, "cql", dataset_path, "--steps", "30", "--eval-every", "15",
                            "--eval-episodes", "2")


@pytest.fixture(scope="module")
def halfcheetah_td3bc(tmp_path_factory, mujoco_path):
    return train_and_export(tmp_path_factory, "td3bc", mujoco_path("halfcheetah"), "--steps", "20",
                            "--eval-every", "10", "--eval-episodes", "1")


def interface(model):
    return {v.name: (v.type.tensor_type.elem_type, [x.dim_param or x.dim_value for x in v.type.tensor_type.shape.dim])
            for v in [*model.graph.input, *model.graph.output]}


def test_cql_exports_the_d3qn_interface(acrobot_cql, read, dataset_path):
    run, model_path, golden = acrobot_cql
    model = onnx.load(model_path)
    onnx.checker.check_model(model, full_check=True)
    f, i64 = onnx.TensorProto.FLOAT, onnx.TensorProto.INT64
    assert interface(model) == {"state": (f, ["batch", 2, 6]), "q_values": (f, ["batch", 3]), "action": (i64, ["batch"])}
    q, ckpt = cql.load_checkpoint(run)
    props = {p.key: p.value for p in model.metadata_props}
    assert props["ctdg.kind"] == "policy" and props["ctdg.algo"] == "cql"
    assert props["ctdg.model_id"] == model_id(q) and props["ctdg.env"] == "Acrobot-v1"
    assert props["ctdg.eval_return_mean"] == repr(ckpt["eval"]["mean"])
    assert ckpt["args"]["alpha"] == 1.0 and ckpt["args"]["steps"] == 30
    state = read(dataset_path).state[:97]
    q_values, action = ort.InferenceSession(str(model_path)).run(["q_values", "action"], {"state": state})
    with torch.no_grad():
        want = q(torch.from_numpy(state)).numpy()
    np.testing.assert_allclose(q_values, want, atol=1e-5, rtol=0)
    assert action.dtype == np.int64 and (action == want.argmax(1)).all()
    # the file that ships reproduces the run's logged return on the same episodes
    r = returns(str(model_path), ckpt["eval"]["episodes"])
    assert (r.mean(), r.std()) == pytest.approx((ckpt["eval"]["mean"], ckpt["eval"]["std"]), rel=1e-9)
    assert golden.exists()


def test_td3bc_exports_raw_state_policy_with_its_normalisation_folded(halfcheetah_td3bc, read, mujoco_path):
    run, model_path, _ = halfcheetah_td3bc
    model = onnx.load(model_path)
    onnx.checker.check_model(model, full_check=True)
    f = onnx.TensorProto.FLOAT
    assert interface(model) == {"state": (f, ["batch", 4, 17]), "action": (f, ["batch", 6])}
    actor, ckpt = td3bc.load_checkpoint(run)
    props = {p.key: p.value for p in model.metadata_props}
    assert props["ctdg.algo"] == "td3bc" and props["ctdg.model_id"] == model_id(actor)
    assert props["ctdg.action_space"] == "box:6:-1:1" and props["ctdg.stack_len"] == "4"
    assert ckpt["config"]["hidden"] == [256, 256]
    ds = read(mujoco_path("halfcheetah"))
    # Fujimoto & Gu's normalisation: the dataset's mean and std + 1e-3, per frame and dimension
    np.testing.assert_allclose(actor.state_mean.numpy(), ds.state.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(actor.state_std.numpy(), ds.state.std(0, ddof=1) + 1e-3, rtol=1e-4)
    # ... inside the graph: raw states in, the torch actor's (standardising) actions out
    session = ort.InferenceSession(str(model_path))
    (action,) = session.run(["action"], {"state": ds.state})
    with torch.no_grad():
        want = actor(torch.from_numpy(ds.state)).numpy()
    np.testing.assert_allclose(action, want, atol=1e-5, rtol=0)
    assert np.abs(action).max() <= 1
    # and a graph without the fold would differ: the states are far from standardised
    with torch.no_grad():
        unnormalised = actor.action_bias + actor.action_scale * torch.tanh(
            actor.head(actor.trunk(torch.from_numpy(ds.state).flatten(1))))
    assert np.abs(unnormalised.numpy() - action).max() > 1e-2
