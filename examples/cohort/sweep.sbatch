#!/bin/bash
#SBATCH --job-name=ibl-sweep
#SBATCH --cpus-per-task=2
#SBATCH --output=slurm-%A_%a.out
# Usage: sbatch --array=0-7 sweep.sbatch SPEC OUT  (eight shards of SPEC's cases into OUT)
set -euo pipefail
spec=${1:-spec.toml}
out=${2:-results}
exec "${IBL_GPU:-ibl-gpu}" sweep "$spec" --out "$out" --shard auto -q
