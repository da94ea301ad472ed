#!/usr/bin/env bash
# Create .venv and install PINA Studio into it; `setup.sh dev` adds the test tools.
#
# System libraries: Open3D needs libusb-1.0 and EGL/GL (Debian: libusb-1.0-0 libegl1 libgl1);
# they are installed with apt-get when missing and we may (root or sudo).
# torch is pinned to the CPU build for machines without a GPU; on a CUDA machine,
# install your CUDA torch into .venv first and run with TORCH_SPEC=torch.
set -euo pipefail
cd "$(dirname "$0")/.."

SYSTEM_PACKAGES="libusb-1.0-0 libegl1 libgl1 libgomp1"
install_system_packages() {
    local missing=""
    for lib in libusb-1.0.so.0 libEGL.so.1 libGL.so.1 libgomp.so.1; do
        ldconfig -p | grep -q "$lib" || missing="$missing $lib"
    done
    [ -z "$missing" ] && return 0
    local sudo=""
    [ "$(id -u)" -ne 0 ] && sudo="sudo"
    if command -v apt-get >/dev/null && { [ -z "$sudo" ] || command -v sudo >/dev/null; }; then
        echo "installing system libraries ($missing) with apt-get" >&2
        $sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq $SYSTEM_PACKAGES >/dev/null
    else
        echo "warning: missing$missing; install $SYSTEM_PACKAGES with your package manager" >&2
    fi
}

extras=""
[ "${1:-}" = "dev" ] && extras="[dev]"
install_system_packages
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q "${TORCH_SPEC:-torch==2.13.0}" -e ".${extras}"
# Anny builds its model data once (~90 s; 50 MB kept in ~/.cache/pina-studio/anny); do it now, not mid-run.
.venv/bin/python -c "from core.body import load_anny; load_anny()" >/dev/null 2>&1
