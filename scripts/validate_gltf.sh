#!/usr/bin/env bash
# Validate glTF/GLB files with the Khronos glTF-Validator (npm gltf-validator, pinned in
# scripts/gltf_view/package-lock.json; installed there by `npm ci` when missing).
#
#   scripts/validate_gltf.sh avatar.glb [more.glb ...]
#
# Prints each file's report summary (JSON); exits 0 when no file has errors, 1 otherwise.
set -euo pipefail
cd "$(dirname "$0")/gltf_view"
[ $# -gt 0 ] || { echo "usage: $0 FILE.glb [FILE.glb ...]" >&2; exit 2; }
[ -d node_modules/gltf-validator ] || npm ci --no-audit --no-fund --loglevel=error >/dev/null
status=0
for file in "$@"; do
    case "$file" in /*) path="$file" ;; *) path="$OLDPWD/$file" ;; esac
    echo "$file:"
    node validate.mjs "$path" || status=1
done
exit $status
