"""Offline D3QN: dueling double deep Q-network for discrete actions (thesis §3.2.1, §5.3.3, §5.4.4).

Dueling heads (Wang et al., 2016): Q(s, a) = V(s) + A(s, a) - mean_a' A(s, a'). Double-Q target
(van Hasselt et al., 2015): the online network picks the next action, the target network values
it, y = r + gamma (1 - terminated) Q_target(s', argmax_a Q(s', a)). Offline: minibatches come
from a fixed dataset (offline.py), observed and, in augmented files, generated transitions; the
environment is only used for periodic evaluation episodes.

    python -m ctdg_train d3qn --data data.mcap [augmented.mcap ...] --out run_dir
    python -m ctdg_train export --run run_dir --out d3qn.onnx --golden d3qn.golden.json
"""

from __future__ import annotations

import copy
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
from .dataset import parse_action_space
from .nets import StateStandardiser, mlp
from .offline import EvalLog, budget, evaluate, load_experience, state_sample

CHECKPOINT = "d3qn.pt"


@dataclass
class Args:
    data: tuple[str, ...] = arg(help="MCAP datasets with a discrete action space; augmented files "
                                     "(ctdg-infer augment) add their generated transitions")
    out: str = arg(help="run directory: checkpoint, CSV log and plot")
    steps: int | None = arg(None, "gradient steps; unset: the thesis' count for the env "
                                  "(§5.4.4: Acrobot 1 000, Diabetes 8 000)", minimum=1)
    batch_size: int = arg(256, "transitions per step (thesis §5.4.4: 256)", minimum=1)
    gamma: float = arg(0.99, "discount factor (thesis §5.4.4: 0.99)")
    lr: float = arg(1e-4, "Adam learning rate (thesis §5.4.4: 1e-4)")
    betas: tuple[float, float] = arg((0.0, 0.9), "Adam betas (thesis §5.4.4: 0.0, 0.9)")
    tau: float = arg(0.005, "soft target update, target <- tau online + (1 - tau) target, every step "
                            "(thesis §5.4.4's 'decay factor tau = 0.005'; offline there is no exploration)")
    hidden: tuple[int, ...] = arg((32, 64, 128, 128), "hidden layer widths (thesis §5.3.3)")
    max_grad_norm: float = arg(10.0, "gradient norm clip (Wang et al., 2016, §4.2)")
    eval_every: int | None = arg(None, "steps between evaluations; unset: a tenth of the steps", minimum=1)
    eval_episodes: int | None = arg(None, "episodes per evaluation; unset: 10, Diabetes 1 000 (offline.py)", minimum=1)
    eval_seed: int = arg(10_000, "seeds the evaluation episodes (the same ones at every evaluation)")
    seed: int = arg(0, "seeds the initialisation and the minibatches")
    threads: int = arg(1, "torch CPU threads", minimum=1)


class QNetwork(StateStandardiser):
    """Dueling Q-network over raw states [B, N_S, D] (thesis §5.3.3: 32, 64, 128, 128 ReLU units,
    output the action count). The stack is flattened; standardisation lives here as buffers,
    so the exported graph takes raw values (contract §2)."""

    def __init__(self, stack_len: int, state_dim: int, n_actions: int, hidden=(32, 64, 128, 128)):
        super().__init__(stack_len, state_dim)
        self.config = {"stack_len": stack_len, "state_dim": state_dim, "n_actions": n_actions,
                       "hidden": list(hidden)}
        self.trunk, width = mlp(stack_len * state_dim, hidden)
        self.value = nn.Linear(width, 1)
        self.advantage = nn.Linear(width, n_actions)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        h = self.trunk(self.standardised(state))
        advantage = self.advantage(h)
        # Wang et al. (2016) Eq. 9: subtracting the mean advantage makes V and A identifiable
        return self.value(h) + advantage - advantage.mean(dim=1, keepdim=True)


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    metadata, data, counts = load_experience(args.data)
    kind, n_actions = parse_action_space(metadata["action_space"])
    if kind != "discrete":
        raise ValueError(f"D3QN needs a discrete action space, the data has {metadata['action_space']}; use td3")
    steps, eval_every, eval_episodes = budget(metadata, args.steps, args.eval_every, args.eval_episodes)
    n = len(data["state"])
    print(f"{counts['observed']} observed + {counts['generated']} generated transitions "
          f"from {len(args.data)} file(s); {steps} steps, evaluation every {eval_every} on {eval_episodes} episodes")

    q = QNetwork(int(metadata["stack_len"]), int(metadata["state_dim"]), n_actions, args.hidden)
    q.fit_normalisation(data["state"])
    q_target = copy.deepcopy(q)
    optimiser = torch.optim.Adam(q.parameters(), lr=args.lr, betas=args.betas)

    @torch.no_grad()
    def greedy(states: np.ndarray) -> np.ndarray:
        return q(torch.from_numpy(states)).argmax(1).numpy()

    sample = state_sample(data["state"], args.seed)
    log, losses, q_means, start = EvalLog(out), [], [], time.time()
    for step in tqdm(range(1, steps + 1), desc="train D3QN", unit="step"):
        idx = torch.randint(n, (args.batch_size,))
        b = {k: v[idx] for k, v in data.items()}
        with torch.no_grad():
            next_action = q(b["next_state"]).argmax(1, keepdim=True)  # double Q: online net chooses,
            next_q = q_target(b["next_state"]).gather(1, next_action).squeeze(1)  # target net values
            target = b["reward"] + args.gamma * (1 - b["terminated"]) * next_q
        q_taken = q(b["state"]).gather(1, b["discrete_action"][:, None]).squeeze(1)
        # Huber loss: DQN's error clipping (Mnih et al., 2015), which the dueling paper keeps
        loss = F.smooth_l1_loss(q_taken, target)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(q.parameters(), args.max_grad_norm)
        optimiser.step()
        with torch.no_grad():
            for p, p_target in zip(q.parameters(), q_target.parameters()):
                p_target.lerp_(p, args.tau)
        losses.append(loss.item())
        q_means.append(q_taken.mean().item())
        if step % eval_every and step != steps:
            continue
        evaluation = evaluate(greedy, metadata, eval_episodes, args.eval_seed, step, log, losses, q_means, start)
        losses, q_means = [], []
        checkpoint.save(out / CHECKPOINT, q, args, dataset_metadata=metadata, eval=evaluation, counts=counts,
                        sample=sample)
    log.close(f"D3QN on {metadata['env']}")
    print(f"final return {evaluation['mean']:.4g} ± {evaluation['std']:.3g} over {eval_episodes} episodes; "
          f"checkpoint {out / CHECKPOINT}, log {log.csv_path}, plot {log.png_path}")


def load_checkpoint(run_dir: str | os.PathLike, name: str = CHECKPOINT) -> tuple[QNetwork, dict]:
    """The Q-network of a run's checkpoint `name` (CQL's networks are d3qn.QNetwork too)."""
    return checkpoint.load_model(Path(run_dir) / name, QNetwork)
