"""Export a trained run to ONNX: S-CTDG, WRe-CTDG and the dynamics baseline per contract §2.1, D3QN,
CQL, TD3 and TD3+BC policies per §2.2, with the metadata of §2.3. The run directory's checkpoint
(s_ctdg.pt, wre_ctdg.pt, dynamics.pt, d3qn.pt, cql.pt, td3.pt or td3bc.pt) says which.

The file is written only after ONNX Runtime reproduces torch on random and real inputs at two
batch sizes, and it is written to a temporary name first, so a failed export leaves nothing.

    python -m ctdg_train export --run run_dir --out model.onnx [--golden golden.json]
    python -m ctdg_train export --run run_a run_b run_c --out model.onnx   # an S-CTDG ensemble
"""

from __future__ import annotations

import copy
import hashlib
import json
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from . import FORMAT_VERSION, MIN_OPSET, cql, d3qn, dynamics, s_ctdg, s_ctdg_image, td3, td3bc, wre_ctdg
from .checkpoint import write_atomically
from .cli import Failed, arg
from .dataset import action_space_value

INPUTS = ("state", "next_state", "action", "cf_action")  # counterfactual models', contract §2.1
OUTPUTS = ("cf_next_state", "cf_reward")
WRE_OUTPUTS = (*OUTPUTS, "noise")  # WRe-CTDG also returns its abduced u_{t+1} (contract §2.1, optional)
TERMINATED_OUTPUTS = (*OUTPUTS, "cf_terminated")  # with the optional termination probability (§2.1)
BATCH = "batch"
# Largest |onnxruntime - torch| / (1 + |torch|) allowed: absolute near 0, relative for large
# values (a Q-value of -60 is held to float32's 8 ulps there, not to an absolute 1e-5).
ATOL = 1e-4         # counterfactual models
POLICY_ATOL = 1e-5  # policies
# A policy may also differ from torch by this many times torch's own float32 rounding (its distance
# from the same network in float64): a network trained long on narrow data can have standardised
# inputs and weights large enough that float32 alone errs by more than POLICY_ATOL.
ROUNDING_MARGIN = 8
CHECKPOINTS = {"s-ctdg": s_ctdg.CHECKPOINT, "s-ctdg-image": s_ctdg_image.CHECKPOINT, "wre-ctdg": wre_ctdg.CHECKPOINT,
               "d3qn": d3qn.CHECKPOINT, "td3": td3.CHECKPOINT, "td3bc": td3bc.CHECKPOINT, "cql": cql.CHECKPOINT,
               "dynamics": dynamics.CHECKPOINT}
# Generators by run kind: the module that loads them and their `ctdg.framework`.
GENERATORS = {"s-ctdg": (s_ctdg, "s-ctdg"), "s-ctdg-image": (s_ctdg_image, "s-ctdg"),
              "wre-ctdg": (wre_ctdg, "wre-ctdg"), "dynamics": (dynamics, "dynamics")}
IMAGE_ATOL = 1e-3   # pixels in [0, 1] through a deep conv graph: far below one PNG level (1/255)
# WRe-CTDG's noise on a CAE's latents is in units of each latent's spread over the data, which
# divides the convolutions' rounding; it is a diagnostic output that augment does not write.
LATENT_NOISE_ATOL = 1e-2
# float32 ulps of a latent that its rounding through the encoder's convolutions may reach.
LATENT_ULPS = 32
# Policies by `ctdg.algo`: the module that loads them; CQL's are D3QN networks, TD3+BC's TD3 actors.
POLICIES = {"d3qn": d3qn, "cql": cql, "td3": td3, "td3bc": td3bc}
Q_LEARNERS = ("d3qn", "cql")


