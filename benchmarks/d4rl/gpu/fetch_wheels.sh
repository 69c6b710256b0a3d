#!/usr/bin/env bash
# Downloads, into .whl/ (git-ignored via .git/info/exclude), the wheels the device machine lacks for
# benchmarks/d4rl/gpu/table1_probe.sh: its image has JAX (CUDA), flax, optax, h5py, tqdm, matplotlib, rich and
# typing-extensions, but not tyro, gymnasium or mujoco. Python 3.12, manylinux x86_64; run from the repo root.
set -euo pipefail
cd "$(dirname "$0")/../../.."
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
mkdir -p .whl
plat=(--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64
      --platform manylinux2014_x86_64 --platform manylinux1_x86_64)
for req in tyro docstring-parser typeguard gymnasium farama-notifications mujoco mujoco-core mujoco-studio \
           mujoco-studio-wasm websockets glfw pyopengl; do
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        "${plat[@]}" -d .whl "$(grep -i -E "^${req//-/[-_]}==" constraints.txt || echo "$req")"
done
ls -la .whl
