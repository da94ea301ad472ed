#!/usr/bin/env bash
# Create .venv and install PINA Studio into it. `setup.sh dev` adds the test tools.
# torch is pinned to the CPU build for machines without a GPU; on a CUDA machine,
# install your CUDA torch into .venv first and pass TORCH_SPEC="torch" to keep it.
set -euo pipefail
cd "$(dirname "$0")/.."
extras=""
[ "${1:-}" = "dev" ] && extras="[dev]"
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q "${TORCH_SPEC:-torch==2.13.0}" -e ".${extras}"
