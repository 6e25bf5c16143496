#!/usr/bin/env bash
# Chaos runs against `adp up` (docs/operations.md, "Chaos"): SIGKILL random actors / reward replicas while it
# trains and account for every rollout chunk; then SIGKILL the learner during checkpoint saves and check every
# resume. The logic is services/stack/chaos.py; options: --duration S --kill-every S --learner-kills N --help.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python -m services.stack.chaos "$@"
