"""Export a trained S-CTDG run to ONNX, contract §2.1 (inputs/outputs) and §2.3 (metadata).

The file is written only after ONNX Runtime reproduces torch on random and real inputs at two
batch sizes, and it is written to a temporary name first, so a failed export leaves nothing.

    python -m ctdg_train export --run run_dir --out model.onnx [--golden golden.json]
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from . import FORMAT_VERSION
from .cli import arg
from .s_ctdg import SCTDG, load_checkpoint

INPUTS = ("state", "next_state", "action", "cf_action")
OUTPUTS = ("cf_next_state", "cf_reward")
BATCH = "batch"
ATOL = 1e-4


@dataclass
class Args:
    run: str = arg(help="run directory written by `train`")
    out: str = arg(help="ONNX file to write")
    golden: str | None = arg(None, "also write a JSON golden file: 8 real rows and torch's outputs")
    opset: int = arg(18, "ONNX opset (contract: 17 or later)")


def model_id(model: torch.nn.Module) -> str:
    """Stable hash of the weights: sha256 over parameter and buffer bytes in name order."""
    h = hashlib.sha256()
    for _, tensor in sorted(model.state_dict().items()):
        h.update(tensor.detach().to(torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def name_batch_dim(proto: onnx.ModelProto) -> None:
    """Make the symbolic first dimension be called `batch` everywhere, whatever the exporter chose."""
    graph = proto.graph
    names = {v.type.tensor_type.shape.dim[0].dim_param for v in [*graph.input, *graph.output]}
    if "" in names:
        raise ValueError("an input or output has a fixed first dimension; expected a symbolic batch")
    for v in [*graph.input, *graph.output, *graph.value_info]:
        for d in v.type.tensor_type.shape.dim:
            if d.dim_param in names:
                d.dim_param = BATCH


def random_inputs(model: SCTDG, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    c = model.config
    eye = np.eye(c["action_dim"], dtype=np.float32)
    mean, std = model.state_mean.numpy(), model.state_std.numpy()
    return {
        "state": (mean + std * rng.standard_normal((batch, c["stack_len"], c["state_dim"]))).astype(np.float32),
        "next_state": (mean[-1] + std[-1] * rng.standard_normal((batch, c["state_dim"]))).astype(np.float32),
        "action": eye[rng.integers(c["action_dim"], size=batch)],
        "cf_action": eye[rng.integers(c["action_dim"], size=batch)],
    }


@torch.no_grad()
def torch_outputs(model: SCTDG, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    outs = model(*(torch.from_numpy(inputs[k]) for k in INPUTS))
    return {k: o.numpy() for k, o in zip(OUTPUTS, outs)}


def check_parity(model: SCTDG, proto: onnx.ModelProto, real: dict[str, np.ndarray]) -> float:
    """Largest |onnxruntime - torch| over random and real inputs at batch sizes 1 and 64."""
    session = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    worst = 0.0
    for batch in (1, 64):
        for inputs in (random_inputs(model, batch, rng), {k: v[:batch] for k, v in real.items()}):
            expected = torch_outputs(model, inputs)
            got = dict(zip(OUTPUTS, session.run(list(OUTPUTS), inputs)))
            for k in OUTPUTS:
                if got[k].shape != expected[k].shape:
                    raise RuntimeError(f"{k}: onnxruntime shape {got[k].shape}, torch {expected[k].shape}")
                worst = max(worst, float(np.abs(got[k] - expected[k]).max()))
    if worst > ATOL:
        raise RuntimeError(f"onnxruntime differs from torch by {worst:.3g} > {ATOL}: not writing the model")
    return worst


def write_atomically(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def main(args: Args) -> None:
    if args.opset < 17:
        raise ValueError(f"the contract requires opset 17 or later, got {args.opset}")
    model, ckpt = load_checkpoint(args.run)
    real = {k: v.numpy() for k, v in ckpt["val_sample"].items()}
    meta = ckpt["dataset_metadata"]

    example = tuple(torch.from_numpy(real[k][:4]) for k in INPUTS)
    batch = torch.export.Dim(BATCH)
    program = torch.onnx.export(model, example, dynamo=True, opset_version=args.opset,
                                input_names=list(INPUTS), output_names=list(OUTPUTS),
                                dynamic_shapes={k: {0: batch} for k in INPUTS})
    proto = program.model_proto
    name_batch_dim(proto)
    props = {
        "ctdg.format_version": FORMAT_VERSION, "ctdg.kind": "counterfactual", "ctdg.framework": "s-ctdg",
        "ctdg.model_id": model_id(model), "ctdg.env": meta["env"], "ctdg.state_kind": meta["state_kind"],
        "ctdg.state_dim": meta["state_dim"], "ctdg.stack_len": meta["stack_len"],
        "ctdg.action_space": meta["action_space"], "ctdg.noise": meta["noise"],
        "ctdg.val_mae_state": repr(ckpt["val"]["mae_state"]), "ctdg.val_mae_reward": repr(ckpt["val"]["mae_reward"]),
    }
    del proto.metadata_props[:]
    for k, v in props.items():
        proto.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(proto, full_check=True)
    worst = check_parity(model, proto, real)

    out = Path(args.out)
    write_atomically(out, proto.SerializeToString())
    print(f"wrote {out} (opset {args.opset}, model_id {props['ctdg.model_id']}, "
          f"max |onnxruntime - torch| {worst:.2g})")
    if args.golden:
        rows = {k: v[:8] for k, v in real.items()}
        expected = torch_outputs(model, rows)
        as_json = lambda a: {"shape": list(a.shape), "data": [float(x) for x in a.ravel()]}
        golden = {"model": out.name, "inputs": {k: as_json(rows[k]) for k in INPUTS},
                  "outputs": {k: as_json(expected[k]) for k in OUTPUTS}}
        write_atomically(Path(args.golden), json.dumps(golden).encode())
        print(f"wrote {args.golden}")
