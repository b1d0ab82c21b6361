#!/bin/bash
# Slurm template: one scene, an ensemble over all tasks, checkpoints, resubmittable.
#
# Signals: `--signal=USR1@300` (no `B:`) sends SIGUSR1 to the job steps, i.e. to every srun-launched
# rank, 5 minutes before the time limit: each rank checkpoints its unfinished realisation and goes on.
# (`B:USR1@300` would signal only this batch shell, which does not forward it.) At the time limit
# Slurm sends SIGTERM to the steps: every rank checkpoints again and the run exits with status 3.
# Resubmit the same script: it finds "$OUT.checkpoint" (the default checkpoint directory, see
# epm_mpi/restart.py: default_dir) and resumes with --restart.
#
# `--kill-on-bad-exit=1`: if one rank dies (killed, out of memory, node failure), srun ends the
# other ranks at once instead of leaving them waiting for it until the time limit.
#SBATCH --job-name=epm
#SBATCH --ntasks=64
#SBATCH --time=24:00:00
#SBATCH --signal=USR1@300
#SBATCH --output=epm-%j.log
set -euo pipefail
SCENE=${SCENE:-scenes/extremal_2d.toml}
OUT=${OUT:-results_$(basename "$SCENE" .toml).h5}
# module load openmpi; source .venv/bin/activate    # the environment the README describes
export NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-$PWD/.numba_cache}
RESTART=""
[ -e "$OUT.checkpoint/info.json" ] && RESTART="--restart"
srun --kill-on-bad-exit=1 python -m epm_mpi run "$SCENE" -o "$OUT" --quiet --checkpoint-interval 600 $RESTART "$@"
