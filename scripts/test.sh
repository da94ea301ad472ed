#!/usr/bin/env bash
# Set up everything the tests need on a fresh machine, then run them (the README's test command).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev
exec .venv/bin/python -m pytest -q "$@"
