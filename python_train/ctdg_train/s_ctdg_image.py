"""S-CTDG for image states (thesis §4.3.2, §5.3.2): a U-Net generates the counterfactual next
frame, a second convolutional network its reward. Trained like the numeric S-CTDG (s_ctdg.py),
on pairs (observed transition, one of its ground-truth counterfactuals) with loss Eq. 4.10,
from datasets of `collect --render` (frames.py).

The graph keeps the contract's image interface (§2.1): state [B, N_S*C, H, W], next_state
[B, C, H, W], action and cf_action [B, A], pixels in [0, 1]. The action planes are built inside
it: each component of an action vector as the model sees it (one-hot for discrete spaces, raw for
box spaces) becomes a constant plane. The thesis draws a discrete action as one plane "derived
from the encoding vector" and a box action as a plane per component; one plane per component
for both keeps a discrete action's code free of an order between actions.

    python -m ctdg_train s-ctdg-image --data images.mcap --out run_dir [--base 8]
"""

from __future__ import annotations

import csv
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from . import checkpoint
from .cli import arg
from .dataset import Dataset, read_dataset
from .s_ctdg import split_by_episode

CHECKPOINT = "s_ctdg_image.pt"


@dataclass
class Args:
    data: str = arg(help="MCAP dataset of image states with ground-truth counterfactuals (collect --render)")
    out: str = arg(help="run directory: checkpoint and CSV log")
    iterations: int = arg(100_000, "optimiser steps (thesis §5.4.3: 100 000 for S-CTDG)", minimum=1)
    batch_size: int = arg(32, "pairs per step (thesis §5.4.3: 32)", minimum=1)
    lr: float = arg(1e-4, "Adam learning rate (thesis §5.4.3: 1e-4)")
    betas: tuple[float, float] = arg((0.5, 0.9), "Adam betas (thesis §5.4.3: 0.5, 0.9)")
    base: int = arg(8, "filters of the first block, doubled at each of the 5 levels (thesis §5.3.2: 64; "
                       "8 trains on a CPU)", minimum=1)
    val_fraction: float = arg(0.1, "share of transitions held back for validation, whole episodes")
    eval_every: int = arg(500, "iterations between validation passes", minimum=1)
    seed: int = arg(0, "seeds the split, the initialisation and the batches")
    threads: int = arg(1, "torch CPU threads", minimum=1)


LEVELS = 5  # down blocks, each followed by a 2x2 max-pool (thesis §5.3.2)


def block(c_in: int, c_out: int) -> nn.Sequential:
    """Two 3x3 convolutions (stride 1, padding 1), each with BatchNorm and ReLU (§5.3.2: 2-3)."""
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.BatchNorm2d(c_out), nn.ReLU(),
                         nn.Conv2d(c_out, c_out, 3, padding=1), nn.BatchNorm2d(c_out), nn.ReLU())


