#!/usr/bin/env bash
# Build the carry for a GPU run (run HERE, on a machine with the package registry): scripts/device/README in
# docs/operations.md ("A GPU run"). Writes .carry/ in the repository root (ignored by git):
#   .carry/wheels/    Python 3.12 manylinux x86_64 wheels of what the GPU image lacks: mujoco (+ mujoco-core,
#                     glfw, PyOpenGL), eclipse-zenoh, cryptography (+ cffi, pycparser). Same versions as here.
#                     Not casadi (the dataset is prebuilt), not msgpack / typer / rich / prometheus-client /
#                     matplotlib / numpy / torch (the image has them).
#   .carry/datasets/default/   the reference dataset D_dyn, built here with CasADi (adp dataset build)
#   .carry/SHA256SUMS
# and checks that the carry plus the working tree stay under the device tool's 64 MiB.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
CARRY="$ROOT/.carry"
LIMIT_MIB=64

# versions: whatever this machine runs (the tests passed with them), so both sides train the same physics
ver() { "$PY" -c "import importlib.metadata as m; print(m.version('$1'))"; }
PKGS=(mujoco mujoco-core glfw PyOpenGL eclipse-zenoh cryptography cffi pycparser)
SPECS=()
for p in "${PKGS[@]}"; do SPECS+=("$p==$(ver "$p")"); done

mkdir -p "$CARRY/wheels"
rm -f "$CARRY"/wheels/*.whl
echo "wheels for Python 3.12 manylinux x86_64: ${SPECS[*]}"
# --no-deps: mujoco 4's meta package also wants mujoco-studio (a viewer, ~9 MB + its wasm build): not needed to
# simulate, so it is left out and the install there uses --no-deps too. Each dependency that is needed is named.
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 -d "$CARRY/wheels" "${SPECS[@]}" 2>&1 | grep -v "^WARNING: Location" || true
for p in "${PKGS[@]}"; do
    n="$(echo "$p" | tr 'A-Z-' 'a-z_')"
    ls "$CARRY"/wheels/ | tr 'A-Z' 'a-z' | grep -q "^${n}-" || { echo "missing wheel for $p" >&2; exit 1; }
done

if [ ! -f "$CARRY/datasets/default/manifest.json" ]; then
    echo "building the reference dataset into .carry/datasets/default (CasADi + IPOPT, here)"
    "$PY" -m cli.main dataset build --out "$CARRY/datasets/default"
fi
"$PY" -m cli.main dataset inspect "$CARRY/datasets/default" >/dev/null  # loads and checks it, as the service will

(cd "$CARRY" && find wheels datasets -type f -print0 | sort -z | xargs -0 sha256sum > SHA256SUMS)
carry_kib=$(du -sk "$CARRY" | cut -f1)
tree_kib=$(git ls-files -z --cached --others --exclude-standard | xargs -0 du -ck 2>/dev/null | tail -1 | cut -f1)
total_mib=$(( (carry_kib + tree_kib + 1023) / 1024 ))
echo "carry $(( carry_kib / 1024 )) MiB (wheels $(du -sk "$CARRY/wheels" | cut -f1) KiB, dataset" \
     "$(du -sk "$CARRY/datasets" | cut -f1) KiB) + working tree $(( tree_kib / 1024 )) MiB = ${total_mib} MiB" \
     "(limit ${LIMIT_MIB} MiB)"
if [ "$total_mib" -gt "$LIMIT_MIB" ]; then echo "the carry is too big" >&2; exit 1; fi
