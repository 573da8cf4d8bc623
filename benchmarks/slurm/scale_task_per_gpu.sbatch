#!/bin/bash
# The same 2-node measurement with ONE PROCESS PER GPU (8 processes): each process measures its
# single GPU, then all 8 run the global mesh. mjxgrip.parallel gives each process the GPU of its
# SLURM_LOCALID when the node shows all its GPUs to every task, or keeps the one GPU srun bound
# to it (--gpus-per-task=1). Compare its "8g" speed-up with scale_2nodes.sbatch's.
#SBATCH --job-name=mjxgrip-scale-tpg
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=4
#SBATCH --time=00:40:00
#SBATCH --output=slurm-%x-%j.out
set -euo pipefail
# source /path/to/venv/bin/activate
SIZE=${SIZE:-full}
srun python -m benchmarks.run -f '^grasp_scale$' --size "$SIZE" \
  ${OUT:+--out "$OUT"} "$@"  # default: ~/.cache/mjxgrip/bench/history.jsonl
