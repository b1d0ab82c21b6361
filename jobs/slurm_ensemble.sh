#!/bin/bash
# Slurm template: one scene, an ensemble over all tasks, checkpoints, resubmittable.
#SBATCH --job-name=epm
#SBATCH --ntasks=64
#SBATCH --time=24:00:00
#SBATCH --signal=B:USR1@300          # ask for a checkpoint 5 minutes before the time limit
#SBATCH --output=epm-%j.log
set -euo pipefail
SCENE=${SCENE:-scenes/extremal_2d.toml}
OUT=${OUT:-results_$(basename "$SCENE" .toml).h5}
# module load openmpi; source .venv/bin/activate    # the environment the README describes
export NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-$PWD/.numba_cache}
RESTART=""
[ -e "$OUT.checkpoint" ] && RESTART="--restart"
srun python -m epm_mpi run "$SCENE" -o "$OUT" --quiet --checkpoint-interval 600 $RESTART "$@"
