"""The Diabetes simulator (thesis §4.2.2) and its collected ground truth.

The counterfactual means are checked against Eq. 4.5 on thousands of subjects: each subject
yields Y(A0, 0) and Y(A0, 1), one factual and one counterfactual, and A0 is randomised, so the
average over the subjects with A0 = a0 estimates E[Y(a0, a1)] without confounding.
"""

import json

import numpy as np
import pytest

from ctdg_train.diabetes import DiabetesEnv, anaemia, hba1c
from conftest import DIABETES_SUBJECTS, REPO


def expected_y(a0, a1):
    return 2.1 - 0.5 * a0 - 0.75 * a1 + 0.2 * a0 * a1  # Eq. 4.5


def subjects(ds):
    """Per subject (rows of visit 0 and visit 1): actions, exogenous terms, and the outcome of
    every action at each visit, factual or counterfactual, keyed by action."""
    assert (ds.step[0::2] == 0).all() and (ds.step[1::2] == 1).all()
    out = []
    for r0 in range(0, len(ds), 2):
        r1 = r0 + 1
        visit = []
        for row in (r0, r1):
            outcomes = {int(ds.discrete_action[row]): (ds.next_frame[row], ds.reward[row], ds.terminated[row])}
            for j in np.flatnonzero(ds.cf_source == row):
                outcomes[int(ds.cf_discrete_action[j])] = (ds.cf_next_frame[j], ds.cf_reward[j], ds.cf_terminated[j])
            visit.append(outcomes)
        out.append((int(ds.discrete_action[r0]), int(ds.discrete_action[r1]), ds.noise[r0], ds.state[r1, 0], visit))
    return out


def test_metadata(read, diabetes_path):
    ds = read(diabetes_path)
    assert ds.metadata == {"format_version": "1", "env": "Diabetes-Daniel2013", "state_kind": "numeric",
                           "state_dim": "3", "stack_len": "1", "action_space": "discrete:2", "noise": "none",
                           "dt": "1"}
    assert len(ds) == 2 * DIABETES_SUBJECTS and ds.noise.shape == (len(ds), 3)
    assert len(ds.cf_source) == len(ds)  # the other action at every visit
    assert (ds.terminated == (ds.step == 1)).all() and not ds.truncated.any()


def test_equations_step_by_step():
    env = DiabetesEnv()
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs, [0, 0, 0])
    env.exogenous = np.array([1.0, 0.07, -0.1], dtype=np.float32)  # U0 = 1, u_L = 0.07
    obs, reward, terminated, truncated, _ = env.step(0)
    # P(L1 = 1 | A0 = 0, U0 = 1) = 0.05: u_L = 0.07 is above it
    np.testing.assert_array_equal(obs, [1, 0, 0])
    assert (reward, terminated, truncated) == (0.0, False, False)
    obs, reward, terminated, _, _ = env.step(1)
    y = 2.5 - 0.75 - 1.0 + np.float32(-0.1)
    np.testing.assert_allclose(obs, [2, 1, y], rtol=1e-6)
    assert reward == pytest.approx(1 / y) and terminated
    with pytest.raises(RuntimeError, match="over"):
        env.step(0)
    # with A0 = 1 the threshold is 0.25 + 0.3 - 0.2 - 0.05 = 0.3, above u_L = 0.07
    assert anaemia(1, 1.0, 0.07) == 1.0 and anaemia(0, 1.0, 0.07) == 0.0
    assert hba1c(1, 1, 0.0, 0.0) == pytest.approx(1.45)


