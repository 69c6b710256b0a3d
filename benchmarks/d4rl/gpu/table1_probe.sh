#!/usr/bin/env bash
# Measures Table 1 on one GPU (docs/results.md when run): Algorithm 3 with the paper preset (or the largest part that fits) on one GPU, one dataset,
# alphas 0 and 0.2, seeds vmapped; results and timings in one JSON file ($OUT/table1_probe.json).
#
# On the device machine, from the repository root (JAX with CUDA, flax, optax, h5py, tqdm and matplotlib are
# preinstalled there; tyro, gymnasium, mujoco and their small dependencies travel as wheels in .whl/, made here
# by `bash benchmarks/d4rl/gpu/fetch_wheels.sh`):
#     bash benchmarks/d4rl/gpu/table1_probe.sh                      # defaults of benchmarks/d4rl/gpu/table1_probe.py
#     bash benchmarks/d4rl/gpu/table1_probe.sh --budget-s 300       # any of its options
# The dataset is built there from the shipped behaviour policies unless $WME_DATA_DIR already holds it.
# On a CPU, `bash benchmarks/d4rl/gpu/table1_probe.sh --tiny` checks the logic in about a minute.
set -euo pipefail
cd "$(dirname "$0")/../../.."
OUT="${OUT:-runs/gpu}"
mkdir -p "$OUT"
PY="${PYTHON:-python3}"
if ! "$PY" -c "import tyro, gymnasium, mujoco" 2> /dev/null && compgen -G ".whl/*.whl" > /dev/null; then
    SITE="$(mktemp -d)"  # private to this run (mode 700), removed at exit: nobody else can plant modules in it
    trap 'rm -rf "$SITE"' EXIT
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" .whl/*.whl
    export PYTHONPATH="$SITE:${PYTHONPATH:-}"
fi
export PYTHONPATH="$PWD/src:${PYTHONPATH:-}"
export PYTHONUNBUFFERED=1
export WME_DATA_DIR="${WME_DATA_DIR:-$OUT/data}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
"$PY" -c "import jax; print('jax', jax.__version__, jax.devices())"
"$PY" benchmarks/d4rl/gpu/table1_probe.py --out "$OUT/table1_probe.json" "$@" 2>&1 | tee "$OUT/table1_probe.log"
