#!/usr/bin/env bash
# Two-host partition of ADP (docs/operations.md, "Partition"): two network namespaces joined by a veth pair,
# one zenoh router in each; cut the link for --cut seconds (default 10), restore it, print the figures.
# Needs root (ip netns); exits 77 ("skipped") with the reason otherwise. Logic: services/stack/partition.py.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python -m services.stack.partition "$@"
