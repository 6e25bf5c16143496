#!/usr/bin/env bash
# The final evaluation of one checkpoint, as results/README.md reports every finished run:
#   push recovery (Table I, 32 trials per cell, the Δv sweep, the representative push as a video),
#   velocity tracking, and survival under training conditions at push level 0.25 (pushes up to 1.5 m/s) and 1.
# Usage: bash scripts/final_eval.sh CKPT CONFIG LABEL OUT_DIR
set -euo pipefail
if [ "$#" -ne 4 ]; then echo "usage: bash scripts/final_eval.sh CKPT CONFIG LABEL OUT_DIR" >&2; exit 2; fi
ckpt=$1 cfg=$2 label=$3 out=$4
mkdir -p "$out"
adp eval push "$ckpt" --config "$cfg" --label "$label" --out "$out" --video "$out" \
  --set eval.trials=32 --set eval.dv_unified=1.5 --set 'eval.dv_sweep=[1.0,1.5,2.0,2.5,3.0]'
adp eval track "$ckpt" --config "$cfg" --label "$label" --out "$out"
adp eval survival "$ckpt" --config "$cfg" --level 1 --push-level 0.25 --label "$label" --out "$out/survival"
adp eval survival "$ckpt" --config "$cfg" --level 1 --push-level 1 --label "$label" --out "$out/survival_3mps"
