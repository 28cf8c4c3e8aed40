"""examples/python/ray_augment.py: a folder of MCAP files augmented as a Ray Data job on a local Ray
instance of two CPUs, each file by a worker's ctdg_infer, each output byte for byte what the
command line writes for that file and seed on the same engine."""

import shutil
import subprocess
import sys

import pytest

from conftest import REPO, ctdg_infer

pytest.importorskip("ray", reason="ray is not installed (python_train's ecosystem extra)")
pytest.importorskip("ctdg_infer", reason="the ctdg_infer module is not installed (scripts/setup.sh full builds it)")

MODEL = REPO / "models/acrobot/wre-ctdg.onnx"


def test_ray_job_augments_every_file_as_the_command_line_does(tmp_path, dataset_path):
    src, out = tmp_path / "in", tmp_path / "out"
    src.mkdir()
    shutil.copy(REPO / "models/acrobot/demo.mcap", src / "a.mcap")  # 2 000 transitions
    shutil.copy(dataset_path, src / "b.mcap")  # the collected test dataset: 1 200
    run = subprocess.run([sys.executable, str(REPO / "examples/python/ray_augment.py"), str(MODEL), str(src), str(out),
                          "--factor", "3", "--seed", "7", "--workers", "2", "--backend", "dense"],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-4000:]
    assert run.stdout.splitlines()[-3:] == [
        f"a.mcap -> {out / 'a.augmented.mcap'}: 2000 observed + 4000 counterfactual transitions, seed 7",
        f"b.mcap -> {out / 'b.augmented.mcap'}: 1200 observed + 2400 counterfactual transitions, seed 8",
        "2 files: 3200 observed + 6400 counterfactual transitions",
    ]
    for seed, name in enumerate(("a", "b"), start=7):
        expected = tmp_path / f"{name}.cli.mcap"
        cli = subprocess.run([str(ctdg_infer()), "augment", str(MODEL), str(src / f"{name}.mcap"), "-o", str(expected),
                              "--factor", "3", "--seed", str(seed), "--backend", "dense"], capture_output=True, text=True)
        assert cli.returncode == 0, cli.stderr
        assert (out / f"{name}.augmented.mcap").read_bytes() == expected.read_bytes()
    assert sorted(p.name for p in out.iterdir()) == ["a.augmented.mcap", "b.augmented.mcap"]
