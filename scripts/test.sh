#!/usr/bin/env bash
# Every test: the Rust crate's (unit, integration, doc), the GPU carry script's and python_train's, after installing
# what they need. ONNX Runtime tests are required here, not skipped (CTDG_REQUIRE_ORT).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh full
export CTDG_REQUIRE_ORT=1
cargo test --release --locked
# The GPU machine's carry plan: its split and reassembly, on synthetic parts (no network).
scripts/test-gpu-carry.sh
export CTDG_INFER="$(cd "${CARGO_TARGET_DIR:-target}" && pwd)/release/ctdg-infer"
python -m pytest -q python_train/tests
