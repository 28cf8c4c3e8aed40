#!/usr/bin/env bash
# The GPU check of the CUDA path, for a machine with an NVIDIA GPU and the `onnxruntime-gpu`
# wheel (CUDA 13 and cuDNN from pip) in the active Python environment:
#   1. ONNX Runtime's CUDA provider really runs the graph (`--backend ort-cuda` succeeds),
#   2. its outputs match torch's golden file (1e-3 relative) like the CPU backends (1e-4),
#   3. the bench table on this GPU, beside the CPU backends, into $OUT (default benches/).
# Usage: scripts/gpu-check.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-${OUT:-benches}}"
mkdir -p "$out"
bin="${CARGO_TARGET_DIR:-target}/release/ctdg-infer"
[ -x "$bin" ] || cargo build --release --locked
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$out/gpu.txt"
# 1: must say `backend ort-cuda`, never fall back.
"$bin" augment models/acrobot/s-ctdg.onnx models/acrobot/demo.mcap -o "$out/gpu-demo.mcap" --backend ort-cuda | tee -a "$out/gpu.txt"
# 2: the golden test opens ort-cuda when it registers and compares it with torch.
CTDG_REQUIRE_ORT=1 cargo test --release --locked --test cli every_backend_matches_torch_on_the_golden_file ort_and_tract_agree
# 3: the throughput table, every backend.
"$bin" bench models/acrobot/s-ctdg.onnx --backend all --seconds 3 | tee "$out/bench-gpu.txt"
"$bin" bench models/acrobot/s-ctdg.onnx --backend all --seconds 3 --json > "$out/bench-gpu.json"
