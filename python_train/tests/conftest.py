"""Shared, session-scoped artefacts: one small collected dataset, one short training run, one export.

They go through the real command line (python -m ctdg_train ...), so the flags are tested too.
"""

import functools
import os
import pathlib

import pytest
import torch

from ctdg_train.__main__ import main as cli
from ctdg_train.dataset import read_dataset

REPO = pathlib.Path(__file__).resolve().parents[2]
SEED = 3
TRANSITIONS = 1_200  # Acrobot episodes under a random policy run to the 500-step limit: 3 episodes


def ctdg_infer() -> pathlib.Path:
    """The Rust binary: $CTDG_INFER (scripts/test.sh sets it) or the default cargo target; the
    test is skipped when neither is there."""
    path = os.environ.get("CTDG_INFER")
    if path:
        return pathlib.Path(path)
    default = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target")) / "release/ctdg-infer"
    if not default.exists():
        pytest.skip("ctdg-infer is not built (cargo build --release, or set CTDG_INFER)")
    return default


def pytest_configure(config):
    """With CTDG_REQUIRE_ORT set (scripts/test.sh, which installs every optional package), a
    module that `pytest.importorskip` cannot import fails the test, or its file's collection,
    instead of skipping it: there a missing module is a broken install. Other skips stay skips."""
    if not os.environ.get("CTDG_REQUIRE_ORT"):
        return
    importorskip = pytest.importorskip

    def import_or_fail(modname, *args, **kwargs):
        __tracebackhide__ = True
        try:
            return importorskip(modname, *args, **kwargs)
        except pytest.skip.Exception as skipped:
            pytest.fail(f"CTDG_REQUIRE_ORT is set, and {modname} does not import: {skipped.msg}", pytrace=False)

    pytest.importorskip = import_or_fail
    config.add_cleanup(lambda: setattr(pytest, "importorskip", importorskip))


@pytest.fixture(scope="session", autouse=True)
def one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def read():
    """read_dataset, once per file: the tests only read the arrays."""
    return functools.cache(read_dataset)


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


# Offline RL: a few dozen MuJoCo transitions, many Diabetes subjects (the counterfactual means
# are checked on them), and runs of a few steps with evaluations of a few episodes.
MUJOCO_TRANSITIONS = 40
DIABETES_SUBJECTS = 8_000


@pytest.fixture(scope="session")
def mujoco_path(tmp_path_factory):
    """One short recording per MuJoCo env, by the collector's env name."""
    out = tmp_path_factory.mktemp("mujoco")

    def collect(env: str):
        path = out / f"{env}.mcap"
        if not path.exists():
            cli(["collect", "--env", env, "--transitions", str(MUJOCO_TRANSITIONS), "--seed", str(SEED),
                 "--out", str(path)])
        return path
    return collect


@pytest.fixture(scope="session")
def diabetes_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("diabetes") / "diabetes.mcap"
    cli(["collect", "--env", "diabetes", "--transitions", str(2 * DIABETES_SUBJECTS), "--seed", str(SEED),
         "--out", str(path)])
    return path


def train_and_export(tmp_path_factory, algo: str, data, *flags: str):
    """A short `algo` run on `data` and its export: (run dir, model, golden file)."""
    run = tmp_path_factory.mktemp(f"run-{algo}")
    cli([algo, "--data", str(data), "--out", str(run), *flags])
    model = run / f"{algo}.onnx"
    cli(["export", "--run", str(run), "--out", str(model), "--golden", str(run / f"{algo}.golden.json")])
    return run, model, run / f"{algo}.golden.json"


@pytest.fixture(scope="session")
def acrobot_d3qn(tmp_path_factory, dataset_path):
    return train_and_export(tmp_path_factory, "d3qn", dataset_path, "--steps", "30", "--eval-every", "15",
                            "--eval-episodes", "2")


@pytest.fixture(scope="session")
def halfcheetah_td3(tmp_path_factory, mujoco_path):
    return train_and_export(tmp_path_factory, "td3", mujoco_path("halfcheetah"), "--steps", "20",
                            "--eval-every", "10", "--eval-episodes", "1")


@pytest.fixture(scope="session")
def diabetes_d3qn(tmp_path_factory, diabetes_path):
    return train_and_export(tmp_path_factory, "d3qn", diabetes_path, "--steps", "600", "--eval-every", "300",
                            "--eval-episodes", "400")


@pytest.fixture(scope="session")
def image_run(tmp_path_factory):
    """A rendered Acrobot dataset at 32x32 and both image frameworks trained on it briefly:
    `images.mcap`, `s-ctdg.onnx` (run `s-ctdg/`), the CAE (`cae/`) and the WRe-CTDG on its
    latents, `wre-ctdg.onnx` (run `wre-ctdg/`)."""
    root = tmp_path_factory.mktemp("images")
    data = str(root / "images.mcap")
    # two Acrobot episodes (500 random steps each, then a second one): a validation split needs two
    cli(["collect", "--env", "acrobot", "--render", "32", "--transitions", "520", "--seed", "5", "--out", data])
    cli(["s-ctdg-image", "--data", data, "--out", str(root / "s-ctdg"), "--iterations", "3", "--eval-every", "3",
         "--base", "4", "--batch-size", "4"])
    cli(["export", "--run", str(root / "s-ctdg"), "--out", str(root / "s-ctdg.onnx")])
    cli(["cae", "--data", data, "--out", str(root / "cae"), "--iterations", "3", "--eval-every", "3", "--base", "4",
         "--bottleneck", "4", "--batch-size", "8"])
    cli(["wre-ctdg", "--data", data, "--cae", str(root / "cae"), "--out", str(root / "wre-ctdg"), "--iterations", "3",
         "--eval-every", "3"])
    cli(["export", "--run", str(root / "wre-ctdg"), "--out", str(root / "wre-ctdg.onnx")])
    return root
