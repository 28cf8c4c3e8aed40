"""What the offline RL algorithms (d3qn.py, td3.py, td3bc.py, cql.py) share: experience read
from datasets, evaluation episodes in the real environment, the run's budget and the
evaluation log.

Offline (thesis §3.2.1): the agent never acts while it learns; it samples minibatches from a
fixed set of transitions, the observed ones of one or several MCAP files plus, in files written
by `ctdg-infer augment`, the generated ones of `/ctdg/counterfactuals` (contract §1.4). Only the
periodic evaluation touches the environment, and it sees what the dataset saw: the same
observation noise (metadata `noise`) and the same stack of N_S frames.
"""

from __future__ import annotations

import csv
import hashlib
import time
from collections import deque
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from .checkpoint import read_log
from .collect import make_env
from .dataset import read_dataset

# Thesis §5.4.4: "Number of training steps: 1'000 for Acrobot, 2'000 for Half Cheetah, 3'000 for
# Ant, 8'000 for Diabetes".
TRAINING_STEPS = {"Acrobot-v1": 1_000, "HalfCheetah-v5": 2_000, "Ant-v5": 3_000, "Diabetes-Daniel2013": 8_000}
# A Diabetes episode is one subject's two decisions, and its return 1/Y varies widely across
# subjects: 10 episodes cannot tell policies apart (python_train/README.md, Design notes).
EVAL_EPISODES = {"Diabetes-Daniel2013": 1_000}
DEFAULT_EVAL_EPISODES = 10
# Files trained on together must agree on these, or their states and actions do not line up.
SHARED_KEYS = ("env", "state_kind", "state_dim", "stack_len", "action_space", "noise")


def load_experience(paths) -> tuple[dict[str, str], dict[str, torch.Tensor], dict[str, int]]:
    """All transitions of the datasets as tensors: `state` and `next_state` [N, N_S, D], `action`
    [N, A] (one-hot for discrete spaces), `discrete_action` [N], `reward` [N], `terminated` [N].
    Also the first file's metadata, and how many transitions were observed and generated.

    An augmented file carries its source's observed transitions (D' = copy(D) plus the
    counterfactuals, Algorithms 1 and 2), so files whose observed transitions are the same (a
    dataset and its augmentation, or two augmentations of one dataset) contribute them once;
    files that share only some (a subset and its source) contribute all of theirs.

    Only `terminated` stops bootstrapping: a time-limit truncation is not the end of the task.
    The ground-truth counterfactuals on `/ctdg/transitions` (S-CTDG's training data) are not
    used: an agent trained on them would learn from an oracle, not from the data.
    """
    metadata, parts, counts = None, [], {"observed": 0, "generated": 0}
    holding: dict[str, str] = {}  # digest of a file's observed transitions -> the first file holding them
    for path in paths:
        ds = read_dataset(path)
        if ds.metadata["state_kind"] != "numeric":
            raise ValueError(f"{path}: these agents take numeric states, the dataset has state_kind "
                             f"{ds.metadata['state_kind']}")
        if metadata is None:
            metadata = ds.metadata
        for key in SHARED_KEYS:
            if ds.metadata.get(key) != metadata.get(key):
                raise ValueError(f"{path} has {key} {ds.metadata.get(key)!r} but {paths[0]} has {metadata.get(key)!r}")
        digest = observed_digest(ds)
        shared = digest in holding
        if shared:
            print(f"{path}: its observed transitions are those of {holding[digest]}, counted once")
        holding.setdefault(digest, path)
        for name, t in (("observed", ds), ("generated", ds.generated)):
            if name == "observed" and shared:
                continue
            # s_{t+1} is s_t shifted by one frame plus the new frame (contract §1.2)
            next_state = np.concatenate([t.state[:, 1:], t.next_frame[:, None]], axis=1)
            parts.append({"state": t.state, "next_state": next_state, "action": t.action,
                          "discrete_action": t.discrete_action, "reward": t.reward, "terminated": t.terminated})
            counts[name] += len(t.state)
    data = {k: torch.from_numpy(np.concatenate([p[k] for p in parts])) for k in parts[0]}
    data["terminated"] = data["terminated"].float()
    return metadata, data, counts


def observed_digest(ds) -> str:
    """SHA-256 of a dataset's observed transitions, field by field."""
    h = hashlib.sha256()
    for field in ("index", "episode", "step", "state", "next_frame", "discrete_action", "action", "reward",
                  "terminated", "truncated"):
        h.update(np.ascontiguousarray(getattr(ds, field)).tobytes())
    return h.hexdigest()


def eval_episodes_for(env_id: str) -> int:
    return EVAL_EPISODES.get(env_id, DEFAULT_EVAL_EPISODES)


def default_steps(env_id: str) -> int:
    if env_id not in TRAINING_STEPS:
        raise ValueError(f"no thesis step count for env {env_id!r}; pass --steps")
    return TRAINING_STEPS[env_id]


