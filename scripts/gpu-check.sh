#!/usr/bin/env bash
# The GPU check of the CUDA path, on a machine with an NVIDIA GPU and no Rust toolchain: it runs
# the built binaries (the release CLI and the integration-test binary), never cargo.
#   1. ONNX Runtime's CUDA provider opens every shipped model with CPU fallback disabled, and
#      `augment --backend ort-cuda` succeeds on the demo (never falls back);
#   2. the golden test (every backend against torch on every shipped model: 1e-4 relative on
#      the CPU, 1e-3 on CUDA) and the ort/tract agreement test, with CTDG_REQUIRE_ORT=1;
#   3. `bench` on the GPU beside the CPU engines at batch sizes up to 65 536 (text and JSON);
#   4. `augment` end to end on a file of at least 1 000 000 transitions made here from the
#      shipped demo (scripts/replicate_dataset.py), against pure inference (step 3);
#   5. the image models (both frameworks, Acrobot 64x64): `bench` in frames per second at
#      IMAGE_BATCHES, and `augment` of the image demo.
# Every step runs even if an earlier one failed, so one run records all it can; the exit status
# is non-zero if any failed. What it measures lands in OUT_DIR (default $OUT, else
# target/gpu-check): gpu.txt, tests.txt, bench-gpu.txt, bench-gpu.json, augment.txt, images.txt,
# summary.txt.
#
# Usage: scripts/gpu-check.sh [--ort-lib PATH] [OUT_DIR]
#   the library: --ort-lib, else $ORT_DYLIB_PATH (one of them is required: the check says which
#   library ran). scripts/gpu-carry.sh device-run calls this on the lent machine.
# Environment (defaults in brackets):
#   CTDG_BIN [target/release/ctdg-infer], CTDG_TEST_BIN [newest target/release/deps/cli-*]
#   CTDG_BACKEND [ort-cuda]: ort-cpu runs every step on a machine without a GPU (a dry run of this
#     script; nvidia-smi is then optional)
#   CTDG_BIG_MCAP: a ready million-transition file (else made here, needs the `mcap` package)
#   BENCH_BATCHES [1,64,512,4096,16384,65536], BENCH_SECONDS [1], AUGMENT_BATCHES [4096 65536],
#   IMAGE_BATCHES [1,16,64,256],
#   BIG_TRANSITIONS [1000000] (fewer only for a dry run: the check is about a million)
set -euo pipefail

lib="${ORT_DYLIB_PATH:-}"
out=""
while [ $# -gt 0 ]; do
    case $1 in
        --ort-lib) lib=$2; shift 2 ;;
        -*) echo "gpu-check: unknown option $1" >&2; exit 2 ;;
        *) out=$1; shift ;;
    esac
done
[ -n "$lib" ] || { echo "gpu-check: name the ONNX Runtime library (--ort-lib PATH or ORT_DYLIB_PATH)" >&2; exit 2; }
[ -f "$lib" ] || { echo "gpu-check: no ONNX Runtime library at $lib" >&2; exit 2; }
# Paths given are the caller's; the steps run from the repo root.
lib=$(cd "$(dirname "$lib")" && pwd -P)/$(basename "$lib")
if [ -n "$out" ] || [ -n "${OUT:-}" ]; then
    out="${out:-$OUT}"
    mkdir -p "$out" && out=$(cd "$out" && pwd -P)
fi
cd "$(dirname "$0")/.."
out="${out:-target/gpu-check}"
# The tests open ONNX Runtime with default options, which read ORT_DYLIB_PATH.
export ORT_DYLIB_PATH="$lib"
backend="${CTDG_BACKEND:-ort-cuda}"
bin="${CTDG_BIN:-target/release/ctdg-infer}"
test_bin="${CTDG_TEST_BIN:-$(ls -t target/release/deps/cli-* 2>/dev/null | grep -v '\.d$' | head -1 || true)}"
[ -x "$bin" ] || { echo "gpu-check: no ctdg-infer binary at $bin (CTDG_BIN)" >&2; exit 2; }
[ -x "$test_bin" ] || { echo "gpu-check: no integration-test binary (CTDG_TEST_BIN)" >&2; exit 2; }
mkdir -p "$out"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
: > "$out/summary.txt"

