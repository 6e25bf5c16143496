"""scripts/test.sh (what .ci/run calls) must fail when the linter fails.

Under ``set -e`` a failing command on the left of ``&&`` does not stop a bash script, so a lint step written as
``ruff check . && ruff format --check .`` let every lint error through while CI passed. This runs the script's
own lint lines on a file with an unused import and expects a failure before the format check.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def lint_lines() -> list[str]:
    """The commands of scripts/test.sh from its '== ruff' marker up to the '== mypy' one."""
    lines = (ROOT / "scripts" / "test.sh").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if "== ruff" in line)
    stop = next(i for i, line in enumerate(lines) if "== mypy" in line)
    return [line for line in lines[start:stop] if line.strip() and not line.lstrip().startswith("#")]


def test_the_lint_step_stops_the_script_on_a_lint_error(tmp_path: Path) -> None:
    (tmp_path / "bad.py").write_text("import os\n")  # F401: unused import
    (tmp_path / "pyproject.toml").write_text("[tool.ruff]\nline-length = 120\n")
    script = "\n".join(["set -euo pipefail", *lint_lines(), "echo REACHED_THE_END"])
    script = script.replace("python -m", f"{sys.executable} -m")
    res = subprocess.run(["bash", "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert res.returncode != 0 and "REACHED_THE_END" not in res.stdout, res.stdout + res.stderr
    assert "F401" in res.stdout + res.stderr
    (tmp_path / "bad.py").write_text("import os\n\nprint(os.sep)\n")  # clean: the same lines pass
    ok = subprocess.run(["bash", "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and "REACHED_THE_END" in ok.stdout, ok.stdout + ok.stderr
