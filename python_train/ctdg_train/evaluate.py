"""Evaluate an exported policy (contract §2.2) in its real environment: the Rust library
(`ctdg_infer.Policy`, the engine a controller runs) acts while Gymnasium steps the environment.

The model's metadata names the environment, the observation noise and the stack length, and
the episodes are those of the training runs' evaluations (offline.episode_returns, same seed),
so the return printed here is the one the run logged, computed from the file that ships.
`--random` replaces the policy by uniformly random actions, the reference baseline, on the
same episodes.

    python -m ctdg_train evaluate POLICY.onnx [--episodes N] [--random]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cli import arg, require
from .collect import make_env
from .offline import episode_returns, eval_episodes_for


@dataclass
class Args:
    model: str = arg(help="ONNX policy (contract §2.2)", positional=True)
    episodes: int | None = arg(None, "evaluation episodes; unset: 10, Diabetes 1 000 (as in training)", minimum=1)
    seed: int = arg(10_000, "seeds the episodes (training's --eval-seed)")
    random: bool = arg(False, "act uniformly at random in the action space instead of using the policy")


def returns(model: str, episodes: int | None = None, seed: int = 10_000, random: bool = False) -> np.ndarray:
    ctdg_infer = require("ctdg_infer", "scripts/setup.sh full builds it (docs/PYTHON.md)")
    policy = ctdg_infer.Policy(model)  # refuses a file that is not a policy, with the library's reason
    # The model's `ctdg.*` metadata under the dataset's key names (contract §1.1, §2.3).
    meta = {k.removeprefix("ctdg."): v for k, v in policy.metadata.items()}
    episodes = eval_episodes_for(meta["env"]) if episodes is None else episodes
    if random:
        space = make_env(meta["env"]).action_space
        space.seed(seed)
        act = lambda states: [space.sample() for _ in states]
    else:  # D3QN's argmax, int64 [B], or TD3's box action, float32 [B, A]
        act = policy.act_batch
    return episode_returns(act, meta, episodes, seed)


def main(args: Args) -> None:
    r = returns(args.model, args.episodes, args.seed, args.random)
    who = "random policy" if args.random else args.model
    print(f"{who}: return {r.mean():.6g} ± {r.std():.6g} over {len(r)} episodes "
          f"(min {r.min():.6g}, max {r.max():.6g})")
