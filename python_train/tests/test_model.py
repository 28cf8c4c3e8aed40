"""Training, ONNX export (contract §2.1, §2.3), the golden file and the validate tool."""

import csv
import dataclasses
import json
import re
import subprocess

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import helper, numpy_helper

from ctdg_train import ctdg_pb2
from ctdg_train.__main__ import main as cli, run
from ctdg_train.dataset import DatasetWriter, read_dataset
from ctdg_train.export import model_id
from ctdg_train.s_ctdg import SCTDG, Ensemble, Outcomes, counterfactual_pairs, load_checkpoint, median
from ctdg_train.validate import check_compatible, check_interface, score
from conftest import ctdg_infer

INPUTS = ["state", "next_state", "action", "cf_action"]


def test_training_beats_copying_the_factual(run_dir):
    rows = list(csv.DictReader(open(run_dir / "log.csv")))
    assert [int(r["iteration"]) for r in rows] == [100, 200, 300, 400]
    _, ckpt = load_checkpoint(run_dir)
    best = min(rows, key=lambda r: float(r["val_mae_state"]))  # the checkpoint keeps the best pass
    assert ckpt["val"]["iteration"] == int(best["iteration"])
    assert ckpt["val"]["mae_state"] == pytest.approx(float(best["val_mae_state"]), rel=1e-5)
    # the offset parameterisation makes even 400 steps far better than copying the factual frame
    assert ckpt["val"]["mae_state"] < 0.5 * ckpt["val"]["copy_mae_state"]


def test_graph_interface(exported):
    model = onnx.load(exported[0])
    onnx.checker.check_model(model, full_check=True)
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    shapes = {v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in [*model.graph.input, *model.graph.output]}
    assert shapes == {"state": ["batch", 2, 6], "next_state": ["batch", 6], "action": ["batch", 3],
                      "cf_action": ["batch", 3], "cf_next_state": ["batch", 6], "cf_reward": ["batch", 1]}
    assert [v.name for v in model.graph.input] == INPUTS
    assert all(v.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
               for v in [*model.graph.input, *model.graph.output])


def test_metadata(exported, run_dir):
    props = {p.key: p.value for p in onnx.load(exported[0]).metadata_props}
    torch_model, ckpt = load_checkpoint(run_dir)
    assert props == {
        "ctdg.format_version": "1", "ctdg.kind": "counterfactual", "ctdg.framework": "s-ctdg",
        "ctdg.model_id": model_id(torch_model), "ctdg.env": "Acrobot-v1", "ctdg.state_kind": "numeric",
        "ctdg.state_dim": "6", "ctdg.stack_len": "2", "ctdg.action_space": "discrete:3",
        "ctdg.noise": "observation:normal:0.01:1.0",
        "ctdg.val_mae_state": props["ctdg.val_mae_state"], "ctdg.val_mae_reward": props["ctdg.val_mae_reward"],
    }
    assert float(props["ctdg.val_mae_state"]) == ckpt["val"]["mae_state"]
    assert float(props["ctdg.val_mae_reward"]) == ckpt["val"]["mae_reward"]
    assert len(props["ctdg.model_id"]) == 16
    with torch.no_grad():
        torch_model.trunk[0].weight[0, 0] += 1e-3
    assert model_id(torch_model) != props["ctdg.model_id"]


@pytest.mark.parametrize("batch", [1, 5, 333])
def test_onnxruntime_matches_torch_on_dataset_rows(exported, run_dir, dataset_path, batch):
    pairs = counterfactual_pairs(read_dataset(dataset_path))
    rows = np.random.default_rng(batch).choice(len(pairs["state"]), size=batch, replace=False)
    inputs = {k: pairs[k][rows] for k in INPUTS}
    got = ort.InferenceSession(str(exported[0])).run(["cf_next_state", "cf_reward"], inputs)
    torch_model, _ = load_checkpoint(run_dir)
    with torch.no_grad():
        want = torch_model(*(torch.from_numpy(inputs[k]) for k in INPUTS))
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w.numpy(), atol=1e-4, rtol=0)


