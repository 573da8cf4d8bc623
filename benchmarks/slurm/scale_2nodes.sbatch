#!/bin/bash
# Grasp-rollout scaling over TWO nodes: every process first measures its own node's GPUs
# (1, 2, 4), then both processes run the global 8-GPU mesh together (jax.distributed, set up by
# mjxgrip.parallel.initialize_distributed from the SLURM step: coordinator = first node,
# port 61440 + job id mod 4096, or JAX_COORDINATOR_PORT).
# One process per node sees all of that node's GPUs. Process 0 gathers every process's records
# (host, device, process_index) and the runner writes them to ONE file.
#
#   sbatch benchmarks/slurm/scale_2nodes.sbatch           # from the repository root
#
# The working tree must be on a file system both nodes see (results, and checkpoints of
# `mjxgrip run`, are written by process 0 and read by all).
#SBATCH --job-name=mjxgrip-scale-2n
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=16
#SBATCH --time=00:40:00
#SBATCH --output=slurm-%x-%j.out
set -euo pipefail
# source /path/to/venv/bin/activate
SIZE=${SIZE:-full}
srun python -m benchmarks.run -f '^grasp_scale$' --size "$SIZE" \
  ${OUT:+--out "$OUT"} "$@"  # default: ~/.cache/mjxgrip/bench/history.jsonl
