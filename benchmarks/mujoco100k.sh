#!/usr/bin/env bash
# The mujoco-100k study in the order that gives a useful picture soonest, one trial at a
# time (two JAX processes on 2 cores only slow each other), then its cause runs (mujoco-100k-causes).
# Rerun it to resume: finished trials are skipped, interrupted ones resume from their newest checkpoint.
#
#   bash benchmarks/mujoco100k.sh [RUNS_DIR [SWEEP OPTIONS...]]        # default runs/
#   maxentdp report RUNS_DIR/mujoco-100k --out report-100k/ --threshold Hopper-v5=1000 --threshold HalfCheetah-v5=3000
#
# Options after RUNS_DIR go to every stage's sweep. To carry the study on from a machine whose run
# directories are gone, skip what the committed record already holds, and report both together:
#   bash benchmarks/mujoco100k.sh RUNS_DIR --skip-recorded benchmarks/data/mujoco-100k.csv
#   maxentdp report RUNS_DIR/mujoco-100k --evaluations benchmarks/data/mujoco-100k.csv --out report-100k/ ...
# After each finished trial, record it in the repository (its small files, the CSV and the figure), so that a
# lost machine loses only the unfinished trial:
#   bash benchmarks/mujoco100k_record.sh RUNS_DIR
set -uo pipefail
RUNS="${1:-runs}"
shift || true
EXTRA=("$@")
# A stage whose trials failed (exit 1, reported in its summary) does not hold up the next one; a stop
# (130) or a configuration error (2) ends the script.
stage() {
  local experiment="$1"
  shift
  echo "== $(date '+%F %T') stage: $experiment $*" >&2
  maxentdp sweep "$experiment" --runs-dir "$RUNS" --order seed "$@" "${EXTRA[@]}"
  rc=$?
  if [ "$rc" -ne 0 ] && [ "$rc" -ne 1 ]; then exit "$rc"; fi
}
stage mujoco-100k --seeds 0,1 --only '*/vanilla' --only '*/sac'  # required: lite and SAC, seeds 0, 1
stage mujoco-100k --seeds 0 --only '*/auto-alpha'                # then auto-alpha, seed 0
stage mujoco-100k --seeds 2 --only '*/vanilla' --only '*/sac'    # then seed 2 of lite and SAC
stage mujoco-100k                                                # then the rest (auto-alpha seeds 1, 2)
stage mujoco-100k-causes --seeds 0                               # then the cause runs (K = 128): seed 0,
stage mujoco-100k-causes --only 'HalfCheetah-v5/*'               # HalfCheetah's seeds 1, 2,
stage mujoco-100k-causes                                         # and Walker2d's
