"""Collect observed transitions and their ground-truth counterfactuals (S-CTDG training data).

Thesis §4.2: a Gaussian noise Normal(0.01, 1) is applied on the state at each time step; §5.4.1:
a uniformly random behaviour policy, 20 000 transitions and a stack of N_S = 2 frames for
Acrobot. S-CTDG (§4.3.2) assumes the noise is known while collecting, so for each step we also
record what every OTHER action would have produced under the same noise draw u_{t+1}: we save
the simulator's internal state, step each other action from it, and restore it before stepping
the real action. The noise is observation noise: the agent sees frame = obs + u, the simulator
state itself is untouched, so the shared u is exactly the exogenous variable of the SCM.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from . import ctdg_pb2
from .cli import arg
from .dataset import DatasetWriter

# Environments whose whole simulator state is `env.unwrapped.state` (classic control), so that
# saving and restoring it replays a step exactly. Acrobot draws no randomness inside `step`
# (torque_noise_max = 0), so the restored step is the counterfactual step.
ENVS = {"acrobot": "Acrobot-v1"}


@dataclass
class Args:
    out: str = arg(help="MCAP file to write")
    env: str = arg("acrobot", "environment", choices=sorted(ENVS))
    transitions: int = arg(20_000, "observed transitions to record (thesis §5.4.1: 20 000 for Acrobot)")
    seed: int = arg(0, "seeds the environment, the behaviour policy and the noise")
    stack_len: int = arg(2, "N_S, frames in a state (thesis §5.4.1: 2 for Acrobot)")
    noise_mean: float = arg(0.01, "mean of the Gaussian observation noise (thesis §4.2)")
    noise_std: float = arg(1.0, "std of the Gaussian observation noise (thesis §4.2)")


def noise_spec(args: Args) -> str:
    return f"observation:normal:{args.noise_mean}:{args.noise_std}"


def main(args: Args) -> None:
    env = gym.make(ENVS[args.env])
    sim = env.unwrapped
    n_actions = int(env.action_space.n)
    state_dim = int(env.observation_space.shape[0])
    rng = np.random.default_rng(args.seed)

    def draw_noise() -> np.ndarray:
        return rng.normal(args.noise_mean, args.noise_std, size=state_dim).astype(np.float32)

    metadata = {
        "env": env.spec.id, "state_kind": "numeric", "state_dim": str(state_dim),
        "stack_len": str(args.stack_len), "action_space": f"discrete:{n_actions}",
        "noise": noise_spec(args), "dt": str(sim.dt),
    }
    with DatasetWriter(args.out, metadata) as writer:
        writer.add_metadata("ctdg.collection", {
            "tool": "ctdg_train.collect", "seed": str(args.seed), "behaviour_policy": "uniform random",
            "transitions": str(args.transitions),
        })
        obs, _ = env.reset(seed=args.seed)
        # Episode start: the stack is padded by repeating the first (noisy) frame.
        stack = deque([obs + draw_noise()] * args.stack_len, maxlen=args.stack_len)
        episode, step = 0, 0
        for index in tqdm(range(args.transitions), desc="collect", unit="transition"):
            action = int(rng.integers(n_actions))
            u = draw_noise()  # u_{t+1}, shared by the factual step and every counterfactual one
            saved = np.array(sim.state, copy=True)
            outcomes = []
            for cf_action in range(n_actions):
                if cf_action == action:
                    continue
                sim.state = saved.copy()
                # Step the bare simulator: the TimeLimit wrapper must count only the real step.
                cf_obs, cf_reward, cf_terminated, _, _ = sim.step(cf_action)
                outcomes.append(ctdg_pb2.Outcome(discrete_action=cf_action, next_frame=cf_obs + u,
                                                 reward=cf_reward, terminated=cf_terminated))
            sim.state = saved
            obs, reward, terminated, truncated, _ = env.step(action)
            next_frame = obs + u
            writer.write(ctdg_pb2.Transition(
                index=index, episode=episode, step=step, state=np.concatenate(stack),
                next_frame=next_frame, discrete_action=action, reward=reward,
                terminated=terminated, truncated=truncated, noise=u, counterfactuals=outcomes,
                origin=ctdg_pb2.OBSERVED,
            ))
            if terminated or truncated:
                obs, _ = env.reset()
                stack = deque([obs + draw_noise()] * args.stack_len, maxlen=args.stack_len)
                episode, step = episode + 1, 0
            else:
                stack.append(next_frame)
                step += 1
    env.close()
