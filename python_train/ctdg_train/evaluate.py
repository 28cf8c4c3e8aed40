"""Evaluate an exported policy (contract §2.2) with ONNX Runtime in its real environment.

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
import onnxruntime as ort

from .cli import arg
from .collect import make_env
from .offline import episode_returns, eval_episodes_for


@dataclass
class Args:
    model: str = arg(help="ONNX policy (contract §2.2)", positional=True)
    episodes: int | None = arg(None, "evaluation episodes; unset: 10, Diabetes 1 000 (as in training)")
    seed: int = arg(10_000, "seeds the episodes (training's --eval-seed)")
    random: bool = arg(False, "act uniformly at random in the action space instead of using the policy")


def policy_metadata(session: ort.InferenceSession) -> dict[str, str]:
    """The model's `ctdg.*` metadata under the dataset's key names (contract §1.1, §2.3)."""
    props = session.get_modelmeta().custom_metadata_map
    if props.get("ctdg.kind") != "policy":
        raise ValueError(f"model ctdg.kind is {props.get('ctdg.kind')!r}, expected 'policy'")
    return {k.removeprefix("ctdg."): v for k, v in props.items()}


def returns(model: str, episodes: int | None = None, seed: int = 10_000, random: bool = False) -> np.ndarray:
    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    meta = policy_metadata(session)
    episodes = eval_episodes_for(meta["env"]) if episodes is None else episodes
    if random:
        space = make_env(meta["env"]).action_space
        space.seed(seed)
        act = lambda states: [space.sample() for _ in states]
    else:  # D3QN's int64 argmax or TD3's box action, [B] or [B, A]
        act = lambda states: session.run(["action"], {"state": states})[0]
    return episode_returns(act, meta, episodes, seed)


def main(args: Args) -> None:
    r = returns(args.model, args.episodes, args.seed, args.random)
    who = "random policy" if args.random else args.model
    print(f"{who}: return {r.mean():.6g} ± {r.std():.6g} over {len(r)} episodes "
          f"(min {r.min():.6g}, max {r.max():.6g})")
