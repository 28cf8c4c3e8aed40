"""conftest.py's own rule: under CTDG_REQUIRE_ORT a missing optional module fails, other skips stay."""

import os
import pathlib
import re
import shutil
import subprocess
import sys

HERE = pathlib.Path(__file__).parent


def outcomes(tmp_path, require: bool) -> dict[str, int]:
    shutil.copy(HERE / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_inside.py").write_text(
        "import pytest\n"
        "def test_missing():\n    pytest.importorskip('ctdg_no_such_module', reason='not installed')\n"
        "def test_machine():\n    pytest.skip('auto takes tract here')\n")
    (tmp_path / "test_module_level.py").write_text(
        "import pytest\npytest.importorskip('ctdg_no_such_module')\ndef test_never():\n    pass\n")
    env = {k: v for k, v in os.environ.items() if k != "CTDG_REQUIRE_ORT"}
    if require:
        env["CTDG_REQUIRE_ORT"] = "1"
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          "--continue-on-collection-errors", str(tmp_path)],
                         cwd=tmp_path, env=env, capture_output=True, text=True)
    summary = run.stdout.strip().splitlines()[-1]
    return {k: int(n) for n, k in re.findall(r"(\d+) (failed|skipped|errors?|passed)", summary)}


def test_a_missing_module_fails_only_where_every_module_is_required(tmp_path):
    assert outcomes(tmp_path, require=False) == {"skipped": 3}
    assert outcomes(tmp_path, require=True) == {"failed": 1, "skipped": 1, "error": 1}
