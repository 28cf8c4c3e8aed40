"""Minari and D4RL interchange: the mapping between offline-RL episodes and the contract's transitions.

This module owns four conversions and nothing else:
- `import-minari`: a Minari dataset (an id among the local datasets under MINARI_DATASETS_PATH, or a
  folder; any storage backend Minari reads, HDF5 or Arrow) into a contract dataset (CONTRACT.md §1):
  every episode's steps in order with their terminations and truncations, `noise none` and no
  ground-truth counterfactuals, since a log holds only what happened. WRe-CTDG learns from such
  data; S-CTDG cannot.
- `export-minari`: a contract dataset, augmented or not, into a Minari dataset that
  `minari.load_dataset` opens: the observed episodes as they were, then every counterfactual as a
  one-step episode [s_t, s'_{t+1}] that ends in termination if it terminated and in truncation
  otherwise (its value bootstraps from s'_{t+1}), its origin in the episode's metadata (`ctdg_*`).
- `export-minari --format d4rl`: one flat file (`.npz`, or HDF5 for `.hdf5`/`.h5`) of the arrays
  `d4rl.qlearning_dataset` returns, which SynthER and CORL train from (`observations`, `actions`,
  `rewards`, `next_observations`, `terminals`), with `timeouts`, `origin` (0 observed,
  1 counterfactual) and `source_index` beside them.
- `mdp_columns`: a Minari dataset's episodes as the rows of d3rlpy's `MDPDataset`
  (examples/python/minari_d3rlpy.py trains DiscreteCQL on them).

States: a Minari observation is one frame. With `--stack N` the contract's state is the last N
frames, the first repeated at an episode's start (§1.2); an exported observation is the whole
state flattened, [N_S * D], so that a one-step counterfactual episode is Markov on its own (with
N_S = 1 it is the frame itself). Values are float32, as in the contract. Output files appear only
when complete: each is built under a hidden temporary name beside its destination and renamed.

    python -m ctdg_train import-minari DATASET_ID_OR_PATH --out data.mcap [--stack N]
    python -m ctdg_train export-minari augmented.mcap --out DIR --dataset-id ctdg/augmented-v0
    python -m ctdg_train export-minari augmented.mcap --out augmented.npz --format d4rl
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
from mcap.records import Metadata

from . import ctdg_pb2
from .cli import arg, require
from .dataset import (Dataset, DatasetWriter, check_output, mcap_records, open_partial, open_partial_folder,
                      action_space_value, parse_action_space, read_dataset, sync_folder)

IMPORT_RECORD = "ctdg.minari"  # an import's source: its id, its frame's bounds and its env spec, for the export
D4RL_SUFFIXES = (".npz", ".hdf5", ".h5")


# Import: Minari episodes -> contract transitions.

def require_minari():
    """The minari package (python_train's `ecosystem` extra), or cli.Missing saying so."""
    return require("minari", "pip install -e 'python_train[ecosystem]' (docs/ECOSYSTEM.md)")


def open_minari(source: str):
    """The Minari dataset at a folder (the dataset's own, its `data/`, or a file in that) or with
    this id among the local datasets; never downloaded."""
    minari = require_minari()
    path = Path(source)
    if path.exists():
        data = path.parent if path.is_file() else path / "data" if (path / "data").is_dir() else path
        if not (data / "metadata.json").is_file():
            raise ValueError(f"{source}: not a Minari dataset (no metadata.json in {data})")
        return minari.MinariDataset(data)
    try:
        return minari.load_dataset(source)
    except FileNotFoundError:
        root = os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")
        raise ValueError(f"{source!r} is neither a folder nor the id of a dataset under {root} (MINARI_DATASETS_PATH); "
                         f"remote datasets are not downloaded here: `minari download {source}` first") from None


def state_dim(space: gym.Space) -> int:
    """D of a flat Box observation; every other space is refused, naming it."""
    if isinstance(space, gym.spaces.Box) and len(space.shape) == 1 and np.issubdtype(space.dtype, np.number):
        return int(space.shape[0])
    raise ValueError(f"observation space {space}: the contract's numeric states are flat Box vectors, so Dict, Tuple, "
                     "Discrete and image observations are not imported (flatten them while collecting, e.g. with "
                     "gymnasium.wrappers.FlattenObservation)")


def bound(value: float) -> str:
    """A box bound as the contract writes it: the shortest text of its float32 (`-1`, `0.4`)."""
    return np.format_float_positional(np.float32(value), trim="-")


def action_space_spec(space: gym.Space) -> str:
    """`discrete:N` or `box:DIM:LOW:HIGH` (§1.1); every other space is refused, naming it."""
    if isinstance(space, gym.spaces.Discrete) and space.start == 0:
        return f"discrete:{int(space.n)}"
    if isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
        low, high = float(space.low.min()), float(space.high.max())
        if np.all(space.low == low) and np.all(space.high == high) and np.isfinite([low, high]).all() and low < high:
            return f"box:{space.shape[0]}:{bound(low)}:{bound(high)}"
    raise ValueError(f"action space {space}: the contract's actions are Discrete(n) counted from 0, or a flat Box "
                     "with one finite low and one finite high for every dimension")


def recorded_dt(dataset) -> float:
    """Minari records no step length: the recorded environment's `dt` where it builds here and has
    one (MuJoCo, Acrobot), else 1, so that time counts steps."""
    if dataset.spec.env_spec is None:
        return 1.0
    try:
        env = dataset.recover_environment()
    except (gym.error.Error, ImportError):
        return 1.0
    dt = float(getattr(env.unwrapped, "dt", 1.0))
    env.close()
    return dt


def seconds_text(seconds: float) -> str:
    """`dt` as the record's text, every digit kept (Python's shortest repr): 0.05, 1, 1e-06."""
    text = repr(float(seconds))
    return text.removesuffix(".0")


def import_minari(source: str, out: str | os.PathLike, stack: int = 1, dt: float | None = None) -> int:
    """Writes the Minari dataset `source` to the contract dataset `out`; returns its transition count."""
    require_minari()
    from minari.serialization import serialize_space

    if stack < 1 or (dt is not None and not (math.isfinite(dt) and dt > 0)):
        raise ValueError(f"--stack {stack}, --dt {dt}: a state holds at least one frame, and steps take some time")
    dataset = open_minari(source)
    check_output(out, dataset.spec.data_path)
    space = dataset.observation_space
    d, actions = state_dim(space), action_space_spec(dataset.action_space)
    kind, n_actions = parse_action_space(actions)
    discrete = kind == "discrete"
    env_spec = dataset.spec.env_spec
    metadata = {"env": env_spec.id if env_spec else dataset.spec.dataset_id, "state_kind": "numeric",
                "state_dim": str(d), "stack_len": str(stack), "action_space": actions, "noise": "none",
                "dt": seconds_text(recorded_dt(dataset) if dt is None else dt)}
    frame_space = gym.spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)
    record = {"dataset_id": dataset.spec.dataset_id, "minari_version": dataset.spec.minari_version,
              "frame_space": serialize_space(frame_space), **({"env_spec": env_spec.to_json()} if env_spec else {})}
    # export-minari's counterfactual episodes: imported, they would pass for observed experience.
    generated = [i for i, m in zip(dataset.episode_indices, dataset.storage.get_episode_metadata(dataset.episode_indices))
                 if m.get("ctdg_origin") == "counterfactual"]
    if generated:
        raise ValueError(f"{source}: {len(generated)} episodes (the first {generated[0]}) are generated experience "
                         f"(ctdg_origin counterfactual, written by export-minari): import the observed dataset, and "
                         f"augment it again")
    index = 0
    with DatasetWriter(out, metadata) as writer:
        writer.add_metadata(IMPORT_RECORD, record)
        for episode in dataset.iterate_episodes():
            act = np.asarray(episode.actions)  # [T] or [T, A]
            steps = len(act)
            lengths = {"rewards": len(episode.rewards), "terminations": len(episode.terminations),
                       "truncations": len(episode.truncations)}
            if any(n != steps for n in lengths.values()):
                raise ValueError(f"{source}: episode {episode.id} has {steps} actions and "
                                 f"{', '.join(f'{n} {k}' for k, n in lengths.items())}: one of each a step")
            obs = np.asarray(episode.observations, dtype=np.float32)  # [T + 1, D]
            if discrete and not (act.ndim == 1 and np.all((act >= 0) & (act < n_actions) & (act == np.floor(act)))):
                raise ValueError(f"{source}: episode {episode.id} has actions outside {actions} (the contract's discrete "
                                 f"actions are the whole numbers 0 to {n_actions - 1})")
            if obs.shape != (steps + 1, d):
                raise ValueError(f"{source}: episode {episode.id} has observations of shape {obs.shape}, expected "
                                 f"({steps + 1}, {d}): one more than its {steps} steps")
            if not (np.isfinite(obs).all() and np.isfinite(act).all() and np.isfinite(episode.rewards).all()):
                raise ValueError(f"{source}: episode {episode.id} holds a NaN or infinite observation, action or reward")
            # Frame numbers of each step's state, oldest first; before the start, the first frame (§1.2).
            frames = np.maximum(np.arange(steps)[:, None] + np.arange(1 - stack, 1), 0)  # [T, N_S]
            states = obs[frames].reshape(steps, stack * d)
            for t in range(steps):
                writer.write(ctdg_pb2.Transition(
                    index=index, episode=int(episode.id), step=t, state=states[t], next_frame=obs[t + 1],
                    reward=float(episode.rewards[t]), terminated=bool(episode.terminations[t]),
                    truncated=bool(episode.truncations[t]), origin=ctdg_pb2.OBSERVED,
                    **({"discrete_action": int(act[t])} if discrete else {"action": act[t].astype(np.float32)})))
                index += 1
    return index