def latent_noise_atol(model: wre_ctdg.LatentWReCTDG) -> float:
    """The noise output's tolerance: LATENT_NOISE_ATOL, or LATENT_ULPS ulps of the largest latent
    magnitude over its spread where that is more. Abduction reads each latent as (φ - mean) / std,
    so the rounding of φ reaches the noise divided by std, and a briefly trained CAE's latents
    barely spread, so little that 1e-2 can be a few ulps, which CPUs differ by."""
    w = model.wre
    ratio = max(float(((mean.abs() + std) / std).max()) for mean, std in ((w.state_mean, w.state_std), (w.next_mean, w.next_std)))
    return max(LATENT_NOISE_ATOL, LATENT_ULPS * float(np.finfo(np.float32).eps) * ratio)


@dataclass
class Args:
    run: tuple[str, ...] = arg(help="run directory written by `train`, `wre-ctdg`, `dynamics`, `d3qn`, `td3`, "
                               "`td3bc` or `cql`; several S-CTDG runs on one dataset export as one graph, their "
                               "median (s_ctdg.Ensemble)")
    out: str = arg(help="ONNX file to write")
    golden: str | None = arg(None, "also write a JSON golden file: real rows (8, or 2 of image states) and torch's "
                                   "outputs")
    opset: int = arg(18, "ONNX opset (contract: 17 or later)")


@dataclass
class Graph:
    """One run, ready to export: a torch module over raw values and how to name and test it."""

    module: nn.Module            # what is exported
    reference: nn.Module         # what it must reproduce: the trained module (often `module` itself)
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    real: dict[str, np.ndarray]  # real inputs from the run's data, at least 64 rows
    random_inputs: Callable[[int, np.random.Generator], dict[str, np.ndarray]]
    props: dict[str, str]        # metadata_props (contract §2.3)
    atol: float                  # of |onnxruntime - torch| / (1 + |torch|)
    output_atol: dict[str, float] = dataclasses.field(default_factory=dict)  # per output, in place of atol
    exact: nn.Module | None = None  # `reference` in float64, whose distance from it widens the tolerance (ROUNDING_MARGIN)


class Greedy(nn.Module):
    """D3QN's graph (contract §2.2): the Q-values and their argmax, an int64 action index."""

    def __init__(self, q: d3qn.QNetwork):
        super().__init__()
        self.q = q

    def forward(self, state):
        q_values = self.q(state)
        return q_values, q_values.argmax(dim=1)


# A controller calls a policy on one state at a time, where each graph node costs an
# interpreter step and the arithmetic almost nothing. The policies are therefore
# exported with their affine steps folded into the neighbouring linear layers: the same
# function, fewer nodes. The torch modules they come from stay the reference of the parity check.

@torch.no_grad()
def fold_standardisation(trunk: nn.Sequential, mean: torch.Tensor, std: torch.Tensor) -> nn.Sequential:
    """W((x - m) / s) + b = (W / s) x + (b - (W / s) m): the first layer takes raw flattened states."""
    trunk = copy.deepcopy(trunk)
    first = trunk[0]
    first.weight.div_(std.flatten())
    first.bias.sub_(first.weight @ mean.flatten())
    return trunk


@torch.no_grad()
def dueling_head(value: nn.Linear, advantage: nn.Linear) -> nn.Linear:
    """Wang et al. (2016) Eq. 9, V + A_i - mean_j A_j, is linear in the last hidden layer: one layer
    with weights W_V + W_A,i - mean_j W_A,j and the same combination of biases."""
    head = nn.Linear(advantage.in_features, advantage.out_features)
    head.weight.copy_(value.weight + advantage.weight - advantage.weight.mean(0, keepdim=True))
    head.bias.copy_(value.bias + advantage.bias - advantage.bias.mean())
    return head


class FoldedGreedy(nn.Module):
    """Greedy(q) as exported: standardisation and the dueling aggregation folded."""

    def __init__(self, q: d3qn.QNetwork):
        super().__init__()
        self.trunk = fold_standardisation(q.trunk, q.state_mean, q.state_std)
        self.head = dueling_head(q.value, q.advantage)

    def forward(self, state):
        q_values = self.head(self.trunk(state.flatten(1)))
        return q_values, q_values.argmax(dim=1)


