"""Score an ONNX counterfactual model on a dataset's ground-truth counterfactuals.

Runs the model with ONNX Runtime on every (observed transition, ground-truth counterfactual)
pair of the dataset and prints the MAE of the counterfactual next frame and reward, beside the
copy-the-factual baseline (s'_{t+1} = S_{t+1}, r'_{t+1} = r_{t+1}). Use a dataset collected with
a seed the model was not trained on. For image states the pixel MAE (values in [0, 1]) is given
over the whole frame and over the foreground only (pixels where the true or the factual frame
differs from the background, the per-pixel median of a sample of the dataset's frames, as
training's validation takes it: `s_ctdg_image.background_of`): on rendered frames
the moving parts cover few pixels, so a copy already scores a small whole-frame MAE.

    python -m ctdg_train validate MODEL.onnx DATA.mcap
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import onnx
import onnxruntime as ort

from . import MIN_OPSET
from .checkpoint import write_atomically
from .cli import arg
from .dataset import check_model, parse_action_space, read_dataset
from .export import INPUTS
from .s_ctdg import counterfactual_pairs


@dataclass
class Args:
    model: str = arg(help="ONNX counterfactual model (contract §2.1)", positional=True)
    data: str = arg(help="MCAP dataset with ground-truth counterfactuals", positional=True)
    batch_size: int = arg(4096, "rows per onnxruntime call", minimum=1)
    json: str | None = arg(None, "also write the figures to this JSON file")


def check_compatible(model_meta: dict[str, str], data_meta: dict[str, str]) -> None:
    """A counterfactual model (§2.3's `ctdg.kind`, one of its frameworks, a `ctdg.model_id`) that
    `check_model` finds fit for the dataset, as ctdg-infer's `CounterfactualModel::check` holds it."""
    if model_meta.get("ctdg.kind") != "counterfactual":
        raise ValueError(f"model ctdg.kind is {model_meta.get('ctdg.kind')!r}, expected 'counterfactual'")
    if model_meta.get("ctdg.framework") not in ("wre-ctdg", "s-ctdg", "dynamics"):
        raise ValueError(f"model ctdg.framework is {model_meta.get('ctdg.framework')!r}, not one of 'wre-ctdg', "
                         f"'s-ctdg' and 'dynamics'")
    if not model_meta.get("ctdg.model_id", "").strip():
        raise ValueError("model ctdg.model_id is absent or empty: the counterfactuals would name no generator")
    check_model(model_meta, data_meta)


_DTYPES = {number: name.lower() for name, number in onnx.TensorProto.DataType.items()}


def check_interface(model_path: str, data_meta: dict[str, str]) -> None:
    """§2's interface of the model at `model_path`, fit for the dataset (a checked `ctdg.dataset`
    record, whose shape `check_compatible` found the model's), as ctdg-infer's
    `CounterfactualModel::check` holds it, before any row is scored: opset 17 or later; the
    inputs `state`, `next_state`, `action` and `cf_action` and no other (a tool gives no
    other); the outputs `cf_next_state`, `cf_reward` and, where the graph has it,
    `cf_terminated`; each float32 of the shape §2.1 gives it, where the file declares one."""
    model = onnx.load(model_path, load_external_data=False)
    opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), None)
    if opset is None or opset < MIN_OPSET:
        raise ValueError(f"{model_path}: opset {'absent' if opset is None else opset}: the contract's models are "
                         f"opset {MIN_OPSET} or later (§2); export again with a later one")
    if data_meta["state_kind"] == "numeric":
        frame = [int(data_meta["state_dim"])]
        state = [int(data_meta["stack_len"]), *frame]
    else:
        frame = [int(d) for d in data_meta["image_shape"].split(",")]
        state = [int(data_meta["stack_len"]) * frame[0], *frame[1:]]  # the frames stacked on channels
    action = [parse_action_space(data_meta["action_space"])[1]]
    initialized = {t.name for t in model.graph.initializer}  # listed among the inputs by older exporters
    inputs = {v.name: v for v in model.graph.input if v.name not in initialized}
    outputs = {v.name: v for v in model.graph.output}
    wanted = {"state": state, "next_state": frame, "action": action, "cf_action": action}
    for name, dims in wanted.items():
        _check_tensor(model_path, inputs.get(name), "input", name, dims)
    other = next((name for name in inputs if name not in wanted), None)
    if other is not None:
        raise ValueError(f"{model_path}: input `{other}` is not one of §2.1's (state, next_state, action, cf_action), "
                         f"and a tool gives no other")
    _check_tensor(model_path, outputs.get("cf_next_state"), "output", "cf_next_state", frame)
    _check_tensor(model_path, outputs.get("cf_reward"), "output", "cf_reward", [1])
    if "cf_terminated" in outputs:
        _check_tensor(model_path, outputs["cf_terminated"], "output", "cf_terminated", [1])


