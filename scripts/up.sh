#!/usr/bin/env bash
# Install everything, then run the main job on the embedded default (one machine, all services).
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install -q --disable-pip-version-check 'torch==2.13.0' -e '.[dev]'
exec adp up "$@"