# Export: contract transitions -> Minari episodes or D4RL arrays.

@dataclass
class Episode:
    """One exported episode, as Minari stores it: one observation more than it has steps."""

    observations: np.ndarray  # [T + 1, N_S * D] float32: each step's state, then the last next state
    actions: np.ndarray       # [T] int64 (discrete) or [T, A] float32 (box)
    rewards: np.ndarray       # [T] float32
    terminations: np.ndarray  # [T] bool
    truncations: np.ndarray   # [T] bool
    metadata: dict            # where it came from: `ctdg_origin` observed or counterfactual, and its keys


def flat(state: np.ndarray) -> np.ndarray:
    """[N, N_S, D] states -> [N, N_S * D] observations, oldest frame first."""
    return state.reshape(len(state), math.prod(state.shape[1:]))  # -1 cannot be solved for no rows


def advanced(state: np.ndarray, next_frame: np.ndarray) -> np.ndarray:
    """s_{t+1} as observations: s_t shifted by one frame plus the new frame (§1.2)."""
    return flat(np.concatenate([state[:, 1:], next_frame[:, None]], axis=1))


def actions_of(rows, discrete: bool) -> np.ndarray:
    """A Dataset's or a Generated's actions as offline-RL code takes them: indices, or box vectors."""
    return rows.discrete_action if discrete else rows.action


