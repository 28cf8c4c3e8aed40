"""Shared, session-scoped artefacts: one small collected dataset, one short training run, one export.

They go through the real command line (python -m ctdg_train ...), so the flags are tested too.
"""

import pytest
import torch

from ctdg_train.__main__ import main as cli

SEED = 3
TRANSITIONS = 1_200  # Acrobot episodes under a random policy run to the 500-step limit: 3 episodes


@pytest.fixture(scope="session", autouse=True)
def one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def dataset_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "train.mcap"
    cli(["collect", "--transitions", str(TRANSITIONS), "--seed", str(SEED), "--out", str(path)])
    return path


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory, dataset_path):
    path = tmp_path_factory.mktemp("run")
    cli(["train", "--data", str(dataset_path), "--out", str(path), "--iterations", "400",
         "--eval-every", "100", "--val-fraction", "0.3"])
    return path


@pytest.fixture(scope="session")
def exported(tmp_path_factory, run_dir):
    out = tmp_path_factory.mktemp("model")
    cli(["export", "--run", str(run_dir), "--out", str(out / "s-ctdg.onnx"), "--golden", str(out / "golden.json")])
    return out / "s-ctdg.onnx", out / "golden.json"
