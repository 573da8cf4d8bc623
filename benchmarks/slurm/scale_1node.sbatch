#!/bin/bash
# Grasp-rollout scaling on ONE node: 1, 2, 4 (all) GPUs, same per-device batch, one job.
# One process sees every GPU of the node; bench_scale shards the designs over 1, 2, ... of them.
#
#   sbatch benchmarks/slurm/scale_1node.sbatch            # from the repository root
#   GPUS=2 sbatch --gpus-per-node=2 benchmarks/slurm/scale_1node.sbatch
#
# Results: benchmarks/results/grasp_scale_<job>.jsonl (one record per device count + a summary
# with speedup_vs_1 and meets_bar). Site-specific lines (partition, account, modules) are yours.
#SBATCH --job-name=mjxgrip-scale-1n
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=16
#SBATCH --time=00:30:00
#SBATCH --output=benchmarks/results/slurm-%x-%j.out
set -euo pipefail
mkdir -p benchmarks/results
# source /path/to/venv/bin/activate   # the environment with mjxgrip installed (pip install -e .)
SIZE=${SIZE:-full}
srun --ntasks=1 python -m benchmarks.run -f '^grasp_scale$' --size "$SIZE" \
  --out "benchmarks/results/grasp_scale_${SLURM_JOB_ID}.jsonl"