def numeric(ds: Dataset, path) -> Dataset:
    """`ds`, refused if its states are images."""
    if ds.metadata["state_kind"] != "numeric":
        raise ValueError(f"{path} has image states; the Minari and D4RL exports take numeric states only")
    return ds


def observed_episodes(ds: Dataset, path) -> list[Episode]:
    """The observed transitions regrouped into their episodes, in order of first appearance; each
    episode's states must chain (a step's state is the previous one advanced by its next_frame)."""
    discrete = parse_action_space(ds.metadata["action_space"])[0] == "discrete"
    obs, nxt, actions = flat(ds.state), advanced(ds.state, ds.next_frame), actions_of(ds, discrete)
    by_episode = np.argsort(ds.episode, kind="stable")  # rows grouped by episode, in index order within each
    ids = ds.episode[by_episode]
    groups = np.split(by_episode, np.flatnonzero(ids[1:] != ids[:-1]) + 1) if len(ds) else []
    groups.sort(key=lambda rows: rows[0])
    episodes = []
    for rows in groups:
        episode = int(ds.episode[rows[0]])
        if np.any(np.diff(ds.step[rows].astype(np.int64)) != 1):
            raise ValueError(f"{path}: episode {episode} has steps {ds.step[rows].tolist()[:8]}..., not one after another")
        broken = np.flatnonzero(np.any(obs[rows[1:]] != nxt[rows[:-1]], axis=1))
        if len(broken):
            raise ValueError(f"{path}: episode {episode} step {ds.step[rows[broken[0] + 1]]}: its state is not the "
                             f"previous step's advanced by that step's next_frame, so the episode does not chain")
        episodes.append(Episode(np.concatenate([obs[rows], nxt[rows[-1:]]]), actions[rows], ds.reward[rows],
                                ds.terminated[rows], ds.truncated[rows],
                                {"ctdg_origin": "observed", "ctdg_episode": episode}))
    return episodes