class FoldedActor(nn.Module):
    """td3.Actor as exported: standardisation folded; the box scaling stays after the Tanh."""

    def __init__(self, actor: td3.Actor):
        super().__init__()
        self.trunk = fold_standardisation(actor.trunk, actor.state_mean, actor.state_std)
        self.head = copy.deepcopy(actor.head)
        self.register_buffer("action_scale", actor.action_scale.clone())
        self.register_buffer("action_bias", actor.action_bias.clone())

    def forward(self, state):
        return self.action_bias + self.action_scale * torch.tanh(self.head(self.trunk(state.flatten(1))))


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


def shape_props(meta: dict[str, str]) -> dict[str, str]:
    """The dataset's description that a model carries (contract §2.3)."""
    shape = "state_dim" if meta["state_kind"] == "numeric" else "image_shape"
    return {"ctdg.env": meta["env"], "ctdg.state_kind": meta["state_kind"], f"ctdg.{shape}": meta[shape],
            "ctdg.stack_len": meta["stack_len"], "ctdg.action_space": meta["action_space"],
            "ctdg.noise": meta["noise"]}


def random_actions(action_space: str, batch: int, rng: np.random.Generator) -> np.ndarray:
    """One-hot rows for `discrete:N`, uniform draws in the box for `box:DIM:LOW:HIGH`."""
    kind, width, *box = action_space_value(action_space)
    if kind == "discrete":
        return np.eye(width, dtype=np.float32)[rng.integers(width, size=batch)]
    return rng.uniform(*box, (batch, width)).astype(np.float32)


def random_inputs(model: nn.Module, action_space: str, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Counterfactual-model inputs around the training data's statistics (the model's buffers);
    for images, uniform pixels."""
    c = model.config
    if "channels" in c:
        n, ch, h, w = c["stack_len"], c["channels"], c["height"], c["width"]
        return {"state": rng.uniform(0, 1, (batch, n * ch, h, w)).astype(np.float32),
                "next_state": rng.uniform(0, 1, (batch, ch, h, w)).astype(np.float32),
                "action": random_actions(action_space, batch, rng), "cf_action": random_actions(action_space, batch, rng)}
    mean, std = model.state_mean.numpy(), model.state_std.numpy()
    return {
        "state": (mean + std * rng.standard_normal((batch, c["stack_len"], c["state_dim"]))).astype(np.float32),
        "next_state": (mean[-1] + std[-1] * rng.standard_normal((batch, c["state_dim"]))).astype(np.float32),
        "action": random_actions(action_space, batch, rng),
        "cf_action": random_actions(action_space, batch, rng),
    }


def counterfactual_graph(runs: tuple[str, ...], kind: str) -> Graph:
    """S-CTDG's G_sup (one run, or the ensemble of several; the U-Net's for images), WRe-CTDG's
    Algorithm 1 whole (abduction, prediction, reward) as one graph, or the dynamics baseline's
    forward model."""
    module_of, framework = GENERATORS[kind]
    loaded = [module_of.load_checkpoint(run) for run in runs]
    first, ckpt = loaded[0]
    meta = ckpt["dataset_metadata"]
    for run, (_, other) in zip(runs[1:], loaded[1:]):
        if other["dataset_metadata"] != meta:
            raise ValueError(f"{run} was trained on data described otherwise than {runs[0]}'s: "
                             f"{other['dataset_metadata']} against {meta}")
    module = first if len(loaded) == 1 else s_ctdg.Ensemble([m for m, _ in loaded])
    # Each member held out its own validation episodes, so no split scores the ensemble: its
    # figures are the members' mean (the test set's `validate` scores the ensemble itself).
    val = {k: float(np.mean([c["val"][k] for _, c in loaded])) for k in ("mae_state", "mae_reward")}
    props = {"ctdg.format_version": FORMAT_VERSION, "ctdg.kind": "counterfactual", "ctdg.framework": framework,
             "ctdg.model_id": model_id(module), **shape_props(meta),
             "ctdg.val_mae_state": repr(val["mae_state"]), "ctdg.val_mae_reward": repr(val["mae_reward"])}
    outputs = {"s-ctdg": TERMINATED_OUTPUTS if first.config.get("terminated_head") else OUTPUTS,
               "s-ctdg-image": OUTPUTS, "wre-ctdg": WRE_OUTPUTS, "dynamics": TERMINATED_OUTPUTS}[kind]
    return Graph(module, module, INPUTS, outputs,
                 {k: v.numpy() for k, v in ckpt["val_sample"].items()},
                 lambda batch, rng: random_inputs(first, meta["action_space"], batch, rng), props,
                 IMAGE_ATOL if meta["state_kind"] == "image" else ATOL,
                 {"noise": latent_noise_atol(first)} if isinstance(first, wre_ctdg.LatentWReCTDG) else {})


def policy_graph(run: str, algo: str) -> Graph:
    net, ckpt = POLICIES[algo].load_checkpoint(run)
    if algo in Q_LEARNERS:
        module, reference, outputs = FoldedGreedy(net), Greedy(net), ("q_values", "action")
    else:
        module, reference, outputs = FoldedActor(net), net, ("action",)
    evaluation = ckpt["eval"]
    props = {"ctdg.format_version": FORMAT_VERSION, "ctdg.kind": "policy", "ctdg.algo": algo,
             "ctdg.model_id": model_id(net), **shape_props(ckpt["dataset_metadata"]),
             "ctdg.eval_return_mean": repr(evaluation["mean"]), "ctdg.eval_return_std": repr(evaluation["std"]),
             "ctdg.eval_episodes": str(evaluation["episodes"])}
    mean, std = net.state_mean.numpy(), net.state_std.numpy()

    def random_states(batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        return {"state": (mean + std * rng.standard_normal((batch, *mean.shape))).astype(np.float32)}

    return Graph(module, reference, ("state",), outputs, {"state": ckpt["sample"].numpy()}, random_states, props, POLICY_ATOL,
                 exact=copy.deepcopy(reference).double().eval())


@torch.no_grad()
def torch_outputs(graph: Graph, inputs: dict[str, np.ndarray], exact: bool = False) -> dict[str, np.ndarray]:
    """`graph.reference`'s outputs, or with `exact` those of `graph.exact` on the inputs in float64."""
    module = graph.exact if exact else graph.reference
    outs = module(*(torch.from_numpy(inputs[k]).to(torch.float64 if exact else torch.float32) for k in graph.inputs))
    outs = outs if isinstance(outs, tuple) else (outs,)
    return {k: o.numpy() for k, o in zip(graph.outputs, outs)}


