#!/usr/bin/env bash
# Tests scripts/gpu-carry.sh without a GPU or a network: a synthetic wheel of a few MB is split
# with small parts, and the generated device commands run here, each in a fresh copy of the
# tree holding only what that call carries (as the device tool lays it), with a temporary
# folder standing in for the device's $CTDG_GPU_DIR. The wheel must come back byte for byte and
# install; a corrupted, missing, repeated or uncarried part, a cold machine and a damaged
# assembly must each stop with its message and a non-zero status. gpu-check.sh itself is
# replaced by a recorder of what it was handed (CTDG_GPU_CHECK).
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
T=$(mktemp -d)
fails=0
ok() { echo "ok: $*"; }
bad() { echo "FAIL: $*" >&2; fails=$((fails + 1)); }

name=onnxruntime_gpu-1.31.1-py3-none-any.whl
# wheel PATH PACKAGE VERSION FILE=CONTENT_FILE...: a valid py3-none-any wheel, stored (not
# deflated) so that its size is its payload's.
wheel() {
    python3 - "$@" <<'PY'
import base64, hashlib, sys, zipfile
path, package, version, *entries = sys.argv[1:]
info = f"{package.replace('-', '_')}-{version}.dist-info"
files = {name: open(source, "rb").read() for name, source in (e.split("=", 1) for e in entries)}
files[f"{info}/METADATA"] = f"Metadata-Version: 2.1\nName: {package}\nVersion: {version}\n".encode()
files[f"{info}/WHEEL"] = b"Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: false\nTag: py3-none-any\n"
record = "".join(
    f"{n},sha256={base64.urlsafe_b64encode(hashlib.sha256(d).digest()).rstrip(b'=').decode()},{len(d)}\n"
    for n, d in files.items()
) + f"{info}/RECORD,,\n"
files[f"{info}/RECORD"] = record.encode()
with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
    for n, d in files.items():
        z.writestr(n, d)
PY
}
# A source tree "here": a git repo with the script, .gpu-carry/ ignored as in the project. It
# is built in $built, then moved away: the device lacks that path, as it lacks this machine's.
built=$T/built/main
src=$built
mkdir -p "$src/scripts" "$src/.gpu-carry/download"
cp "$repo/scripts/gpu-carry.sh" "$src/scripts/"
printf '/.gpu-carry/\n/target/\n' > "$src/.gitignore"
git -C "$src" init -q

# The wheel: around 3 MB of random bytes standing in for libonnxruntime.so.
head -c 3000000 /dev/urandom > "$T/payload.so"
: > "$T/empty.py"
wheel "$src/.gpu-carry/download/$name" onnxruntime-gpu 1.31.1 \
    onnxruntime/__init__.py="$T/empty.py" onnxruntime/capi/libonnxruntime.so.1.31.1="$T/payload.so"
wheel="$src/.gpu-carry/download/$name"

# Stand-ins for the release and test binaries (real ELF files, so strip works on them; the test
# binary holds the test names and the CLI path, as the real one does). Plan finds binaries under
# $CARGO_TARGET_DIR: point it at them, not at the caller's real build (CI may set one).
export CARGO_TARGET_DIR="$src/target"
mkdir -p "$src/target/release/deps"
cp "$(type -P true)" "$src/target/release/ctdg-infer"
{ cat "$(type -P true)"; printf '%s\n' every_backend_matches_torch_on_every_shipped_model ort_and_tract_agree \
    "$src/target/release/ctdg-infer"; } > "$src/target/release/deps/cli-0123abcd"
chmod +x "$src/target/release/deps/cli-0123abcd"
# Stand-ins for the small wheels, so that plan needs no network: installable, but their
# `mcap` cannot read, so the background million-transition file fails and device-run must
# say so and leave it to gpu-check.
echo 'raise ImportError("a stand-in")' > "$T/fake.py"
wheel "$src/.gpu-carry/download/mcap-1.6.0-py3-none-any.whl" mcap 1.6.0 mcap/__init__.py="$T/fake.py"
wheel "$src/.gpu-carry/download/zstandard-0.26.0-py3-none-any.whl" zstandard 0.26.0 zstandard/__init__.py="$T/fake.py"
mkdir -p "$src/models/acrobot"
cp "$repo/scripts/replicate_dataset.py" "$src/scripts/"
cp "$repo/models/acrobot/demo.mcap" "$src/models/acrobot/"