def counterfactual_episodes(ds: Dataset) -> list[Episode]:
    """Each generated transition as a one-step episode ending in termination if it terminated, else truncation."""
    g = ds.generated
    discrete = parse_action_space(ds.metadata["action_space"])[0] == "discrete"
    obs, nxt, actions = flat(g.state), advanced(g.state, g.next_frame), actions_of(g, discrete)
    return [Episode(np.stack([obs[k], nxt[k]]), actions[k:k + 1], g.reward[k:k + 1], g.terminated[k:k + 1],
                    ~g.terminated[k:k + 1],
                    {"ctdg_origin": "counterfactual", "ctdg_index": int(g.index[k]),
                     "ctdg_source_index": int(g.source_index[k]), "ctdg_source_episode": int(g.episode[k]),
                     "ctdg_source_step": int(g.step[k]), "ctdg_generator": g.generator[k]})
            for k in range(len(g))]


def metadata_record(path, name: str) -> dict[str, str] | None:
    """The first metadata record called `name` in an MCAP file, or None."""
    with open(path, "rb") as f:
        for record in mcap_records(path, f):
            if isinstance(record, Metadata) and record.name == name:
                return dict(record.metadata)
    return None


def spaces(ds: Dataset, path):
    """Observation space (the frame's bounds, from an import, tiled over the stack; unbounded
    otherwise, as noisy frames are), action space, and the env spec (an import's, else the
    registered Gymnasium env of that name, else None)."""
    from minari.serialization import deserialize_space

    record = metadata_record(path, IMPORT_RECORD) or {}
    n_s, d = ds.stack_len, ds.state_dim
    if "frame_space" in record:
        frame = deserialize_space(record["frame_space"])
        low, high = np.tile(frame.low, n_s), np.tile(frame.high, n_s)
    else:
        low, high = np.full(n_s * d, -np.inf, np.float32), np.full(n_s * d, np.inf, np.float32)
    observation_space = gym.spaces.Box(low, high, dtype=np.float32)
    kind, width, *box = action_space_value(ds.metadata["action_space"])
    action_space = (gym.spaces.Discrete(width) if kind == "discrete" else
                    gym.spaces.Box(*box, (width,), dtype=np.float32))
    env_spec = (gym.envs.registration.EnvSpec.from_json(record["env_spec"]) if "env_spec" in record
                else gym.envs.registry.get(ds.metadata["env"]))
    return observation_space, action_space, env_spec


def check_dataset_id(dataset_id: str | None) -> str:
    from minari.dataset.minari_dataset import DATASET_ID_RE

    match = DATASET_ID_RE.fullmatch(dataset_id or "")
    if match is None or match.group("version") is None:
        raise ValueError(f"--dataset-id {dataset_id!r}: a Minari id is (namespace/)name-vN, e.g. ctdg/acrobot-augmented-v0")
    return dataset_id


