#!/usr/bin/env bash
# Install everything, then run the main job on the embedded default (one machine, all services).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/system_deps.sh  # GL for rendering, only where missing
python -m pip install -q --disable-pip-version-check 'torch==2.13.0' -e '.[dev]'
exec adp up "$@"
