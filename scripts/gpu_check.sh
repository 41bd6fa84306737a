#!/usr/bin/env bash
# The CUDA path measured in one command, for the day a GPU is at hand (README "Speed"): the
# model-only benchmark (`stereonet_bench model`) of the four variants (1280x720 and 960x540, fp16
# and fp32), the node end to end with stereonet_fake_camera at 1280x720, a 3-minute --finetune
# at batch 8 on full frames, and 20 steps of `torchrun --nproc_per_node 1` training (DDP; NCCL for
# the gradients, gloo for the trainer's CPU tensors), in about 8 minutes, into one JSON report
# (default ./gpu_check.json; options: --json PATH, --steps bench,node,finetune,ddp, --short).
# Without a CUDA GPU it says so and
# runs a short form of the same steps on the CPU (the test suite does, so the script keeps working).
# PYTHON=python3 uses an interpreter that already has CUDA torch and this package's dependencies
# (a GPU machine's own); by default the project's .venv, set up first if it is missing.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ -z "${PYTHON:-}" ]; then
  [ -x "$repo/.venv/bin/python" ] || bash "$repo/scripts/setup_env.sh"
fi
source "$repo/scripts/ros_env.sh"
export PYTHONPATH="$repo${PYTHONPATH:+:$PYTHONPATH}"
exec "${PYTHON:-$venv/bin/python}" -m stereonet_ros.tools.gpu_check "$@"
