#!/usr/bin/env bash
# Data parallelism on a laptop: XLA splits the CPU into N fake devices, and the same
# `bevbert-jax pretrain` shards each global batch over them (batch_size must divide by N).
# Slower than one device on a small CPU; it is for trying out the multi-device path.
#
#   DEVICES=8 launch/multi_device_cpu.sh --config configs/synthetic.py --workdir runs/dp8
set -euo pipefail
DEVICES="${DEVICES:-8}"
export JAX_PLATFORMS=cpu
export XLA_FLAGS="${XLA_FLAGS:-} --xla_force_host_platform_device_count=${DEVICES}"
exec bevbert-jax pretrain "$@"
