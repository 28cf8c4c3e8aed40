"""Collect observed transitions and their ground-truth counterfactuals (S-CTDG training data).

Thesis §4.2: a Gaussian noise Normal(0.01, 1) is applied on the state at each time step; §5.4.1:
a uniformly random behaviour policy, and per environment the dataset size and the stack of N_S
frames (Acrobot 20 000 and 2, Half Cheetah and Ant 50 000 and 4, Diabetes 100 and 1). S-CTDG
(§4.3.2) assumes the noise is known while collecting, so for each step we also record what
OTHER actions would have produced under the same noise draw u_{t+1}: we save the simulator's
internal state, step each other action from it, and restore it before stepping the real action.
The noise is observation noise: the agent sees frame = obs + u, the simulator state itself is
untouched, so the shared u is exactly the exogenous variable of the SCM.

Discrete spaces get every other action; box spaces get --counterfactuals actions drawn
uniformly in the box. Diabetes (diabetes.py) is different: its observations are exact (noise
`none`), its exogenous terms are the subject's [U0, u_L, eps], recorded in `noise`, and its
behaviour policy is the study's prescription rule rather than a uniform one.

On Acrobot, `--behaviour mixed:P` takes a share P of the actions from an energy-pumping rule
instead: uniformly random torques almost never swing the tip to the goal, so such data holds no
termination and no reward but -1, and no offline learner can do better than random on it.

`--render SIZE` makes image states (thesis §4.3, §5.4.1: 128x128; 64x64 for CPU work): every
state, factual or counterfactual, is the env's `rgb_array` render resized to SIZE x SIZE,
stored as PNG on `/ctdg/frames` (frames.py) and named by id. The thesis puts its Gaussian noise
on the state (§4.2) and says nothing of images; here that noise is observation noise that the
simulator never sees, so a render, which draws the simulator's state, carries none of it, and
an image dataset is declared `noise none`. A careful reading rather than a pixel noise of std 1
on values in [0, 1], which would drown the frame.
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from . import ctdg_pb2, diabetes
from .cli import arg
from .dataset import DatasetWriter, check_output
from .frames import encode_png, render


@dataclass(frozen=True)
class EnvSetting:
    id: str
    transitions: int  # thesis §5.4.1
    stack_len: int    # thesis §5.4.1


ENVS = {
    "acrobot": EnvSetting("Acrobot-v1", 20_000, 2),
    "halfcheetah": EnvSetting("HalfCheetah-v5", 50_000, 4),
    "ant": EnvSetting("Ant-v5", 50_000, 4),
    "diabetes": EnvSetting(diabetes.ENV_ID, 100, 1),
}


@dataclass
class Args:
    out: str = arg(help="MCAP file to write")
    env: str = arg("acrobot", "environment", choices=sorted(ENVS))
    transitions: int | None = arg(None, "observed transitions to record; unset: the thesis' count for "
                                        "the env (§5.4.1: acrobot 20 000, halfcheetah and ant 50 000, diabetes 100)")
    seed: int = arg(0, "seeds the environment, the behaviour policy and the noise")
    stack_len: int | None = arg(None, "N_S, frames in a state; unset: the thesis' value for the env "
                                      "(§5.4.1: acrobot 2, halfcheetah and ant 4, diabetes 1)")
    counterfactuals: int = arg(3, "K, counterfactual actions per transition for box action spaces, "
                                  "drawn uniformly in the box (discrete spaces take every other action)", minimum=0)
    noise_mean: float = arg(0.01, "mean of the Gaussian observation noise (thesis §4.2; not diabetes)")
    noise_std: float = arg(1.0, "std of the Gaussian observation noise (thesis §4.2; not diabetes)")
    behaviour: str = arg("uniform", "behaviour policy (not diabetes): uniform (the thesis, §5.4.1), or, on "
                         "acrobot, mixed:P: with probability P the energy-pumping rule a = 2 if dtheta2 > 0 "
                         "else 0 on the simulator's true state, else uniform (see energy_pumping)")
    render: int | None = arg(None, "image states: render every state as SIZE x SIZE RGB PNG frames (thesis "
                                   "128; 64 for CPU work), noise none; unset: numeric states (not diabetes)")


def parse_behaviour(spec: str, env: str) -> float:
    """The probability of the energy-pumping rule: 0 for `uniform`, P for `mixed:P`."""
    if spec == "uniform":
        return 0.0
    kind, _, p = spec.partition(":")
    try:
        share = float(p)
    except ValueError:
        share = -1.0
    if kind != "mixed" or not 0.0 <= share <= 1.0:
        raise ValueError(f"--behaviour {spec!r}: expected `uniform` or `mixed:P` with P in [0, 1]")
    if env != "acrobot":
        raise ValueError(f"--behaviour {spec}: the energy-pumping rule is Acrobot's, not {env}'s")
    return share


def energy_pumping(sim_state) -> int:
    """Torque in the direction the second joint already turns (+1 as action 2, -1 as action 0):
    it feeds the swing energy, so the tip reaches the goal height, which a uniformly random
    policy almost never does. Read from the simulator's true state [θ1, θ2, dθ1, dθ2], not the
    noisy observation, so it is the same rule whatever the noise."""
    return 2 if sim_state[3] > 0 else 0


def make_env(env_id: str, render: int | None = None) -> gym.Env:
    """A Gymnasium environment by id, the Diabetes simulator included (used for evaluation too);
    with `render`, one that renders `rgb_array` frames (MuJoCo's straight at that size)."""
    if env_id == diabetes.ENV_ID:
        return diabetes.DiabetesEnv()
    if render is None:
        return gym.make(env_id)
    # Headless: pygame (classic control) draws without a display, MuJoCo through EGL.
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("MUJOCO_GL", "egl")
    size = {"width": render, "height": render} if env_id.split("-")[0] in ("HalfCheetah", "Ant") else {}
    return gym.make(env_id, render_mode="rgb_array", **size)


def noise_spec(args: Args) -> str:
    if args.env == "diabetes" or args.render:
        return "none"
    return f"observation:normal:{args.noise_mean}:{args.noise_std}"


def action_space_spec(space: gym.Space) -> str:
    if isinstance(space, gym.spaces.Discrete):
        return f"discrete:{int(space.n)}"
    low, high = float(space.low.min()), float(space.high.max())
    if not (np.all(space.low == low) and np.all(space.high == high)):
        raise ValueError(f"the contract's box has one low and one high for every dimension, got {space}")
    return f"box:{space.shape[0]}:{low:g}:{high:g}"


class Snapshot:
    """Saves and restores everything the simulator's next step reads.

    Classic control and Diabetes keep it in `state`. MuJoCo keeps qpos and qvel, which
    `set_state` restores, but a step also reads more of its MjData: the constraint solver's warm
    start (without it the factual step would depend on which counterfactual was stepped last)
    and, on Ant, body positions that a plain step leaves from its last substep while `set_state`
    refreshes them (python_train/README.md, Design notes, has what each changes). So we copy the
    whole MjData, which restores qpos and qvel with all of it, and the factual run stays exactly
    the one Gymnasium makes without us.
    """

    def __init__(self, sim):
        self.sim = sim
        self.mujoco = hasattr(sim, "model")
        if self.mujoco:
            import mujoco  # only the MuJoCo envs need it
            self._copy = mujoco.mj_copyData
            self._saved = mujoco.MjData(sim.model)

    def save(self) -> None:
        if self.mujoco:
            self._copy(self._saved, self.sim.model, self.sim.data)
        else:
            self._saved = np.array(self.sim.state, copy=True)

    def restore(self) -> None:
        if self.mujoco:
            self._copy(self.sim.data, self.sim.model, self._saved)
        else:
            self.sim.state = self._saved.copy()


def main(args: Args) -> None:
    check_output(args.out)
    setting = ENVS[args.env]
    transitions = setting.transitions if args.transitions is None else args.transitions
    stack_len = setting.stack_len if args.stack_len is None else args.stack_len
    if transitions < 1 or stack_len < 1:
        raise ValueError(f"--transitions is {transitions} and --stack-len {stack_len}: both must be at least 1")
    if args.render is not None and (args.env == "diabetes" or not 8 <= args.render <= 1024):
        raise ValueError(f"--render {args.render}: diabetes has no images, and a frame is 8 to 1024 pixels wide")
    env = make_env(setting.id, args.render)
    sim = env.unwrapped
    space = env.action_space
    discrete = isinstance(space, gym.spaces.Discrete)
    state_dim = int(env.observation_space.shape[0])
    exact = args.env == "diabetes"
    images = args.render is not None
    snapshot = Snapshot(sim)
    rng = np.random.default_rng(args.seed)
    rule_share = parse_behaviour(args.behaviour, args.env)

    def draw_noise() -> np.ndarray:
        if exact or images:
            return np.zeros(state_dim, dtype=np.float32)
        return rng.normal(args.noise_mean, args.noise_std, size=state_dim).astype(np.float32)

    def behaviour(obs) -> int | np.ndarray:
        if exact:
            return diabetes.behaviour_action(obs, rng)
        # `uniform` draws nothing more, so its datasets are those collected before the flag existed
        if rule_share and rng.random() < rule_share:
            return energy_pumping(sim.state)
        if discrete:
            return int(rng.integers(int(space.n)))
        return rng.uniform(space.low, space.high).astype(np.float32)

    def other_actions(action) -> list:
        if discrete:
            return [a for a in range(int(space.n)) if a != action]
        return [rng.uniform(space.low, space.high).astype(np.float32) for _ in range(args.counterfactuals)]

    frame_ids = iter(range(2**63))

    def frame(obs, log_time: int) -> dict:
        """The state's fields of one frame: its noisy values, or, for images, the id of its render,
        written now (before the transition that names it)."""
        if not images:
            return {"next_frame": obs}
        frame_id = next(frame_ids)
        writer.write_frame(frame_id, encode_png(render(sim, args.render)), log_time)
        return {"next_frame_id": frame_id}

    def outcome_message(action, next_frame: dict, reward, terminated) -> ctdg_pb2.Outcome:
        if discrete:
            return ctdg_pb2.Outcome(discrete_action=action, reward=reward, terminated=terminated, **next_frame)
        return ctdg_pb2.Outcome(action=action, reward=reward, terminated=terminated, **next_frame)

    shape = ({"state_kind": "image", "image_shape": f"3,{args.render},{args.render}"} if images
             else {"state_kind": "numeric", "state_dim": str(state_dim)})
    metadata = {
        "env": setting.id, **shape,
        "stack_len": str(stack_len), "action_space": action_space_spec(space),
        "noise": noise_spec(args), "dt": f"{sim.dt:g}",
    }
    dt_ns = round(sim.dt * 1e9)
    with DatasetWriter(args.out, metadata) as writer:
        writer.add_metadata("ctdg.collection", {
            "tool": "ctdg_train.collect", "seed": str(args.seed),
            "behaviour_policy": ("Daniel et al. (2013) prescriptions" if exact else "uniform random" if not rule_share
                                 else f"mixed: with probability {rule_share:g} the energy-pumping rule "
                                      f"a = 2 if dtheta2 > 0 else 0, else uniform random"),
            **({"behaviour": args.behaviour} if args.behaviour != "uniform" else {}),
            "transitions": str(transitions),
            **({} if discrete else {"counterfactuals_per_transition": str(args.counterfactuals)}),
        })
        def first_frame(obs, index: int) -> deque:
            # Episode start: the stack is padded by repeating the first (noisy) frame.
            first = frame(obs + draw_noise(), index * dt_ns)
            return deque([first] * stack_len, maxlen=stack_len)

        def state(stack: deque) -> dict:
            if images:
                return {"state_frames": [f["next_frame_id"] for f in stack]}
            return {"state": np.concatenate([f["next_frame"] for f in stack])}

        obs, _ = env.reset(seed=args.seed)
        stack = first_frame(obs, 0)
        episode, step = 0, 0
        for index in tqdm(range(transitions), desc="collect", unit="transition"):
            action = behaviour(obs)
            u = draw_noise()  # u_{t+1}, shared by the factual step and every counterfactual one
            log_time = (index + 1) * dt_ns  # of s_{t+1}, as DatasetWriter.write stamps the transition
            snapshot.save()
            outcomes = []
            for cf_action in other_actions(action):
                snapshot.restore()
                # Step the bare simulator: the TimeLimit wrapper must count only the real step.
                cf_obs, cf_reward, cf_terminated, _, _ = sim.step(cf_action)
                outcomes.append(outcome_message(cf_action, frame(cf_obs + u, log_time), cf_reward, cf_terminated))
            snapshot.restore()
            obs, reward, terminated, truncated, _ = env.step(action)
            next_frame = frame(obs + u, log_time)
            writer.write(ctdg_pb2.Transition(
                index=index, episode=episode, step=step, **state(stack), **next_frame,
                reward=reward, terminated=terminated, truncated=truncated,
                noise=sim.exogenous if exact else [] if images else u, counterfactuals=outcomes, origin=ctdg_pb2.OBSERVED,
                **({"discrete_action": action} if discrete else {"action": action}),
            ))
            if terminated or truncated:
                obs, _ = env.reset()
                stack = first_frame(obs, index + 1)
                episode, step = episode + 1, 0
            else:
                stack.append(next_frame)
                step += 1
    env.close()
