"""Offline D3QN and TD3: experience loading, short training runs, policy export (contract §2.2,
§2.3), onnxruntime parity, golden files and evaluation of the exported file."""

import copy
import csv
import dataclasses
import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from ctdg_train import ctdg_pb2, d3qn, export, td3
from ctdg_train.__main__ import main as cli
from ctdg_train.dataset import COUNTERFACTUALS_TOPIC, DatasetWriter, read_dataset, schema_data
from ctdg_train.evaluate import returns
from ctdg_train.export import model_id
from ctdg_train.offline import episode_returns, load_experience

RUNS = {  # fixture, algo, env, (N_S, D), action space
    "acrobot_d3qn": ("d3qn", "Acrobot-v1", (2, 6), "discrete:3"),
    "halfcheetah_td3": ("td3", "HalfCheetah-v5", (4, 17), "box:6:-1:1"),
    "diabetes_d3qn": ("d3qn", "Diabetes-Daniel2013", (1, 3), "discrete:2"),
}


@pytest.fixture(params=sorted(RUNS))
def run(request):
    """(algo, env, (N_S, D), action space, run dir, model, golden file) of each trained run."""
    return (*RUNS[request.param], *request.getfixturevalue(request.param))


def load(algo, run_dir):
    return (d3qn if algo == "d3qn" else td3).load_checkpoint(run_dir)


def with_generated(src, dst, rows=5):
    """A copy of dataset `src` plus a `/ctdg/counterfactuals` channel: for each of its first
    `rows` transitions another action with a made-up next frame, reward and termination."""
    ds = read_dataset(src)
    with DatasetWriter(dst, {k: v for k, v in ds.metadata.items() if k != "format_version"}) as w:
        for row in range(len(ds)):
            w.write(ctdg_pb2.Transition(
                index=row, episode=int(ds.episode[row]), step=int(ds.step[row]), state=ds.state[row].ravel(),
                next_frame=ds.next_frame[row], discrete_action=int(ds.discrete_action[row]),
                reward=float(ds.reward[row]), terminated=bool(ds.terminated[row]), truncated=bool(ds.truncated[row])))
        channel = w._mcap.register_channel(COUNTERFACTUALS_TOPIC, "protobuf",
                                           w._mcap.register_schema("ctdg.Transition", "protobuf", schema_data()))
        for i in range(rows):
            w._mcap.add_message(channel, log_time=i + 1, publish_time=i + 1, data=ctdg_pb2.Transition(
                index=i, episode=int(ds.episode[i]), step=int(ds.step[i]), state=ds.state[i].ravel(),
                next_frame=np.full(ds.state_dim, 100.0 + i, np.float32),
                discrete_action=(int(ds.discrete_action[i]) + 1) % 3, reward=7.0 + i, terminated=i == 2,
                origin=ctdg_pb2.COUNTERFACTUAL, source_index=i, generator="abc").SerializeToString())
    return ds


def test_experience_from_several_files_with_generated_transitions(dataset_path, tmp_path, capsys):
    """A dataset and its augmentation: the observed transitions they share count once."""
    ds = with_generated(dataset_path, tmp_path / "augmented.mcap")
    metadata, data, counts = load_experience([str(dataset_path), str(tmp_path / "augmented.mcap")])
    n = len(ds)
    assert counts == {"observed": n, "generated": 5} and len(data["state"]) == n + 5
    assert "augmented.mcap: its observed transitions are those of" in capsys.readouterr().out
    assert metadata == ds.metadata
    # observed: s_{t+1} is s_t shifted by one frame plus the new frame, the next row's s_t within an episode
    same_episode = np.flatnonzero(ds.episode[1:] == ds.episode[:-1])
    np.testing.assert_array_equal(data["next_state"][same_episode].numpy(), ds.state[same_episode + 1])
    g = slice(n, n + 5)  # the generated rows come after the observed ones
    np.testing.assert_array_equal(data["state"][g].numpy(), ds.state[:5])
    np.testing.assert_array_equal(data["next_state"][g][:, 0].numpy(), ds.state[:5, 1])
    np.testing.assert_array_equal(data["next_state"][g][:, 1].numpy(), 100.0 + np.arange(5)[:, None] * np.ones(6))
    assert data["reward"][g].tolist() == [7, 8, 9, 10, 11] and data["terminated"][g].tolist() == [0, 0, 1, 0, 0]
    assert data["discrete_action"][g].tolist() == ((ds.discrete_action[:5] + 1) % 3).tolist()
    np.testing.assert_array_equal(data["action"][g].numpy(), np.eye(3)[(ds.discrete_action[:5] + 1) % 3])