def test_golden_file(exported):
    model_path, golden_path = exported
    golden = json.loads(golden_path.read_text())
    assert golden["model"] == model_path.name
    shapes = {k: v["shape"] for part in ("inputs", "outputs") for k, v in golden[part].items()}
    assert shapes == {"state": [8, 2, 6], "next_state": [8, 6], "action": [8, 3], "cf_action": [8, 3],
                      "cf_next_state": [8, 6], "cf_reward": [8, 1]}
    inputs = {k: np.array(v["data"], np.float32).reshape(v["shape"]) for k, v in golden["inputs"].items()}
    assert set(inputs["action"].sum(1)) == {1.0}  # real one-hot rows
    got = ort.InferenceSession(str(model_path)).run(["cf_next_state", "cf_reward"], inputs)
    for g, k in zip(got, ["cf_next_state", "cf_reward"]):
        np.testing.assert_allclose(g.ravel(), golden["outputs"][k]["data"], atol=1e-4, rtol=0)


def test_validate_scores_fresh_ground_truth(exported, run_dir, tmp_path, capsys):
    fresh = tmp_path / "fresh.mcap"
    cli(["collect", "--transitions", "300", "--seed", "11", "--out", str(fresh)])
    m = score(str(exported[0]), str(fresh))
    pairs = counterfactual_pairs(read_dataset(fresh))
    torch_model, _ = load_checkpoint(run_dir)
    with torch.no_grad():
        s, r = torch_model(*(torch.from_numpy(pairs[k]) for k in INPUTS))
    assert m["pairs"] == 600
    assert m["mae_state"] == pytest.approx(np.abs(s.numpy() - pairs["cf_next_state"]).mean(), rel=1e-4)
    assert m["mae_reward"] == pytest.approx(np.abs(r.numpy() - pairs["cf_reward"]).mean(), rel=1e-4, abs=1e-6)
    assert m["copy_mae_state"] == pytest.approx(np.abs(pairs["next_state"] - pairs["cf_next_state"]).mean())
    cli(["validate", str(exported[0]), str(fresh)])
    assert f"state {m['mae_state']:.6f}" in capsys.readouterr().out


def test_validate_refuses_a_mismatched_dataset(exported, tmp_path):
    meta = {"env": "Acrobot-v1", "state_kind": "numeric", "state_dim": "6", "stack_len": "3",
            "action_space": "discrete:3", "noise": "none", "dt": "0.2"}
    with DatasetWriter(tmp_path / "n3.mcap", meta):
        pass
    with pytest.raises(ValueError, match="ctdg.stack_len is '2' but the dataset's stack_len is '3'"):
        score(str(exported[0]), str(tmp_path / "n3.mcap"))


BOX_DATASET = {"format_version": "1", "env": "HalfCheetah-v5", "state_kind": "numeric", "state_dim": "17",
               "stack_len": "2", "action_space": "box:6:-1:1", "noise": "none", "dt": "0.05"}
BOX_MODEL = {"ctdg.kind": "counterfactual", "ctdg.framework": "s-ctdg", "ctdg.model_id": "0123abcd",
             "ctdg.format_version": "1", "ctdg.state_kind": "numeric",
             "ctdg.state_dim": "17", "ctdg.stack_len": "2", "ctdg.action_space": "box:6:-1:1"}


@pytest.mark.parametrize("key,value", [("ctdg.action_space", "box:6:-1.0:1.0"), ("ctdg.state_dim", " 17"),
                                       ("ctdg.stack_len", "02"), ("ctdg.format_version", "1 ")])
def test_validate_compares_the_models_metadata_as_values(key, value):
    # As ctdg-infer's Spec::check_model: one space, one dimension, whatever the spelling.
    check_compatible({**BOX_MODEL, key: value}, BOX_DATASET)


@pytest.mark.parametrize("key,value,message", [
    ("ctdg.format_version", "2", "model ctdg.format_version is '2', this tool reads version '1'"),
    ("ctdg.format_version", None, "model ctdg.format_version is None"),
    ("ctdg.action_space", "box:6:-1:2", "model ctdg.action_space is 'box:6:-1:2' but the dataset's action_space "
                                        "is 'box:6:-1:1'"),
    ("ctdg.action_space", "discrete:6", "model ctdg.action_space is 'discrete:6'"),
    ("ctdg.state_dim", "seventeen", "model ctdg.state_dim is 'seventeen' but the dataset's state_dim is '17'"),
    ("ctdg.image_shape", "3,64,64", "model ctdg.image_shape is '3,64,64' but the dataset's image_shape is None"),
    ("ctdg.kind", "policy", "model ctdg.kind is 'policy', expected 'counterfactual'"),
    ("ctdg.framework", "banana", "model ctdg.framework is 'banana', not one of"),
    ("ctdg.model_id", None, "model ctdg.model_id is absent or empty"),
])
def test_validate_refuses_a_model_of_another_version_or_shape(key, value, message):
    model = {k: v for k, v in {**BOX_MODEL, key: value}.items() if v is not None}
    with pytest.raises(ValueError, match=re.escape(message)):
        check_compatible(model, BOX_DATASET)


