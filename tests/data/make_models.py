"""Writes the fixture models of the Acrobot contract interface (§2.1) that no training makes:

- nan-model.onnx: its weights hold a NaN, as a model damaged in training or in transit would:
  a tool refuses it as it loads it, naming the constant.
- inf-model.onnx: its weights are finite, and every row it predicts has exactly one non-finite
  value (the last state dimension, divided by 0), so a tool can be checked to count them.
- noisy-model.onnx: it draws its noise inside the graph (`RandomNormalLike`), as an export
  sampling u from its prior instead of abducting it would. Two rows with the same inputs get
  different outcomes, so a tool must not compute such rows once and copy the result.
- noise-output-model.onnx: it has §2.1's optional `noise` output too, computed by a `Gather`
  that the dense engines do not have, where its two other outputs lower: a tool asks an engine
  for the outputs it reads, so the dense engines still run it.

Run with the project's venv: python tests/data/make_models.py
"""
import pathlib

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

HERE = pathlib.Path(__file__).parent


def save(name: str, framework: str, nodes, initializers, extra_outputs=()) -> None:
    """Saves a graph over the contract's Acrobot inputs and outputs (and `extra_outputs`, each
    a name and its dims after the batch) with its metadata."""
    def tensor(name, *dims):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["batch", *dims])
    graph = helper.make_graph(
        nodes,
        name,
        [tensor("state", 2, 6), tensor("next_state", 6), tensor("action", 3), tensor("cf_action", 3)],
        [tensor("cf_next_state", 6), tensor("cf_reward", 1), *(tensor(n, *dims) for n, dims in extra_outputs)],
        initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="make_models.py")
    model.ir_version = 8
    metadata = {
        "ctdg.format_version": "1", "ctdg.kind": "counterfactual", "ctdg.framework": framework,
        "ctdg.model_id": f"{name.removesuffix('-model')}-fixture", "ctdg.env": "Acrobot-v1", "ctdg.state_kind": "numeric",
        "ctdg.state_dim": "6", "ctdg.stack_len": "2", "ctdg.action_space": "discrete:3",
        "ctdg.noise": "observation:normal:0.01:1.0",
    }
    helper.set_model_props(model, metadata)
    onnx.checker.check_model(model)
    onnx.save(model, HERE / f"{name}.onnx")


def main() -> None:
    # nan-model: cf_next_state [B, 6] = next_state + [0, 0, 0, 0, 0, NaN];
    # cf_reward [B, 1] = cf_action [B, 3] @ zeros [3, 1]
    bias = np.zeros(6, np.float32)
    bias[5] = np.nan
    save("nan-model", "s-ctdg", [
        helper.make_node("Add", ["next_state", "bias"], ["cf_next_state"]),
        helper.make_node("MatMul", ["cf_action", "reward_weights"], ["cf_reward"]),
    ], [numpy_helper.from_array(bias, "bias"), numpy_helper.from_array(np.zeros((3, 1), np.float32), "reward_weights")])
    # inf-model: cf_next_state [B, 6] = next_state / [1, 1, 1, 1, 1, 0] (its last value ±inf,
    # or NaN where it was 0); cf_reward [B, 1] = cf_action [B, 3] @ zeros [3, 1]
    divisor = np.ones(6, np.float32)
    divisor[5] = 0.0
    save("inf-model", "s-ctdg", [
        helper.make_node("Div", ["next_state", "divisor"], ["cf_next_state"]),
        helper.make_node("MatMul", ["cf_action", "reward_weights"], ["cf_reward"]),
    ], [numpy_helper.from_array(divisor, "divisor"), numpy_helper.from_array(np.zeros((3, 1), np.float32), "reward_weights")])
    # noisy-model: cf_next_state [B, 6] = next_state + u, u ~ N(0, 0.1) drawn per value;
    # cf_reward [B, 1] = cf_action [B, 3] @ [0, 1, 2]^T
    save("noisy-model", "wre-ctdg", [
        helper.make_node("RandomNormalLike", ["next_state"], ["u"], scale=0.1),
        helper.make_node("Add", ["next_state", "u"], ["cf_next_state"]),
        helper.make_node("MatMul", ["cf_action", "reward_weights"], ["cf_reward"]),
    ], [numpy_helper.from_array(np.arange(3, dtype=np.float32).reshape(3, 1), "reward_weights")])
    # noise-output-model: cf_next_state [B, 6] = next_state + 0.5; cf_reward [B, 1] = cf_action
    # [B, 3] @ [0, 1, 2]^T; noise [B, 6] = next_state - state[:, 1] (Gather of the last frame)
    save("noise-output-model", "wre-ctdg", [
        helper.make_node("Add", ["next_state", "half"], ["cf_next_state"]),
        helper.make_node("MatMul", ["cf_action", "reward_weights"], ["cf_reward"]),
        helper.make_node("Gather", ["state", "last"], ["last_frame"], axis=1),
        helper.make_node("Sub", ["next_state", "last_frame"], ["noise"]),
    ], [numpy_helper.from_array(np.full(6, 0.5, np.float32), "half"),
        numpy_helper.from_array(np.arange(3, dtype=np.float32).reshape(3, 1), "reward_weights"),
        numpy_helper.from_array(np.array(1, np.int64), "last")], extra_outputs=[("noise", (6,))])


if __name__ == "__main__":
    main()
