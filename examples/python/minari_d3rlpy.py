"""Worked example (docs/ECOSYSTEM.md): Minari's DataCollector records random Acrobot-v1 episodes;
ctdg_train imports them (noise none, no ground truth), trains WRe-CTDG on them and exports it;
ctdg_infer augments the import; ctdg_train exports that to Minari; d3rlpy's DiscreteCQL trains on it.

    python examples/python/minari_d3rlpy.py runs/minari-example [--wre-iterations 200] [--cql-steps 200]

Prints, among the training's and export's own lines (backend and loss vary with the machine):
    recorded 4 Minari episodes of Acrobot-v1, 400 steps
    imported 400 transitions: states [400, 2, 6], noise none
    augmented: 400 observed + 1200 counterfactual transitions, backend ort-cpu
    exported 1204 episodes, 1600 steps, to example/acrobot-augmented-v0
    DiscreteCQL: 200 steps on 1600 transitions, loss 1.2096
"""

import argparse
import logging
import os
from pathlib import Path

import ctdg_infer
import d3rlpy
import gymnasium as gym
import minari
import structlog

from ctdg_train import minari_io
from ctdg_train.__main__ import main as ctdg_train

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
# Absolute: Minari's DataCollector joins a relative MINARI_DATASETS_PATH onto itself.
parser.add_argument("workdir", type=lambda p: Path(p).resolve())
for flag, default in (("--episodes", 4), ("--max-steps", 100), ("--wre-iterations", 200), ("--cql-steps", 200)):
    parser.add_argument(flag, type=int, default=default)
args = parser.parse_args()
os.environ["MINARI_DATASETS_PATH"] = str(args.workdir / "minari")  # Minari's datasets root, read at each call
structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))  # d3rlpy's info lines

# 1. Record random episodes with Minari's own DataCollector: each one T steps, T + 1 observations [6].
env = minari.DataCollector(gym.make("Acrobot-v1", max_episode_steps=args.max_steps))
env.action_space.seed(0)
for episode in range(args.episodes):
    env.reset(seed=episode)
    done = False
    while not done:
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
source = env.create_dataset("example/acrobot-random-v0", eval_env="Acrobot-v1", algorithm_name="uniform random",
                            author="ctdg", author_email="none", code_permalink="examples/python/minari_d3rlpy.py",
                            description="random Acrobot-v1 episodes")
print(f"recorded {source.total_episodes} Minari episodes of Acrobot-v1, {source.total_steps} steps")

# 2. Import into the contract: states of 2 frames [N, 2, 6], no ground-truth counterfactuals.
data, run, model = args.workdir / "data.mcap", args.workdir / "wre-ctdg", args.workdir / "wre-ctdg.onnx"
n = minari_io.import_minari("example/acrobot-random-v0", data, stack=2)
print(f"imported {n} transitions: states [{n}, 2, 6], noise none")

# 3. Train WRe-CTDG on the observed transitions and export Algorithm 1 as one graph (contract §2.1).
ctdg_train(["wre-ctdg", "--data", str(data), "--out", str(run), "--iterations", str(args.wre_iterations),
            "--eval-every", str(args.wre_iterations)])
ctdg_train(["export", "--run", str(run), "--out", str(model)])

# 4. Augment: factor 4 = 3 counterfactuals per observed transition, drawn by seed 0.
done = ctdg_infer.augment(str(model), str(data), str(args.workdir / "augmented.mcap"), factor=4, seed=0)
print(f"augmented: {done['observed']} observed + {done['counterfactuals']} counterfactual transitions, "
      f"backend {done['backend']}")

# 5. Export as a Minari dataset: the observed episodes, then each counterfactual a one-step episode.
minari_io.export_minari(args.workdir / "augmented.mcap", args.workdir / "minari", "example/acrobot-augmented-v0")
augmented = minari.load_dataset("example/acrobot-augmented-v0")
print(f"exported {augmented.total_episodes} episodes, {augmented.total_steps} steps, to example/acrobot-augmented-v0")

# 6. d3rlpy's MDPDataset: observations [R, 12], a row a step, plus a timeout row ending each episode not terminated.
mdp = d3rlpy.dataset.MDPDataset(**minari_io.mdp_columns(augmented), action_space=d3rlpy.ActionSpace.DISCRETE)

# 7. Train DiscreteCQL on it: observations [12] (2 frames of 6), 3 actions.
cql = d3rlpy.algos.DiscreteCQLConfig(batch_size=32).create(device="cpu:0")
history = cql.fit(mdp, n_steps=args.cql_steps, n_steps_per_epoch=args.cql_steps, show_progress=False,
                  logger_adapter=d3rlpy.logging.NoopAdapterFactory())
print(f"DiscreteCQL: {args.cql_steps} steps on {mdp.transition_count} transitions, loss {history[-1][1]['loss']:.4f}")
