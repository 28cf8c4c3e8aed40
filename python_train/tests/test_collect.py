"""Collected ground truth, checked against Gymnasium replaying the run on its own (Acrobot,
HalfCheetah, Ant; Diabetes has test_diabetes.py).

The replay re-seeds a fresh Acrobot-v1 exactly as the collector does, steps the recorded
actions, and for each transition copies the simulator state into a second, separate environment
to step every other action there: an implementation independent of the collector's
save-step-restore loop. Frames must equal Gymnasium's observation plus the recorded noise u_{t+1}.
"""

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from ctdg_train.dataset import read_dataset
from conftest import MUJOCO_TRANSITIONS, SEED, TRANSITIONS


def test_metadata(dataset_path):
    ds = read_dataset(dataset_path)
    assert ds.metadata == {"format_version": "1", "env": "Acrobot-v1", "state_kind": "numeric",
                           "state_dim": "6", "stack_len": "2", "action_space": "discrete:3",
                           "noise": "observation:normal:0.01:1.0", "dt": "0.2"}
    assert len(ds) == TRANSITIONS and list(ds.index) == list(range(TRANSITIONS))
    assert ds.state.shape == (TRANSITIONS, 2, 6) and ds.noise.shape == (TRANSITIONS, 6)
    assert len(ds.cf_source) == 2 * TRANSITIONS  # both other actions, every transition


def test_noise_is_the_configured_gaussian(dataset_path):
    u = read_dataset(dataset_path).noise
    # 7200 draws of Normal(0.01, 1): the sample mean is within 4 standard errors of 0.01
    assert abs(u.mean() - 0.01) < 4 / np.sqrt(u.size)
    assert abs(u.std() - 1.0) < 0.05


def test_ground_truth_matches_independent_replay(dataset_path):
    ds = read_dataset(dataset_path)
    env, other = gym.make("Acrobot-v1"), gym.make("Acrobot-v1")
    env.reset(seed=SEED)
    other.reset(seed=SEED + 1)
    for row in range(len(ds)):
        if row > 0 and ds.step[row] == 0:
            assert ds.terminated[row - 1] or ds.truncated[row - 1]
            env.reset()
        u = ds.noise[row]
        if ds.step[row] == 0:  # padded by repeating the first frame
            np.testing.assert_array_equal(ds.state[row][0], ds.state[row][1])
        else:  # the stack shifts by one frame
            np.testing.assert_array_equal(ds.state[row][-1], ds.next_frame[row - 1])
            np.testing.assert_array_equal(ds.state[row][:-1], ds.state[row - 1][1:])
        a = ds.discrete_action[row]
        cf_rows = np.flatnonzero(ds.cf_source == row)
        assert sorted(ds.cf_discrete_action[cf_rows]) == sorted(set(range(3)) - {a})
        for j in cf_rows:
            other.unwrapped.state = np.array(env.unwrapped.state, copy=True)
            obs, reward, terminated, _, _ = other.step(int(ds.cf_discrete_action[j]))
            np.testing.assert_array_equal(ds.cf_next_frame[j], obs + u)
            assert ds.cf_reward[j] == reward and ds.cf_terminated[j] == terminated
        obs, reward, terminated, truncated, _ = env.step(int(a))
        np.testing.assert_array_equal(ds.next_frame[row], obs + u)
        assert ds.reward[row] == reward
        assert (ds.terminated[row], ds.truncated[row]) == (terminated, truncated)
    assert ds.truncated.sum() == 2  # two 500-step episodes ended by the time limit


def test_counterfactuals_differ_from_the_factual_outcome(dataset_path):
    """Guards against the ground truth collapsing onto the factual step (e.g. a missed restore)."""
    ds = read_dataset(dataset_path)
    offset = np.abs(ds.cf_next_frame - ds.next_frame[ds.cf_source])
    assert (offset[:, 5].mean() > 0.1) and (offset.max(axis=1) > 0).mean() > 0.99


@pytest.mark.parametrize("env_name, env_id, state_dim, action_dim", [
    ("halfcheetah", "HalfCheetah-v5", 17, 6), ("ant", "Ant-v5", 105, 8)])