# CUDA and cuDNN: the pip packages of this Python (torch's on the lent machine), for the
# libraries that ONNX Runtime's CUDA provider loads by name.
cuda_dirs=$(python3 -c 'import os, sys
seen = []
for p in sys.path:
    for d in ("nvidia/cu13/lib", "nvidia/cu12/lib", "nvidia/cudnn/lib", "nvidia/cufft/lib", "nvidia/curand/lib",
              "nvidia/cublas/lib", "nvidia/cuda_runtime/lib", "nvidia/cuda_nvrtc/lib"):
        d = os.path.join(p, d)
        if os.path.isdir(d) and d not in seen: seen.append(d)
print(":".join(seen))' 2>/dev/null || true)
# The toolkit's own folder last: it has CUDA but not cuDNN.
[ ! -d /usr/local/cuda/lib64 ] || cuda_dirs="${cuda_dirs:+$cuda_dirs:}/usr/local/cuda/lib64"
[ -z "$cuda_dirs" ] || export LD_LIBRARY_PATH="$cuda_dirs${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"

failed=()
# step NAME FUNCTION: runs it, records PASS/FAIL in summary.txt, carries on either way.
step() {
    echo "== $1"
    if "$2"; then
        echo "PASS $1" | tee -a "$out/summary.txt"
    else
        echo "FAIL $1" | tee -a "$out/summary.txt"
        failed+=("$1")
    fi
}

# Bodies run as `if` conditions, where bash ignores `set -e`: every command checks itself.
machine() {
    {
        echo "library: $lib"
        echo "LD_LIBRARY_PATH: ${LD_LIBRARY_PATH:-}"
        echo "backend checked: $backend"
    } > "$out/gpu.txt"
    # What the CUDA provider would load, and from where: the first thing to read if it fails.
    local provider
    provider="$(dirname "$lib")/libonnxruntime_providers_cuda.so"
    if [ -f "$provider" ]; then
        ldd "$provider" | grep -E 'cuda|cublas|curand|cufft|cudnn|nvrtc|not found' | sed 's/^\s*/ldd: /' >> "$out/gpu.txt" || true
    fi
    if command -v nvidia-smi > /dev/null; then
        nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee -a "$out/gpu.txt" || return 1
    else
        echo "no nvidia-smi here" | tee -a "$out/gpu.txt"
        [ "$backend" != ort-cuda ] || return 1
    fi
}

# Opening a session is what refuses a node that CUDA cannot run (CPU fallback is disabled), so
# a short bench per model proves the provider takes every node of every shipped model. ort-cpu
# is named beside it so that `bench`'s matrix-product ceiling runs on that engine alone, not on
# every CPU engine, for each model.
opened=0
every_model_opens() {
    local m ok=0 backends=$backend
    [ "$backend" = ort-cpu ] || backends="$backend,ort-cpu"
    for m in models/*/*.onnx; do
        if "$bin" bench "$m" --backend "$backends" --batch 1 --seconds 0.05 --ort-lib "$lib" > "$work/open.txt" 2>&1; then
            echo "$backend opens $m: $(grep -E "^$backend " "$work/open.txt" | head -1)" | tee -a "$out/gpu.txt"
        else
            echo "$backend REFUSED $m: $(tail -3 "$work/open.txt" | tr '\n' ' ')" | tee -a "$out/gpu.txt"
            ok=1
        fi
    done
    [ $ok -eq 0 ] && opened=1
    return $ok
}

# `augment` prints the provider it chose (stderr) and the backend that ran (stdout).
augment_demo() {
    "$bin" augment models/acrobot/s-ctdg.onnx models/acrobot/demo.mcap -o "$work/demo.mcap" \
        --backend "$backend" --ort-lib "$lib" > "$work/demo.txt" 2>&1
    local rc=$?
    tee -a "$out/gpu.txt" < "$work/demo.txt"
    [ $rc -eq 0 ] && grep -q "backend $backend\$" "$work/demo.txt"
}

tests=(every_backend_matches_torch_on_every_shipped_model ort_and_tract_agree)
golden_tests() {
    local t n
    : > "$out/tests.txt"
    # A filter that matches no test runs nothing and passes: count each one first.
    for t in "${tests[@]}"; do
        n=$("$test_bin" --list --exact "$t" 2>/dev/null | grep -c ': test$' || true)
        if [ "$n" -ne 1 ]; then
            echo "the test binary has no test named $t ($n matches)" | tee -a "$out/tests.txt"
            return 1
        fi
    done
    # The golden test compares ort-cuda where it opens, which step 2 checked. A test binary that
    # knows CTDG_REQUIRE_CUDA (a later change to tests/cli.rs) asserts that itself.
    if [ "$backend" = ort-cuda ] && grep -aqF CTDG_REQUIRE_CUDA "$test_bin"; then
        export CTDG_REQUIRE_CUDA=1
        echo "CTDG_REQUIRE_CUDA=1: the golden test must open ort-cuda" >> "$out/tests.txt"
    fi
    CTDG_REQUIRE_ORT=1 "$test_bin" --exact "${tests[@]}" > "$work/tests.txt" 2>&1
    local rc=$?
    tee -a "$out/tests.txt" < "$work/tests.txt"
    [ $rc -eq 0 ] && grep -q "^running ${#tests[@]} tests\$" "$work/tests.txt" &&
        grep -q "test result: ok. ${#tests[@]} passed" "$work/tests.txt" || return 1
    # Without CTDG_REQUIRE_CUDA the test skips a CUDA that does not open: no pass on CPU alone.
    if [ "$backend" = ort-cuda ] && [ -z "${CTDG_REQUIRE_CUDA:-}" ] && [ "$opened" != 1 ]; then
        echo "ort-cuda did not open on every model (step 2), so the test compared the CPU backends only" |
            tee -a "$out/tests.txt"
        return 1
    fi
}

big_transitions="${BIG_TRANSITIONS:-1000000}"
batches="${BENCH_BATCHES:-1,64,512,4096,16384,65536}"
seconds="${BENCH_SECONDS:-1}"
# `all` with the library named: tract, dense, ort-cpu and ort-cuda, in turns at each batch size;
# a backend that cannot open is listed as skipped. One run gives the table and its JSON.
bench_gpu() {
    "$bin" bench models/acrobot/s-ctdg.onnx --backend all --batch "$batches" --seconds "$seconds" \
        --ort-lib "$lib" --export-json "$out/bench-gpu.json" 2>&1 | tee "$out/bench-gpu.txt" || return 1
    # The backend under check measured at the largest batch size, in both.
    grep -qE "^$backend +${batches##*,} " "$out/bench-gpu.txt" || return 1
    python3 - "$out/bench-gpu.json" "$backend" "${batches##*,}" <<'PY'
import json, sys
report = json.load(open(sys.argv[1]))
measured = {(r["measurement"]["backend"], r["measurement"]["batch"]) for r in report["results"]}
sys.exit(0 if (sys.argv[2], int(sys.argv[3])) in measured else 1)
PY
}

# A million transitions: too large to carry, so made here from the shipped demo.
big_augment() {
    local big="${CTDG_BIG_MCAP:-}" b start end
    : > "$out/augment.txt"
    if [ -z "$big" ] || [ ! -f "$big" ]; then
        big="$work/big.mcap"
        python3 scripts/replicate_dataset.py models/acrobot/demo.mcap "$big" --transitions "$big_transitions" 2>&1 |
            tee -a "$out/augment.txt" || return 1
    fi
    echo "input: $big, $(stat -c %s "$big") bytes" | tee -a "$out/augment.txt"
    local batches_run=()
    for b in ${AUGMENT_BATCHES:-4096 65536}; do
        start=$(date +%s.%N)
        "$bin" augment models/acrobot/s-ctdg.onnx "$big" -o "$work/big.augmented.mcap" --backend "$backend" \
            --batch "$b" --ort-lib "$lib" 2>&1 | tee -a "$out/augment.txt" || return 1
        end=$(date +%s.%N)
        echo "batch $b: wall $(awk -v a="$start" -v b="$end" 'BEGIN {printf "%.2f", b - a}') s with start-up" |
            tee -a "$out/augment.txt"
        rm -f "$work/big.augmented.mcap"
        batches_run+=("$b")
    done
    # Against pure inference: augment's model rows from its summary line (fewer than its
    # counterfactuals where they share rows); bench's rows/s at the same batch size come from
    # step 3's JSON.
    python3 - "$out/augment.txt" "$out/bench-gpu.json" "$backend" "${batches_run[@]}" <<'PY' |
import json, re, sys
text = open(sys.argv[1]).read()
try:
    bench = {r["measurement"]["batch"]: r["measurement"]["rows_per_second"]
             for r in json.load(open(sys.argv[2]))["results"] if r["measurement"]["backend"] == sys.argv[3]}
except (OSError, ValueError, KeyError):
    bench = {}
runs = re.findall(r"(\d+) observed \+ \d+ counterfactual transitions \(.*?, (\d+) model rows\) in ([\d.]+) s, (\d+) transitions/s", text)
if len(runs) != len(sys.argv[4:]):
    sys.exit(f"found {len(runs)} augment reports for {len(sys.argv[4:])} runs")
for (observed, model_rows, seconds, rate), batch in zip(runs, map(int, sys.argv[4:])):
    rows = int(model_rows) / float(seconds)
    pure = bench.get(batch)
    share = f", {100 * rows / pure:.0f}% of pure inference ({pure:.0f} rows/s)" if pure else ", no bench row at this batch"
    print(f"augment {sys.argv[3]} batch {batch}: {observed} observed, {rate} transitions/s end to end, "
          f"{rows:.0f} model rows/s{share}")
PY
        tee -a "$out/augment.txt" "$out/summary.txt"
}

# A row of an image model is one generated frame; augment of the image demo decodes and encodes
# its PNGs on the CPU around the GPU's frames.
image_models() {
    local m
    : > "$out/images.txt"
    for m in models/acrobot/s-ctdg-image.onnx models/acrobot/wre-ctdg-image.onnx; do
        "$bin" bench "$m" --backend "$backend" --batch "${IMAGE_BATCHES:-1,16,64,256}" --seconds "$seconds" \
            --ort-lib "$lib" 2>&1 | tee -a "$out/images.txt" || return 1
        # This model's summary line, not the file's: the first model's would pass for both.
        "$bin" augment "$m" models/acrobot/demo-images.mcap -o "$work/images.mcap" --backend "$backend" \
            --ort-lib "$lib" 2>&1 | tee "$work/image-augment.txt" | tee -a "$out/images.txt" || return 1
        grep -q "backend $backend\$" "$work/image-augment.txt" || return 1
        rm -f "$work/images.mcap"
    done
}

step "machine and library" machine
step "$backend opens every shipped model (no CPU fallback)" every_model_opens
step "augment --backend $backend on the demo" augment_demo
step "golden and agreement tests (CTDG_REQUIRE_ORT=1)" golden_tests
step "bench, batch up to ${batches##*,} (table and JSON)" bench_gpu
step "augment $big_transitions transitions on $backend" big_augment
step "image models: bench and augment of the image demo on $backend" image_models
echo "results in $out: $(ls "$out" | tr '\n' ' ')"
if [ ${#failed[@]} -gt 0 ]; then
    echo "gpu-check: FAILED: ${failed[*]}" | tee -a "$out/summary.txt"
    exit 1
fi
echo "gpu-check: all passed" | tee -a "$out/summary.txt"
