#!/usr/bin/env bash
# Install everything, then lint, type-check and run the whole test suite.
# pytest's "no tests collected" (exit 5) is a failure here, not a pass.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/system_deps.sh --test  # GL for rendering, the Prometheus binary, only where missing
python -m pip install -q --disable-pip-version-check 'torch==2.13.0' -e '.[dev]'
echo "== ruff"  # one command per line: under set -e a failure inside an && list does not stop the script
python -m ruff check .
python -m ruff format --check .
echo "== mypy"; python -m mypy
echo "== pytest"
set +e
python -m pytest -q "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "pytest collected no tests: failing"; exit 1; fi
exit "$rc"
