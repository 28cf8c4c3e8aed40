"""benches/compare.py's smoke run: every pipeline of the side-by-side comparison runs on a small
dataset and writes the same augmented transitions, and the report names each one, with commands
that name no folder of this machine."""

from __future__ import annotations

import subprocess
import sys

from conftest import REPO, ctdg_infer


def test_compare_smoke_runs_every_pipeline(dataset_path, tmp_path):
    report = tmp_path / "RESULTS.md"
    report.write_text("# Benchmarks\n")
    run = subprocess.run([sys.executable, str(REPO / "benches/compare.py"), "--smoke", "--data", str(dataset_path),
                          "--ctdg-infer", str(ctdg_infer()), "--write", str(report)],
                         capture_output=True, text=True, cwd=REPO)
    assert run.returncode == 0, run.stderr
    written = report.read_text()
    for pipeline in ("Python + onnxruntime-python", "Python + PyTorch", "ctdg-infer augment --backend tract",
                     "ctdg-infer augment --backend dense", "ctdg-infer augment --backend ort-cpu"):
        assert f"| {pipeline} |" in written, written
    assert "torch replay matches onnxruntime" in run.stderr
    for folder in (REPO, tmp_path, dataset_path.parent, ctdg_infer().parent):
        assert str(folder) not in written, f"the report names {folder}:\n{written}"
    assert "augment models/acrobot/s-ctdg.onnx DATA -o OUT" in written, written