def export_minari(data: str | os.PathLike, out: str | os.PathLike, dataset_id: str | None, storage: str = "hdf5") -> Path:
    """Writes the contract dataset `data` as the Minari dataset `dataset_id` under the datasets root
    `out` (what MINARI_DATASETS_PATH names); returns the dataset's folder."""
    minari = require_minari()
    from minari.data_collector import EpisodeBuffer
    from minari.dataset.minari_storage import MinariStorage

    final = Path(out).resolve() / check_dataset_id(dataset_id)  # absolute: Minari sizes its files by a walk of the path
    if final.exists():
        raise ValueError(f"{final} exists: delete it (minari.delete_dataset) or choose another --dataset-id")
    ds = numeric(read_dataset(data), data)
    episodes = observed_episodes(ds, data) + counterfactual_episodes(ds)
    observation_space, action_space, env_spec = spaces(ds, data)
    generators = sorted(set(ds.generated.generator))
    final.parent.mkdir(parents=True, exist_ok=True)
    metadata = {
        "dataset_id": dataset_id, "minari_version": minari.__version__,
        "algorithm_name": f"ctdg counterfactual augmentation ({', '.join(generators)})" if generators else "observed",
        "description": f"{Path(data).name}: {len(ds)} observed transitions in their episodes, then "
                       f"{len(ds.generated)} counterfactuals as one-step episodes (ctdg_origin in each episode's "
                       f"metadata); env {ds.metadata['env']}, stack_len {ds.stack_len}, noise {ds.metadata['noise']}",
    }
    staging, held = open_partial_folder(final)  # locked until renamed or removed
    with held:
        try:
            target = MinariStorage.new(staging / "data", observation_space=observation_space,
                                       action_space=action_space, env_spec=env_spec, data_format=storage)
            target.update_metadata(metadata)
            target.update_episodes(EpisodeBuffer(id=i, observations=e.observations, actions=e.actions,
                                                 rewards=e.rewards, terminations=e.terminations,
                                                 truncations=e.truncations)
                                   for i, e in enumerate(episodes))
            target.update_episode_metadata(e.metadata for e in episodes)
            sync_tree(staging)  # every file on the disk before the folder takes its name
            os.rename(staging, final)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    sync_folder(final.parent)
    return final


