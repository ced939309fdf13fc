#!/usr/bin/env bash
# Create benchmarks/.peer_env: a private virtual environment holding the
# `imitation` library (MCE IRL peer for benchmarks/bench_core.py).
#
# imitation is NEVER a dependency of elirl_ros; it lives only in this venv and
# is driven as a subprocess by the benchmark.  torch is installed first and
# CPU-only (pip finds torch 2.13.0+cpu in the local wheel directory; the
# PyTorch CUDA index is never consulted), then imitation with its own
# dependencies.
#
# Usage:  bash benchmarks/setup_imitation_env.sh [PYTHON]
#         (PEER_ENV_DIR=DIR installs elsewhere; bench_core.py --peer-python DIR/bin/python)
#         (PYTHON defaults to python3; re-running reuses an existing venv)
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
env_dir="${PEER_ENV_DIR:-${here}/.peer_env}"
python="${1:-python3}"

if [ ! -x "${env_dir}/bin/python" ]; then
    "${python}" -m venv "${env_dir}"
fi
pip=("${env_dir}/bin/python" -m pip)

# 1. torch, CPU build only: peer_constraints.txt pins torch==2.13.0+cpu, so pip
#    can take only the CPU wheel (here: the local file in pip's find-links) and
#    fails instead of fetching a CUDA build.  --only-binary: never build.
"${pip[@]}" install --only-binary=:all: -c "${here}/peer_constraints.txt" "torch==2.13.0"
"${env_dir}/bin/python" - <<'PY'
import torch
v = torch.__version__
assert v.startswith("2.13.0"), f"expected torch 2.13.0, got {v}"
assert torch.version.cuda is None, f"expected a CPU-only torch build, got CUDA {torch.version.cuda}"
print(f"torch {v} (CPU build) OK")
PY

# 2. imitation, with every dependency pinned to the versions that were found
#    to work (peer_constraints.txt, a pip freeze of a working env; numpy 1.26:
#    gymnasium 0.29 / stable-baselines3 2.2 predate numpy 2).
"${pip[@]}" install -c "${here}/peer_constraints.txt" "imitation==1.0.1" "numpy<2"

"${env_dir}/bin/python" - <<'PY'
import importlib.metadata as md
from imitation.algorithms import mce_irl  # noqa: F401  (import check)
for name in ("imitation", "torch", "numpy", "gymnasium", "stable-baselines3", "seals"):
    try:
        print(f"{name}=={md.version(name)}")
    except md.PackageNotFoundError:
        print(f"{name}: not installed")
PY
echo "peer env ready: ${env_dir}/bin/python"
