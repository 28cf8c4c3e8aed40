"""The `dynamics` baseline: an ordinary one-step forward model (s_t, a) -> (S_{t+1}, r_{t+1},
P(terminated)), trained on observed transitions only, with no abduction.

It answers "what would a' have done?" with the average outcome of a' from s_t, where S-CTDG and
WRe-CTDG answer it for the noise draw u_{t+1} this transition actually had (read off s_{t+1}).
Augmenting with it is plain model-based data augmentation, so an arm trained on its outcomes
isolates what the counterfactual reasoning adds. To make that comparison about the reasoning
alone, it has S-CTDG's trunk (§5.3.2 widths), optimiser and budget (§5.4.3), and it is exported
with the counterfactual interface of contract §2.1: it takes `state`, `next_state`, `action`
and `cf_action` and reads only `state` and `cf_action`, so `ctdg-infer augment` runs it
unchanged. Its optional `cf_terminated` output, learnt from the observed terminations, lets a
generated transition end the episode.

    python -m ctdg_train dynamics --data data.mcap --out run_dir
    python -m ctdg_train export --run run_dir --out dynamics.onnx --golden dynamics.golden.json
"""

from __future__ import annotations

import csv
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from . import checkpoint
from .cli import arg
from .dataset import Dataset, read_dataset
from .nets import mean_std, mlp
from .s_ctdg import counterfactual_pairs, split_by_episode

CHECKPOINT = "dynamics.pt"


@dataclass
class Args:
    data: str = arg(help="MCAP dataset; training reads its observed transitions only (ground-truth "
                         "counterfactuals, where present, only score the validation episodes)")
    out: str = arg(help="run directory: checkpoint and CSV log")
    iterations: int = arg(100_000, "optimiser steps (S-CTDG's, thesis §5.4.3: 100 000)", minimum=1)
    batch_size: int = arg(32, "transitions per step (thesis §5.4.3: 32)", minimum=1)
    lr: float = arg(1e-4, "Adam learning rate (thesis §5.4.3: 1e-4)")
    betas: tuple[float, float] = arg((0.5, 0.9), "Adam betas (thesis §5.4.3: 0.5, 0.9)")
    hidden: tuple[int, ...] = arg((512, 512, 512, 256), "hidden layer widths (S-CTDG's, thesis §5.3.2)")
    loss: str = arg("mse", "error of the frame and reward: mse or l1, as S-CTDG's --loss (the termination "
                    "head always takes the binary cross-entropy)", choices=("mse", "l1"))
    val_fraction: float = arg(0.1, "share of transitions held back for validation, whole episodes")
    eval_every: int = arg(1_000, "iterations between validation passes", minimum=1)
    seed: int = arg(0, "seeds the split, the initialisation and the batches")
    threads: int = arg(1, "torch CPU threads", minimum=1)


