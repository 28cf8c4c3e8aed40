"""minari_io: Minari datasets made by Minari's own DataCollector, imported into the contract,
augmented by ctdg-infer, exported back to Minari and to D4RL's flat layout, and read again with
Minari's loader; and the refusals, which leave no output behind."""

import functools
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

from ctdg_train import ctdg_pb2, minari_io
from ctdg_train.__main__ import main as cli
from ctdg_train.dataset import DatasetWriter, read_dataset
from conftest import REPO, ctdg_infer

minari = pytest.importorskip("minari")

# Two datasets cover both action kinds, both storage backends, terminations and truncations:
# random CartPole episodes terminate within a few dozen steps, Pendulum's never do and are cut.
DATASETS = {"cartpole": ("CartPole-v1", "hdf5"), "pendulum": ("Pendulum-v1", "arrow")}
EPISODES, MAX_STEPS = 4, 40


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory):
    """A datasets root (MINARI_DATASETS_PATH) holding test/<name>-v0 for each of DATASETS."""
    root = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(root))
        for name, (env_id, storage) in DATASETS.items():
            env = minari.DataCollector(gym.make(env_id, max_episode_steps=MAX_STEPS), data_format=storage)
            env.action_space.seed(0)
            for episode in range(EPISODES):
                env.reset(seed=episode)
                done = False
                while not done:
                    _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                    done = terminated or truncated
            env.create_dataset(f"test/{name}-v0", algorithm_name="random", author="ctdg tests",
                               author_email="none", code_permalink="python_train/tests/test_minari.py",
                               description="random policy")
        yield root


@pytest.fixture(scope="module")
def augmented(minari_root, tmp_path_factory):
    """augmented(name, stack): test/<name>-v0 imported with that stack, a dynamics model trained a
    few steps on it and exported (it needs no ground truth, and its optional cf_terminated output
    lets a counterfactual terminate), and the import augmented by ctdg-infer: (imported, augmented)."""
    @functools.cache
    def make(name: str, stack: int):
        out = tmp_path_factory.mktemp(f"{name}-stack{stack}")
        data, run, done = out / "data.mcap", out / "run", out / "augmented.mcap"
        cli(["import-minari", str(minari_root / f"test/{name}-v0"), "--out", str(data), "--stack", str(stack)])
        cli(["dynamics", "--data", str(data), "--out", str(run), "--iterations", "20", "--eval-every", "10",
             "--hidden", "32", "32", "--val-fraction", "0.3"])
        cli(["export", "--run", str(run), "--out", str(run / "dynamics.onnx")])
        augment = subprocess.run([str(ctdg_infer()), "augment", str(run / "dynamics.onnx"), str(data), "-o", str(done),
                                  "--factor", "3", "--seed", "1"], capture_output=True, text=True)
        assert augment.returncode == 0, augment.stderr
        return data, done
    return make


def stacked(frames: np.ndarray, stack: int) -> np.ndarray:
    """[T + 1, D] frames -> [T + 1, stack * D] states, the first frame repeated before the start."""
    rows = np.maximum(np.arange(len(frames))[:, None] + np.arange(1 - stack, 1), 0)
    return frames[rows].reshape(len(frames), -1)


