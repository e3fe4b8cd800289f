#!/usr/bin/env bash
# One host, all of its local devices (1 CPU, 1 GPU, 8 GPUs, or a single TPU VM): the mesh spans
# every device jax sees; nothing to initialise.
#
#   launch/local.sh --config configs/synthetic.py --workdir runs/synthetic
#   launch/local.sh --config configs/r2r_pretrain.py --workdir runs/r2r --config.batch_size=64
#
# Rerunning with the same --workdir resumes (a larger --config.schedule.total_steps continues).
set -euo pipefail
exec bevbert-jax pretrain "$@"
