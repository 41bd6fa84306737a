#!/usr/bin/env bash
# The main job on a built-in default: set up, then run StereoNet on the bundled sample pair.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$repo/scripts/setup_env.sh"
source "$repo/scripts/ros_env.sh"
cd "$repo"
stereonet_demo --output "$repo/demo_output" "$@"