def relative_error(got: np.ndarray, expected: np.ndarray) -> float:
    return float((np.abs(got - expected) / (1 + np.abs(expected))).max())


def check_parity(graph: Graph, proto: onnx.ModelProto) -> float:
    """Largest |onnxruntime - torch| / (1 + |torch|) over random and real inputs at batch sizes 1 and 64,
    each output held to its tolerance, or where the graph has an `exact` network to ROUNDING_MARGIN
    times torch's own float32 rounding where that is more.
    Integer outputs (D3QN's argmax) must agree exactly: a flip would need two Q-values within
    rounding of each other, which random and real states do not produce."""
    session = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    worst = dict.fromkeys(graph.outputs, 0.0)
    rounding = dict.fromkeys(graph.outputs, 0.0)
    for batch in (1, 64):
        for inputs in (graph.random_inputs(batch, rng), {k: v[:batch] for k, v in graph.real.items()}):
            expected = torch_outputs(graph, inputs)
            exact = torch_outputs(graph, inputs, exact=True) if graph.exact is not None else {}
            got = dict(zip(graph.outputs, session.run(list(graph.outputs), inputs)))
            for k in graph.outputs:
                if got[k].shape != expected[k].shape or got[k].dtype != expected[k].dtype:
                    raise Failed(f"{k}: onnxruntime {got[k].dtype} {got[k].shape}, "
                                       f"torch {expected[k].dtype} {expected[k].shape}")
                # A NaN would pass any tolerance (every comparison with it is false): a
                # non-finite output is a broken checkpoint or graph, never a rounding difference.
                broken = [who for who, v in (("onnxruntime", got[k]), ("torch", expected[k])) if not np.isfinite(v).all()]
                if broken:
                    raise Failed(f"{k}: non-finite values from {' and '.join(broken)} at batch {batch}: "
                                       f"not writing the model")
                if np.issubdtype(expected[k].dtype, np.integer):
                    if not np.array_equal(got[k], expected[k]):
                        raise Failed(f"{k}: onnxruntime and torch disagree: not writing the model")
                else:
                    worst[k] = max(worst[k], relative_error(got[k], expected[k]))
                    if k in exact:
                        rounding[k] = max(rounding[k], relative_error(expected[k], exact[k]))
    for k, w in worst.items():
        allowed = max(graph.output_atol.get(k, graph.atol), ROUNDING_MARGIN * rounding[k])
        if w > allowed:
            own = f"; torch's own float32 rounding {rounding[k]:.3g}" if graph.exact is not None else ""
            raise Failed(f"{k}: onnxruntime differs from torch by {w:.3g} > {allowed:.3g} (relative to 1 + |torch|"
                               f"{own}): not writing the model")
    return max(worst.values())


