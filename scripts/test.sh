#!/usr/bin/env bash
# Set up, then run the whole test suite. Where this user may create a network namespace, the
# suite runs inside one with only loopback up, so no DDS packet can leave the machine.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$repo/scripts/setup_env.sh"
source "$repo/scripts/ros_env.sh"
cd "$repo"
# Arguments go to pytest; the first one, where it is a path (test/ros/test_node.py), picks what
# runs instead of the whole suite.
case "${1:-}" in ""|-*) set -- test "$@" ;; esac
# --durations: every run says where its time goes (the suite is kept under 15 minutes)
pytest_cmd=("$venv/bin/python" -m pytest -q -p no:cacheprovider --durations=25 "$@")
if unshare -n true 2>/dev/null; then
  echo "[test] running in a private network namespace (loopback only)"
  exec unshare -n bash -c 'ip link set lo up && exec "$@"' bash "${pytest_cmd[@]}"
fi
echo "[test] no network namespace available; relying on ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST"
exec "${pytest_cmd[@]}"