def test_mujoco_ground_truth_matches_restored_simulator(mujoco_path, env_name, env_id, state_dim, action_dim):
    """A replay steps the recorded actions in a fresh env seeded like the collector's, so its
    trajectory must be the recorded one exactly (the counterfactual steps must not disturb the
    factual run). Each counterfactual is checked in a second env: the replay's simulator state
    copied into it, then the counterfactual action stepped."""
    ds = read_dataset(mujoco_path(env_name))
    assert ds.metadata == {"format_version": "1", "env": env_id, "state_kind": "numeric",
                           "state_dim": str(state_dim), "stack_len": "4", "action_space": f"box:{action_dim}:-1:1",
                           "noise": "observation:normal:0.01:1.0", "dt": "0.05"}
    assert ds.state.shape == (MUJOCO_TRANSITIONS, 4, state_dim) and ds.action.shape == (MUJOCO_TRANSITIONS, action_dim)
    assert len(ds.cf_source) == 3 * MUJOCO_TRANSITIONS  # K = 3 by default
    assert np.abs(ds.action).max() <= 1 and np.abs(ds.cf_action).max() <= 1
    env, other = gym.make(env_id), gym.make(env_id)
    env.reset(seed=SEED)
    other.reset(seed=SEED + 1)
    sim, cf_sim = env.unwrapped, other.unwrapped
    for row in range(len(ds)):
        if row > 0 and ds.step[row] == 0:
            assert ds.terminated[row - 1] or ds.truncated[row - 1]
            env.reset()
        u = ds.noise[row]
        if ds.step[row] > 0:
            np.testing.assert_array_equal(ds.state[row][-1], ds.next_frame[row - 1])
        cf_rows = np.flatnonzero(ds.cf_source == row)
        for j in cf_rows:
            mujoco.mj_copyData(cf_sim.data, cf_sim.model, sim.data)
            obs, reward, terminated, _, _ = cf_sim.step(ds.cf_action[j])
            np.testing.assert_array_equal(ds.cf_next_frame[j], (obs + u).astype(np.float32))
            assert ds.cf_reward[j] == np.float32(reward) and ds.cf_terminated[j] == terminated
        obs, reward, terminated, truncated, _ = env.step(ds.action[row])
        np.testing.assert_array_equal(ds.next_frame[row], (obs + u).astype(np.float32))
        assert ds.reward[row] == np.float32(reward)
        assert (ds.terminated[row], ds.truncated[row]) == (terminated, truncated)
    # the counterfactual actions are other actions, with other outcomes
    assert (np.abs(ds.cf_next_frame - ds.next_frame[ds.cf_source]).max(axis=1) > 0).all()


def collection_metadata(path):
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        return next(m.metadata for m in make_reader(f).iter_metadata() if m.name == "ctdg.collection")


def replayed_actions(ds, seed: int, rule_share: float):
    """The behaviour actions the collector must have drawn, re-derived from its seed: its rng
    draws the first frame's noise, then per step (rule or not with probability `rule_share`,
    only when it is not 0) an action and the noise u_{t+1}, and the first frame's noise again
    after each reset. The rule reads a separate Acrobot replaying the recorded run. Returns
    the actions and which of them the rule chose."""
    env = gym.make("Acrobot-v1")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rng.normal(size=6)
    actions, by_rule = [], []
    for row in range(len(ds)):
        if row > 0 and ds.step[row] == 0:
            env.reset()
            rng.normal(size=6)
        rule = bool(rule_share) and rng.random() < rule_share
        a = (2 if env.unwrapped.state[3] > 0 else 0) if rule else int(rng.integers(3))
        rng.normal(size=6)
        env.step(int(ds.discrete_action[row]))
        actions.append(a)
        by_rule.append(rule)
    return np.array(actions), np.array(by_rule)


def test_default_behaviour_is_the_uniform_one(dataset_path):
    meta = collection_metadata(dataset_path)
    assert meta["behaviour_policy"] == "uniform random" and "behaviour" not in meta
    ds = read_dataset(dataset_path)
    actions, by_rule = replayed_actions(ds, SEED, 0.0)
    assert not by_rule.any()
    np.testing.assert_array_equal(ds.discrete_action, actions)


