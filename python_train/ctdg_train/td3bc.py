"""Offline TD3+BC for box actions (Fujimoto & Gu, 2021, "A Minimalist Approach to Offline
Reinforcement Learning").

TD3 (td3.py: twin critics, target policy smoothing, delayed actor) with two changes, both from
the paper. The actor maximises lambda Q(s, pi(s)) - (pi(s) - a)^2 over dataset pairs (s, a): a
behaviour-cloning term keeps it near actions the data holds, where the critic was fitted, instead
of extrapolating off the data (plain offline TD3 on uniformly random data finds the critic's
errors, not good actions). lambda = alpha / mean|Q| makes the trade-off independent of the
reward's scale. And states are standardised by the dataset's mean and std (+1e-3); the
statistics live in the networks as buffers and export folds them into the first layer, so the
ONNX policy takes raw states (contract §2).

    python -m ctdg_train td3bc --data data.mcap [augmented.mcap ...] --out run_dir
    python -m ctdg_train export --run run_dir --out td3bc.onnx --golden td3bc.golden.json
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

from . import checkpoint, td3
from .cli import arg
from .offline import EvalLog, budget, evaluate, load_experience, state_sample
from .td3 import Actor, Critic, parse_box

CHECKPOINT = "td3bc.pt"


@dataclass
class Args:
    data: tuple[str, ...] = arg(help="MCAP datasets with a box action space; augmented files "
                                     "(ctdg-infer augment) add their generated transitions")
    out: str = arg(help="run directory: checkpoint, CSV log and plot")
    steps: int | None = arg(None, "critic gradient steps; unset: the thesis' count for the env (§5.4.4: "
                                  "Half Cheetah 2 000, Ant 3 000), so every learner has the same budget "
                                  "(the paper trains 1 000 000)", minimum=1)
    alpha: float = arg(2.5, "alpha of lambda = alpha / mean|Q|, the weight of Q against behaviour cloning "
                            "(Fujimoto & Gu: 2.5)")
    batch_size: int = arg(256, "transitions per step (Fujimoto & Gu: 256)", minimum=1)
    gamma: float = arg(0.99, "discount factor (Fujimoto & Gu: 0.99)")
    lr: float = arg(3e-4, "Adam learning rate of actor and critics (Fujimoto & Gu: 3e-4)")
    betas: tuple[float, float] = arg((0.9, 0.999), "Adam betas (Fujimoto & Gu: PyTorch's defaults)")
    tau: float = arg(0.005, "soft target update, target <- tau online + (1 - tau) target (Fujimoto & Gu: 0.005)")
    hidden: tuple[int, ...] = arg((256, 256), "hidden layer widths of actor and critics (Fujimoto & Gu: 256, 256)")
    policy_noise: float = arg(0.2, "std of the target smoothing noise, in half-widths of the box (Fujimoto & Gu: 0.2)")
    noise_clip: float = arg(0.5, "clip of the target smoothing noise, in half-widths of the box (Fujimoto & Gu: 0.5)")
    policy_delay: int = arg(2, "critic steps per actor and target update (Fujimoto & Gu: 2)", minimum=1)
    state_eps: float = arg(1e-3, "added to the std of each state column before dividing (Fujimoto & Gu: 1e-3)")
    eval_every: int | None = arg(None, "steps between evaluations; unset: a tenth of the steps", minimum=1)
    eval_episodes: int | None = arg(None, "episodes per evaluation; unset: 10", minimum=1)
    eval_seed: int = arg(10_000, "seeds the evaluation episodes (the same ones at every evaluation)")
    seed: int = arg(0, "seeds the initialisation, the minibatches and the smoothing noise")
    threads: int = arg(1, "torch CPU threads", minimum=1)


def actor_loss(q: torch.Tensor, policy_action: torch.Tensor, data_action: torch.Tensor, alpha: float) -> torch.Tensor:
    """Fujimoto & Gu (2021): -lambda mean Q(s, pi(s)) + mean (pi(s) - a)^2, lambda = alpha / mean|Q(s, pi(s))|.
    lambda is a constant of the step (no gradient flows through its denominator), as in the
    paper's code. The squared error is over every action dimension, in [-1, 1] units of the box."""
    lam = alpha / q.abs().mean().detach()
    return -lam * q.mean() + F.mse_loss(policy_action, data_action)


def fit_state_normalisation(nets, state: torch.Tensor, eps: float) -> None:
    """Fujimoto & Gu's s <- (s - mean) / (std + eps), per frame and dimension of the stack."""
    mean, std = state.mean(0), state.std(0) + eps
    for net in nets:
        net.state_mean.copy_(mean)
        net.state_std.copy_(std)


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    metadata, data, counts = load_experience(args.data)
    if not metadata["action_space"].startswith("box:"):
        raise ValueError(f"TD3+BC needs a box action space, the data has {metadata['action_space']}; use cql")
    action_dim, low, high = parse_box(metadata["action_space"])
    steps, eval_every, eval_episodes = budget(metadata, args.steps, args.eval_every, args.eval_episodes)
    n = len(data["state"])
    print(f"{counts['observed']} observed + {counts['generated']} generated transitions "
          f"from {len(args.data)} file(s); {steps} steps, evaluation every {eval_every} on {eval_episodes} episodes")

    shape = (int(metadata["stack_len"]), int(metadata["state_dim"]), action_dim, low, high)
    actor = Actor(*shape, hidden=args.hidden)
    critics = nn.ModuleList([Critic(*shape, hidden=args.hidden) for _ in range(2)])
    fit_state_normalisation((actor, *critics), data["state"], args.state_eps)
    actor_target, critics_target = copy.deepcopy(actor), copy.deepcopy(critics)
    actor_optimiser = torch.optim.Adam(actor.parameters(), lr=args.lr, betas=args.betas)
    critic_optimiser = torch.optim.Adam(critics.parameters(), lr=args.lr, betas=args.betas)
    unit = lambda a: (a - actor.action_bias) / actor.action_scale  # box -> [-1, 1]

    @torch.no_grad()
    def act(states: np.ndarray) -> np.ndarray:
        return actor(torch.from_numpy(states)).numpy()

    sample = state_sample(data["state"], args.seed)
    log, losses, q_means, start = EvalLog(out), [], [], time.time()
    for step in tqdm(range(1, steps + 1), desc="train TD3+BC", unit="step"):
        idx = torch.randint(n, (args.batch_size,))
        b = {k: v[idx] for k, v in data.items()}
        with torch.no_grad():  # TD3's target: smoothed target action, the smaller of two target critics
            noise = (torch.randn_like(b["action"]) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
            next_action = (actor_target(b["next_state"]) + noise * actor.action_scale).clamp(low, high)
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
            policy_action = actor(b["state"])
            a_loss = actor_loss(critics[0](b["state"], policy_action), unit(policy_action), unit(b["action"]),
                                args.alpha)
            actor_optimiser.zero_grad(set_to_none=True)
            a_loss.backward()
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
    log.close(f"TD3+BC on {metadata['env']}")
    print(f"final return {evaluation['mean']:.4g} ± {evaluation['std']:.3g} over {eval_episodes} episodes; "
          f"checkpoint {out / CHECKPOINT}, log {log.csv_path}, plot {log.png_path}")


def load_checkpoint(run_dir: str | os.PathLike) -> tuple[Actor, dict]:
    return td3.load_checkpoint(run_dir, CHECKPOINT)
