#!/usr/bin/env bash
# The GPU run (run THERE: Python 3.12, torch with CUDA, no network), from the repository root of a copy of the
# working tree that carries .carry/ (scripts/device/build_carry.sh, run here first):
#
#   bash scripts/device/run_device.sh OUT [--stage scaling|train|all] [--max-actors 14] [--train-seconds 360]
#   bash scripts/device/run_device.sh OUT --dry-run      # HERE: build the carry, then the same steps on the CPU
#
# 1. installs the carried wheels into a temporary site (pip --no-index --no-deps --target; torch, numpy and the
#    rest come from the image) and checks that torch sees the GPU;
# 2. scaling: bench/bench_scaling.py with 1, 2, 4, 8, ... --max-actors actors, learner and D on cuda;
# 3. train: `adp up` (ADP, --actors auto, learner and D on cuda, the prebuilt dataset, --no-dataset-build) for
#    --train-seconds, then SIGINT (the learner writes its final checkpoint, the stack its summary and curves).
# OUT gets at most 8 flat files (the device tool brings back 8): device.log, scaling.json, metrics.jsonl,
# learning_curves.png, summary.md, ckpt_final.pt, disc_ckpt_final.pt, config.toml.
# The dry run installs the wheels with pip's cross-target flags (--python-version 3.12: it checks the set is
# complete and installable for the GPU image) but runs with this machine's own packages, on cpu, for a few updates.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$ROOT"
OUT="" STAGE=all DRY=0 MAX_ACTORS=14 TRAIN_S=360
while [ $# -gt 0 ]; do
    case "$1" in
        --dry-run) DRY=1 ;;
        --stage) STAGE="$2"; shift ;;
        --max-actors) MAX_ACTORS="$2"; shift ;;
        --train-seconds) TRAIN_S="$2"; shift ;;
        -*) echo "unknown option $1" >&2; exit 2 ;;
        *) OUT="$1" ;;
    esac
    shift
done
[ -n "$OUT" ] || { echo "usage: $0 OUT [--dry-run] [--stage scaling|train|all]" >&2; exit 2; }
case "$STAGE" in scaling|train|all) ;; *) echo "--stage: scaling, train or all" >&2; exit 2 ;; esac
mkdir -p "$OUT"
OUT="$(cd "$OUT" && pwd)"
PY="${PYTHON:-python3}"
WORK="$(mktemp -d /tmp/adp-device-XXXXXX)"
LOG="$OUT/device.log"
log() { echo "[$(date +%H:%M:%S)] $*" | tee -a "$LOG"; }
export PYTHONUNBUFFERED=1

if [ "$DRY" = 1 ]; then
    bash scripts/device/build_carry.sh 2>&1 | tee -a "$LOG"
    DEVICE=cpu MAX_ACTORS=1 TRAIN_S=60
    SCALING=(--counts 1 --updates 2 --skip 1 --set env.num_envs=32)
    TRAIN_SETS=(--set env.num_envs=32)
else
    DEVICE=cuda
    SCALING=(--max-actors "$MAX_ACTORS" --updates 8 --skip 2)
    TRAIN_SETS=()
fi
[ -f .carry/datasets/default/manifest.json ] || { echo "no .carry/: run scripts/device/build_carry.sh here first" >&2; exit 1; }

log "installing $(ls .carry/wheels | wc -l) carried wheels into $WORK/site"
PIP_TARGET_ARGS=()
if [ "$DRY" = 1 ]; then  # wheels for 3.12: check they install for that target, but do not run them here
    PIP_TARGET_ARGS=(--python-version 3.12 --implementation cp --only-binary=:all: --platform manylinux_2_28_x86_64
                     --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64)
fi
"$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$WORK/site" \
    "${PIP_TARGET_ARGS[@]}" .carry/wheels/*.whl 2>&1 | tee -a "$LOG"
if [ "$DRY" = 1 ]; then export PYTHONPATH="$ROOT"; else export PYTHONPATH="$ROOT:$WORK/site"; fi
"$PY" - <<PYEOF 2>&1 | tee -a "$LOG"
import importlib.metadata as md, os, platform, sys
import torch, mujoco, zenoh, cryptography, msgpack, numpy
print("python", platform.python_version(), "torch", torch.__version__, "cuda", torch.cuda.is_available(),
      torch.cuda.get_device_name(0) if torch.cuda.is_available() else "-", "cores", os.cpu_count())
print("mujoco", mujoco.__version__, "zenoh", md.version("eclipse-zenoh"), "cryptography",
      cryptography.__version__, "msgpack", msgpack.version, "numpy", numpy.__version__)
if "$DEVICE" == "cuda" and not torch.cuda.is_available():
    sys.exit("torch sees no GPU here: not a device run")
PYEOF
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>&1 | tee -a "$LOG" || true
DEV_SETS=(--set "ppo.device=\"$DEVICE\"" --set "discriminator.device=\"$DEVICE\"")
DATA=(--data-dir "$ROOT/.carry/datasets" --no-dataset-build)

if [ "$STAGE" != train ]; then
    log "scaling: ${SCALING[*]} on $DEVICE"
    "$PY" bench/bench_scaling.py "${SCALING[@]}" "${DEV_SETS[@]}" "${DATA[@]}" --json "$OUT/scaling.json" \
        --timeout 900 2>&1 | tee -a "$LOG"
fi

if [ "$STAGE" != scaling ]; then
    log "train: adp up (ADP, --actors auto) for ${TRAIN_S} s on $DEVICE"
    set +e
    timeout -s INT -k 180 "$TRAIN_S" "$PY" -m cli.main up --method adp --total-steps 1000000000 "${DATA[@]}" \
        --set "run.out_dir=\"$WORK/runs\"" "${DEV_SETS[@]}" "${TRAIN_SETS[@]}" >> "$LOG" 2>&1
    rc=$?
    set -e
    log "adp up ended with $rc (124: stopped by the time limit, as planned)"
    [ "$rc" = 0 ] || [ "$rc" = 124 ] || { tail -40 "$LOG"; exit 1; }
    RUN="$(ls -d "$WORK"/runs/*/ | tail -1)"
    cp "$RUN/metrics.jsonl" "$RUN/config.toml" "$OUT/"
    for f in learning_curves.png summary.md; do [ -f "$RUN/$f" ] && cp "$RUN/$f" "$OUT/"; done
    cp "$(ls "$RUN"/checkpoints/ckpt_*.pt | sort | tail -1)" "$OUT/ckpt_final.pt"
    disc="$(ls "$RUN"/disc/ckpt_*.pt 2>/dev/null | sort | tail -1 || true)"
    [ -n "$disc" ] && cp "$disc" "$OUT/disc_ckpt_final.pt"
    tail -30 "$RUN/logs/learner-0.log" >> "$LOG" || true
fi
"$PY" scripts/device/check_outputs.py "$OUT" --stage "$STAGE" 2>&1 | tee -a "$LOG"
rm -rf "$WORK"