def test_validate_names_every_key_that_differs():
    model = {**BOX_MODEL, "ctdg.state_dim": "18", "ctdg.stack_len": "3"}
    with pytest.raises(ValueError, match="ctdg.state_dim is '18' .*; model ctdg.stack_len is '3'"):
        check_compatible(model, BOX_DATASET)


FLOAT, DOUBLE, INT64 = onnx.TensorProto.FLOAT, onnx.TensorProto.DOUBLE, onnx.TensorProto.INT64
ACROBOT = {"format_version": "1", "env": "Acrobot-v1", "state_kind": "numeric", "state_dim": "6", "stack_len": "2",
           "action_space": "discrete:3", "noise": "none", "dt": "0.2"}
IMAGES = {**{k: v for k, v in ACROBOT.items() if k != "state_dim"}, "state_kind": "image", "image_shape": "3,8,8"}
ACROBOT_TENSORS = {"state": (FLOAT, ["batch", 2, 6]), "next_state": (FLOAT, ["batch", 6]), "action": (FLOAT, ["batch", 3]),
                   "cf_action": (FLOAT, ["batch", 3]), "cf_next_state": (FLOAT, ["batch", 6]),
                   "cf_reward": (FLOAT, ["batch", 1])}
IMAGE_TENSORS = {**ACROBOT_TENSORS, "state": (FLOAT, ["batch", 6, 8, 8]), "next_state": (FLOAT, ["batch", 3, 8, 8]),
                 "cf_next_state": (FLOAT, ["batch", 3, 8, 8])}


