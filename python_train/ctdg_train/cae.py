"""The convolutional autoencoder of image states (thesis §4.3.1 "Dimensionality Reduction via
Convolutional AutoEncoders", §5.3.1, §5.4.2, Eq. 4.6): an encoder E_s maps a frame to a small
latent phi, a decoder D_s maps phi back to a frame. WRe-CTDG then learns its structural causal
model on the latents of frozen E_s and D_s (wre_ctdg.py `--cae`), and its exported graph runs
encode, abduction, prediction and decode in one.

One CAE serves every dataset given, trained on their frames together (§5.4.2: "trained ... on
the combined dataset from all three environments"); its reconstruction error is reported per
dataset, beside Table 5.1. The loss is Eq. 4.6's MSE with a weight mask: background pixels
(those equal to the dataset's per-pixel median frame) weigh `background_weight`, the rest 1
(§5.4.2 gives "less importance to the background pixels" without a figure). §4.3.1 calls the
CAE "a Variational AutoEncoder ... made by two CNNs", but Eq. 4.6, its loss, is the
reconstruction alone, with no KL term or sampled latent: the reading taken is a deterministic
autoencoder, as the latent the SCM is learnt on is one point per frame.

Validation frames are those of whole held-out episodes, chosen by `split_by_episode` with the
run's seed and `val_fraction`, the split WRe-CTDG draws with the same flags: its validation
episodes' frames are then never seen by the CAE it encodes with (WRe-CTDG refuses a CAE trained
on its dataset with other flags).

    python -m ctdg_train cae --data acrobot.mcap [halfcheetah.mcap ant.mcap] --out cae_run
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
from .s_ctdg_image import LEVELS, background, block

CHECKPOINT = "cae.pt"


@dataclass
class Args:
    data: tuple[str, ...] = arg(help="MCAP datasets of image states (collect --render), one frame size for all")
    out: str = arg(help="run directory: checkpoint and CSV log")
    iterations: int = arg(10_000, "optimiser steps (thesis §5.4.2: 10 000)", minimum=1)
    batch_size: int = arg(128, "frames per step (thesis §5.4.2: 128)", minimum=1)
    lr: float = arg(1e-4, "Adam learning rate (thesis §5.4.2: 1e-4)")
    betas: tuple[float, float] = arg((0.5, 0.9), "Adam betas (thesis §5.4.2: 0.5, 0.9)")
    base: int = arg(8, "filters of the first block, doubled at each of the 5 levels (thesis §5.3.1: 8)", minimum=1)
    bottleneck: int = arg(1, "channels of the latent, bn (thesis §5.3.1: 1, which at 128x128 gives a 4x4 latent "
                             "of 16 values; at 64x64, 4 keeps those 16 values on a 2x2 grid)", minimum=1)
    background_weight: float = arg(0.1, "weight of a background pixel in the reconstruction MSE, foreground 1 "
                                        "(thesis §5.4.2: less, unstated)")
    val_fraction: float = arg(0.1, "share of each dataset's transitions whose episodes' frames are held back")
    eval_every: int = arg(500, "iterations between validation passes", minimum=1)
    seed: int = arg(0, "seeds the split, the initialisation and the batches")
    threads: int = arg(1, "torch CPU threads", minimum=1)


class ConvAutoencoder(nn.Module):
    """E_s and D_s of §5.3.1. Encoder: 5 blocks of base, 2 base, ..., 16 base filters (two 3x3
    convolutions with BatchNorm and ReLU each), each followed by a 2x2 max-pool, then a 1x1
    convolution to `bottleneck` channels. Decoder, the mirror: a 1x1 convolution back to 16 base,
    then at each level a 2x2 stride-2 transposed convolution and a block to the next width down,
    the last to the frame's channels with Tanh. The thesis pools "between blocks" (four pools)
    but upsamples in all five decoder blocks; five of each keeps the decoder's output the size
    of its input. Pixels are [0, 1] outside, [-1, 1] (Tanh's range) inside."""

    def __init__(self, channels: int, height: int, width: int, base: int = 8, bottleneck: int = 1):
        super().__init__()
        if height % 2 ** LEVELS or width % 2 ** LEVELS:
            raise ValueError(f"frames of {height}x{width}: the CAE's {LEVELS} max-pools need sides divisible "
                             f"by {2 ** LEVELS}")
        self.config = {"channels": channels, "height": height, "width": width, "base": base, "bottleneck": bottleneck}
        widths = [base * 2 ** k for k in range(LEVELS)]
        layers = []
        for a, b in zip([channels, *widths[:-1]], widths):
            layers += [block(a, b), nn.MaxPool2d(2, 2)]
        self.encoder = nn.Sequential(*layers, nn.Conv2d(widths[-1], bottleneck, 1))
        layers = [nn.Conv2d(bottleneck, widths[-1], 1)]
        for a, b in zip(reversed(widths[1:]), reversed(widths[:-1])):
            layers += [nn.ConvTranspose2d(a, a, 2, stride=2), block(a, b)]
        w = widths[0]
        layers += [nn.ConvTranspose2d(w, w, 2, stride=2), nn.Conv2d(w, w, 3, padding=1), nn.BatchNorm2d(w), nn.ReLU(),
                   nn.Conv2d(w, channels, 3, padding=1), nn.Tanh()]
        self.decoder = nn.Sequential(*layers)
        self.grid = (bottleneck, height // 2 ** LEVELS, width // 2 ** LEVELS)

    @property
    def latent_dim(self) -> int:
        """Values in one frame's latent phi."""
        return int(np.prod(self.grid))

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """E_s: frames [B, C, H, W] in [0, 1] -> phi [B, latent_dim]."""
        return self.encoder(2 * frames - 1).flatten(1)

    def decode(self, phi: torch.Tensor) -> torch.Tensor:
        """D_s: phi [B, latent_dim] -> frames [B, C, H, W] in [0, 1]."""
        return (self.decoder(phi.reshape(-1, *self.grid)) + 1) / 2

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(frames))


class Frames:
    """The frames of one dataset as uint8 [F, C, H, W], split by episode into training and
    validation, with the dataset's background."""

    def __init__(self, path: str, val_fraction: float, seed: int):
        ds = read_dataset(path, frames=True)
        if ds.metadata["state_kind"] != "image":
            raise ValueError(f"{path} has numeric states: a CAE encodes image frames (collect --render)")
        self.name, self.shape = ds.metadata["env"], ds.image_shape
        _, val_rows = split_by_episode(ds, val_fraction, np.random.default_rng(seed))
        held = {int(i) for i in np.concatenate([ds.state_frames[val_rows].ravel(), ds.next_frame_id[val_rows],
                                                ds.cf_next_frame_id[np.isin(ds.cf_source, val_rows)]])}
        ids = sorted(ds.frames)
        stack = lambda keep: torch.from_numpy(np.stack([np.moveaxis(ds.frames[i], -1, 0) for i in keep]))
        self.train = stack([i for i in ids if i not in held])
        self.val = stack(sorted(held))
        self.background = background(self.train)


def weights(frames: torch.Tensor, bg: torch.Tensor, background_weight: float) -> torch.Tensor:
    """The mask of §5.4.2 for uint8 frames [B, C, H, W]: 1 where a pixel differs from the
    background in any channel, `background_weight` elsewhere; [B, 1, H, W]."""
    foreground = (frames != bg).any(1, keepdim=True)
    return torch.where(foreground, 1.0, background_weight)


def weighted_mse(rec: torch.Tensor, target: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Eq. 4.6 with the mask: sum_i w_i (I_i - I_rec,i)^2 / sum_i w_i, pixels in [0, 1]."""
    return (w * (rec - target) ** 2).sum() / (w.sum() * rec.shape[1])


@torch.no_grad()
def reconstruction(model: ConvAutoencoder, frames: torch.Tensor, bg: torch.Tensor, chunk: int = 256) -> dict[str, float]:
    """Reconstruction MSE of uint8 frames over every pixel, in [0, 1] and in [0, 255] units
    (Table 5.1 states neither; its Acrobot 1.364 reads as the latter, about one grey level RMS),
    and over the foreground only."""
    model.eval()
    sq = sq_fg = fg = 0.0
    for i in range(0, len(frames), chunk):
        x = frames[i:i + chunk]
        err = (model(x.float() / 255) - x.float() / 255) ** 2
        mask = (x != bg).any(1, keepdim=True).expand_as(err)
        sq += err.sum().item()
        sq_fg += err[mask].sum().item()
        fg += mask.sum().item()
    model.train()
    mse = sq / frames.numel()
    return {"mse": mse, "mse_255": mse * 255 ** 2, "mse_fg": sq_fg / max(fg, 1.0)}


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    sets = [Frames(path, args.val_fraction, args.seed) for path in args.data]
    shapes = {s.shape for s in sets}
    if len(shapes) != 1:
        raise ValueError(f"one CAE needs one frame size; the datasets have {sorted(shapes)}")
    names = [s.name for s in sets]
    if len(set(names)) != len(names):
        raise ValueError(f"one dataset per env: {names}")
    for s in sets:
        print(f"{s.name}: {len(s.train)} training frames, {len(s.val)} validation frames")
    train = torch.cat([s.train for s in sets])
    # each training frame's dataset, whose background its mask compares with
    owner = torch.cat([torch.full((len(s.train),), k) for k, s in enumerate(sets)])
    backgrounds = torch.stack([s.background for s in sets])

    model = ConvAutoencoder(*shapes.pop(), args.base, args.bottleneck)
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr, betas=args.betas)
    columns = [f"{s.name}_{k}" for s in sets for k in ("mse", "mse_255", "mse_fg")]
    running, start = [], time.time()
    log_path = out / "log.csv"
    with open(log_path, "w", newline="") as log_file:
        log = csv.writer(log_file)
        log.writerow(["iteration", "train_loss", *columns, "seconds"])
        for it in tqdm(range(1, args.iterations + 1), desc="train CAE", unit="it"):
            idx = torch.randint(len(train), (args.batch_size,))
            x = train[idx]
            w = weights(x, backgrounds[owner[idx]], args.background_weight)
            loss = weighted_mse(model(x.float() / 255), x.float() / 255, w)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            running.append(loss.item())
            if it % args.eval_every and it != args.iterations:
                continue
            val = {s.name: reconstruction(model, s.val, s.background) for s in sets}
            log.writerow([it, f"{np.mean(running):.6g}", *(f"{val[s.name][k]:.6g}" for s in sets
                                                           for k in ("mse", "mse_255", "mse_fg")),
                          f"{time.time() - start:.1f}"])
            log_file.flush()
            running = []
            # The latest model is kept: WRe-CTDG, which encodes with it, is scored on ground truth
            # the CAE never chose by.
            checkpoint.save(out / CHECKPOINT, model, args, val={**val, "iteration": it})
    print(f"iteration {it}: validation reconstruction MSE "
          + ", ".join(f"{n} {v['mse']:.6f} ([0, 255]: {v['mse_255']:.3f}; foreground {v['mse_fg']:.5f})"
                      for n, v in val.items())
          + f"; checkpoint {out / CHECKPOINT}, log {log_path}")


def load_checkpoint(run_dir: str | os.PathLike) -> tuple[ConvAutoencoder, dict]:
    return checkpoint.load_model(Path(run_dir) / CHECKPOINT, ConvAutoencoder)


@torch.no_grad()
def latents(model: ConvAutoencoder, ds: Dataset, chunk: int = 512) -> dict[int, np.ndarray]:
    """E_s of every frame of an image dataset read with its frames: id -> phi [latent_dim]."""
    ids = sorted(ds.frames)
    phi = {}
    for i in range(0, len(ids), chunk):
        part = ids[i:i + chunk]
        x = torch.from_numpy(np.stack([np.moveaxis(ds.frames[j], -1, 0) for j in part])).float() / 255
        phi.update(zip(part, model.encode(x).numpy()))
    return phi
