"""Writes nan-model.onnx: a counterfactual model of the Acrobot contract interface (§2.1) whose
weights hold a NaN, as a model damaged in training or in transit would. Every row it predicts
has exactly one non-finite value (the last state dimension), so a tool can be checked to count
them. Run with the project's venv: python tests/data/make_nan_model.py
"""
import pathlib

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def main() -> None:
    # cf_next_state [B, 6] = next_state + bias, bias = [0, 0, 0, 0, 0, NaN]
    bias = np.zeros(6, np.float32)
    bias[5] = np.nan
    # cf_reward [B, 1] = cf_action [B, 3] @ zeros [3, 1]
    reward = np.zeros((3, 1), np.float32)
    nodes = [
        helper.make_node("Add", ["next_state", "bias"], ["cf_next_state"]),
        helper.make_node("MatMul", ["cf_action", "reward_weights"], ["cf_reward"]),
    ]
    def tensor(name, *dims):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["batch", *dims])
    graph = helper.make_graph(
        nodes,
        "nan-model",
        [tensor("state", 2, 6), tensor("next_state", 6), tensor("action", 3), tensor("cf_action", 3)],
        [tensor("cf_next_state", 6), tensor("cf_reward", 1)],
        [numpy_helper.from_array(bias, "bias"), numpy_helper.from_array(reward, "reward_weights")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="make_nan_model.py")
    model.ir_version = 8
    metadata = {
        "ctdg.format_version": "1", "ctdg.kind": "counterfactual", "ctdg.framework": "s-ctdg",
        "ctdg.model_id": "nan-fixture", "ctdg.env": "Acrobot-v1", "ctdg.state_kind": "numeric",
        "ctdg.state_dim": "6", "ctdg.stack_len": "2", "ctdg.action_space": "discrete:3",
        "ctdg.noise": "observation:normal:0.01:1.0",
    }
    helper.set_model_props(model, metadata)
    onnx.checker.check_model(model)
    onnx.save(model, pathlib.Path(__file__).with_name("nan-model.onnx"))


if __name__ == "__main__":
    main()
