#!/usr/bin/env bash
# Multi-host pre-training on SLURM: one task per host, each task drives all GPUs of its host.
# With SLURM_NTASKS > 1, `bevbert-jax pretrain` calls jax.distributed.initialize(), which reads
# the coordinator, process count and process id from SLURM; the mesh then spans every GPU of
# every host and batch_size is the global batch. --workdir and the data must be on a shared
# filesystem; process 0 writes the logs, every process takes part in the checkpoints.
#
#   sbatch launch/slurm.sbatch configs/r2r_pretrain.py runs/r2r [--config.k=v ...]
#
#SBATCH --job-name=bevbert-pretrain
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=24:00:00
#SBATCH --output=%x-%j.out
set -euo pipefail
CONFIG="${1:?usage: sbatch launch/slurm.sbatch CONFIG WORKDIR [--config.k=v ...]}"
WORKDIR="${2:?usage: sbatch launch/slurm.sbatch CONFIG WORKDIR [--config.k=v ...]}"
shift 2
# activate the environment that has bevbert-jax installed, e.g.: source ~/bevbert/.venv/bin/activate
srun bevbert-jax pretrain --config "$CONFIG" --workdir "$WORKDIR" "$@"