def test_mixed_behaviour_takes_the_energy_pumping_rule_with_its_probability(tmp_path):
    from ctdg_train.__main__ import main as cli
    path = tmp_path / "mixed.mcap"
    cli(["collect", "--transitions", "1500", "--seed", "5", "--behaviour", "mixed:0.3", "--out", str(path)])
    meta = collection_metadata(path)
    assert meta["behaviour"] == "mixed:0.3"
    assert meta["behaviour_policy"] == ("mixed: with probability 0.3 the energy-pumping rule "
                                        "a = 2 if dtheta2 > 0 else 0, else uniform random")
    ds = read_dataset(path)
    actions, by_rule = replayed_actions(ds, 5, 0.3)
    np.testing.assert_array_equal(ds.discrete_action, actions)
    # 1500 Bernoulli(0.3) draws: std 0.012
    assert abs(by_rule.mean() - 0.3) < 0.05
    # the rule never takes action 1 (no torque); uniform steps take each action about a third of the time
    assert set(ds.discrete_action[by_rule]) <= {0, 2}
    assert abs((ds.discrete_action[~by_rule] == 1).mean() - 1 / 3) < 0.05
    # the ground truth is unchanged by the behaviour: every other action, every transition
    assert len(ds.cf_source) == 2 * len(ds)


@pytest.mark.parametrize("flags, message", [
    (["--behaviour", "mixed:0.3", "--env", "halfcheetah"], "the energy-pumping rule is Acrobot's, not halfcheetah's"),
    (["--behaviour", "mixed:1.5"], "expected `uniform` or `mixed:P` with P in \\[0, 1\\]"),
    (["--behaviour", "greedy"], "expected `uniform` or `mixed:P`"),
])
def test_behaviour_refuses_what_it_cannot_do(tmp_path, flags, message):
    from ctdg_train.__main__ import main as cli
    with pytest.raises(ValueError, match=message):
        cli(["collect", "--transitions", "10", "--out", str(tmp_path / "x.mcap"), *flags])
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize("argv, message", [
    (["collect", "--seed", "-1", "--out", "x.mcap"], "argument --seed: -1 is below 0"),
    (["collect", "--counterfactuals", "-1", "--out", "x.mcap"], "argument --counterfactuals: -1 is below 0"),
    (["subset", "--data", "x.mcap", "--transitions", "5", "--seed", "-2", "--out", "y.mcap"], "--seed: -2 is below 0"),
    (["strips", "x.mcap", "--out", "x.png", "--rows", "0"], "argument --rows: 0 is below 1"),
    (["strips", "x.mcap", "--out", "x.png", "--scale", "0"], "argument --scale: 0 is below 1"),
    (["d3qn", "--data", "x.mcap", "--out", "run", "--eval-seed", "-1"], "argument --eval-seed: -1 is below 0"),
    # counts of work: 0 used to reach a loop and end in a ZeroDivisionError or an unbound name
    (["d3qn", "--data", "x.mcap", "--out", "run", "--eval-every", "0"], "argument --eval-every: 0 is below 1"),
    (["wre-ctdg", "--data", "x.mcap", "--out", "run", "--iterations", "0"], "argument --iterations: 0 is below 1"),
    (["wre-ctdg", "--data", "x.mcap", "--out", "run", "--noise-dim", "0"], "argument --noise-dim: 0 is below 1"),
    (["train", "--data", "x.mcap", "--out", "run", "--batch-size", "0"], "argument --batch-size: 0 is below 1"),
    (["validate", "m.onnx", "x.mcap", "--batch-size", "0"], "argument --batch-size: 0 is below 1"),
    (["suite", "--out", "runs", "--test-transitions", "0"], "argument --test-transitions: 0 is below 1"),
])
def test_numbers_below_a_flags_least_value_are_refused_as_the_command_line_is_read(argv, message, capsys):
    """By argparse, naming the flag, before any file is opened: seeds are never negative."""
    from ctdg_train.__main__ import main as cli

    with pytest.raises(SystemExit) as exit:
        cli(argv)
    assert exit.value.code == 2 and message in capsys.readouterr().err
