#!/bin/bash
# Grasp-rollout scaling on ONE node: 1, 2, 4 (all) GPUs, same per-device batch, one job.
# One process sees every GPU of the node; bench_scale shards the designs over 1, 2, ... of them.
#
#   sbatch benchmarks/slurm/scale_1node.sbatch            # from the repository root
#   GPUS=2 sbatch --gpus-per-node=2 benchmarks/slurm/scale_1node.sbatch
#
# Results: appended to ~/.cache/mjxgrip/bench/history.jsonl, or $OUT (one record per device
# count + a summary with speedup_vs_1 and meets_bar). Runner flags go after the script's name
# (e.g. --scale 8,128). Site-specific lines (partition, account, modules) are yours.
#SBATCH --job-name=mjxgrip-scale-1n
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=16
#SBATCH --time=00:30:00
#SBATCH --output=slurm-%x-%j.out
set -euo pipefail
# source /path/to/venv/bin/activate   # the environment with mjxgrip installed (pip install -e .)
SIZE=${SIZE:-full}
srun --ntasks=1 python -m benchmarks.run -f '^grasp_scale$' --size "$SIZE" \
  ${OUT:+--out "$OUT"} "$@"  # default: ~/.cache/mjxgrip/bench/history.jsonl