class Dynamics(nn.Module):
    """f(s_t, a) over raw values, normalisation inside as buffers: N_S * D + A inputs, S-CTDG's
    trunk, heads for the standardised next frame, the standardised reward and the logit of
    termination. The frame is predicted outright: its noise u_{t+1} is a fresh draw that s_t
    says nothing about, so the best guess is the frame's conditional mean."""

    def __init__(self, stack_len: int, state_dim: int, action_dim: int, hidden=(512, 512, 512, 256)):
        super().__init__()
        self.config = {"stack_len": stack_len, "state_dim": state_dim, "action_dim": action_dim,
                       "hidden": list(hidden)}
        self.trunk, width = mlp(stack_len * state_dim + action_dim, hidden)
        self.state_head = nn.Linear(width, state_dim)
        self.reward_head = nn.Linear(width, 1)
        self.terminated_head = nn.Linear(width, 1)
        for name, shape in [("state_mean", (stack_len, state_dim)), ("state_std", (stack_len, state_dim)),
                            ("next_mean", (state_dim,)), ("next_std", (state_dim,)),
                            ("reward_mean", (1,)), ("reward_std", (1,))]:
            self.register_buffer(name, torch.zeros(shape) if "mean" in name else torch.ones(shape))

    def fit_normalisation(self, state, next_frame, reward) -> None:
        for prefix, x in [("state", state), ("next", next_frame), ("reward", reward)]:
            mean, std = mean_std(x)
            getattr(self, f"{prefix}_mean").copy_(mean)
            getattr(self, f"{prefix}_std").copy_(std)

    def heads(self, state, action):
        h = self.trunk(torch.cat([((state - self.state_mean) / self.state_std).flatten(1), action], dim=1))
        return self.state_head(h), self.reward_head(h), self.terminated_head(h)

    def forward(self, state, next_state, action, cf_action):
        """Contract §2.1's signature; `next_state` and `action` (the factual outcome) are not read."""
        z_state, z_reward, logit = self.heads(state, cf_action)
        return (self.next_mean + self.next_std * z_state, self.reward_mean + self.reward_std * z_reward,
                torch.sigmoid(logit))

    def loss(self, batch: dict[str, torch.Tensor], kind: str = "mse") -> torch.Tensor:
        """Errors of the standardised frame and reward (as S-CTDG's Eq. 4.10, for the observed
        outcome) plus the binary cross-entropy of the termination."""
        z_state, z_reward, logit = self.heads(batch["state"], batch["action"])
        target_state = (batch["next_frame"] - self.next_mean) / self.next_std
        target_reward = (batch["reward"] - self.reward_mean) / self.reward_std
        bce = F.binary_cross_entropy_with_logits(logit, batch["terminated"])
        if kind == "l1":
            return torch.cat([z_state - target_state, z_reward - target_reward], dim=1).abs().mean() + bce
        return ((z_state - target_state) ** 2).mean() + ((z_reward - target_reward) ** 2).mean() + bce


def observed(ds: Dataset, rows: np.ndarray) -> dict[str, torch.Tensor]:
    """The observed transitions `rows`: inputs (s_t, a_t) and outcome (S_{t+1}, r_{t+1}, terminated)."""
    return {"state": torch.from_numpy(ds.state[rows]), "action": torch.from_numpy(ds.action[rows]),
            "next_frame": torch.from_numpy(ds.next_frame[rows]),
            "reward": torch.from_numpy(ds.reward[rows][:, None]),
            "terminated": torch.from_numpy(ds.terminated[rows][:, None].astype(np.float32))}