def test_the_rust_simulators_cases_replay_through_the_python_env():
    """tests/data/diabetes_cases.json, the Rust simulator's fixture (from the NumPy reference of
    tests/data/make_env_fixtures.py), replayed through DiabetesEnv: each subject's recorded
    exogenous terms and actions give its states, rewards and flags. The env keeps the terms as
    float32, so Y and 1/Y agree to a relative 1e-6; L1 is a threshold, and the fixture's cases
    next to it are far enough from it (1e-4) for float32 to keep the same side."""
    cases = json.loads((REPO / "tests/data/diabetes_cases.json").read_text())
    assert len(cases) == 32 and {tuple(c["actions"]) for c in cases} == {(0, 0), (0, 1), (1, 0), (1, 1)}
    assert {c["states"][1][2] for c in cases} == {0.0, 1.0}
    env = DiabetesEnv()
    for i, case in enumerate(cases):
        obs, _ = env.reset(seed=i)
        env.exogenous = np.array([case["u0"], case["u_l"], case["eps"]], dtype=np.float32)
        np.testing.assert_array_equal(obs, case["states"][0])
        for k, action in enumerate(case["actions"]):
            obs, reward, terminated, truncated, _ = env.step(action)
            np.testing.assert_allclose(obs, case["states"][k + 1], rtol=1e-6, err_msg=f"case {i}, step {k}")
            assert reward == pytest.approx(case["rewards"][k], rel=1e-6), (i, k)
            assert (terminated, truncated) == (case["terminated"][k], False), (i, k)


def test_ground_truth_is_exact(read, diabetes_path):
    """Every outcome, factual or not, is the SCM evaluated on the subject's recorded [U0, u_L, eps]."""
    for a0, _, noise, s1, visits in subjects(read(diabetes_path)):
        u0, u_l, eps = map(float, noise)  # the simulator computes in float64 from the float32 terms
        assert u0 in (0.0, 1.0)
        np.testing.assert_array_equal(s1, [1, a0, anaemia(a0, u0, u_l)])
        for a, (frame, reward, terminated) in visits[0].items():
            np.testing.assert_array_equal(frame, [1, a, anaemia(a, u0, u_l)])
            assert reward == 0 and not terminated
        for a, (frame, reward, terminated) in visits[1].items():
            y = hba1c(a0, a, u0, eps)
            np.testing.assert_array_equal(frame, np.array([2, a, y], dtype=np.float32))
            assert reward == np.float32(1 / y) and terminated


def test_exogenous_laws(read, diabetes_path):
    u = read(diabetes_path).noise[0::2]
    n = len(u)
    assert abs(u[:, 0].mean() - 0.4) < 4 * np.sqrt(0.24 / n)
    assert abs(u[:, 1].mean() - 0.5) < 4 * np.sqrt(1 / 12 / n) and u[:, 1].min() >= 0 and u[:, 1].max() < 1
    assert abs(u[:, 2].mean()) < 4 * 0.2 / np.sqrt(n) and abs(u[:, 2].std() - 0.2) < 0.01


def test_counterfactual_means(read, diabetes_path):
    subs = subjects(read(diabetes_path))
    for a0 in (0, 1):
        mine = [visits for first, _, _, _, visits in subs if first == a0]
        # P(L1(a0) = 1) = 0.25 + 0.3 a0 - 0.2 E[U0] - 0.05 a0 E[U0]
        l1 = np.array([v[0][a0][0][2] for v in mine])
        p = 0.25 + 0.3 * a0 - 0.08 - 0.02 * a0
        assert abs(l1.mean() - p) < 4 * np.sqrt(p * (1 - p) / len(l1))
        for a1 in (0, 1):
            y = np.array([v[1][a1][0][2] for v in mine])
            assert abs(y.mean() - expected_y(a0, a1)) < 4 * y.std() / np.sqrt(len(y)), (a0, a1)


def test_behaviour_policy(read, diabetes_path):
    subs = subjects(read(diabetes_path))
    a0 = np.array([s[0] for s in subs])
    assert abs(a0.mean() - 0.5) < 4 * np.sqrt(0.25 / len(a0))
    for first in (0, 1):
        for l1 in (0, 1):
            a1 = np.array([s[1] for s in subs if s[0] == first and s[3][2] == l1])
            p = 0.4 + 0.5 * first - 0.3 * l1 - 0.4 * first * l1
            assert abs(a1.mean() - p) < 4 * np.sqrt(p * (1 - p) / len(a1)), (first, l1)