@pytest.mark.parametrize("name,stack", [("cartpole", 2), ("pendulum", 1)])
def test_round_trip_keeps_every_observed_step_and_every_counterfactual_once(minari_root, augmented, tmp_path,
                                                                            monkeypatch, name, stack):
    env_id, storage = DATASETS[name]
    original = minari.MinariDataset(minari_root / f"test/{name}-v0/data")
    data, out = augmented(name, stack)
    imported, ds = read_dataset(data), read_dataset(out)
    assert imported.metadata["noise"] == "none" and len(imported.cf_source) == 0
    assert imported.metadata["env"] == env_id and imported.metadata["dt"] == ("0.05" if name == "pendulum" else "1")
    g = ds.generated
    assert len(g) == 2 * len(ds) > 0

    cli(["export-minari", str(out), "--out", str(tmp_path / "exported"), "--dataset-id", "ctdg/round-trip-v0",
         "--storage", storage])
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "exported"))
    back = minari.load_dataset("ctdg/round-trip-v0")
    assert back.total_episodes == EPISODES + len(g) and back.total_steps == original.total_steps + len(g)
    assert back.env_spec.id == env_id and back.action_space == original.action_space
    np.testing.assert_array_equal(back.observation_space.low, np.tile(original.observation_space.low, stack))
    metadata = list(back.storage.get_episode_metadata(range(back.total_episodes)))
    episodes = list(back.iterate_episodes())

    # The observed episodes first, every step as Minari recorded it (float32, as the contract holds it).
    terminated = 0
    for episode, before, meta in zip(episodes, original.iterate_episodes(), metadata):
        assert meta["ctdg_origin"] == "observed" and meta["ctdg_episode"] == before.id
        np.testing.assert_array_equal(episode.observations, stacked(before.observations.astype(np.float32), stack))
        np.testing.assert_array_equal(episode.actions, before.actions.astype(episode.actions.dtype))
        np.testing.assert_array_equal(episode.rewards, before.rewards.astype(np.float32))
        np.testing.assert_array_equal(episode.terminations, before.terminations)
        np.testing.assert_array_equal(episode.truncations, before.truncations)
        terminated += bool(before.terminations[-1])
    assert terminated == (EPISODES if name == "cartpole" else 0)

    # Then each counterfactual once, as a one-step episode from its source's state.
    cf = episodes[EPISODES:]
    assert sorted(m["ctdg_index"] for m in metadata[EPISODES:]) == list(range(len(g)))
    for episode, meta in zip(cf, metadata[EPISODES:]):
        k, source = meta["ctdg_index"], int(meta["ctdg_source_index"])
        assert meta["ctdg_origin"] == "counterfactual" and meta["ctdg_generator"] == g.generator[k]
        assert (meta["ctdg_source_episode"], meta["ctdg_source_step"]) == (ds.episode[source], ds.step[source])
        np.testing.assert_array_equal(episode.observations[0], ds.state[source].ravel())
        np.testing.assert_array_equal(episode.observations[1], np.concatenate([ds.state[source, 1:].ravel(),
                                                                               g.next_frame[k]]))
        action = g.discrete_action[k] if name == "cartpole" else g.action[k]
        np.testing.assert_array_equal(episode.actions[0], action)
        assert episode.rewards.tolist() == [g.reward[k]]
        assert episode.terminations.tolist() == [g.terminated[k]] and episode.truncations.tolist() == [not g.terminated[k]]


def test_d4rl_export_of_a_dataset_without_counterfactuals(tmp_path):
    """An observed dataset, not augmented, exports its transitions alone."""
    demo = Path(__file__).resolve().parents[2] / "models/acrobot/demo.mcap"
    cli(["export-minari", str(demo), "--format", "d4rl", "--out", str(tmp_path / "d4rl.npz")])
    d4rl, ds = np.load(tmp_path / "d4rl.npz"), read_dataset(demo)
    assert d4rl["observations"].shape == (len(ds), ds.state.shape[1] * ds.state.shape[2])
    assert not d4rl["origin"].any()


