#!/bin/bash
# PBS/Torque template: the same as slurm_ensemble.sh.
#PBS -N epm
#PBS -l select=2:ncpus=32:mpiprocs=32
#PBS -l walltime=24:00:00
set -euo pipefail
cd "$PBS_O_WORKDIR"
SCENE=${SCENE:-scenes/extremal_2d.toml}
OUT=${OUT:-results_$(basename "$SCENE" .toml).h5}
export NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-$PWD/.numba_cache}
RESTART=""
[ -e "$OUT.checkpoint" ] && RESTART="--restart"
mpiexec python -m epm_mpi run "$SCENE" -o "$OUT" --quiet --checkpoint-interval 600 $RESTART
