"""Offline conservative D3QN for discrete actions: d3qn.py's dueling double DQN with the CQL(H)
regulariser of Kumar et al. (2020, "Conservative Q-Learning for Offline Reinforcement
Learning", Eq. 4).

Offline, a Q-network is never corrected where the data has no action: a DQN's max over
actions picks out exactly the over-estimated ones, which is why plain offline DQN on random
data learns little. CQL(H) adds alpha E_s[log sum_a exp Q(s, a) - Q(s, a_data)]: it pushes
every action's value down (the soft maximum) and the data's action back up, so the learnt Q is
a lower bound off the data and the greedy policy keeps to actions the data supports. The rest
(network, targets, optimiser, thesis §5.4.4 settings) is d3qn.py's; the exported graph is the
same as D3QN's (contract §2.2: `q_values` and the int64 argmax `action`), with `ctdg.algo` `cql`.

    python -m ctdg_train cql --data data.mcap [augmented.mcap ...] --out run_dir [--alpha 1]
    python -m ctdg_train export --run run_dir --out cql.onnx --golden cql.golden.json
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

from . import checkpoint, d3qn
from .cli import arg
from .d3qn import QNetwork
from .dataset import parse_action_space
from .offline import EvalLog, budget, evaluate, load_experience, state_sample

CHECKPOINT = "cql.pt"


@dataclass
class Args:
    data: tuple[str, ...] = arg(help="MCAP datasets with a discrete action space; augmented files "
                                     "(ctdg-infer augment) add their generated transitions")
    out: str = arg(help="run directory: checkpoint, CSV log and plot")
    alpha: float = arg(1.0, "weight of the CQL(H) term against the TD loss (Kumar et al. tune it per dataset; "
                            "1 weighs the two alike)")
    steps: int | None = arg(None, "gradient steps; unset: the thesis' count for the env "
                                  "(§5.4.4: Acrobot 1 000, Diabetes 8 000)", minimum=1)
    batch_size: int = arg(256, "transitions per step (thesis §5.4.4: 256)", minimum=1)
    gamma: float = arg(0.99, "discount factor (thesis §5.4.4: 0.99)")
    lr: float = arg(1e-4, "Adam learning rate (thesis §5.4.4: 1e-4)")
    betas: tuple[float, float] = arg((0.0, 0.9), "Adam betas (thesis §5.4.4: 0.0, 0.9)")
    tau: float = arg(0.005, "soft target update, target <- tau online + (1 - tau) target, every step "
                            "(thesis §5.4.4's 'decay factor tau = 0.005', as in d3qn)")
    hidden: tuple[int, ...] = arg((32, 64, 128, 128), "hidden layer widths (thesis §5.3.3)")
    max_grad_norm: float = arg(10.0, "gradient norm clip (Wang et al., 2016, §4.2)")
    eval_every: int | None = arg(None, "steps between evaluations; unset: a tenth of the steps", minimum=1)
    eval_episodes: int | None = arg(None, "episodes per evaluation; unset: 10, Diabetes 1 000 (offline.py)", minimum=1)
    eval_seed: int = arg(10_000, "seeds the evaluation episodes (the same ones at every evaluation)")
    seed: int = arg(0, "seeds the initialisation and the minibatches")
    threads: int = arg(1, "torch CPU threads", minimum=1)


def cql_loss(q_values: torch.Tensor, action: torch.Tensor, target: torch.Tensor, alpha: float) -> torch.Tensor:
    """Kumar et al. (2020) Eq. 4, CQL(H), on a D3QN: the base TD loss of Q(s, a_data) against
    `target` (d3qn's Huber loss) plus alpha mean_s[logsumexp_a Q(s, a) - Q(s, a_data)].
    `q_values` [B, n_actions], `action` [B] int64, `target` [B]."""
    q_taken = q_values.gather(1, action[:, None]).squeeze(1)
    penalty = (torch.logsumexp(q_values, dim=1) - q_taken).mean()
    return F.smooth_l1_loss(q_taken, target) + alpha * penalty


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    metadata, data, counts = load_experience(args.data)
    kind, n_actions = parse_action_space(metadata["action_space"])
    if kind != "discrete":
        raise ValueError(f"CQL needs a discrete action space, the data has {metadata['action_space']}; use td3bc")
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
    for step in tqdm(range(1, steps + 1), desc="train CQL", unit="step"):
        idx = torch.randint(n, (args.batch_size,))
        b = {k: v[idx] for k, v in data.items()}
        with torch.no_grad():  # double Q, as in d3qn: the online net chooses, the target net values
            next_action = q(b["next_state"]).argmax(1, keepdim=True)
            next_q = q_target(b["next_state"]).gather(1, next_action).squeeze(1)
            target = b["reward"] + args.gamma * (1 - b["terminated"]) * next_q
        q_values = q(b["state"])
        loss = cql_loss(q_values, b["discrete_action"], target, args.alpha)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(q.parameters(), args.max_grad_norm)
        optimiser.step()
        with torch.no_grad():
            for p, p_target in zip(q.parameters(), q_target.parameters()):
                p_target.lerp_(p, args.tau)
        losses.append(loss.item())
        q_means.append(q_values.gather(1, b["discrete_action"][:, None]).mean().item())
        if step % eval_every and step != steps:
            continue
        evaluation = evaluate(greedy, metadata, eval_episodes, args.eval_seed, step, log, losses, q_means, start)
        losses, q_means = [], []
        checkpoint.save(out / CHECKPOINT, q, args, dataset_metadata=metadata, eval=evaluation, counts=counts,
                        sample=sample)
    log.close(f"CQL (D3QN) on {metadata['env']}")
    print(f"final return {evaluation['mean']:.4g} ± {evaluation['std']:.3g} over {eval_episodes} episodes; "
          f"checkpoint {out / CHECKPOINT}, log {log.csv_path}, plot {log.png_path}")


def load_checkpoint(run_dir: str | os.PathLike) -> tuple[QNetwork, dict]:
    return d3qn.load_checkpoint(run_dir, CHECKPOINT)
