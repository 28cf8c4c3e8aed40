"""Training, ONNX export (contract §2.1, §2.3), the golden file and the validate tool."""

import csv
import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from ctdg_train.__main__ import main as cli
from ctdg_train.dataset import DatasetWriter, read_dataset
from ctdg_train.export import model_id
from ctdg_train.s_ctdg import counterfactual_pairs, load_checkpoint
from ctdg_train.validate import score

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
