"""Offline TD3: twin delayed DDPG for box actions (thesis §3.2.1, §5.3.3, §5.4.4).

Fujimoto et al. (2018): two critics and the smaller of their target values (clipped double Q),
target policy smoothing (clipped Gaussian noise on the target action), and a delayed actor that,
with the target networks, is updated every `policy_delay` critic steps. Offline: minibatches
come from a fixed dataset (offline.py), observed and, in augmented files, generated
transitions; the environment is only used for periodic evaluation episodes.

    python -m ctdg_train td3 --data data.mcap [augmented.mcap ...] --out run_dir
    python -m ctdg_train export --run run_dir --out td3.onnx --golden td3.golden.json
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
from .dataset import action_space_value
from .nets import StateStandardiser, mlp
from .offline import EvalLog, budget, evaluate, load_experience, state_sample

CHECKPOINT = "td3.pt"


@dataclass
class Args:
    data: tuple[str, ...] = arg(help="MCAP datasets with a box action space; augmented files "
                                     "(ctdg-infer augment) add their generated transitions")
    out: str = arg(help="run directory: checkpoint, CSV log and plot")
    steps: int | None = arg(None, "critic gradient steps; unset: the thesis' count for the env "
                                  "(§5.4.4: Half Cheetah 2 000, Ant 3 000)", minimum=1)
    batch_size: int = arg(256, "transitions per step (thesis §5.4.4: 256)", minimum=1)
    gamma: float = arg(0.99, "discount factor (thesis §5.4.4: 0.99)")
    lr: float = arg(1e-4, "Adam learning rate of actor and critics (thesis §5.4.4: 1e-4)")
    betas: tuple[float, float] = arg((0.0, 0.9), "Adam betas (thesis §5.4.4: 0.0, 0.9)")
    tau: float = arg(0.005, "soft target update, target <- tau online + (1 - tau) target "
                            "(thesis §5.4.4's 'decay factor tau = 0.005'; offline there is no exploration)")
    # §5.3.3 says "3 fully connected layers with 32, 64, 128 and 128 units" for actor and critic
    # alike (and 4 layers of the same widths for D3QN): the four widths it names are taken.
    hidden: tuple[int, ...] = arg((32, 64, 128, 128), "hidden layer widths of actor and critics (thesis §5.3.3)")
    policy_noise: float = arg(0.2, "std of the target smoothing noise, in half-widths of the box (Fujimoto et al.)")
    noise_clip: float = arg(0.5, "clip of the target smoothing noise, in half-widths of the box (Fujimoto et al.)")
    policy_delay: int = arg(2, "critic steps per actor and target update (Fujimoto et al.)", minimum=1)
    eval_every: int | None = arg(None, "steps between evaluations; unset: a tenth of the steps", minimum=1)
    eval_episodes: int | None = arg(None, "episodes per evaluation; unset: 10", minimum=1)
    eval_seed: int = arg(10_000, "seeds the evaluation episodes (the same ones at every evaluation)")
    seed: int = arg(0, "seeds the initialisation, the minibatches and the smoothing noise")
    threads: int = arg(1, "torch CPU threads", minimum=1)


def parse_box(spec: str) -> tuple[int, float, float]:
    """`box:6:-1:1` -> (6, -1.0, 1.0) (contract §1.1)."""
    kind, *box = action_space_value(spec)
    if kind != "box":
        raise ValueError(f"TD3 needs a box action space, the data has {spec}; use d3qn")
    return tuple(box)


class Scaled(StateStandardiser):
    """Standardised states and actions in [-1, 1] from raw ones; the buffers go with the export."""

    def __init__(self, stack_len: int, state_dim: int, action_dim: int, low: float, high: float):
        super().__init__(stack_len, state_dim)
        self.register_buffer("action_scale", torch.full((action_dim,), (high - low) / 2))
        self.register_buffer("action_bias", torch.full((action_dim,), (high + low) / 2))


class Actor(Scaled):
    """pi(s) over raw states [B, N_S, D] -> raw action [B, A] in the box (thesis §5.3.3: 32, 64,
    128, 128 ReLU units, Tanh output, after Lillicrap et al.), the Tanh scaled to [low, high]."""

    def __init__(self, stack_len: int, state_dim: int, action_dim: int, low: float, high: float,
                 hidden=(32, 64, 128, 128)):
        super().__init__(stack_len, state_dim, action_dim, low, high)
        self.config = {"stack_len": stack_len, "state_dim": state_dim, "action_dim": action_dim,
                       "low": low, "high": high, "hidden": list(hidden)}
        self.trunk, width = mlp(stack_len * state_dim, hidden)
        self.head = nn.Linear(width, action_dim)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.action_bias + self.action_scale * torch.tanh(self.head(self.trunk(self.standardised(state))))


class Critic(Scaled):
    """Q(s, a) over raw states and actions (thesis §5.3.3: input state + action, 32, 64, 128, 128
    ReLU units, linear output)."""

    def __init__(self, stack_len: int, state_dim: int, action_dim: int, low: float, high: float,
                 hidden=(32, 64, 128, 128)):
        super().__init__(stack_len, state_dim, action_dim, low, high)
        self.trunk, width = mlp(stack_len * state_dim + action_dim, hidden)
        self.head = nn.Linear(width, 1)

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        unit_action = (action - self.action_bias) / self.action_scale
        return self.head(self.trunk(torch.cat([self.standardised(state), unit_action], dim=1))).squeeze(1)


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    metadata, data, counts = load_experience(args.data)
    action_dim, low, high = parse_box(metadata["action_space"])
    steps, eval_every, eval_episodes = budget(metadata, args.steps, args.eval_every, args.eval_episodes)
    n = len(data["state"])
    print(f"{counts['observed']} observed + {counts['generated']} generated transitions "
          f"from {len(args.data)} file(s); {steps} steps, evaluation every {eval_every} on {eval_episodes} episodes")

    shape = (int(metadata["stack_len"]), int(metadata["state_dim"]), action_dim, low, high)
    actor = Actor(*shape, hidden=args.hidden)
    critics = nn.ModuleList([Critic(*shape, hidden=args.hidden) for _ in range(2)])
    for net in (actor, *critics):
        net.fit_normalisation(data["state"])
    actor_target, critics_target = copy.deepcopy(actor), copy.deepcopy(critics)
    actor_optimiser = torch.optim.Adam(actor.parameters(), lr=args.lr, betas=args.betas)
    critic_optimiser = torch.optim.Adam(critics.parameters(), lr=args.lr, betas=args.betas)

    @torch.no_grad()
    def act(states: np.ndarray) -> np.ndarray:
        return actor(torch.from_numpy(states)).numpy()

    sample = state_sample(data["state"], args.seed)
    log, losses, q_means, start = EvalLog(out), [], [], time.time()
    for step in tqdm(range(1, steps + 1), desc="train TD3", unit="step"):
        idx = torch.randint(n, (args.batch_size,))
        b = {k: v[idx] for k, v in data.items()}
        with torch.no_grad():
            # target policy smoothing: nearby actions should have nearby values
            noise = (torch.randn_like(b["action"]) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
            next_action = (actor_target(b["next_state"]) + noise * actor.action_scale).clamp(low, high)
            # clipped double Q: the smaller target value counters the critics' overestimation
            next_q = torch.min(*(c(b["next_state"], next_action) for c in critics_target))
            target = b["reward"] + args.gamma * (1 - b["terminated"]) * next_q
        q_taken = [c(b["state"], b["action"]) for c in critics]
        loss = sum(F.mse_loss(q, target) for q in q_taken)
        critic_optimiser.zero_grad(set_to_none=True)
        loss.backward()
        critic_optimiser.step()
        losses.append(loss.item())
        q_means.append(q_taken[0].mean().item())
        if step % args.policy_delay == 0:
            actor_loss = -critics[0](b["state"], actor(b["state"])).mean()
            actor_optimiser.zero_grad(set_to_none=True)
            actor_loss.backward()
            actor_optimiser.step()
            with torch.no_grad():
                for net, target_net in ((actor, actor_target), (critics, critics_target)):
                    for p, p_target in zip(net.parameters(), target_net.parameters()):
                        p_target.lerp_(p, args.tau)
        if step % eval_every and step != steps:
            continue
        evaluation = evaluate(act, metadata, eval_episodes, args.eval_seed, step, log, losses, q_means, start,
                              "critic loss")
        losses, q_means = [], []
        # The actor alone: it is the policy that export writes (contract §2.2).
        checkpoint.save(out / CHECKPOINT, actor, args, dataset_metadata=metadata, eval=evaluation, counts=counts,
                        sample=sample)
    log.close(f"TD3 on {metadata['env']}")
    print(f"final return {evaluation['mean']:.4g} ± {evaluation['std']:.3g} over {eval_episodes} episodes; "
          f"checkpoint {out / CHECKPOINT}, log {log.csv_path}, plot {log.png_path}")


def load_checkpoint(run_dir: str | os.PathLike, name: str = CHECKPOINT) -> tuple[Actor, dict]:
    """The actor of a run's checkpoint `name` (TD3+BC's actors are td3.Actor too)."""
    return checkpoint.load_model(Path(run_dir) / name, Actor)