@torch.no_grad()
def evaluate(model: Dynamics, val: dict[str, torch.Tensor], pairs: dict[str, torch.Tensor] | None) -> dict[str, float]:
    """MAE of frame and reward on the observed validation transitions (`obs_*`, what the model is
    trained for and chosen by) and, where the dataset has ground truth, on the validation
    episodes' counterfactuals (`mae_*`, the figure S-CTDG and WRe-CTDG report, beside
    copy-the-factual's)."""
    model.eval()
    s, r, p = model(val["state"], val["next_frame"], val["action"], val["action"])
    m = {"obs_mae_state": (s - val["next_frame"]).abs().mean().item(),
         "obs_mae_reward": (r - val["reward"]).abs().mean().item(),
         "obs_bce_terminated": F.binary_cross_entropy(p, val["terminated"]).item()}
    if pairs is not None:
        s, r, _ = model(pairs["state"], pairs["next_state"], pairs["action"], pairs["cf_action"])
        m |= {"mae_state": (s - pairs["cf_next_state"]).abs().mean().item(),
              "mae_reward": (r - pairs["cf_reward"]).abs().mean().item(),
              "copy_mae_state": (pairs["next_state"] - pairs["cf_next_state"]).abs().mean().item(),
              "copy_mae_reward": (pairs["reward"] - pairs["cf_reward"]).abs().mean().item()}
    else:  # no ground truth: the observed figures are the only ones there are
        m |= {"mae_state": m["obs_mae_state"], "mae_reward": m["obs_mae_reward"]}
    model.train()
    return m


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    ds = read_dataset(args.data)
    if ds.metadata["state_kind"] != "numeric":
        raise ValueError(f"this dynamics model is for numeric states, the dataset has state_kind "
                         f"{ds.metadata['state_kind']}")
    train_rows, val_rows = split_by_episode(ds, args.val_fraction, rng)
    train, val = observed(ds, train_rows), observed(ds, val_rows)
    ground_truth = len(ds.cf_source) > 0
    pairs = {k: torch.from_numpy(v) for k, v in counterfactual_pairs(ds, val_rows).items()} if ground_truth else None
    print(f"{len(train_rows)} training / {len(val_rows)} validation observed transitions"
          + (f"; {len(pairs['state'])} validation counterfactuals score it" if ground_truth else ""))

    model = Dynamics(ds.stack_len, ds.state_dim, ds.action.shape[1], args.hidden)
    model.fit_normalisation(train["state"], train["next_frame"], train["reward"])
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr, betas=args.betas)

    # Real validation inputs, as the counterfactual interface takes them, travel with the
    # checkpoint: export checks ONNX parity and writes its golden file on them.
    if ground_truth:
        sample = {k: pairs[k][:64].clone() for k in ("state", "next_state", "action", "cf_action")}
    else:
        sample = {"state": val["state"][:64].clone(), "next_state": val["next_frame"][:64].clone(),
                  "action": val["action"][:64].clone(), "cf_action": val["action"][:64].roll(1, 0).clone()}
    best, running, start = None, [], time.time()
    log_path = out / "log.csv"
    columns = ["obs_mae_state", "obs_mae_reward", "obs_bce_terminated", "mae_state", "mae_reward"]
    columns += ["copy_mae_state", "copy_mae_reward"] if ground_truth else []
    with open(log_path, "w", newline="") as log_file:
        log = csv.writer(log_file)
        log.writerow(["iteration", "train_loss", *(f"val_{c}" if c.startswith("mae") else c for c in columns),
                      "seconds"])
        bar = tqdm(range(1, args.iterations + 1), desc="train dynamics", unit="it")
        for it in bar:
            idx = torch.randint(len(train_rows), (args.batch_size,))
            loss = model.loss({k: v[idx] for k, v in train.items()}, args.loss)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            running.append(loss.item())
            if it % args.eval_every and it != args.iterations:
                continue
            m, train_loss, running = evaluate(model, val, pairs), np.mean(running), []
            log.writerow([it, f"{train_loss:.6g}", *(f"{m[c]:.6g}" for c in columns), f"{time.time() - start:.1f}"])
            log_file.flush()
            bar.set_postfix(loss=f"{train_loss:.4f}", obs_mae_s=f"{m['obs_mae_state']:.5f}",
                            mae_s=f"{m['mae_state']:.5f}")
            # Chosen on the observed validation transitions: choosing on the ground truth would
            # give this baseline supervision it is meant to do without.
            if checkpoint.improves(m["obs_mae_state"], best, "obs_mae_state"):
                best = {**m, "iteration": it}
                checkpoint.save(out / CHECKPOINT, model, args, dataset_metadata=ds.metadata, val=best,
                                val_sample=sample)
    best = checkpoint.chosen(best)
    print(f"best at iteration {best['iteration']}: observed validation MAE state {best['obs_mae_state']:.5f} "
          f"reward {best['obs_mae_reward']:.5f}; counterfactual MAE state {best['mae_state']:.5f}; "
          f"checkpoint {out / CHECKPOINT}, log {log_path}")


def load_checkpoint(run_dir: str | os.PathLike) -> tuple[Dynamics, dict]:
    return checkpoint.load_model(Path(run_dir) / CHECKPOINT, Dynamics)
