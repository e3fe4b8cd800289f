#!/usr/bin/env bash
# A Cloud TPU pod slice (e.g. v4-32: 4 hosts): run the same command on every worker at once.
# The TPU runtime connects the workers by itself (no jax.distributed variables needed); the
# mesh spans every chip of the slice and batch_size is the global batch. Put --workdir and the
# data where every worker reads the same files (a shared mount such as a Filestore or
# gcsfuse path); worker 0 writes the logs.
#
#   TPU=my-v4-32 ZONE=us-central2-b launch/tpu_pod.sh \
#       --config configs/r2r_pretrain.py --workdir /mnt/shared/runs/r2r
#
# Install first on every worker, e.g.:
#   gcloud compute tpus tpu-vm ssh "$TPU" --zone "$ZONE" --worker=all \
#       --command 'pip install "jax[tpu]" ./bevbert-jax'
set -euo pipefail
TPU="${TPU:?set TPU to the TPU VM name}"
ZONE="${ZONE:?set ZONE to its zone}"
ARGS=$(printf ' %q' "$@")
gcloud compute tpus tpu-vm ssh "$TPU" --zone "$ZONE" --worker=all \
    --command "bevbert-jax pretrain${ARGS}"
