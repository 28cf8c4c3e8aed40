"""benches/compare.py's smoke run: every pipeline of the side-by-side comparison runs on a small
dataset and writes a file of its observed transitions and `factor - 1` counterfactuals of each
(compare.py counts each output's messages per topic, and stops where they differ), and the
report gives each one its times, with commands that name no folder of this machine."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from conftest import REPO, ctdg_infer


def test_compare_smoke_runs_every_pipeline(dataset_path, tmp_path):
    """A pipeline that fails is not an error of compare.py: it writes the row `| pipeline | | |
    not available: why |`. Here each must have run and been timed, ONNX Runtime's too where the
    tests require it (CTDG_REQUIRE_ORT); elsewhere its library may be missing, and its row says so."""
    report = tmp_path / "RESULTS.md"
    report.write_text("# Benchmarks\n")
    run = subprocess.run([sys.executable, str(REPO / "benches/compare.py"), "--smoke", "--data", str(dataset_path),
                          "--ctdg-infer", str(ctdg_infer()), "--write", str(report)],
                         capture_output=True, text=True, cwd=REPO)
    assert run.returncode == 0, run.stderr
    written = report.read_text()
    for pipeline in ("Python + onnxruntime-python", "Python + PyTorch", "ctdg-infer augment --backend tract",
                     "ctdg-infer augment --backend dense", "ctdg-infer augment --backend ort-cpu"):
        timed = re.search(rf"^\| {re.escape(pipeline)} \| \d+\.\d\d \| [\d,]+ \| .*\|$", written, re.MULTILINE)
        if not timed and pipeline.endswith("ort-cpu") and not os.environ.get("CTDG_REQUIRE_ORT"):
            assert f"| {pipeline} | | | not available: " in written, written
            continue
        assert timed, f"{pipeline} did not run:\n{written}"
    assert "torch replay matches onnxruntime" in run.stderr
    for folder in (REPO, tmp_path, dataset_path.parent, ctdg_infer().parent):
        assert str(folder) not in written, f"the report names {folder}:\n{written}"
    assert "augment models/acrobot/s-ctdg.onnx DATA -o OUT" in written, written
