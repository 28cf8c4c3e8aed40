#!/usr/bin/env bash
# A long mutation campaign before a release: N damaged copies of each dataset fixture, of each
# shipped model, and of both through the real binary (the same tests the test command runs
# with a few hundred). Every mutant must be refused with an error or read in full, without a
# panic, an abort, an allocation past the bound, or a file left behind.
# Usage: scripts/mutate.sh [N]   (default 5000)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh runtime
export CTDG_MUTANTS="${1:-5000}"
# The whole output in a log (a build error would otherwise show nothing), its summary here.
log="$(mktemp -t ctdg-mutate.XXXXXX.log)"
echo "full output: $log" >&2
# The workspace, as test.sh builds it: the root package alone resolves other features, another build.
cargo test --release --locked --workspace --test cli mutants_ -- --nocapture --test-threads 1 2>&1 | tee "$log" |
    grep -oE "(datasets|models|binary): .* failures|test result.*|panicked.*|FAILED.*|^error.*"
