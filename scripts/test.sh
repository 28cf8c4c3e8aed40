#!/usr/bin/env bash
# Every test: the README's demo, the Rust crate's (unit, integration, doc), the GPU carry script's
# and python_train's (the ctdg_infer module's among them: python_train/tests/test_module.py),
# after installing what they need. ONNX Runtime tests are required here, not skipped (CTDG_REQUIRE_ORT).
set -euo pipefail
cd "$(dirname "$0")/.."
# The module is built after the workspace's tests, which compile what it shares with them.
CTDG_MODULE=later source scripts/setup.sh full
export CTDG_REQUIRE_ORT=1
# The README's first command, first: its build leaves tract out (scripts/demo.sh), says so when
# asked for it, and the workspace's build below puts it back into target/release/ctdg-infer.
scripts/demo.sh > /dev/null
bin="${CARGO_TARGET_DIR:-target}/release/ctdg-infer"
demo="$(mktemp -d)"
trap 'rm -rf "$demo"' EXIT
if "$bin" augment models/acrobot/s-ctdg.onnx models/acrobot/demo.mcap -o "$demo/tract.mcap" --backend tract 2> "$demo/err"; then
    echo "the demo's build ran tract, which it leaves out" >&2
    exit 1
fi
grep -q 'built without the `tract` feature' "$demo/err"
# The workspace: its dependencies are compiled once, with the features the module needs too, and
# the module's build below compiles the binding crate and pyo3's crates only (its tests are Python's).
cargo test --release --locked --workspace
# The benches compile (they have criterion's harness, which `cargo test` does not build).
cargo build --release --locked --workspace --benches
# The demo's output is the full build's, byte for byte.
"$bin" augment models/acrobot/s-ctdg.onnx models/acrobot/demo.mcap -o "$demo/full.mcap" > /dev/null
cmp demo.augmented.mcap "$demo/full.mcap"
install_ctdg_infer
# The GPU machine's carry plan: its split and reassembly, on synthetic parts (no network).
scripts/test-gpu-carry.sh
CTDG_INFER="$(cd "${CARGO_TARGET_DIR:-target}" && pwd)/release/ctdg-infer"
export CTDG_INFER
python -m pytest -q python_train/tests
