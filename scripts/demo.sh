#!/usr/bin/env bash
# The main job on the shipped demo: build ctdg-infer, then augment the Acrobot demo dataset
# (2 000 transitions) fourfold with the shipped S-CTDG model.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh runtime
# The workspace's binaries, without the tract engine (the demo runs on the dense engine, which
# `auto` picks for its batches, or on ONNX Runtime's CPU provider where the dense engine does
# not outrun it): tract's crates are more than half of a build from nothing.
# The other dependencies are built with the features scripts/test.sh and the Python module
# build them with (docs/PYTHON.md), so a later test run builds tract, this crate and a few small
# crates whose features the test targets add (serde's, prost's) again.
cargo build --release --locked --workspace --bins --no-default-features --features ctdg-infer/ort,ctdg-infer/cuda
bin="${CARGO_TARGET_DIR:-target}/release/ctdg-infer"
"$bin" augment models/acrobot/s-ctdg.onnx models/acrobot/demo.mcap -o demo.augmented.mcap "$@"
"$bin" inspect demo.augmented.mcap
