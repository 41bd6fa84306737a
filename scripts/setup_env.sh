#!/usr/bin/env bash
# Sets up everything on a fresh machine: a virtual environment in .venv with the pinned
# dependencies (requirements.txt) and an ordinary (non-editable) install of this package, so the
# ament index and lib/stereonet_ros/<exe> exist under the venv prefix as `ros2 run` expects.
# Idempotent: re-running only reinstalls the package itself.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${STEREONET_VENV:-$repo/.venv}"
python="${PYTHON:-python3}"

if [ ! -x "$venv/bin/python" ]; then
  echo "[setup] creating $venv"
  "$python" -m venv "$venv"
fi
stamp="$venv/.requirements.sha256"
wanted="$(sha256sum "$repo/requirements.txt" | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$wanted" ]; then
  echo "[setup] installing pinned dependencies (requirements.txt)"
  # setuptools is needed in the venv: the package itself is installed without build isolation
  # (an isolated build would fetch setuptools again for every install).
  "$venv/bin/python" -m pip install --quiet --upgrade pip "setuptools>=68" wheel
  # torch first and alone: the pinned CPU build comes from this machine's local disk.
  "$venv/bin/python" -m pip install --quiet "$(grep -E '^torch==' "$repo/requirements.txt")"
  "$venv/bin/python" -m pip install --quiet -r "$repo/requirements.txt"
  echo "$wanted" > "$stamp"
fi
echo "[setup] installing stereonet_ros into $venv"
"$venv/bin/python" -m pip install --quiet --no-deps --no-build-isolation --force-reinstall "$repo"
