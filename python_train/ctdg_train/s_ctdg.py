"""S-CTDG: Supervised Counterfactual Data Generation for numeric states (thesis §4.3.2, §5.3.2).

The noise u_{t+1} is known while collecting, so every observed transition comes with the true
outcome of the other actions under the same u_{t+1} (see collect.py). A generator
G_sup(s_t, s_{t+1}, a_t, a'_t) -> (s'_{t+1}, r'_{t+1}) is then plain supervised regression on
pairs (observed transition, one of its ground-truth counterfactuals), loss Eq. 4.10. Abduction is
implicit: the network reads u_{t+1} off (s_t, s_{t+1}, a_t); action and prediction are the
change of a_t to a'_t and the output.

    python -m ctdg_train train --data data.mcap --out run_dir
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

CHECKPOINT = "s_ctdg.pt"


@dataclass
class Args:
    data: str = arg(help="MCAP dataset with ground-truth counterfactuals (python -m ctdg_train collect)")
    out: str = arg(help="run directory: checkpoint and CSV log")
    iterations: int = arg(100_000, "optimiser steps (thesis §5.4.3: 100 000 for S-CTDG)", minimum=1)
    batch_size: int = arg(32, "pairs per step (thesis §5.4.3: 32)", minimum=1)
    lr: float = arg(1e-4, "Adam learning rate (thesis §5.4.3: 1e-4)")
    betas: tuple[float, float] = arg((0.5, 0.9), "Adam betas (thesis §5.4.3: 0.5, 0.9)")
    lr_schedule: str = arg("constant", "constant (the thesis) or cosine, annealed to 0 over --iterations: the "
                           "gradient of an absolute error keeps its size at the optimum, so only a falling "
                           "step lets an l1 fit settle", choices=("constant", "cosine"))
    hidden: tuple[int, ...] = arg((512, 512, 512, 256), "hidden layer widths (thesis §5.3.2)")
    state_inputs: tuple[int, int] | None = arg(None, "read only state dimensions [start, end) of each frame "
                                               "(all are still predicted); default: all of them")
    loss: str = arg("mse", "Eq. 4.10's error: mse (the thesis) or l1, whose minimiser is the conditional "
                    "median, the MAE-optimal prediction (see SCTDG.loss)", choices=("mse", "l1"))
    pairs: str = arg("observed", "training pairs: observed (the thesis: each observed transition to each of its "
                     "counterfactuals) or all (every ordered pair of a transition's K + 1 outcomes, see Outcomes; "
                     "only where the behaviour policy draws actions as the counterfactuals do)",
                     choices=("observed", "all"))
    terminated_head: bool = arg(False, "also learn P(terminated) of the counterfactual from the ground truth's "
                                "`terminated` (binary cross-entropy added to the loss), exported as the contract's "
                                "optional `cf_terminated` output, so a generated transition can end its episode")
    val_fraction: float = arg(0.1, "share of transitions held back for validation, whole episodes")
    eval_every: int = arg(1_000, "iterations between validation passes", minimum=1)
    patience: int = arg(0, "stop after this many validation passes without a better state MAE (0: never)", minimum=0)
    seed: int = arg(0, "seeds the split, the initialisation and the batches")
    threads: int = arg(1, "torch CPU threads", minimum=1)


class SCTDG(nn.Module):
    """G_sup over raw values; the normalisation lives here as buffers, so exported graphs take raw inputs.

    The thesis gives the input as 2 x state dim + 2 x action dim (one frame each of s_t and
    s_{t+1}); with a stack of N_S frames we feed all of s_t, as the contract's `state` input has
    them, plus the new frame S_{t+1}: N_S * D + D + 2 * A inputs. The thesis lists "7 fully
    connected layers with 512, 512, 512 and 256 units"; we read the four widths it names.

    Design choice: the state head predicts the scaled offset of the counterfactual next frame
    from the factual one, s'_{t+1} = S_{t+1} + mean + scale * head, added back in the graph
    (one scale for every dimension, see fit_normalisation).
    It is the same function class as predicting s'_{t+1} outright (the input contains S_{t+1}),
    but far better conditioned: both frames carry the same noise u_{t+1} (std 1 on Acrobot,
    larger than most of the signal), so the offset is small and nearly noise-free while the
    frame itself is not.

    `state_inputs` = (start, end) makes the network read only those dimensions of each frame,
    for observations where the others are noise at the inputs: Ant-v5's 78 contact forces are
    clipped to [-1, 1], zero most of the time, and observed under noise of std 1, so as inputs
    they are 390 columns of noise to overfit (see models/ant/README.md). Every dimension is
    still predicted.

    `terminated_head` adds a third head, the logit of the counterfactual's termination, whose
    sigmoid is the contract's optional `cf_terminated` output. It is created after the other
    layers, so the rest of the network starts from the same weights with or without it.
    """

    def __init__(self, stack_len: int, state_dim: int, action_dim: int, hidden=(512, 512, 512, 256),
                 state_inputs: tuple[int, int] | None = None, terminated_head: bool = False):
        super().__init__()
        start, end = state_inputs or (0, state_dim)
        if not 0 <= start < end <= state_dim:
            raise ValueError(f"state inputs [{start}, {end}) are not within the {state_dim} state dimensions")
        self.config = {"stack_len": stack_len, "state_dim": state_dim, "action_dim": action_dim,
                       "hidden": list(hidden), "state_inputs": [start, end], "terminated_head": terminated_head}
        self.trunk, width = mlp((stack_len + 1) * (end - start) + 2 * action_dim, hidden)
        self.state_head = nn.Linear(width, state_dim)  # linear activation (§5.3.2)
        self.reward_head = nn.Linear(width, 1)  # identity activation (§5.3.2)
        self.terminated_head = nn.Linear(width, 1) if terminated_head else None
        for name, shape in [("state_mean", (stack_len, state_dim)), ("state_std", (stack_len, state_dim)),
                            ("next_mean", (state_dim,)), ("next_std", (state_dim,)),
                            ("offset_mean", (state_dim,)), ("offset_std", (state_dim,)),
                            ("reward_mean", (1,)), ("reward_std", (1,))]:
            self.register_buffer(name, torch.zeros(shape) if "mean" in name else torch.ones(shape))

    def fit_normalisation(self, state, next_state, cf_next_state, cf_reward) -> None:
        """Input and target statistics from the training split; a constant column keeps std 1."""
        for prefix, x in [("state", state), ("next", next_state), ("reward", cf_reward)]:
            mean, std = mean_std(x)
            getattr(self, f"{prefix}_mean").copy_(mean)
            getattr(self, f"{prefix}_std").copy_(std)
        # The offset is scaled by one number for all its dimensions, so the state term of Eq. 4.10
        # weighs each dimension in its own units, as MAE does. Per-dimension scales would blow up
        # the rare offsets of dimensions that are almost always unchanged (Ant's contact forces)
        # until they swamp the joint velocities that the action moves.
        offset = cf_next_state - next_state
        self.offset_mean.copy_(offset.mean(0))
        self.offset_std.fill_(max(float((offset - self.offset_mean).std()), 1e-6))

    def heads(self, state, next_state, action, cf_action):
        """Standardised outputs: (offset of s'_{t+1} from S_{t+1}, r'_{t+1}), and the logit of
        termination with the terminated head."""
        z_state, z_next = (state - self.state_mean) / self.state_std, (next_state - self.next_mean) / self.next_std
        start, end = self.config["state_inputs"]
        if (start, end) != (0, self.config["state_dim"]):
            z_state, z_next = z_state[..., start:end], z_next[:, start:end]
        x = torch.cat([z_state.flatten(1), z_next, action, cf_action], dim=1)
        h = self.trunk(x)
        if self.terminated_head is None:
            return self.state_head(h), self.reward_head(h)
        return self.state_head(h), self.reward_head(h), self.terminated_head(h)

    def forward(self, state, next_state, action, cf_action):
        z_state, z_reward, *logit = self.heads(state, next_state, action, cf_action)
        cf_next_state = next_state + self.offset_mean + self.offset_std * z_state
        cf_reward = self.reward_mean + self.reward_std * z_reward
        return (cf_next_state, cf_reward, *(torch.sigmoid(z) for z in logit))

    def loss(self, batch: dict[str, torch.Tensor], kind: str = "mse") -> torch.Tensor:
        """Eq. 4.10, MSE(state) + MSE(reward), taken in the standardised units of the targets so
        that neither term swamps the other whatever the scales of the environment.

        With kind "l1" the errors are absolute, and each output, the reward and every state
        dimension, weighs the same. The thesis scores generators by MAE (Table 5.2), and an offset
        that is zero for most pairs and large for a few (Ant's contact forces, a joint pressed
        against its limit) has a conditional mean that misses the usual zero on every pair, while
        its median does not: on Ant, MSE training left the 78 contact-force dimensions worse than
        copying the factual frame. Absolute errors pull on every output alike however small its
        error, so Eq. 4.10's two equal terms would let the one reward output pull on the shared
        trunk as hard as all the state dimensions together (python_train/README.md, Design notes).

        With the terminated head, the binary cross-entropy of the ground truth's termination is
        added, whichever the kind."""
        z_state, z_reward, *logit = self.heads(batch["state"], batch["next_state"], batch["action"],
                                               batch["cf_action"])
        target_state = (batch["cf_next_state"] - batch["next_state"] - self.offset_mean) / self.offset_std
        target_reward = (batch["cf_reward"] - self.reward_mean) / self.reward_std
        if kind == "l1":
            loss = torch.cat([z_state - target_state, z_reward - target_reward], dim=1).abs().mean()
        else:
            loss = ((z_state - target_state) ** 2).mean() + ((z_reward - target_reward) ** 2).mean()
        if logit:
            loss = loss + F.binary_cross_entropy_with_logits(logit[0], batch["cf_terminated"])
        return loss


class Ensemble(nn.Module):
    """Several S-CTDG generators trained alike from different seeds, one graph that takes the
    elementwise median of their outputs. A seed picks a member's initialisation, its batches and
    its validation episodes (split_by_episode, drawn for each seed on its own, so two members may
    hold back the same episode), so the members err differently.

    Why: on Ant the fit is bounded by variance, not capacity (python_train/README.md, Design
    notes). The median, not the mean: each member trained on absolute errors estimates a
    conditional median (SCTDG.loss), and one member's outlier moves a median less."""

    def __init__(self, members: list[SCTDG]):
        super().__init__()
        configs = [m.config for m in members]
        if not members or any(c != configs[0] for c in configs):
            raise ValueError(f"ensemble members must share one architecture and dataset shape, got {configs}")
        self.members = nn.ModuleList(members)
        self.config = configs[0]

    def forward(self, state, next_state, action, cf_action):
        outs = [m(state, next_state, action, cf_action) for m in self.members]
        return tuple(median(o) for o in zip(*outs))