def interface_model(path, tensors=None, opset=17, dataset=ACROBOT, base=ACROBOT_TENSORS):
    """A counterfactual model of `dataset`'s metadata (cf_next_state = next_state, cf_reward =
    cf_action @ 1) that declares `base`'s tensors changed by `tensors`: a name to (element type,
    shape; None for no shape), or to None to leave it out. §2.1's output names are outputs, any
    other name an input."""
    declared = {name: t for name, t in {**base, **(tensors or {})}.items() if t is not None}
    values = [helper.make_tensor_value_info(name, *t) for name, t in declared.items()]
    outputs = [v for v in values if v.name in ("cf_next_state", "cf_reward", "cf_terminated", "noise")]
    graph = helper.make_graph([helper.make_node("Identity", ["next_state"], ["cf_next_state"]),
                               helper.make_node("MatMul", ["cf_action", "w"], ["cf_reward"])],
                              "interface", [v for v in values if v not in outputs], outputs,
                              [numpy_helper.from_array(np.ones((3, 1), np.float32), "w")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = 8
    helper.set_model_props(model, {"ctdg.format_version": "1", "ctdg.kind": "counterfactual",
                                   "ctdg.framework": "s-ctdg", "ctdg.model_id": "interface-fixture",
                                   **{f"ctdg.{k}": v for k, v in dataset.items()
                                      if k in ("state_kind", "state_dim", "image_shape", "stack_len", "action_space")}})
    onnx.save(model, path)
    return path


@pytest.mark.parametrize("tensors, opset, message", [
    ({}, 16, "opset 16: the contract's models are opset 17 or later (§2)"),
    ({"state": (DOUBLE, ["batch", 2, 6])}, 17, "input `state` is double, the contract wants float32"),
    ({"cf_terminated": (INT64, ["batch", 1])}, 17, "output `cf_terminated` is int64, the contract wants float32"),
    ({"state": (FLOAT, [1, 2, 6])}, 17, "input `state` has shape [1, 2, 6], where its `ctdg.*` metadata says "
                                        "[batch, 2, 6] (batch symbolic"),
    ({"state": (FLOAT, ["batch", 2, "d"])}, 17, "input `state` has shape [batch, 2, d], where"),
    ({"next_state": (FLOAT, ["batch", 6, 1])}, 17, "input `next_state` has shape [batch, 6, 1], where its `ctdg.*` "
                                                   "metadata says [batch, 6]"),
    ({"action": (FLOAT, ["batch", 4])}, 17, "input `action` has shape [batch, 4], where its `ctdg.*` metadata says "
                                            "[batch, 3]"),
    ({"cf_reward": (FLOAT, ["batch"])}, 17, "output `cf_reward` has shape [batch], where its `ctdg.*` metadata says "
                                            "[batch, 1]"),
    ({"cf_terminated": (FLOAT, ["batch"])}, 17, "output `cf_terminated` has shape [batch], where"),
    ({"cf_action": None}, 17, "has no input `cf_action`; the contract's counterfactual interface (§2.1) needs it"),
    ({"cf_next_state": None}, 17, "has no output `cf_next_state`; the contract's counterfactual interface"),
    ({"seed": (FLOAT, ["batch", 1])}, 17, "input `seed` is not one of §2.1's (state, next_state, action, cf_action)"),
])
def test_validate_refuses_a_model_whose_interface_is_not_the_contract_s(tmp_path, tensors, opset, message):
    """As ctdg-infer's CounterfactualModel::check refuses it, in its words, before any row is scored."""
    path = interface_model(tmp_path / "m.onnx", tensors, opset)
    with pytest.raises(ValueError) as refused:
        check_interface(str(path), ACROBOT)
    assert str(refused.value).startswith(f"{path}: {message}"), refused.value


@pytest.mark.parametrize("dataset, base, tensors", [
    (ACROBOT, ACROBOT_TENSORS, {}),
    # No shape declared, or a batch dimension of no name: nothing disagrees with the contract.
    (ACROBOT, ACROBOT_TENSORS, {"state": (FLOAT, None), "next_state": (FLOAT, [None, 6])}),
    # §2.1's optional outputs; `noise` is computed by no tool, whatever its width.
    (ACROBOT, ACROBOT_TENSORS, {"cf_terminated": (FLOAT, ["batch", 1]), "noise": (FLOAT, ["batch", 4])}),
    (IMAGES, IMAGE_TENSORS, {}),
])
def test_validate_takes_a_model_of_the_contract_s_interface(tmp_path, dataset, base, tensors):
    check_interface(str(interface_model(tmp_path / "m.onnx", tensors, dataset=dataset, base=base)), dataset)


def test_an_image_model_is_held_to_the_image_shapes(tmp_path):
    path = interface_model(tmp_path / "m.onnx", {"state": (FLOAT, ["batch", 2, 3, 8, 8])}, dataset=IMAGES,
                           base=IMAGE_TENSORS)
    with pytest.raises(ValueError, match=re.escape("input `state` has shape [batch, 2, 3, 8, 8], where its `ctdg.*` "
                                                   "metadata says [batch, 6, 8, 8]")):
        check_interface(str(path), IMAGES)


@pytest.mark.parametrize("tensors, opset, message", [
    ({}, 16, "opset 16: the contract's models are opset 17 or later (§2)"),
    ({"cf_reward": (FLOAT, ["batch"])}, 17, "output `cf_reward` has shape [batch], where"),
    ({"state": (FLOAT, [4, 2, 6])}, 17, "input `state` has shape [4, 2, 6], where"),
])
def test_the_validate_command_refuses_such_a_model_in_one_line(tmp_path, capsys, tensors, opset, message):
    """onnxruntime scores each of these models (a batch of 4 rows fits `state`'s fixed 4) where
    ctdg-infer refuses it; `validate` refuses it before it scores, in ctdg-infer's words."""
    rng = np.random.default_rng(0)
    with DatasetWriter(tmp_path / "d.mcap", ACROBOT) as w:
        for i in range(4):
            w.write(ctdg_pb2.Transition(index=i, state=rng.normal(size=12), next_frame=rng.normal(size=6),
                                        counterfactuals=[ctdg_pb2.Outcome(discrete_action=1, next_frame=[0.0] * 6)]))
    path = interface_model(tmp_path / "m.onnx", tensors, opset)
    assert run(["validate", str(path), str(tmp_path / "d.mcap")]) == 1
    out = capsys.readouterr()
    assert out.out == "" and out.err.startswith(f"error: {path}: {message}") and out.err.count("\n") == 1, out
    rust = subprocess.run([ctdg_infer(), "augment", path, tmp_path / "d.mcap", "-o", tmp_path / "out.mcap"],
                          capture_output=True, text=True)
    assert rust.returncode == 1 and f"{path}: {message}" in rust.stderr, rust.stderr


def test_a_file_that_is_not_a_checkpoint_or_a_model_is_named_in_one_line(tmp_path, dataset_path, capsys):
    """export of a run whose checkpoint is another file, validate of a model that is none: the
    command names the file in one line, no traceback of torch's or onnxruntime's."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for content, message in [(b"\x00junk" * 10, "not a torch checkpoint (UnpicklingError)"),
                             (None, "a torch file, but not a checkpoint of ctdg_train")]:
        if content is None:
            torch.save({"weights": torch.zeros(2)}, run_dir / "d3qn.pt")
        else:
            (run_dir / "d3qn.pt").write_bytes(content)
        assert run(["export", "--run", str(run_dir), "--out", str(tmp_path / "m.onnx")]) == 1
        err = capsys.readouterr().err
        assert err.startswith(f"error: {run_dir / 'd3qn.pt'}: {message}") and "Traceback" not in err, err
    assert not (tmp_path / "m.onnx").exists()
    assert run(["validate", str(dataset_path), str(dataset_path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"error: {dataset_path}: onnxruntime cannot load it as a model") and "Traceback" not in err, err


@pytest.fixture(scope="module")
def second_run(tmp_path_factory, dataset_path):
    """Another member: the same data and budget as run_dir, from another seed."""
    path = tmp_path_factory.mktemp("run-seed1")
    cli(["train", "--data", str(dataset_path), "--out", str(path), "--iterations", "200",
         "--eval-every", "100", "--val-fraction", "0.3", "--seed", "1"])
    return path


@pytest.mark.parametrize("members", [1, 2, 3, 4, 5])
def test_the_ensemble_takes_its_members_elementwise_median(members):
    torch.manual_seed(members)
    xs = [torch.randn(40, 9) for _ in range(members)]
    torch.testing.assert_close(median(xs), torch.stack(xs).quantile(0.5, dim=0))
    nets = [SCTDG(2, 6, 3, hidden=(16,)) for _ in range(members)]
    inputs = (torch.randn(40, 2, 6), torch.randn(40, 6), torch.eye(3)[torch.arange(40) % 3],
              torch.eye(3)[torch.arange(40) % 2])
    with torch.no_grad():
        got = Ensemble(nets)(*inputs)
        outs = [net(*inputs) for net in nets]
    for i, g in enumerate(got):
        torch.testing.assert_close(g, torch.stack([o[i] for o in outs]).quantile(0.5, dim=0))


def test_an_ensemble_of_differing_members_is_refused():
    with pytest.raises(ValueError, match="must share one architecture"):
        Ensemble([SCTDG(2, 6, 3, hidden=(16,)), SCTDG(2, 6, 3, hidden=(32,))])


def test_an_ensemble_exports_the_median_of_its_members(run_dir, second_run, dataset_path, tmp_path):
    model = tmp_path / "ensemble.onnx"
    cli(["export", "--run", str(run_dir), str(second_run), "--out", str(model), "--golden", str(tmp_path / "g.json")])
    pairs = counterfactual_pairs(read_dataset(dataset_path))
    inputs = {k: pairs[k][:257] for k in INPUTS}
    got = ort.InferenceSession(str(model)).run(["cf_next_state", "cf_reward"], inputs)
    members = [load_checkpoint(run)[0] for run in (run_dir, second_run)]
    with torch.no_grad():
        outs = [m(*(torch.from_numpy(inputs[k]) for k in INPUTS)) for m in members]
    for i, g in enumerate(got):
        # the median of two is their mean
        np.testing.assert_allclose(g, (outs[0][i].numpy() + outs[1][i].numpy()) / 2, atol=1e-4, rtol=0)
        assert np.abs(outs[0][i].numpy() - outs[1][i].numpy()).max() > 1e-2  # the members differ
    props = {p.key: p.value for p in onnx.load(model).metadata_props}
    vals = [load_checkpoint(run)[1]["val"]["mae_state"] for run in (run_dir, second_run)]
    assert float(props["ctdg.val_mae_state"]) == pytest.approx(np.mean(vals))
    assert props["ctdg.model_id"] != model_id(members[0])


def test_an_ensemble_refuses_members_of_other_data_or_without_a_checkpoint(run_dir, tmp_path):
    other = tmp_path / "diabetes.mcap"
    cli(["collect", "--env", "diabetes", "--transitions", "200", "--seed", "12", "--out", str(other)])
    run = tmp_path / "diabetes-run"
    cli(["train", "--data", str(other), "--out", str(run), "--iterations", "20", "--eval-every", "10",
         "--val-fraction", "0.5"])
    out = tmp_path / "bad.onnx"
    with pytest.raises(ValueError, match=f"{run} was trained on data described otherwise than {run_dir}'s"):
        cli(["export", "--run", str(run_dir), str(run), "--out", str(out)])
    with pytest.raises(ValueError, match=f"{tmp_path} must hold exactly one of"):
        cli(["export", "--run", str(run_dir), str(tmp_path), "--out", str(out)])
    assert not out.exists()


def test_all_pairs_are_true_outcome_pairs_of_one_transition(dataset_path, read):
    ds = read(dataset_path)
    rows = np.arange(0, len(ds), 3)
    outcomes = Outcomes(ds, rows)
    k = len(ds.cf_source) // len(ds)
    assert outcomes.next_frame.shape == (len(rows), k + 1, 6)
    batch = {name: v.numpy() for name, v in outcomes.sample(4000).items()}
    # the transition each pair came from: its stacked state is unique to it
    flat = ds.state[rows].reshape(len(rows), -1)
    t = np.array([np.flatnonzero((flat == s.ravel()).all(1))[0] for s in batch["state"]])
    seen = set()
    for n, r in enumerate(rows[t]):
        cf = np.flatnonzero(ds.cf_source == r)
        outs = [(ds.action[r], ds.next_frame[r], ds.reward[r])] + [
            (ds.cf_action[c], ds.cf_next_frame[c], ds.cf_reward[c]) for c in cf]
        i = next(m for m, (a, f, _) in enumerate(outs) if (a == batch["action"][n]).all() and (f == batch["next_state"][n]).all())
        j = next(m for m, (a, f, w) in enumerate(outs) if (a == batch["cf_action"][n]).all()
                 and (f == batch["cf_next_state"][n]).all() and w == batch["cf_reward"][n, 0])
        assert i != j
        seen.add((i, j))
    assert seen == {(i, j) for i in range(k + 1) for j in range(k + 1) if i != j}  # the observed one swaps too


def test_all_pairs_need_as_many_counterfactuals_per_transition(dataset_path, read):
    ds = read(dataset_path)
    keep = np.ones(len(ds.cf_source), bool)
    keep[0] = False
    short = dataclasses.replace(ds, cf_source=ds.cf_source[keep])
    with pytest.raises(ValueError, match="the same number of counterfactuals for every transition; the dataset has 1 to 2"):
        Outcomes(short, np.arange(len(ds)))


def test_a_diverged_run_keeps_no_checkpoint(dataset_path, tmp_path):
    """A non-finite validation error never counts as the best pass (every comparison with NaN
    is false, so the first pass's NaN used to be kept for good): a run that diverges at once
    writes no checkpoint and says so; a validation split of nothing is refused outright."""
    from ctdg_train import checkpoint

    assert checkpoint.improves(1.0, None, "e") and checkpoint.improves(0.5, {"e": 1.0}, "e")
    assert not checkpoint.improves(float("nan"), None, "e") and not checkpoint.improves(float("inf"), {"e": 1.0}, "e")
    run = tmp_path / "diverged"
    with pytest.raises(RuntimeError, match="no validation pass had a finite error: training diverged"):
        cli(["train", "--data", str(dataset_path), "--out", str(run), "--iterations", "20", "--eval-every", "10",
             "--lr", "1e12", "--val-fraction", "0.3"])
    assert not (run / "s_ctdg.pt").exists()
    with pytest.raises(ValueError, match="--val-fraction 0.0: a share in"):
        cli(["train", "--data", str(dataset_path), "--out", str(tmp_path / "none"), "--iterations", "20",
             "--val-fraction", "0"])