def to_onnx(graph: Graph, opset: int) -> onnx.ModelProto:
    """`graph.module` as a checked ONNX graph with a symbolic batch and `graph.props` as its metadata."""
    graph.module.eval()
    graph.reference.eval()
    example = tuple(torch.from_numpy(graph.real[k][:4]) for k in graph.inputs)
    batch = torch.export.Dim(BATCH)
    program = torch.onnx.export(graph.module, example, dynamo=True, opset_version=opset,
                                input_names=list(graph.inputs), output_names=list(graph.outputs),
                                dynamic_shapes={k: {0: batch} for k in graph.inputs})
    proto = program.model_proto
    name_batch_dim(proto)
    del proto.metadata_props[:]
    for k, v in graph.props.items():
        proto.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(proto, full_check=True)
    return proto


def main(args: Args) -> None:
    if args.opset < MIN_OPSET:
        raise ValueError(f"the contract requires opset {MIN_OPSET} or later, got {args.opset}")
    kinds = []
    for run in args.run:
        found = [kind for kind, name in CHECKPOINTS.items() if (Path(run) / name).exists()]
        if len(found) != 1:
            raise ValueError(f"{run} must hold exactly one of {sorted(CHECKPOINTS.values())}, found {found}")
        kinds += found
    kind = kinds[0]
    if len(kinds) > 1 and set(kinds) != {"s-ctdg"}:
        raise ValueError(f"only S-CTDG runs export as an ensemble; the runs hold {kinds}")
    graph = (counterfactual_graph(args.run, kind) if kind in GENERATORS
             else policy_graph(args.run[0], kind))
    proto = to_onnx(graph, args.opset)
    worst = check_parity(graph, proto)

    out = Path(args.out)
    write_atomically(out, proto.SerializeToString())
    print(f"wrote {out} ({kind}{f' ensemble of {len(kinds)}' if len(kinds) > 1 else ''}, opset {args.opset}, model_id {graph.props['ctdg.model_id']}, "
          f"max |onnxruntime - torch| / (1 + |torch|) {worst:.2g})")
    if args.golden:
        # A stack of image frames is tens of thousands of floats: two rows keep the JSON near a megabyte.
        n = 2 if graph.props.get("ctdg.state_kind") == "image" else 8
        rows = {k: v[:n] for k, v in graph.real.items()}
        expected = torch_outputs(graph, rows)
        # tolist(): float32 values become the same doubles as before, int64 actions JSON integers
        as_json = lambda a: {"shape": list(a.shape), "data": a.ravel().tolist()}
        golden = {"model": out.name, "inputs": {k: as_json(rows[k]) for k in graph.inputs},
                  "outputs": {k: as_json(expected[k]) for k in graph.outputs}}
        write_atomically(Path(args.golden), json.dumps(golden).encode())
        print(f"wrote {args.golden}")
