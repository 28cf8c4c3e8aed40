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
import onnxruntime as ort

from .checkpoint import write_atomically
from .cli import arg
from .dataset import check_model, read_dataset
from .export import INPUTS
from .s_ctdg import counterfactual_pairs


@dataclass
class Args:
    model: str = arg(help="ONNX counterfactual model (contract §2.1)", positional=True)
    data: str = arg(help="MCAP dataset with ground-truth counterfactuals", positional=True)
    batch_size: int = arg(4096, "rows per onnxruntime call")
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
    session = ort.InferenceSession(model_path, providers=["CPUExecutionProvider"])
    image = session.get_modelmeta().custom_metadata_map.get("ctdg.state_kind") == "image"
    ds = read_dataset(data_path, frames=image)
    check_compatible(session.get_modelmeta().custom_metadata_map, ds.metadata)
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
