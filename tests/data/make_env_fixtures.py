"""Writes the parity fixtures of the native environments (src/envs):

- acrobot_trajectories.json: episodes of Gymnasium's real `Acrobot-v1` (TimeLimit included),
  each with its initial internal state, its actions and, after every step, the internal state,
  the float32 observation, the reward and the terminated/truncated flags. The episodes mix
  seeded resets under random actions (long, some truncated at 500 steps), starts set near the
  goal (they terminate), an energy-pumping controller (terminates after a swing-up) and
  starts at high velocity (they hit the velocity bounds and wrap the angles).
- diabetes_cases.json: subjects of the simulated type-II diabetes study of Daniel et al. (2013)
  with their exogenous terms (U0, u_L, eps) and, for each of the four action sequences, the
  states and rewards of the two-decision MDP, from the reference implementation below (the
  equations of src/envs/diabetes.rs, which the Python collector implements too).

Floats are stored at repr precision: float64 values as Python floats, float32 observations as
their shortest float32 repr. The initial states are also stored exactly, as IEEE-754 bit
patterns: a JSON reader may round a 17-digit number to a neighbouring float (serde_json does
by default), and the Acrobot is chaotic enough to grow that one ulp past 1e-6 in a few steps. Run with the project's venv from the crate root:
    .venv/bin/python tests/data/make_env_fixtures.py
"""
import json
import pathlib

import gymnasium as gym
import numpy as np

HERE = pathlib.Path(__file__).parent


def f32(x) -> float:
    # The shortest repr that reads back as the same float32.
    return float(str(np.float32(x)))


def acrobot_episode(env, name, seed, policy, state=None, max_steps=500):
    """Resets with `seed` (then sets `state` if given) and steps `policy` until the episode
    ends or `max_steps` steps were taken."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    if state is not None:
        env.unwrapped.state = np.array(state, dtype=np.float64)
    episode = {
        "name": name,
        "initial_state": [float(x) for x in env.unwrapped.state],
        "initial_state_bits": [int(b) for b in np.asarray(env.unwrapped.state, np.float64).view(np.uint64)],
        "actions": [], "states": [], "observations": [],
        "rewards": [], "terminated": [], "truncated": [],
    }
    for _ in range(max_steps):
        action = policy(env.unwrapped.state, rng)
        obs, reward, terminated, truncated, _ = env.step(action)
        episode["actions"].append(int(action))
        episode["states"].append([float(x) for x in env.unwrapped.state])
        episode["observations"].append([f32(x) for x in obs])
        episode["rewards"].append(float(reward))
        episode["terminated"].append(bool(terminated))
        episode["truncated"].append(bool(truncated))
        if terminated or truncated:
            break
    return episode


def random_policy(_state, rng):
    return int(rng.integers(3))


def pumping_policy(state, rng):
    # Torque along the second joint's velocity pumps energy in; 10% random actions vary it.
    if rng.random() < 0.1:
        return int(rng.integers(3))
    return 2 if state[3] > 0 else 0


def acrobot_fixture():
    env = gym.make("Acrobot-v1")
    episodes = []
    for seed in range(6):
        episodes.append(acrobot_episode(env, f"random-{seed}", seed, random_policy))
    near_goal = [
        [np.pi - 0.3, 0.2, 1.0, -0.5], [1.5, 0.5, 2.0, 0.0], [2.2, -0.5, 0.0, 2.0],
        [-2.0, 0.3, -1.0, 1.0], [2.0, 0.0, 0.0, 0.0], [np.pi, np.pi / 2, 0.0, 0.0],
    ]
    for k, state in enumerate(near_goal):
        episodes.append(acrobot_episode(env, f"near-goal-{k}", 100 + k, random_policy, state))
    for k in range(4):
        episodes.append(acrobot_episode(env, f"pumping-{k}", 200 + k, pumping_policy))
    fast = [
        [0.0, 0.0, 4 * np.pi, 9 * np.pi], [3.0, -3.0, -12.0, 28.0],
        [-1.0, 2.0, 12.5, -28.2], [0.5, -0.5, -4 * np.pi, -9 * np.pi],
    ]
    for k, state in enumerate(fast):
        episodes.append(acrobot_episode(env, f"fast-{k}", 300 + k, random_policy, state, 120))
    return episodes


def diabetes_reference(u0, u_l, eps, a0, a1):
    """The two-decision MDP of Daniel et al. (2013) as src/envs/diabetes.rs specifies it:
    states s0, s1, s2 ([visit, previous action, last measurement]) and rewards r1, r2."""
    l1 = (u_l < 0.25 + 0.3 * a0 - 0.2 * u0 - 0.05 * a0 * u0).astype(np.float64)
    y = 2.5 - 0.5 * a0 - 0.75 * a1 + 0.2 * a0 * a1 - u0 + eps
    zeros = np.zeros_like(y)
    states = np.stack([
        np.stack([zeros, zeros, zeros], -1),
        np.stack([zeros + 1, a0 + zeros, l1], -1),
        np.stack([zeros + 2, a1 + zeros, y], -1),
    ], 1)
    rewards = np.stack([zeros, 1.0 / y], -1)
    return states, rewards


def diabetes_fixture():
    rng = np.random.default_rng(2013)
    n = 8
    u0 = (rng.random(n) < 0.4).astype(np.float64)
    u_l = rng.uniform(0.0, 1.0, n)
    eps = rng.normal(0.0, 0.2, n)
    # Four subjects next to the L1 thresholds, on either side, so both values of L1 appear
    # for each (U0, A0).
    u0[:4], u_l[:4] = [0.0, 1.0, 1.0, 1.0], [0.2499, 0.0499, 0.0501, 0.3001]
    cases = []
    for a0 in (0, 1):
        for a1 in (0, 1):
            states, rewards = diabetes_reference(u0, u_l, eps, float(a0), float(a1))
            for i in range(n):
                cases.append({
                    "u0": float(u0[i]), "u_l": float(u_l[i]), "eps": float(eps[i]),
                    "actions": [a0, a1],
                    "states": states[i].tolist(), "rewards": rewards[i].tolist(),
                    "terminated": [False, True],
                })
    return cases


def main() -> None:
    episodes = acrobot_fixture()
    (HERE / "acrobot_trajectories.json").write_text(json.dumps(episodes, separators=(",", ":")))
    cases = diabetes_fixture()
    (HERE / "diabetes_cases.json").write_text(json.dumps(cases, separators=(",", ":")))

    for e in episodes:
        s = np.array(e["states"])
        print(f"{e['name']:12} steps {len(e['actions']):3} terminated {e['terminated'][-1]!s:5} "
              f"truncated {e['truncated'][-1]!s:5} "
              f"|w1|=4pi {int(np.sum(np.abs(s[:, 2]) == 4 * np.pi)):3} "
              f"|w2|=9pi {int(np.sum(np.abs(s[:, 3]) == 9 * np.pi)):3} "
              f"wraps {int(np.sum(np.abs(np.diff(s[:, :2], axis=0)) > np.pi))}")
    l1 = {(c["u0"], c["actions"][0], c["states"][1][2]) for c in cases}
    print(f"diabetes: {len(cases)} cases, (U0, A0, L1) seen: {sorted(l1)}")


if __name__ == "__main__":
    main()
