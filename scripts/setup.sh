# Sourced by demo.sh and test.sh: the project's Python environment in .venv, made on first
# use and refreshed when python_train/pyproject.toml changes. `$1` is `runtime` (ONNX Runtime
# only, enough for the demo) or `full` (python_train with its dev extras: torch, gymnasium...).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
stamp="$venv/.ctdg-$1-$(sha256sum "$root/python_train/pyproject.toml" | cut -c1-16)"
if [ ! -e "$stamp" ]; then
    echo "setting up $venv ($1)..." >&2
    "$venv/bin/python" -m pip install -q --upgrade pip
    if [ "$1" = full ]; then
        "$venv/bin/python" -m pip install -q -e "$root/python_train[dev]"
    else
        "$venv/bin/python" -m pip install -q "onnxruntime>=1.31"
    fi
    touch "$stamp"
fi
# ctdg-infer finds the onnxruntime wheel of the active environment.
export VIRTUAL_ENV="$venv"
export PATH="$venv/bin:$PATH"
