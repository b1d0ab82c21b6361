#!/bin/bash
# PBS Pro template: the same as slurm_ensemble.sh (select= resources; Torque would need nodes=:ppn=).
#
# PBS has no early-warning signal: at the walltime it sends SIGTERM to every process of the job (every
# rank checkpoints its unfinished realisation and the run exits with status 3), then SIGKILL after the
# server's kill_delay; the periodic checkpoints (--checkpoint-interval) bound what a SIGKILL loses.
# Resubmit the same script: it finds "$OUT.checkpoint" (the default checkpoint directory, see
# epm_mpi/restart.py: default_dir) and resumes with --restart.
#PBS -N epm
#PBS -V
#PBS -l select=2:ncpus=32:mpiprocs=32
#PBS -l walltime=24:00:00
set -euo pipefail
cd "$PBS_O_WORKDIR"
SCENE=${SCENE:-scenes/extremal_2d.toml}
OUT=${OUT:-results_$(basename "$SCENE" .toml).h5}
export NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-$PWD/.numba_cache}
RESTART=""
[ -e "$OUT.checkpoint/info.json" ] && RESTART="--restart"
mpiexec python -m epm_mpi run "$SCENE" -o "$OUT" --quiet --checkpoint-interval 600 $RESTART "$@"