def budget(metadata: dict[str, str], steps: int | None, eval_every: int | None,
           eval_episodes: int | None) -> tuple[int, int, int]:
    """A run's gradient steps, steps between evaluations and episodes per evaluation: the flags
    where set, else the thesis' steps for the env, a tenth of them, and the env's episodes."""
    steps = default_steps(metadata["env"]) if steps is None else steps
    eval_every = max(1, steps // 10) if eval_every is None else eval_every
    eval_episodes = eval_episodes_for(metadata["env"]) if eval_episodes is None else eval_episodes
    return steps, eval_every, eval_episodes


def state_sample(state: torch.Tensor, seed: int) -> torch.Tensor:
    """64 real training states that travel with a policy's checkpoint: export checks ONNX
    parity and writes its golden file on them without needing the datasets again."""
    return state[torch.randperm(len(state), generator=torch.Generator().manual_seed(seed))[:64]].clone()


def evaluate(act: Callable[[np.ndarray], np.ndarray], metadata: dict[str, str], episodes: int, seed: int,
             step: int, log: "EvalLog", losses: list[float], q_means: list[float], start: float,
             loss_name: str = "loss") -> dict:
    """One periodic evaluation: the returns of `act`, a row of the log (the mean training loss
    and Q since the last one) and a progress line. Returns what the checkpoint records."""
    returns = episode_returns(act, metadata, episodes, seed)
    evaluation = {"step": step, "mean": float(returns.mean()), "std": float(returns.std()), "episodes": episodes}
    log.write(step=step, loss=float(np.mean(losses)), q_mean=float(np.mean(q_means)),
              eval_return_mean=evaluation["mean"], eval_return_std=evaluation["std"],
              eval_return_min=float(returns.min()), eval_return_max=float(returns.max()),
              seconds=time.time() - start)
    tqdm.write(f"step {step}: return {returns.mean():.4g} ± {returns.std():.3g} over {episodes} "
               f"episodes, {loss_name} {np.mean(losses):.4g}")
    return evaluation


def observation_noise(spec: str) -> tuple[float, float]:
    """(mean, std) of the Gaussian observation noise of a `noise` spec (contract §1.1); (0, 0) for `none`."""
    if spec == "none":
        return 0.0, 0.0
    parts = spec.split(":")
    if len(parts) == 4 and parts[:2] == ["observation", "normal"]:
        return float(parts[2]), float(parts[3])
    raise ValueError(f"cannot evaluate under noise {spec!r}: only `none` and `observation:normal:MEAN:STD`")


def episode_returns(act: Callable[[np.ndarray], np.ndarray], metadata: dict[str, str], episodes: int,
                    seed: int) -> np.ndarray:
    """Undiscounted returns of `act` over `episodes` episodes of the dataset's env, observed as
    the dataset was: frame = observation + noise, the stack padded at the start by repeating
    the first frame. The episodes run side by side: `act` maps the states of those still
    running, [B, N_S, D] float32, to B actions. Episode i's env is reset with
    `seed=seed + i` (its initial state; Diabetes' exogenous terms too) and its observation noise
    drawn from `np.random.default_rng([seed, i])`, so every evaluation of a run, and every
    policy, faces the same episodes."""
    mean, std = observation_noise(metadata["noise"])
    stack_len = int(metadata["stack_len"])
    envs = [make_env(metadata["env"]) for _ in range(episodes)]
    rngs = [np.random.default_rng([seed, i]) for i in range(episodes)]

    def frame(i: int, obs: np.ndarray) -> np.ndarray:  # as collect.py draws it
        return (obs + rngs[i].normal(mean, std, size=obs.shape).astype(np.float32)).astype(np.float32)

    stacks = []
    for i, env in enumerate(envs):
        obs, _ = env.reset(seed=seed + i)
        stacks.append(deque([frame(i, obs)] * stack_len, maxlen=stack_len))
    totals, running = np.zeros(episodes), list(range(episodes))
    while running:
        actions = act(np.stack([np.stack(stacks[i]) for i in running]))
        still = []
        for i, action in zip(running, actions):
            obs, reward, terminated, truncated, _ = envs[i].step(action)
            stacks[i].append(frame(i, obs))
            totals[i] += float(reward)
            if not (terminated or truncated):
                still.append(i)
        running = still
    for env in envs:
        env.close()
    return totals


class EvalLog:
    """The CSV log of a training run, one row per evaluation, and its plot."""

    FIELDS = ("step", "loss", "q_mean", "eval_return_mean", "eval_return_std", "eval_return_min",
              "eval_return_max", "seconds")

    def __init__(self, out: Path):
        self.csv_path, self.png_path = out / "log.csv", out / "returns.png"
        self._file = open(self.csv_path, "w", newline="")
        self._csv = csv.writer(self._file)
        self._csv.writerow(self.FIELDS)

    def write(self, **row) -> None:
        self._csv.writerow([f"{row[k]:.6g}" if isinstance(row[k], float) else row[k] for k in self.FIELDS])
        self._file.flush()

    def close(self, title: str) -> None:
        self._file.close()
        plot_log(self.csv_path, self.png_path, title)


def plot_log(csv_path: Path, png_path: Path, title: str) -> None:
    """Evaluation return (mean +- std over the episodes, and the best episode, the thesis'
    Table 5.3 figure) and training loss against the training step."""
    from .figures import plt, save_figure  # imported here: only the end of a run needs matplotlib

    log = {k: np.array(v) for k, v in read_log(csv_path).items()}
    step, mean, std = log["step"], log["eval_return_mean"], log["eval_return_std"]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    top.plot(step, mean, marker="o", label="mean over episodes")
    top.fill_between(step, mean - std, mean + std, alpha=0.25, label="± std")
    top.plot(step, log["eval_return_max"], linestyle="--", label="best episode")
    top.set_ylabel("evaluation return")
    top.legend()
    top.set_title(title)
    bottom.plot(step, log["loss"])
    bottom.set_ylabel("training loss")
    bottom.set_xlabel("training step")
    fig.tight_layout()
    save_figure(fig, png_path, dpi=100)