def test_experience_refuses_mixed_datasets(dataset_path, diabetes_path):
    with pytest.raises(ValueError, match="has env 'Diabetes-Daniel2013' but .* has 'Acrobot-v1'"):
        load_experience([str(dataset_path), str(diabetes_path)])


def test_algorithms_refuse_the_other_action_space(dataset_path, mujoco_path, tmp_path):
    with pytest.raises(ValueError, match="D3QN needs a discrete action space"):
        cli(["d3qn", "--data", str(mujoco_path("halfcheetah")), "--out", str(tmp_path / "a")])
    with pytest.raises(ValueError, match="TD3 needs a box action space"):
        cli(["td3", "--data", str(dataset_path), "--out", str(tmp_path / "b")])


def test_log_plot_and_checkpoint(run):
    algo, env, _, _, run_dir, _, _ = run
    rows = list(csv.DictReader(open(run_dir / "log.csv")))
    _, ckpt = load(algo, run_dir)
    args = ckpt["args"]
    assert [int(r["step"]) for r in rows] == list(range(args["eval_every"], args["steps"] + 1, args["eval_every"]))
    last = rows[-1]
    # the checkpoint is the final policy with its final evaluation
    assert ckpt["eval"] == {"step": args["steps"], "mean": pytest.approx(float(last["eval_return_mean"]), rel=1e-5),
                            "std": pytest.approx(float(last["eval_return_std"]), rel=1e-5, abs=1e-9),
                            "episodes": args["eval_episodes"]}
    assert all(float(r["eval_return_min"]) <= float(r["eval_return_mean"]) <= float(r["eval_return_max"]) for r in rows)
    assert np.isfinite([float(r["loss"]) for r in rows]).all()
    assert (run_dir / "returns.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert ckpt["dataset_metadata"]["env"] == env


def test_graph_interface(run):
    algo, _, (n_s, d), space, _, model_path, _ = run
    model = onnx.load(model_path)
    onnx.checker.check_model(model, full_check=True)
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    types = {v.name: (v.type.tensor_type.elem_type, [x.dim_param or x.dim_value for x in v.type.tensor_type.shape.dim])
             for v in [*model.graph.input, *model.graph.output]}
    width = int(space.split(":")[1])
    f, i64 = onnx.TensorProto.FLOAT, onnx.TensorProto.INT64
    if algo == "d3qn":
        assert types == {"state": (f, ["batch", n_s, d]), "q_values": (f, ["batch", width]), "action": (i64, ["batch"])}
    else:
        assert types == {"state": (f, ["batch", n_s, d]), "action": (f, ["batch", width])}


def test_metadata(run):
    algo, env, (n_s, d), space, run_dir, model_path, _ = run
    props = {p.key: p.value for p in onnx.load(model_path).metadata_props}
    net, ckpt = load(algo, run_dir)
    noise = "none" if env.startswith("Diabetes") else "observation:normal:0.01:1.0"
    assert props == {
        "ctdg.format_version": "1", "ctdg.kind": "policy", "ctdg.algo": algo, "ctdg.model_id": model_id(net),
        "ctdg.env": env, "ctdg.state_kind": "numeric", "ctdg.state_dim": str(d), "ctdg.stack_len": str(n_s),
        "ctdg.action_space": space, "ctdg.noise": noise,
        "ctdg.eval_return_mean": repr(ckpt["eval"]["mean"]), "ctdg.eval_return_std": repr(ckpt["eval"]["std"]),
        "ctdg.eval_episodes": str(ckpt["eval"]["episodes"]),
    }


@pytest.mark.parametrize("batch", [1, 7, 40])
def test_onnxruntime_matches_torch_on_dataset_rows(run, read, dataset_path, mujoco_path, diabetes_path, batch):
    algo, env, _, _, run_dir, model_path, _ = run
    data = {"Acrobot-v1": dataset_path, "HalfCheetah-v5": mujoco_path("halfcheetah"),
            "Diabetes-Daniel2013": diabetes_path}[env]
    ds = read(data)
    state = ds.state[np.random.default_rng(batch).choice(len(ds), size=batch, replace=False)]
    session = ort.InferenceSession(str(model_path))
    net, _ = load(algo, run_dir)
    with torch.no_grad():
        want = net(torch.from_numpy(state)).numpy()
    if algo == "d3qn":
        q_values, action = session.run(["q_values", "action"], {"state": state})
        np.testing.assert_allclose(q_values, want, atol=1e-5, rtol=0)
        assert action.dtype == np.int64 and (action == want.argmax(1)).all()
    else:
        (action,) = session.run(["action"], {"state": state})
        np.testing.assert_allclose(action, want, atol=1e-5, rtol=0)
        assert np.abs(action).max() <= 1  # within the box [-1, 1]


def test_golden_file(run):
    algo, _, (n_s, d), space, _, model_path, golden_path = run
    golden = json.loads(golden_path.read_text())
    width = int(space.split(":")[1])
    assert golden["model"] == model_path.name
    shapes = {k: v["shape"] for part in ("inputs", "outputs") for k, v in golden[part].items()}
    want = {"state": [8, n_s, d], **({"q_values": [8, width], "action": [8]} if algo == "d3qn" else {"action": [8, width]})}
    assert shapes == want
    state = np.array(golden["inputs"]["state"]["data"], np.float32).reshape(8, n_s, d)
    names = list(golden["outputs"])
    for name, got in zip(names, ort.InferenceSession(str(model_path)).run(names, {"state": state})):
        expected = golden["outputs"][name]["data"]
        if got.dtype == np.int64:
            assert all(type(a) is int for a in expected) and got.tolist() == expected
        else:
            np.testing.assert_allclose(got.ravel(), expected, atol=1e-5, rtol=0)


def test_exported_policy_reproduces_the_logged_return(acrobot_d3qn, diabetes_d3qn):
    """`evaluate` runs the ONNX file on the training run's evaluation episodes: same return.
    D3QN only: its discrete actions are the same in torch and ONNX Runtime, while TD3's differ
    in the last bits (the parity tests bound them), which MuJoCo's contacts can amplify over a
    1000-step episode."""
    for run_dir, model_path, _ in (acrobot_d3qn, diabetes_d3qn):
        _, ckpt = d3qn.load_checkpoint(run_dir)
        r = returns(str(model_path), ckpt["eval"]["episodes"])
        assert (r.mean(), r.std()) == pytest.approx((ckpt["eval"]["mean"], ckpt["eval"]["std"]), rel=1e-9)


def test_evaluation_sees_the_datasets_noise_and_stack():
    """The states a policy is shown: first frame repeated, then shifted one frame a step, each
    frame the observation plus Normal(0.01, 1) noise; the same episodes at every call."""
    seen = []

    def no_torque(states):
        seen.append(states.copy())
        return np.ones(len(states), dtype=np.int64)  # Acrobot's action 1: torque 0

    meta = {"env": "Acrobot-v1", "noise": "observation:normal:0.01:1.0", "stack_len": "3"}
    r = episode_returns(no_torque, meta, 2, seed=5)
    assert r.tolist() == [-500.0, -500.0] and len(seen) == 500 and seen[0].shape == (2, 3, 6)
    np.testing.assert_array_equal(seen[0][:, 0], seen[0][:, 2])
    for before, after in zip(seen, seen[1:]):
        np.testing.assert_array_equal(after[:, :2], before[:, 1:])
    # Without torque the links hang within 0.1 rad of rest: cos ~ 1, sin ~ 0; the frames add
    # the noise. 1000 frames per feature: standard error 0.03.
    frames = np.concatenate([s[:, -1, :4] for s in seen])
    np.testing.assert_allclose(frames.mean(0), [1.01, 0.01, 1.01, 0.01], atol=0.15)
    np.testing.assert_allclose(frames.std(0), 1.0, atol=0.1)
    first = seen[0].copy()
    seen.clear()
    episode_returns(no_torque, meta, 2, seed=5)
    np.testing.assert_array_equal(seen[0], first)


def test_diabetes_policy_beats_random_and_never_treating(diabetes_d3qn):
    """Treating lowers Y and so raises 1/Y. 600 steps on thousands of subjects are enough for
    the greedy policy to treat at visit 1 whatever the history; its return on the same 400
    subjects beats the random policy's."""
    run_dir, model_path, _ = diabetes_d3qn
    q, _ = d3qn.load_checkpoint(run_dir)
    visit1 = torch.tensor([[[1, a0, l1]] for a0 in (0, 1) for l1 in (0, 1)], dtype=torch.float32)
    with torch.no_grad():
        assert (q(visit1).argmax(1) == 1).all()
    policy, random = returns(str(model_path), 400), returns(str(model_path), 400, random=True)
    # the median: 1/Y has a heavy tail (Y can come close to 0) that makes means noisy
    assert np.median(policy) > np.median(random)


def test_td3_actor_climbs_its_critic(read, mujoco_path, tmp_path):
    """HalfCheetah states with the reward relabelled r = w . a, w = (1, -1, 1, -1, 1, -1), and
    gamma 0: the critic learns the slope, and the actor must follow it to the corner w of the
    box (a sign error in the actor's loss or in the action scaling sends it elsewhere)."""
    ds = read(mujoco_path("halfcheetah"))
    w = np.array([1, -1, 1, -1, 1, -1], np.float32)
    path = tmp_path / "linear.mcap"
    with DatasetWriter(path, {k: v for k, v in ds.metadata.items() if k != "format_version"}) as writer:
        for row in range(len(ds)):
            writer.write(ctdg_pb2.Transition(
                index=row, episode=int(ds.episode[row]), step=int(ds.step[row]), state=ds.state[row].ravel(),
                next_frame=ds.next_frame[row], action=ds.action[row], reward=float(ds.action[row] @ w)))
    cli(["td3", "--data", str(path), "--out", str(tmp_path / "run"), "--gamma", "0", "--lr", "1e-3",
         "--steps", "200", "--eval-every", "200", "--eval-episodes", "1"])
    actor, _ = td3.load_checkpoint(tmp_path / "run")
    with torch.no_grad():
        actions = actor(torch.from_numpy(ds.state)).numpy()
    assert (actions.mean(0) * w > 0.5).all(), actions.mean(0)


def test_export_allows_a_policy_torchs_own_rounding_and_no_more():
    """An actor whose output cancels large terms (two near-equal last hidden units weighted +1e3
    and -1e3) errs in float32 alone by more than POLICY_ATOL, as actors trained long on narrow
    data do: export holds it to ROUNDING_MARGIN times torch's own float32 rounding (against the
    same network in float64) instead, and still refuses a graph whose output bias is off by 0.1."""
    torch.manual_seed(0)
    actor = td3.Actor(1, 6, 2, -1.0, 1.0)
    with torch.no_grad():
        last = actor.trunk[-2]
        last.weight[1], last.bias[1] = last.weight[0] * (1 + 1e-3), last.bias[0] * (1 + 1e-3)
        actor.head.weight.zero_()
        actor.head.weight[:, 0], actor.head.weight[:, 1] = 1e3, -1e3
    mean, std = actor.state_mean.numpy(), actor.state_std.numpy()

    def states(batch, rng):
        return {"state": (mean + std * rng.standard_normal((batch, *mean.shape))).astype(np.float32)}

    graph = export.Graph(export.FoldedActor(actor), actor, ("state",), ("action",), states(64, np.random.default_rng(1)),
                         states, {}, export.POLICY_ATOL, exact=copy.deepcopy(actor).double().eval())
    proto = export.to_onnx(graph, 18)
    assert export.POLICY_ATOL < export.check_parity(graph, proto)
    with pytest.raises(RuntimeError, match="not writing the model"):
        export.check_parity(dataclasses.replace(graph, exact=None), proto)
    bias = next(t for t in proto.graph.initializer if list(t.dims) == [2])  # the head's
    shifted = onnx.numpy_helper.to_array(bias) + np.array([0.1, 0], np.float32)
    bias.CopyFrom(onnx.numpy_helper.from_array(shifted, bias.name))
    with pytest.raises(RuntimeError, match="torch's own float32 rounding"):
        export.check_parity(graph, proto)


def test_export_refuses_a_graph_or_a_checkpoint_that_gives_nan():
    """A NaN compares false with any tolerance, so parity must refuse it outright: a graph whose
    output bias is NaN, and a checkpoint whose own output is NaN (a diverged training)."""
    torch.manual_seed(0)
    actor = td3.Actor(1, 6, 2, -1.0, 1.0)

    def states(batch, rng):
        return {"state": rng.standard_normal((batch, 1, 6)).astype(np.float32)}

    graph = export.Graph(export.FoldedActor(actor), actor, ("state",), ("action",), states(64, np.random.default_rng(1)),
                         states, {}, export.POLICY_ATOL)
    proto = export.to_onnx(graph, 18)
    export.check_parity(graph, proto)
    broken = copy.deepcopy(proto)
    bias = next(t for t in broken.graph.initializer if list(t.dims) == [2])  # the head's
    bias.CopyFrom(onnx.numpy_helper.from_array(np.array([np.nan, 0], np.float32), bias.name))
    with pytest.raises(RuntimeError, match="action: non-finite values from onnxruntime at batch 1"):
        export.check_parity(graph, broken)
    with torch.no_grad():
        actor.head.bias[0] = float("nan")
    diverged = dataclasses.replace(graph, module=export.FoldedActor(actor))
    with pytest.raises(RuntimeError, match="non-finite values from onnxruntime and torch"):
        export.check_parity(diverged, export.to_onnx(diverged, 18))