def sync_tree(folder: Path) -> None:
    """Makes every file under `folder`, and the folders themselves, durable."""
    for root, _, names in os.walk(folder):
        for name in names:
            fd = os.open(os.path.join(root, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        sync_folder(Path(root))


def mdp_columns(dataset) -> dict[str, np.ndarray]:
    """A Minari dataset's episodes as the columns of d3rlpy's `MDPDataset(**columns, action_space=...)`:
    `observations`, `actions`, `rewards`, `terminals`, `timeouts`, one row a step. A terminated
    episode gives its T steps; any other keeps its last observation as one more row (action and
    reward 0), marked timeout, so that its last step has its next state."""
    columns = {key: [] for key in ("observations", "actions", "rewards", "terminals", "timeouts")}
    for e in dataset.iterate_episodes():
        ended = bool(e.terminations[-1])
        rows = len(e) + (not ended)  # T or T + 1
        last = np.arange(rows) == rows - 1
        # [T, ...] actions and rewards -> [rows, ...]: a zero row beside a kept last observation
        actions, rewards = (np.concatenate([a, np.zeros_like(a[:1])])[:rows]
                            for a in map(np.asarray, (e.actions, e.rewards)))
        values = (np.asarray(e.observations)[:rows], actions, rewards, last & ended, last & (not ended))
        for column, value in zip(columns.values(), values):
            column.append(value)
    return {key: np.concatenate(values) for key, values in columns.items()}


def d4rl_arrays(ds: Dataset) -> dict[str, np.ndarray]:
    """D4RL's flat arrays over every transition, the observed ones in index order, then the
    counterfactuals; a counterfactual that does not terminate ends its one-step episode in a timeout.
    Each row carries its own next observation, so unlike Minari's episodes nothing needs to chain."""
    discrete = parse_action_space(ds.metadata["action_space"])[0] == "discrete"
    g = ds.generated
    return {
        "observations": np.concatenate([flat(ds.state), flat(g.state)]),                  # [N + K, N_S * D]
        "actions": np.concatenate([actions_of(ds, discrete), actions_of(g, discrete)]),  # [N + K] or [N + K, A]
        "rewards": np.concatenate([ds.reward, g.reward]),                                 # [N + K]
        "next_observations": np.concatenate([advanced(ds.state, ds.next_frame), advanced(g.state, g.next_frame)]),
        "terminals": np.concatenate([ds.terminated, g.terminated]),
        "timeouts": np.concatenate([ds.truncated, ~g.terminated]),
        "origin": np.concatenate([np.zeros(len(ds), np.uint8), np.ones(len(g), np.uint8)]),
        "source_index": np.concatenate([ds.index, g.source_index]).astype(np.int64),
    }


def export_d4rl(data: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Writes the contract dataset `data` as one D4RL-layout file `out` (.npz, or HDF5 for .hdf5/.h5)."""
    out = Path(out)
    if out.suffix not in D4RL_SUFFIXES:
        raise ValueError(f"--out {out}: a D4RL file ends in one of {', '.join(D4RL_SUFFIXES)}")
    check_output(out, data)
    arrays = d4rl_arrays(numeric(read_dataset(data), data))
    tmp, held = open_partial(out)  # held open, and so locked, until renamed
    try:
        if out.suffix == ".npz":
            np.savez(held, **arrays)
            held.flush()
        else:
            import h5py  # with minari[hdf5]

            # HDF5's own flock would conflict with the one `held` has
            with h5py.File(tmp, "w", locking=False) as f:
                for key, value in arrays.items():
                    f.create_dataset(key, data=value)
        os.fsync(held.fileno())
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        held.close()
    sync_folder(out.parent)
    return out


# The two subcommands, as __main__ takes them: a docstring, `Args` and `main`.

@dataclass
class ImportArgs:
    source: str = arg(help="a Minari dataset id among the local datasets (MINARI_DATASETS_PATH), or its folder",
                      positional=True)
    out: str = arg(help="MCAP dataset to write (contract §1)")
    stack: int = arg(1, "N_S, frames in a state: the last N observations, the first repeated at an episode's start",
                     minimum=1)
    dt: float | None = arg(None, "seconds between steps, which Minari does not record; unset: the recorded "
                                 "environment's `dt` where it builds here and has one, else 1")


def import_main(args: ImportArgs) -> None:
    n = import_minari(args.source, args.out, args.stack, args.dt)
    print(f"imported {args.source} -> {args.out}: {n} transitions, stack_len {args.stack}, noise none")


@dataclass
class ExportArgs:
    data: str = arg(help="MCAP dataset, augmented (ctdg-infer augment) or not", positional=True)
    out: str = arg(help="minari: the datasets root the dataset goes under (what MINARI_DATASETS_PATH names); "
                        "d4rl: the file to write, .npz or .hdf5")
    format: str = arg("minari", "minari, or d4rl: one flat file of D4RL's keys", choices=("minari", "d4rl"))
    dataset_id: str | None = arg(None, "minari: the new dataset's id, (namespace/)name-vN")
    storage: str = arg("hdf5", "minari: the storage backend", choices=("hdf5", "arrow"))


def export_main(args: ExportArgs) -> None:
    if args.format == "d4rl":
        print(f"exported {args.data} -> {export_d4rl(args.data, args.out)} (D4RL layout)")
        return
    folder = export_minari(args.data, args.out, args.dataset_id, args.storage)
    print(f"exported {args.data} -> {folder}: open it with MINARI_DATASETS_PATH={args.out} and "
          f"minari.load_dataset({args.dataset_id!r})")


IMPORT_COMMAND = SimpleNamespace(__doc__=__doc__, Args=ImportArgs, main=import_main)
EXPORT_COMMAND = SimpleNamespace(__doc__=__doc__, Args=ExportArgs, main=export_main)