def median(tensors) -> torch.Tensor:
    """Elementwise median, by an odd-even transposition sort (Knuth, TAOCP vol. 3, 5.3.4) of
    minima and maxima: ONNX has no median, and every engine runs Min and Max."""
    xs = list(tensors)  # sorted here, not in the caller's sequence
    for r in range(len(xs)):
        for i in range(r % 2, len(xs) - 1, 2):
            xs[i], xs[i + 1] = torch.minimum(xs[i], xs[i + 1]), torch.maximum(xs[i], xs[i + 1])
    mid = len(xs) // 2
    return xs[mid] if len(xs) % 2 else (xs[mid - 1] + xs[mid]) / 2


def counterfactual_pairs(ds: Dataset, rows: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """One entry per ground-truth counterfactual: its observed transition's inputs and its outcome.
    `rows` (observed-transition rows) restricts the pairs to those transitions."""
    keep = np.ones(len(ds.cf_source), bool) if rows is None else np.isin(ds.cf_source, rows)
    src = ds.cf_source[keep]
    return {
        "state": ds.state[src], "next_state": ds.next_frame[src], "action": ds.action[src],
        "cf_action": ds.cf_action[keep], "cf_next_state": ds.cf_next_frame[keep],
        "cf_reward": ds.cf_reward[keep][:, None], "reward": ds.reward[src][:, None],
        "cf_terminated": ds.cf_terminated[keep][:, None].astype(np.float32),
    }


class Outcomes:
    """Every training transition's K + 1 outcomes under its one noise draw u_{t+1}: the observed
    one and its K ground-truth counterfactuals. Any of them can stand as the observed transition
    and any other as its counterfactual: each is S_{t+1} of its action from the same s_t under
    the same u_{t+1}, and when the behaviour policy draws a_t as the counterfactual actions are
    drawn (uniformly in the box, collect.py), (outcome i, outcome j) has the distribution of
    (observed, counterfactual). That gives (K + 1) K training pairs per transition instead of K,
    sampled here by index rather than stored (on Ant 110 pairs of 44 000 transitions).

    Why: on Ant the fit is bounded by variance (Ensemble), and more pairs of the same transitions
    reduce it (python_train/README.md, Design notes)."""

    def __init__(self, ds: Dataset, rows: np.ndarray):
        per_row = np.bincount(ds.cf_source, minlength=len(ds))
        if per_row.min() != per_row.max():
            raise ValueError(f"--pairs all needs the same number of counterfactuals for every transition; "
                             f"the dataset has {per_row.min()} to {per_row.max()}")
        k = int(per_row[0])
        cf = np.argsort(ds.cf_source, kind="stable").reshape(len(ds), k)[rows]  # [N, K] rows of the outcomes
        self.state = torch.from_numpy(ds.state[rows])
        self.next_frame = torch.from_numpy(np.concatenate([ds.next_frame[rows, None], ds.cf_next_frame[cf]], 1))
        self.action = torch.from_numpy(np.concatenate([ds.action[rows, None], ds.cf_action[cf]], 1))
        self.reward = torch.from_numpy(np.concatenate([ds.reward[rows, None], ds.cf_reward[cf]], 1))
        self.terminated = torch.from_numpy(np.concatenate([ds.terminated[rows, None], ds.cf_terminated[cf]], 1)
                                           .astype(np.float32))

    def sample(self, n: int) -> dict[str, torch.Tensor]:
        """n pairs: a transition, an outcome i as observed and another j as its counterfactual."""
        outcomes = self.next_frame.shape[1]
        t = torch.randint(len(self.state), (n,))
        i = torch.randint(outcomes, (n,))
        j = (i + torch.randint(1, outcomes, (n,))) % outcomes
        return {"state": self.state[t], "next_state": self.next_frame[t, i], "action": self.action[t, i],
                "cf_action": self.action[t, j], "cf_next_state": self.next_frame[t, j],
                "cf_reward": self.reward[t, j][:, None], "cf_terminated": self.terminated[t, j][:, None]}


def split_by_episode(ds: Dataset, val_fraction: float, rng: np.random.Generator):
    """Whole episodes go to validation until they hold `val_fraction` of the transitions, so no
    validation frame has a training neighbour that shares its noise draws."""
    if not 0 < val_fraction < 1:
        raise ValueError(f"--val-fraction {val_fraction}: a share in (0, 1); validation picks the checkpoint "
                         f"and reports the run")
    episodes = rng.permutation(np.unique(ds.episode))
    sizes = np.array([(ds.episode == e).sum() for e in episodes])
    n_val = int(np.searchsorted(np.cumsum(sizes), val_fraction * len(ds)) + 1)
    val = np.isin(ds.episode, episodes[:n_val])
    if val.all():
        raise ValueError(f"validation would take all {len(episodes)} episodes; lower --val-fraction")
    return np.flatnonzero(~val), np.flatnonzero(val)


@torch.no_grad()
def evaluate(model: SCTDG, pairs: dict[str, torch.Tensor], chunk: int = 4096) -> dict[str, float]:
    """MAE of the counterfactual next frame and reward, and of the copy-the-factual baseline
    (s'_{t+1} = S_{t+1}, r'_{t+1} = r_{t+1}) on the same pairs. With the terminated head, also
    `terminated_error`: the share of pairs where cf_terminated > 0.5 disagrees with the truth."""
    model.eval()
    err_s = err_r = err_t = 0.0
    for i in range(0, len(pairs["state"]), chunk):
        b = {k: v[i:i + chunk] for k, v in pairs.items()}
        s, r, *p = model(b["state"], b["next_state"], b["action"], b["cf_action"])
        err_s += (s - b["cf_next_state"]).abs().sum().item()
        err_r += (r - b["cf_reward"]).abs().sum().item()
        if p:
            err_t += ((p[0] > 0.5).float() != b["cf_terminated"]).sum().item()
    model.train()
    n = len(pairs["state"])
    return {
        "mae_state": err_s / pairs["cf_next_state"].numel(), "mae_reward": err_r / n,
        "copy_mae_state": (pairs["next_state"] - pairs["cf_next_state"]).abs().mean().item(),
        "copy_mae_reward": (pairs["reward"] - pairs["cf_reward"]).abs().mean().item(),
        **({"terminated_error": err_t / n} if model.terminated_head is not None else {}),
    }


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    ds = read_dataset(args.data)
    if ds.metadata["state_kind"] != "numeric":
        raise ValueError(f"{args.data} has image states: train its S-CTDG with `python -m ctdg_train s-ctdg-image`")
    if len(ds.cf_source) == 0:
        raise ValueError(f"{args.data} has no ground-truth counterfactuals (noise {ds.metadata['noise']}), and S-CTDG "
                         "learns from nothing else: they are the outcomes of other actions under the same noise draw, "
                         "which only a simulator records (`python -m ctdg_train collect`). Data of observations only, "
                         "such as a Minari import or a real log, trains WRe-CTDG (`python -m ctdg_train wre-ctdg`) "
                         "or the dynamics baseline (`python -m ctdg_train dynamics`)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    train_rows, val_rows = split_by_episode(ds, args.val_fraction, rng)
    train = {k: torch.from_numpy(v) for k, v in counterfactual_pairs(ds, train_rows).items()}
    val = {k: torch.from_numpy(v) for k, v in counterfactual_pairs(ds, val_rows).items()}
    print(f"{len(train['state'])} training pairs, {len(val['state'])} validation pairs "
          f"({len(train_rows)} / {len(val_rows)} transitions)")

    outcomes = Outcomes(ds, train_rows) if args.pairs == "all" else None
    model = SCTDG(ds.stack_len, ds.state_dim, ds.action.shape[1], args.hidden, args.state_inputs,
                  args.terminated_head)
    model.fit_normalisation(train["state"], train["next_state"], train["cf_next_state"], train["cf_reward"])
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr, betas=args.betas)
    schedule = (torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, args.iterations)
                if args.lr_schedule == "cosine" else None)

    # A fixed slice of real validation inputs travels with the checkpoint: export checks ONNX
    # parity and writes its golden file on them without needing the dataset again.
    sample = {k: val[k][:64].clone() for k in ("state", "next_state", "action", "cf_action")}
    best, stale, running, start = None, 0, [], time.time()
    log_path = out / "log.csv"
    with open(log_path, "w", newline="") as log_file:
        log = csv.writer(log_file)
        log.writerow(["iteration", "train_loss", "val_mae_state", "val_mae_reward",
                      "copy_mae_state", "copy_mae_reward", "seconds", "lr"]
                     + (["val_terminated_error"] if args.terminated_head else []))
        bar = tqdm(range(1, args.iterations + 1), desc="train S-CTDG", unit="it")
        for it in bar:
            if outcomes is None:
                idx = torch.randint(len(train["state"]), (args.batch_size,))
                batch = {k: v[idx] for k, v in train.items()}
            else:
                batch = outcomes.sample(args.batch_size)
            loss = model.loss(batch, args.loss)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            if schedule is not None:
                schedule.step()
            running.append(loss.item())
            if it % args.eval_every and it != args.iterations:
                continue
            m, train_loss, running = evaluate(model, val), np.mean(running), []
            log.writerow([it, f"{train_loss:.6g}", f"{m['mae_state']:.6g}", f"{m['mae_reward']:.6g}",
                          f"{m['copy_mae_state']:.6g}", f"{m['copy_mae_reward']:.6g}",
                          f"{time.time() - start:.1f}", f"{optimiser.param_groups[0]['lr']:.6g}"]
                         + ([f"{m['terminated_error']:.6g}"] if args.terminated_head else []))
            log_file.flush()
            bar.set_postfix(loss=f"{train_loss:.4f}", mae_s=f"{m['mae_state']:.5f}",
                            mae_r=f"{m['mae_reward']:.5f}", copy_s=f"{m['copy_mae_state']:.4f}")
            if checkpoint.improves(m["mae_state"], best, "mae_state"):
                best, stale = {**m, "iteration": it}, 0
                checkpoint.save(out / CHECKPOINT, model, args, dataset_metadata=ds.metadata, val=best,
                                val_sample=sample)
            else:
                stale += 1
                if args.patience and stale >= args.patience:
                    print(f"validation state MAE has not improved for {stale} passes: stopping at {it}")
                    break
    best = checkpoint.chosen(best)
    print(f"best at iteration {best['iteration']}: val MAE state {best['mae_state']:.5f} "
          f"reward {best['mae_reward']:.5f}; copy-the-factual MAE state {best['copy_mae_state']:.5f} "
          f"reward {best['copy_mae_reward']:.5f}; checkpoint {out / CHECKPOINT}, log {log_path}")


def load_checkpoint(run_dir: str | os.PathLike) -> tuple[SCTDG, dict]:
    return checkpoint.load_model(Path(run_dir) / CHECKPOINT, SCTDG)