cat > "$T/record-check.sh" <<'SH'
#!/usr/bin/env bash
# Records what device-run hands gpu-check.sh.
{ echo "args $*"; echo "bin $CTDG_BIN"; echo "test_bin $CTDG_TEST_BIN"; echo "pwd $(pwd -P)"; } > "$RECORD"
SH
chmod +x "$T/record-check.sh"

dev=$T/device   # the device's $CTDG_GPU_DIR
# Device-init's background job (it fails at once on the stand-in mcap) must end before its
# folder is wiped.
settle() {
    local i
    for i in $(seq 50); do
        [ -f "$dev/big.pid" ] && kill -0 "$(cat "$dev/big.pid")" 2>/dev/null || return 0
        sleep 0.1
    done
}
wipe() { settle; rm -rf "$dev"; }
trap 'settle; rm -rf "$T"' EXIT
# call PATHS CMD: runs CMD as the device would: a fresh tree of the tracked and untracked
# files plus the carried PATHS (comma-separated), $OUT emptied, the device folder kept.
call() {
    local paths=$1 cmd=$2 tree=$T/tree p
    rm -rf "$tree" "$T/out" && mkdir -p "$tree" "$T/out"
    (cd "$src" && git ls-files -z --cached --others --exclude-standard | xargs -0 -r cp --parents -t "$tree")
    for p in ${paths//,/ }; do
        [ -e "$src/$p" ] || continue
        mkdir -p "$tree/$(dirname "$p")" && cp -r "$src/$p" "$tree/$p"
    done
    (cd "$tree" && CTDG_GPU_DIR="$dev" OUT="$T/out" CTDG_GPU_CHECK="$T/record-check.sh" RECORD="$T/recorded" \
        bash -c "$cmd") > "$T/log" 2>&1
}
# expect_fail NEEDLE PATHS CMD
expect_fail() {
    local needle=$1
    shift
    if call "$@"; then
        bad "expected a failure with '$needle'; it succeeded: $(cat "$T/log")"
    elif grep -qF "$needle" "$T/log"; then
        ok "refused: $(grep -F "$needle" "$T/log" | head -1)"
    else
        bad "expected '$needle' in: $(cat "$T/log")"
    fi
}
# The split's calls, as "paths<TAB>command" lines, into the array CALLS.
load_calls() {
    mapfile -t CALLS < <(cd "$src" && bash scripts/gpu-carry.sh calls .gpu-carry/parts "$name")
}
run_all() {
    local line
    for line in "${CALLS[@]}"; do
        call "${line%%$'\t'*}" "${line#*$'\t'}" || { bad "call failed: ${line#*$'\t'}: $(cat "$T/log")"; return 1; }
    done
}
check_result() {
    local what=$1
    if cmp -s "$wheel" "$dev/$name"; then ok "$what: the wheel came back byte for byte"; else bad "$what: wheel differs"; fi
    local lib=$dev/site/onnxruntime/capi/libonnxruntime.so.1.31.1
    if cmp -s "$T/payload.so" "$lib"; then ok "$what: installed library matches"; else bad "$what: installed library differs"; fi
    if grep -qxF "args --ort-lib $lib $T/out" "$T/recorded" 2>/dev/null; then
        ok "$what: gpu-check got --ort-lib $lib and \$OUT"
    else
        bad "$what: gpu-check was handed: $(cat "$T/recorded" 2>/dev/null)"
    fi
    strip -o "$T/cli.stripped" "$src/target/release/deps/cli-0123abcd"
    if [ -x "$dev/bin/ctdg-infer" ] && cmp -s "$dev/bin/cli" "$T/cli.stripped"; then
        ok "$what: binaries unpacked on the device"
    else
        bad "$what: binaries not unpacked"
    fi
    if [ "$(cd "$built" && pwd -P)" = "$T/tree" ] && [ -x "$built/target/release/ctdg-infer" ]; then
        ok "$what: the tests' build paths lead into the device tree"
    else
        bad "$what: $built does not lead to the device tree's binary"
    fi
}

# 1. The split alone: sizes, order, content.
(cd "$src" && bash scripts/gpu-carry.sh split "$wheel" .gpu-carry/parts $((300 << 10)) $((1 << 20)))
parts=$(grep -c '^[0-9]' "$src/.gpu-carry/parts/manifest.tsv")
if [ "$parts" -eq 4 ] && [ "$(stat -c %s "$src/.gpu-carry/parts/000")" -eq $((300 << 10)) ] &&
    cat "$src"/.gpu-carry/parts/[0-9][0-9][0-9] | cmp -s - "$wheel"; then
    ok "split into $parts parts, the first of 300 KiB, which concatenate to the wheel"
else
    bad "split: $parts parts; $(ls -l "$src/.gpu-carry/parts")"
fi

# 2. The happy path, through the real plan (which writes the calls' files): a low limit makes
# parts of 1 MiB.
if (cd "$src" && CTDG_CALL_LIMIT=$((2 << 20)) bash scripts/gpu-carry.sh plan --wheel "$wheel" --margin-mib 0) \
        > "$T/plan.txt" 2>&1; then
    ok "plan wrote $(ls "$src/.gpu-carry/calls" | grep -c '\.cmd$') command files"
else
    bad "plan failed: $(cat "$T/plan.txt")"
fi
grep -qxF "manifest_dir	$built" "$src/.gpu-carry/first/build-root.tsv" || bad "build-root.tsv: $(cat "$src/.gpu-carry/first/build-root.tsv")"
mv "$T/built" "$T/here"   # the device has no such tree: device-run must make it
src=$T/here/main
wheel="$src/.gpu-carry/download/$name"
CALLS=()
for f in "$src"/.gpu-carry/calls/[0-9]*.cmd; do
    CALLS+=("$(paste -sd, "${f%.cmd}.carry")"$'\t'"$(cat "$f")")
done
long=$(for l in "${CALLS[@]}"; do echo "${#l}"; done | sort -n | tail -1)
[ "$long" -lt 2000 ] && ok "${#CALLS[@]} calls, the longest command line $long characters" || bad "a command of $long characters"
grep -q 'MiB with the tree' "$T/plan.txt" && ok "plan prints each call's size" || bad "plan output: $(cat "$T/plan.txt")"
if run_all; then
    check_result "plan"
    grep -q "no background file" "$T/log" && ok "a failed background file is reported" || bad "no report of the background file: $(cat "$T/log")"
fi
# A rerun on the warm machine (nothing carried) reinstalls nothing and runs the check again.
rm -f "$T/recorded"
if call "" "$(cat "$src/.gpu-carry/calls/rerun.cmd")" && [ -f "$T/recorded" ]; then ok "rerun runs the check"; else bad "rerun: $(cat "$T/log")"; fi

# 3. A first part that does not fit beside the bundle: call 1 carries the bundle alone.
wipe
(cd "$src" && bash scripts/gpu-carry.sh split "$wheel" .gpu-carry/parts 0 $((1 << 20)))
load_calls
if [ "${CALLS[0]}" = ".gpu-carry/first,.gpu-carry/extras"$'\t'"bash scripts/gpu-carry.sh device-init $name" ]; then
    ok "with no room beside the bundle, call 1 only starts the assembly"
else
    bad "call 1 is: ${CALLS[0]}"
fi
run_all && check_result "bundle alone"

# 3b. Small wheels that do not fit beside the binaries go alone, in call 2, before the parts
# after call 1's; the background file is still started.
for first in 0 $((512 << 10)); do
    wipe
    (cd "$src" && bash scripts/gpu-carry.sh split "$wheel" .gpu-carry/parts "$first" $((1 << 20)) alone)
    load_calls
    if [ "${CALLS[0]%%$'\t'*}" = ".gpu-carry/first$([ "$first" -eq 0 ] || echo ,.gpu-carry/parts/000)" ] &&
        [ "${CALLS[1]}" = ".gpu-carry/extras"$'\t'"bash scripts/gpu-carry.sh device-extras" ]; then
        ok "extras alone (first part $first bytes): call 2 carries the small wheels"
    else
        bad "extras alone: calls 1 and 2 are: ${CALLS[0]} / ${CALLS[1]}"
    fi
    if run_all; then
        check_result "extras alone"
        grep -q "no background file" "$T/log" && ok "extras alone: the background file was tried" || bad "extras alone: $(cat "$T/log")"
    fi
done
wipe
expect_fail "device-extras: no assembly under $dev (call 1 not run, or the machine went cold): start again from call 1" \
    ".gpu-carry/extras" "bash scripts/gpu-carry.sh device-extras"

# 4. Failures, each on a fresh device folder with parts of 1 MiB.
(cd "$src" && bash scripts/gpu-carry.sh split "$wheel" .gpu-carry/parts $((512 << 10)) $((1 << 20)))
load_calls
cmd() { local l=${CALLS[$1]}; echo "${l#*$'\t'}"; }
paths() { local l=${CALLS[$1]}; echo "${l%%$'\t'*}"; }
fresh() { wipe; call "$(paths 0)" "$(cmd 0)" || bad "call 1 failed: $(cat "$T/log")"; }

fresh
cp "$src/.gpu-carry/parts/001" "$T/001.good"
printf 'X' | dd of="$src/.gpu-carry/parts/001" bs=1 seek=1000 conv=notrunc status=none
expect_fail "part 1 of 4: .gpu-carry/parts/001 fails its sha256: corrupted" "$(paths 1)" "$(cmd 1)"
head -c 1000 "$T/001.good" > "$src/.gpu-carry/parts/001"
expect_fail "is 1000 bytes, expected 1048576: corrupted" "$(paths 1)" "$(cmd 1)"
cp "$T/001.good" "$src/.gpu-carry/parts/001"

fresh
expect_fail "part 2 of 4: 524288 bytes assembled, this part starts at 1572864: a part is missing" "$(paths 2)" "$(cmd 2)"
expect_fail "part 1 of 4: .gpu-carry/parts/001 was not carried" "" "$(cmd 1)"

call "$(paths 1)" "$(cmd 1)" && grep -q "part 1 of 4 appended" "$T/log" || bad "part 1: $(cat "$T/log")"
call "$(paths 1)" "$(cmd 1)" && grep -q "part 1 of 4: already appended" "$T/log" && ok "a repeated call appends nothing" ||
    bad "repeat: $(cat "$T/log")"
call "$(paths 2)" "$(cmd 2)" || bad "part 2: $(cat "$T/log")"
# An earlier call repeated after a later one is refused.
expect_fail "part 1 of 4: 2621440 bytes assembled, this part starts at 524288: a part is missing or repeated" \
    "$(paths 1)" "$(cmd 1)"

wipe
expect_fail "no assembly of $name under $dev (call 1 not run, or the machine went cold): start again from call 1" \
    "$(paths 1)" "$(cmd 1)"

# A byte of the assembly damaged after its part's check: only the whole file's sha256 sees it.
fresh
call "$(paths 1)" "$(cmd 1)" && call "$(paths 2)" "$(cmd 2)" || bad "calls 2, 3: $(cat "$T/log")"
printf 'X' | dd of="$dev/assembly/$name.partial" bs=1 seek=10 conv=notrunc status=none
expect_fail "finish: $name fails its sha256: a part was corrupted" "$(paths 3)" "$(cmd 3)"
[ ! -e "$dev/$name" ] && ok "no wheel is released after a failed check" || bad "a damaged wheel was released"

if [ "$fails" -gt 0 ]; then
    echo "test-gpu-carry: $fails failed" >&2
    exit 1
fi
echo "test-gpu-carry: all passed"