def planes(action: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """[B, A] to [B, A, H, W]: component i as a constant plane."""
    return action[:, :, None, None].expand(-1, -1, like.shape[2], like.shape[3])


class UNet(nn.Module):
    """§5.3.2's U-Net. Down: blocks of base, 2 base, ..., 16 base filters, each followed by a
    max-pool. Up: at each level a 2x2 stride-2 transposed convolution keeps the width, the
    level's down block is concatenated (so the up blocks read 16 base x 2, 8 base x 2, ...,
    base x 2 channels, the thesis' widths), and a block halves the width; the last ends in a
    1x1 convolution to C and Softsign. Softsign's range, (-1, 1), is that of a difference of two
    frames in [0, 1]: the net predicts s'_{t+1} - S_{t+1}, which is zero wherever the action
    changes nothing (most of the frame), and the graph adds S_{t+1} back and clips to [0, 1]."""

    def __init__(self, c_in: int, c_out: int, base: int):
        super().__init__()
        widths = [base * 2 ** k for k in range(LEVELS)]
        self.down = nn.ModuleList(block(a, b) for a, b in zip([c_in, *widths[:-1]], widths))
        self.pool = nn.MaxPool2d(2, 2)
        self.upsample = nn.ModuleList(nn.ConvTranspose2d(w, w, 2, stride=2) for w in reversed(widths))
        outs = [*reversed(widths[:-1])]
        self.up = nn.ModuleList(block(2 * w, o) for w, o in zip(reversed(widths[1:]), outs))
        self.last = nn.Sequential(nn.Conv2d(2 * widths[0], widths[0], 3, padding=1), nn.BatchNorm2d(widths[0]),
                                  nn.ReLU(), nn.Conv2d(widths[0], c_out, 1), nn.Softsign())
        # The difference starts at zero: an untrained generator copies the factual frame, the
        # baseline it has to beat, instead of painting noise over a mostly static frame.
        nn.init.zeros_(self.last[3].weight)
        nn.init.zeros_(self.last[3].bias)

    def forward(self, x):
        skips = []
        for down in self.down:
            x = down(x)
            skips.append(x)
            x = self.pool(x)
        for i, (upsample, skip) in enumerate(zip(self.upsample, reversed(skips))):
            x = torch.cat([upsample(x), skip], dim=1)
            x = self.up[i](x) if i < len(self.up) else self.last(x)
        return x


class RewardNet(nn.Module):
    """§5.3.2's reward network: 5 down blocks with max-pools over the stack, the generated frame
    and the counterfactual action's planes, then a fully connected head (identity activation)
    on the globally averaged features."""

    def __init__(self, c_in: int, base: int):
        super().__init__()
        widths = [base * 2 ** k for k in range(LEVELS)]
        layers = []
        for a, b in zip([c_in, *widths[:-1]], widths):
            layers += [block(a, b), nn.MaxPool2d(2, 2)]
        self.features = nn.Sequential(*layers[:-1], nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.head = nn.Linear(widths[-1], 1)

    def forward(self, x):
        return self.head(self.features(x))


class ImageSCTDG(nn.Module):
    """G_sup over raw pixels: inputs and outputs of the contract's image interface."""

    def __init__(self, stack_len: int, channels: int, height: int, width: int, action_dim: int, base: int = 8):
        super().__init__()
        if height % 2 ** LEVELS or width % 2 ** LEVELS:
            raise ValueError(f"frames of {height}x{width}: the U-Net's {LEVELS} max-pools need sides divisible "
                             f"by {2 ** LEVELS}")
        self.config = {"stack_len": stack_len, "channels": channels, "height": height, "width": width,
                       "action_dim": action_dim, "base": base}
        frames = (stack_len + 1) * channels
        self.unet = UNet(frames + 2 * action_dim, channels, base)
        self.reward = RewardNet(frames + action_dim, base)
        self.register_buffer("reward_mean", torch.zeros(1))
        self.register_buffer("reward_std", torch.ones(1))

    def heads(self, state, next_state, action, cf_action):
        """(the predicted difference s'_{t+1} - S_{t+1}, the standardised reward)."""
        # pixels to [-1, 1], the range the networks' first layers see
        s, n = 2 * state - 1, 2 * next_state - 1
        delta = self.unet(torch.cat([s, n, planes(action, n), planes(cf_action, n)], dim=1))
        cf = torch.clamp(next_state + delta, 0.0, 1.0)
        z_reward = self.reward(torch.cat([s, 2 * cf - 1, planes(cf_action, n)], dim=1))
        return cf, z_reward

    def forward(self, state, next_state, action, cf_action):
        cf, z_reward = self.heads(state, next_state, action, cf_action)
        return cf, self.reward_mean + self.reward_std * z_reward

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Eq. 4.10: MSE of the frame (pixels in [0, 1]) plus MSE of the standardised reward."""
        cf, z_reward = self.heads(batch["state"], batch["next_state"], batch["action"], batch["cf_action"])
        target_reward = (batch["cf_reward"] - self.reward_mean) / self.reward_std
        return ((cf - batch["cf_next_state"]) ** 2).mean() + ((z_reward - target_reward) ** 2).mean()


class Pairs:
    """The pairs (observed transition, ground-truth counterfactual) of some transitions, kept as
    frame rows into one uint8 array of every frame [F, C, H, W] and turned into float tensors
    batch by batch."""

    def __init__(self, ds: Dataset, rows: np.ndarray):
        ids = np.array(sorted(ds.frames), dtype=np.uint64)
        self.pixels = torch.from_numpy(np.stack([np.moveaxis(ds.frames[int(i)], -1, 0) for i in ids]))
        at = lambda frame_ids: np.searchsorted(ids, frame_ids)
        keep = np.isin(ds.cf_source, rows)
        src = ds.cf_source[keep]
        self.state = torch.from_numpy(at(ds.state_frames[src]))   # [P, N_S] frame rows
        self.next = torch.from_numpy(at(ds.next_frame_id[src]))   # [P]
        self.cf = torch.from_numpy(at(ds.cf_next_frame_id[keep]))  # [P]
        self.action = torch.from_numpy(ds.action[src])
        self.cf_action = torch.from_numpy(ds.cf_action[keep])
        self.reward = torch.from_numpy(ds.reward[src][:, None])
        self.cf_reward = torch.from_numpy(ds.cf_reward[keep][:, None])

    def __len__(self) -> int:
        return len(self.cf)

    def batch(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        frame = lambda rows: self.pixels[rows].float() / 255.0
        state = frame(self.state[idx])  # [B, N_S, C, H, W]
        return {"state": state.flatten(1, 2), "next_state": frame(self.next[idx]),
                "cf_next_state": frame(self.cf[idx]), "action": self.action[idx], "cf_action": self.cf_action[idx],
                "reward": self.reward[idx], "cf_reward": self.cf_reward[idx]}


class ImageErrors:
    """Pixel MAE of counterfactual frames over all pixels and over the foreground only (pixels
    where the true or the factual frame differs from the background), each beside copying the
    factual frame, and the reward's MAE, summed batch by batch. On rendered frames the links
    cover few pixels, so the whole-frame MAE of a copy is already small: the foreground figures
    are where the differences are. Training's validation and `validate` both score with it."""

    def __init__(self, background: torch.Tensor):
        self.background = background  # [C, H, W] in [0, 1]
        self.pairs = 0
        self.sums = dict.fromkeys(("all", "copy_all", "fg", "copy_fg", "fg_pixels", "reward", "copy_reward"), 0.0)

    def add(self, cf, b: dict[str, torch.Tensor], reward) -> None:
        """One batch: generated frames `cf` [B, C, H, W] and rewards [B, 1] against the pairs `b`
        (Pairs.batch's fields)."""
        err, copy = (cf - b["cf_next_state"]).abs(), (b["next_state"] - b["cf_next_state"]).abs()
        fg = ((b["cf_next_state"] != self.background) | (b["next_state"] != self.background)).any(1, keepdim=True)
        fg = fg.expand_as(err)
        s = self.sums
        s["all"] += err.sum().item()
        s["copy_all"] += copy.sum().item()
        s["fg"] += err[fg].sum().item()
        s["copy_fg"] += copy[fg].sum().item()
        s["fg_pixels"] += fg.sum().item()
        s["reward"] += (reward - b["cf_reward"]).abs().sum().item()
        s["copy_reward"] += (b["reward"] - b["cf_reward"]).abs().sum().item()
        self.pairs += len(cf)

    def figures(self) -> dict[str, float]:
        s, n = self.sums, self.pairs
        values, fg = n * self.background.numel(), max(self.sums["fg_pixels"], 1.0)
        return {"mae_state": s["all"] / values, "copy_mae_state": s["copy_all"] / values,
                "mae_state_fg": s["fg"] / fg, "copy_mae_state_fg": s["copy_fg"] / fg,
                "mae_reward": s["reward"] / n, "copy_mae_reward": s["copy_reward"] / n,
                "foreground_share": s["fg_pixels"] / values}


@torch.no_grad()
def evaluate(model: ImageSCTDG, pairs: Pairs, background: torch.Tensor, chunk: int = 256) -> dict[str, float]:
    """ImageErrors of the model on every pair."""
    model.eval()
    errors = ImageErrors(background)
    for i in range(0, len(pairs), chunk):
        b = pairs.batch(torch.arange(i, min(i + chunk, len(pairs))))
        cf, r = model(b["state"], b["next_state"], b["action"], b["cf_action"])
        errors.add(cf, b, r)
    model.train()
    return errors.figures()


def background(pixels: torch.Tensor, sample: int = 512) -> torch.Tensor:
    """The per-pixel median of a sample of uint8 frames [F, C, H, W], as uint8 [C, H, W]: the
    frame's background, which the CAE's loss weighs down and validation's foreground masks."""
    rows = torch.linspace(0, len(pixels) - 1, min(sample, len(pixels))).long()
    return pixels[rows].median(dim=0).values


def background_of(pairs: Pairs) -> torch.Tensor:
    """The background of every frame Pairs keeps (validation episodes' too), [C, H, W] in
    [0, 1]. Its foreground mask scores validation, which picks S-CTDG's checkpoint, shipped
    ones included."""
    return background(pairs.pixels).float() / 255.0


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    ds = read_dataset(args.data, frames=True)
    if ds.metadata["state_kind"] != "image":
        raise ValueError(f"{args.data} has numeric states: train its S-CTDG with `python -m ctdg_train train`")
    if len(ds.cf_source) == 0:
        raise ValueError(f"{args.data} has no ground-truth counterfactuals; S-CTDG needs them (collect --render)")
    train_rows, val_rows = split_by_episode(ds, args.val_fraction, rng)
    train, val = Pairs(ds, train_rows), Pairs(ds, val_rows)
    print(f"{len(train)} training pairs, {len(val)} validation pairs ({len(train_rows)} / {len(val_rows)} transitions)")

    c, h, w = ds.image_shape
    model = ImageSCTDG(ds.stack_len, c, h, w, ds.action.shape[1], args.base)
    model.reward_mean.fill_(float(train.cf_reward.mean()))
    model.reward_std.fill_(max(float(train.cf_reward.std()), 1e-6) if len(train) > 1 else 1.0)
    background = background_of(train)
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr, betas=args.betas)
    sample = {k: v for k, v in val.batch(torch.arange(min(64, len(val)))).items()
              if k in ("state", "next_state", "action", "cf_action")}
    best, running, start = None, [], time.time()
    log_path = out / "log.csv"
    with open(log_path, "w", newline="") as log_file:
        log = csv.writer(log_file)
        log.writerow(["iteration", "train_loss", "val_mae_state", "copy_mae_state", "val_mae_state_fg",
                      "copy_mae_state_fg", "val_mae_reward", "copy_mae_reward", "seconds"])
        for it in tqdm(range(1, args.iterations + 1), desc="train S-CTDG (images)", unit="it"):
            loss = model.loss(train.batch(torch.randint(len(train), (args.batch_size,))))
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            running.append(loss.item())
            if it % args.eval_every and it != args.iterations:
                continue
            m, train_loss, running = evaluate(model, val, background), np.mean(running), []
            log.writerow([it, f"{train_loss:.6g}", *(f"{m[k]:.6g}" for k in (
                "mae_state", "copy_mae_state", "mae_state_fg", "copy_mae_state_fg", "mae_reward", "copy_mae_reward")),
                f"{time.time() - start:.1f}"])
            log_file.flush()
            if checkpoint.improves(m["mae_state_fg"], best, "mae_state_fg"):
                best = {**m, "iteration": it}
                checkpoint.save(out / CHECKPOINT, model, args, dataset_metadata=ds.metadata, val=best,
                                val_sample=sample)
    best = checkpoint.chosen(best)
    print(f"best at iteration {best['iteration']}: val pixel MAE {best['mae_state']:.5f} (copy "
          f"{best['copy_mae_state']:.5f}), foreground {best['mae_state_fg']:.5f} (copy {best['copy_mae_state_fg']:.5f}), "
          f"reward {best['mae_reward']:.5f}; checkpoint {out / CHECKPOINT}, log {log_path}")


def load_checkpoint(run_dir: str | os.PathLike) -> tuple[ImageSCTDG, dict]:
    return checkpoint.load_model(Path(run_dir) / CHECKPOINT, ImageSCTDG)
