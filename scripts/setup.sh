# Sourced by demo.sh and test.sh, and by hand: the project's Python environment in .venv, made
# on first use and refreshed when what it is made from changes (this script, the two
# pyproject.toml files, the Python). `$1` is `runtime` (ONNX
# Runtime only, enough for the demo) or `full` (python_train with its dev extras: torch,
# gymnasium...). It sets no shell options: sourced into an interactive shell, a failed step
# returns non-zero instead of ending the shell (the scripts that source it run with `set -e`).
case "${1:-}" in
    runtime | full) ;;
    *) echo "usage: source scripts/setup.sh runtime|full" >&2; return 2 ;;
esac
root="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)" || return 1
venv="$root/.venv"
# `venv` writes bin/python before it installs pip: a run cut short there left a venv without pip,
# which is made again.
"$venv/bin/python" -m pip --version > /dev/null 2>&1 || python3 -m venv --clear "$venv" || return 1
made_of="$( (cat "$root/scripts/setup.sh" "$root/python_train/pyproject.toml" "$root/crates/ctdg-infer-py/pyproject.toml"
    "$venv/bin/python" -VV) | sha256sum | cut -c1-16)" || return 1
stamp="$venv/.ctdg-$1-$made_of"
# The full environment holds the runtime one's ONNX Runtime.
if [ ! -e "$stamp" ] && ! { [ "$1" = runtime ] && [ -e "$venv/.ctdg-full-$made_of" ]; }; then
    echo "setting up $venv ($1)..." >&2
    "$venv/bin/python" -m pip install -q --upgrade pip || return 1
    if [ "$1" = full ]; then
        "$venv/bin/python" -m pip install -q -e "$root/python_train[dev]" || return 1
        # d3rlpy pins gymnasium 1.0.0, the project runs 1.4: it comes without its pins, its
        # runtime dependencies are in python_train's `ecosystem` extra (docs/ECOSYSTEM.md).
        "$venv/bin/python" -m pip install -q --no-deps "d3rlpy==2.8.1" || return 1
    else
        "$venv/bin/python" -m pip install -q "onnxruntime>=1.31" || return 1
    fi
    touch "$stamp" || return 1
fi
# ctdg-infer finds the onnxruntime wheel of the active environment, and maturin's build hook
# (below) runs the `maturin` of the environment from PATH.
export VIRTUAL_ENV="$venv"
export PATH="$venv/bin:$PATH"
# The Rust build's target directory, made absolute: pip runs maturin from the binding crate's
# folder, where a relative one would be another, a second build from nothing.
target="$(mkdir -p "${CARGO_TARGET_DIR:-$root/target}" && cd "${CARGO_TARGET_DIR:-$root/target}" && pwd)" || return 1
export CARGO_TARGET_DIR="$target"
# The Python module ctdg_infer (crates/ctdg-infer-py), which python_train evaluates policies
# with: installed when missing; scripts/test.sh reinstalls it from the current sources (so can
# `install_ctdg_infer` after sourcing this). maturin builds it into the Rust build's target
# directory, release profile: after `cargo build --release --workspace --bins` (test.sh's
# `cargo test` is of the workspace too) it compiles the binding crate and pyo3's crates only.
# Select the workspace, not the root package alone, whose dependencies lack features pyo3's
# macros add to `syn`.
install_ctdg_infer() {
    "$venv/bin/python" -m pip install -q "maturin>=1.16,<2" || return 1
    CARGO_TARGET_DIR="$target" "$venv/bin/python" -m pip install -q --no-build-isolation "$root/crates/ctdg-infer-py"
}
# CTDG_MODULE=later leaves it to the caller, after its own workspace build (scripts/test.sh).
if [ "$1" = full ] && [ "${CTDG_MODULE:-}" != later ] &&
    ! "$venv/bin/python" -c "import importlib.util as u, sys; sys.exit(not u.find_spec('ctdg_infer'))"; then
    echo "building the ctdg_infer module (Rust: minutes the first time)..." >&2
    install_ctdg_infer || return 1
fi
