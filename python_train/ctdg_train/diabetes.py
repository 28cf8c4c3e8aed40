"""The Diabetes environment: the two-visit treatment study of Daniel et al. (2013), thesis §4.2.2.

One episode is one subject. Exogenous terms, drawn once per subject at reset:
U0 ~ Bernoulli(0.4) (health before the study, never observed), u_L ~ Uniform(0, 1) (drives
anaemia), eps ~ Normal(0, 0.2) (the HbA1c measurement). The state is
[visit, previous action, last measurement], s0 = [0, 0, 0]:

  visit 0, action A0 (drug or not): L1 = 1 if u_L < 0.25 + 0.3 A0 - 0.2 U0 - 0.05 A0 U0 else 0,
           s1 = [1, A0, L1], reward 0
  visit 1, action A1:              Y = 2.5 - 0.5 A0 - 0.75 A1 + 0.2 A0 A1 - U0 + eps,
           s2 = [2, A1, Y], reward 1 / Y (the thesis' return), terminated

Writing L1 as a threshold on u_L makes the SCM explicit: given (U0, u_L, eps) every
counterfactual treatment sequence has exactly one outcome, which is what collect.py records.
Averaged over U0, E[Y(a0, a1)] = 2.1 - 0.5 a0 - 0.75 a1 + 0.2 a0 a1 (thesis Eq. 4.5).
Treating at both visits puts Y's mean at 0.45 for a subject with U0 = 1, so Y can be near 0 or
below: under such a policy the reward 1/Y has no finite mean, and the study reads mean Y and
the median return beside it (study.diabetes_figures).

The Rust crate ports these equations; change them in both places or in neither.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

ENV_ID = "Diabetes-Daniel2013"
DT = 1.0  # one step per visit


def anaemia(a0: int, u0: float, u_l: float) -> float:
    """L1 at visit 1 (thesis §4.2.2, P(L1 = 1 | U0, A0) = 0.25 + 0.3 A0 - 0.2 U0 - 0.05 A0 U0)."""
    return float(u_l < 0.25 + 0.3 * a0 - 0.2 * u0 - 0.05 * a0 * u0)


def hba1c(a0: int, a1: int, u0: float, eps: float) -> float:
    """Y = log HbA1c at visit 2 (thesis §4.2.2)."""
    return 2.5 - 0.5 * a0 - 0.75 * a1 + 0.2 * a0 * a1 - u0 + eps


def behaviour_action(obs: np.ndarray, rng: np.random.Generator) -> int:
    """The study's prescriptions: A0 ~ Bernoulli(0.5), then A1 ~ Bernoulli(0.4 + 0.5 A0 - 0.3 L1
    - 0.4 A0 L1), which depends on anaemia and so makes L1 a time-varying confounder."""
    visit, a0, l1 = obs
    p = 0.5 if visit == 0 else 0.4 + 0.5 * a0 - 0.3 * l1 - 0.4 * a0 * l1
    return int(rng.random() < p)


class DiabetesEnv(gym.Env):
    """Gymnasium-style Diabetes simulator. `state` is the whole Markov state given the subject's
    exogenous terms `exogenous` = [U0, u_L, eps], so saving and restoring it replays a step exactly."""

    metadata = {"render_modes": []}
    observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)
    action_space = gym.spaces.Discrete(2)
    dt = DT

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        rng = self.np_random
        u0 = float(rng.random() < 0.4)
        self.exogenous = np.array([u0, rng.random(), rng.normal(0.0, 0.2)], dtype=np.float32)
        self.state = np.zeros(3, dtype=np.float32)
        return self.state.copy(), {}

    def step(self, action):
        action = int(action)
        visit, previous, _ = self.state
        u0, u_l, eps = (float(x) for x in self.exogenous)
        if visit == 0:
            self.state = np.array([1, action, anaemia(action, u0, u_l)], dtype=np.float32)
            return self.state.copy(), 0.0, False, False, {}
        if visit == 1:
            y = hba1c(int(previous), action, u0, eps)
            self.state = np.array([2, action, y], dtype=np.float32)
            return self.state.copy(), 1.0 / y, True, False, {}
        raise RuntimeError("the subject's study is over (visit 2); call reset()")