def _check_tensor(model_path: str, value, role: str, name: str, dims: list[int]) -> None:
    """A declared input or output (`value`, None where the graph has none) of float32 and the shape
    [batch, *dims], its first dimension symbolic, as ctdg-infer's `ModelInfo::check_tensor` holds it."""
    if value is None:
        raise ValueError(f"{model_path}: has no {role} `{name}`; the contract's counterfactual interface (§2.1) "
                         f"needs it")
    tensor = value.type.tensor_type if value.type.HasField("tensor_type") else None
    dtype = _DTYPES.get(tensor.elem_type, "other") if tensor else "other"
    if dtype != "float":
        raise ValueError(f"{model_path}: {role} `{name}` is {dtype}, the contract wants float32")
    if not tensor.HasField("shape"):  # nothing declared to disagree with
        return
    shape = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in tensor.shape.dim]
    if len(shape) != len(dims) + 1 or not isinstance(shape[0], str) or shape[1:] != dims:
        text = ", ".join(str(d) if isinstance(d, int) else d or "?" for d in shape)
        raise ValueError(f"{model_path}: {role} `{name}` has shape [{text}], where its `ctdg.*` metadata says "
                         f"[batch, {', '.join(map(str, dims))}] (batch symbolic, the rest fixed)")


def score_images(session: ort.InferenceSession, ds, batch_size: int) -> dict[str, float]:
    import torch

    from .s_ctdg_image import ImageErrors, Pairs, background_of

    pairs = Pairs(ds, np.arange(len(ds)))
    if len(pairs) == 0:
        raise ValueError("the dataset has no ground-truth counterfactuals to score against")
    # The background training's validation scores with, so that the foreground is the same.
    errors = ImageErrors(background_of(pairs))
    for i in range(0, len(pairs), batch_size):
        b = pairs.batch(torch.arange(i, min(i + batch_size, len(pairs))))
        cf, reward = session.run(["cf_next_state", "cf_reward"], {k: b[k].numpy() for k in INPUTS})
        errors.add(torch.from_numpy(cf), b, torch.from_numpy(reward))
    return {"pairs": len(pairs), **errors.figures()}


def score(model_path: str, data_path: str, batch_size: int = 4096) -> dict[str, float]:
    try:
        session = ort.InferenceSession(model_path, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime's own classes (InvalidProtobuf, InvalidGraph, Fail)
        raise ValueError(f"{model_path}: onnxruntime cannot load it as a model: {e}") from e
    image = session.get_modelmeta().custom_metadata_map.get("ctdg.state_kind") == "image"
    ds = read_dataset(data_path, frames=image)
    check_compatible(session.get_modelmeta().custom_metadata_map, ds.metadata)
    check_interface(model_path, ds.metadata)
    if image:
        return score_images(session, ds, min(batch_size, 64))
    pairs = counterfactual_pairs(ds)
    n = len(pairs["state"])
    if n == 0:
        raise ValueError(f"{data_path} has no ground-truth counterfactuals to score against")
    cf_next, cf_reward = [], []
    for i in range(0, n, batch_size):
        s, r = session.run(["cf_next_state", "cf_reward"], {k: pairs[k][i:i + batch_size] for k in INPUTS})
        cf_next.append(s)
        cf_reward.append(r)
    cf_next, cf_reward = np.concatenate(cf_next), np.concatenate(cf_reward)
    return {
        "pairs": n,
        "mae_state": float(np.abs(cf_next - pairs["cf_next_state"]).mean()),
        "mae_reward": float(np.abs(cf_reward - pairs["cf_reward"]).mean()),
        "copy_mae_state": float(np.abs(pairs["next_state"] - pairs["cf_next_state"]).mean()),
        "copy_mae_reward": float(np.abs(pairs["reward"] - pairs["cf_reward"]).mean()),
    }


def main(args: Args) -> None:
    m = score(args.model, args.data, args.batch_size)
    print(f"{m['pairs']} counterfactual pairs")
    print(f"model           MAE state {m['mae_state']:.6f}  reward {m['mae_reward']:.6f}")
    print(f"copy-the-factual MAE state {m['copy_mae_state']:.6f}  reward {m['copy_mae_reward']:.6f}")
    print(f"state MAE ratio model / copy: {m['mae_state'] / m['copy_mae_state']:.4f}")
    if "mae_state_fg" in m:
        print(f"foreground ({m['foreground_share']:.2%} of the pixels): model {m['mae_state_fg']:.6f}, "
              f"copy {m['copy_mae_state_fg']:.6f}")
    if args.json:
        write_atomically(args.json, json.dumps({"model": args.model, "data": args.data, **m}, indent=2) + "\n")