def test_minari_export_stages_in_a_locked_folder_and_removes_a_dead_export_s(tmp_path):
    """The staging folder is named and swept as the partial files are: a killed export's (its
    lock gone with it, under the process id the next export in a container would have) is
    removed, a live one's kept, and the new export stages beside it."""
    import fcntl
    import os

    out = tmp_path / "exported"
    (out / "ctdg").mkdir(parents=True)
    dead = out / "ctdg" / f".demo-v0.{os.getpid()}.partial"
    (dead / "data").mkdir(parents=True)
    (dead / "data" / "main_data.hdf5").write_bytes(b"half a dataset")
    live = out / "ctdg" / ".demo-v0.1.partial"
    live.mkdir()
    held = os.open(live, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        cli(["export-minari", str(REPO / "models/acrobot/demo.mcap"), "--out", str(out), "--dataset-id", "ctdg/demo-v0"])
    finally:
        os.close(held)
    assert sorted(p.name for p in (out / "ctdg").iterdir()) == [live.name, "demo-v0"]
    assert minari.MinariDataset(out / "ctdg/demo-v0/data").total_steps == len(read_dataset(REPO / "models/acrobot/demo.mcap"))


def test_d4rl_layout_has_every_transition_in_npz_and_hdf5(augmented, tmp_path):
    _, out = augmented("cartpole", 2)
    ds = read_dataset(out)
    n, k = len(ds), len(ds.generated)
    cli(["export-minari", str(out), "--format", "d4rl", "--out", str(tmp_path / "d4rl.npz")])
    cli(["export-minari", str(out), "--format", "d4rl", "--out", str(tmp_path / "d4rl.hdf5")])
    npz = dict(np.load(tmp_path / "d4rl.npz"))
    with h5py.File(tmp_path / "d4rl.hdf5") as f:
        hdf5 = {key: f[key][()] for key in f}
    assert npz.keys() == hdf5.keys() == {"observations", "actions", "rewards", "next_observations", "terminals",
                                         "timeouts", "origin", "source_index"}
    for key in npz:
        np.testing.assert_array_equal(npz[key], hdf5[key])
        assert len(npz[key]) == n + k
    assert npz["observations"].shape == npz["next_observations"].shape == (n + k, 2 * 4)
    # Observed rows: s_t, a_t, r, s_{t+1} in index order, each episode's last step ending it.
    np.testing.assert_array_equal(npz["observations"][:n], ds.state.reshape(n, -1))
    ends = ds.terminated | ds.truncated
    within = np.flatnonzero(~ends[:-1])  # the next row continues the same episode
    np.testing.assert_array_equal(npz["next_observations"][within], npz["observations"][within + 1])
    np.testing.assert_array_equal(npz["terminals"][:n], ds.terminated)
    np.testing.assert_array_equal(npz["timeouts"][:n], ds.truncated)
    # Counterfactual rows: their own action and outcome, each a one-step episode.
    np.testing.assert_array_equal(npz["actions"], np.concatenate([ds.discrete_action, ds.generated.discrete_action]))
    np.testing.assert_array_equal(npz["terminals"][n:] ^ npz["timeouts"][n:], np.ones(k, bool))
    assert npz["origin"].tolist() == [0] * n + [1] * k
    np.testing.assert_array_equal(npz["source_index"][n:], ds.generated.source_index)


def test_s_ctdg_refuses_an_import_and_names_what_trains_on_it(minari_root, tmp_path):
    data = tmp_path / "data.mcap"
    cli(["import-minari", str(minari_root / "test/cartpole-v0"), "--out", str(data)])
    with pytest.raises(ValueError, match="no ground-truth counterfactuals.*noise none.*wre-ctdg"):
        cli(["train", "--data", str(data), "--out", str(tmp_path / "run")])
    assert not (tmp_path / "run").exists()


def test_import_refuses_an_unsupported_space_or_a_missing_dataset(minari_root, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    space = gym.spaces.Dict({"position": gym.spaces.Box(-1, 1, (2,)), "goal": gym.spaces.Box(-1, 1, (2,))})
    steps = 3
    buffer = minari.data_collector.EpisodeBuffer(
        observations={key: np.zeros((steps + 1, 2), np.float32) for key in space}, actions=np.zeros(steps, np.int64),
        rewards=[0.0] * steps, terminations=[False] * steps, truncations=[False] * (steps - 1) + [True])
    minari.create_dataset_from_buffers("test/dict-v0", [buffer], observation_space=space,
                                       action_space=gym.spaces.Discrete(2), algorithm_name="none", author="ctdg tests",
                                       author_email="none", code_permalink="none", description="dict observations")
    out = tmp_path / "data.mcap"
    with pytest.raises(ValueError, match=r"observation space Dict\(.*flat Box"):
        cli(["import-minari", "test/dict-v0", "--out", str(out)])
    with pytest.raises(ValueError, match="'test/absent-v0' is neither a folder nor the id of a dataset under"):
        cli(["import-minari", "test/absent-v0", "--out", str(out)])
    with pytest.raises(ValueError, match="not a Minari dataset"):
        cli(["import-minari", str(tmp_path), "--out", str(out)])
    # A step lasts a positive, finite number of seconds (contract §1.1): readers refuse others.
    for dt in ["0.0", "-0.1", "inf", "nan"]:
        with pytest.raises(ValueError, match=f"--dt {dt}: .*steps take some time"):
            cli(["import-minari", "test/dict-v0", "--out", str(out), "--dt", dt])
    assert list(tmp_path.iterdir()) == []


def test_import_refuses_what_no_reader_would_take_and_an_output_inside_the_input(minari_root, augmented, tmp_path,
                                                                              monkeypatch):
    """Generated experience exported to Minari comes back refused, not as observed transitions;
    so do discrete actions outside the space, and an output in the dataset's own folder."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    _, done = augmented("cartpole", 1)
    cli(["export-minari", str(done), "--out", str(tmp_path / "exported"), "--dataset-id", "ctdg/generated-v0"])
    out = tmp_path / "data.mcap"
    with pytest.raises(ValueError, match=r"episodes \(the first \d+\) are generated experience"):
        cli(["import-minari", str(tmp_path / "exported/ctdg/generated-v0"), "--out", str(out)])
    steps = 3
    for name, actions in [("fraction", [0, 0.5, 1]), ("range", [0, 2, 1]), ("negative", [0, -1, 1])]:
        buffer = minari.data_collector.EpisodeBuffer(
            observations=np.zeros((steps + 1, 2), np.float32), actions=np.array(actions),
            rewards=[0.0] * steps, terminations=[False] * steps, truncations=[False] * (steps - 1) + [True])
        minari.create_dataset_from_buffers(f"test/{name}-v0", [buffer], observation_space=gym.spaces.Box(-1, 1, (2,)),
                                           action_space=gym.spaces.Discrete(2), algorithm_name="none",
                                           author="ctdg tests", author_email="none", code_permalink="none",
                                           description="actions outside the space")
        with pytest.raises(ValueError, match=r"episode 0 has actions outside discrete:2 \(the contract's discrete "
                                             r"actions are the whole numbers 0 to 1\)"):
            cli(["import-minari", f"test/{name}-v0", "--out", str(out)])
    data = minari_root / "test/cartpole-v0/data"
    before = {p.name: p.read_bytes() for p in data.iterdir() if p.is_file()}
    with pytest.raises(ValueError, match="it is inside the input"):
        cli(["import-minari", "test/cartpole-v0", "--out", str(data / "main_data.hdf5")])
    assert {p.name: p.read_bytes() for p in data.iterdir() if p.is_file()} == before
    assert not out.exists()


def test_export_refuses_what_minari_cannot_hold_and_leaves_nothing(tmp_path):
    """A malformed id, an episode whose states do not chain, an existing dataset: each refused
    before anything is written."""
    data = tmp_path / "broken.mcap"
    meta = {"env": "test", "state_kind": "numeric", "state_dim": "1", "stack_len": "1", "action_space": "discrete:2",
            "noise": "none", "dt": "1"}
    with DatasetWriter(data, meta) as writer:
        for index, (state, next_frame) in enumerate([(0.0, 1.0), (5.0, 6.0)]):  # step 1 should start at 1.0
            writer.write(ctdg_pb2.Transition(index=index, episode=0, step=index, state=[state], next_frame=[next_frame],
                                             discrete_action=0, truncated=index == 1))
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="a Minari id is"):
        cli(["export-minari", str(data), "--out", str(out), "--dataset-id", "no version"])
    with pytest.raises(ValueError, match="episode 0 step 1: its state is not the previous step's"):
        cli(["export-minari", str(data), "--out", str(out), "--dataset-id", "ctdg/broken-v0"])
    assert not out.exists()
    (out / "ctdg/broken-v0").mkdir(parents=True)
    with pytest.raises(ValueError, match="exists"):
        cli(["export-minari", str(data), "--out", str(out), "--dataset-id", "ctdg/broken-v0"])
    with pytest.raises(ValueError, match="ends in one of .npz"):
        cli(["export-minari", str(data), "--format", "d4rl", "--out", str(tmp_path / "flat.txt")])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.mcap", "out"]


@pytest.mark.parametrize("name", DATASETS)
def test_mdp_columns_give_each_step_a_row_and_an_unterminated_episode_its_last_observation(minari_root, name):
    """d3rlpy's MDPDataset rows: CartPole's episodes terminate and give their T steps; Pendulum's
    are cut and keep their last observation as a timeout row, its action (a [1] box) and reward 0."""
    dataset = minari.MinariDataset(minari_root / f"test/{name}-v0/data")
    columns = minari_io.mdp_columns(dataset)
    episodes = list(dataset.iterate_episodes())
    rows = dataset.total_steps + (0 if name == "cartpole" else EPISODES)
    assert {key: value.shape[0] for key, value in columns.items()} == dict.fromkeys(columns, rows)
    assert columns["terminals"].dtype == columns["timeouts"].dtype == bool
    ends = np.cumsum([len(e) + (name == "pendulum") for e in episodes]) - 1  # each episode's last row
    assert np.flatnonzero(columns["terminals"] | columns["timeouts"]).tolist() == ends.tolist()
    assert columns["terminals"].sum() == (EPISODES if name == "cartpole" else 0)
    np.testing.assert_array_equal(columns["observations"][ends], [e.observations[-1 - (name == "cartpole")]
                                                                  for e in episodes])
    if name == "pendulum":
        assert columns["actions"].shape == (rows, 1) and not columns["actions"][ends].any()
        assert not columns["rewards"][ends].any()


def test_worked_example_goes_from_minari_through_wre_ctdg_to_d3rlpy(tmp_path):
    """examples/python/minari_d3rlpy.py at tiny budgets: DataCollector, import, WRe-CTDG, ctdg_infer's
    augment, export, minari.load_dataset, DiscreteCQL. Its folder is given relative, as in the docs."""
    pytest.importorskip("ctdg_infer", reason="the ctdg_infer module is not installed (scripts/setup.sh full builds it)")
    pytest.importorskip("d3rlpy", reason="d3rlpy is not installed (scripts/setup.sh full installs it)")
    run = subprocess.run([sys.executable, str(REPO / "examples/python/minari_d3rlpy.py"), tmp_path.name,
                          "--episodes", "2", "--max-steps", "50", "--wre-iterations", "20", "--cql-steps", "20"],
                         capture_output=True, text=True, timeout=600, cwd=tmp_path.parent)
    assert run.returncode == 0, run.stderr[-4000:]
    lines = run.stdout.splitlines()
    for expected in ("recorded 2 Minari episodes of Acrobot-v1, 100 steps",
                     "imported 100 transitions: states [100, 2, 6], noise none",
                     "augmented: 100 observed + 300 counterfactual transitions, backend ",
                     "exported 302 episodes, 400 steps, to example/acrobot-augmented-v0",
                     "DiscreteCQL: 20 steps on 400 transitions, loss "):
        assert any(line.startswith(expected) for line in lines), (expected, run.stdout)
    assert np.isfinite(float(lines[-1].rsplit(" ", 1)[1]))


def test_import_keeps_dt_whole_and_refuses_one_that_log_time_cannot_count(minari_root, tmp_path, monkeypatch):
    """--dt goes into the record with every digit; one under a nanosecond, or so long that the
    steps' log_time would pass 64 bits of nanoseconds, is refused with nothing written."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    out = tmp_path / "data.mcap"
    cli(["import-minari", "test/cartpole-v0", "--out", str(out), "--dt", "0.1234567890123"])
    assert read_dataset(out).metadata["dt"] == "0.1234567890123"
    out.unlink()
    for dt, message in [("1e-12", "is below the nanosecond that log_time counts"), ("1e12", "is past MCAP's 64 bits")]:
        with pytest.raises(ValueError, match=message):
            cli(["import-minari", "test/cartpole-v0", "--out", str(out), "--dt", dt])
    assert list(tmp_path.iterdir()) == []
