#!/usr/bin/env bash
# Record the mujoco-100k study's finished trials in the repository (issue 12), so that a lost machine loses
# only its unfinished trial:
#   - each trial that RUNS_DIR/mujoco-100k/sweep.json marks "done" has its small files (config.json, trial.json,
#     metrics.csv, wall.csv; no checkpoints) copied to benchmarks/data/mujoco-100k-runs/ENV/VARIANT/seedN/;
#   - `maxentdp report` reads those with the committed record (benchmarks/data/mujoco-100k.csv) and rewrites
#     the record and its figure from the result; the report's tables are left in OUT for RESULTS.md.
#
#   bash benchmarks/mujoco100k_record.sh RUNS_DIR [OUT]        # OUT defaults to report-100k/
#
# Run it from the repository root. It only adds: a finished trial's files replace an older copy of the same
# trial, and a trial in the record but not in RUNS_DIR keeps its rows (the report counts each task/variant/seed
# once, from the copy evaluated furthest).
set -euo pipefail
RUNS="${1:?usage: bash benchmarks/mujoco100k_record.sh RUNS_DIR [OUT]}"
OUT="${2:-report-100k}"
STUDY="$RUNS/mujoco-100k"
ARCHIVE=benchmarks/data/mujoco-100k-runs
RECORD=benchmarks/data/mujoco-100k.csv
if [ ! -f "$STUDY/sweep.json" ]; then
  echo "error: $STUDY/sweep.json not found: RUNS_DIR is the --runs-dir the study's sweep was run with." >&2
  exit 2
fi
python - "$STUDY/sweep.json" "$ARCHIVE" <<'EOF'
import json, shutil, sys
from pathlib import Path

status, archive = json.loads(Path(sys.argv[1]).read_text()), Path(sys.argv[2])
for key, rec in status["trials"].items():
    if rec["status"] != "done":  # "done (recorded)" and "done (skipped)" have nothing new to copy
        continue
    src, dst = Path(rec["run_dir"]), archive / key
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("config.json", "trial.json", "metrics.csv", "wall.csv"):
        shutil.copy2(src / name, dst / name)
    print(f"archived {key} (final evaluation {rec['final_eval']:.1f}) in {dst}")
EOF
maxentdp report "$ARCHIVE" --evaluations "$RECORD" --out "$OUT" \
  --threshold Hopper-v5=1000 --threshold HalfCheetah-v5=3000
cp "$OUT/evaluations.csv" "$RECORD"
cp "$OUT/fig1_learning_curves.png" benchmarks/data/mujoco-100k-fig1.png
echo "record: $(($(wc -l < "$RECORD") - 1)) evaluations in $RECORD; figure benchmarks/data/mujoco-100k-fig1.png; report in $OUT/"
