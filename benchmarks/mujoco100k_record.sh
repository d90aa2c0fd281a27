#!/usr/bin/env bash
# Record the mujoco-100k study's finished trials in the repository, so that a lost machine loses
# only its unfinished trial:
#   - each trial under RUNS_DIR/mujoco-100k/ (and RUNS_DIR/mujoco-100k-causes/, when there) evaluated at its step
#     budget has its small files (config.json, trial.json, metrics.csv, wall.csv; no checkpoints) copied to
#     benchmarks/data/mujoco-100k-runs/ENV/VARIANT/seedN/;
#   - `maxentdp report` reads those with the committed record (benchmarks/data/mujoco-100k.csv) and rewrites
#     the record, its figure and the standing summary (benchmarks/data/mujoco-100k-summary.md: the report's
#     tables) from the result; the whole report is left in OUT.
#
#   bash benchmarks/mujoco100k_record.sh RUNS_DIR [OUT]        # OUT defaults to report-100k/
#   STUDY=mujoco-100k-exact bash benchmarks/mujoco100k_record.sh RUNS_DIR report-exact/
#
# STUDY (default mujoco-100k) names the experiment: its trials are RUNS_DIR/STUDY/ (mujoco-100k also takes
# RUNS_DIR/mujoco-100k-causes/), its files benchmarks/data/STUDY.csv, STUDY-runs/, STUDY-fig1.png and
# STUDY-summary.md, and its page docs/results/STUDY.md.
#
# Run it from the repository root. It only adds: a finished trial's files replace an older copy of the same
# trial, and a trial in the record but not in RUNS_DIR keeps its rows (the report counts each task/variant/seed
# once, from the copy evaluated furthest). Trials are found from their run directories' trial.json, not from
# sweep.json, which holds only the last sweep command's trials (one stage of benchmarks/mujoco100k.sh).
set -euo pipefail
RUNS="${1:?usage: bash benchmarks/mujoco100k_record.sh RUNS_DIR [OUT]}"
OUT="${2:-report-100k}"
STUDY="${STUDY:-mujoco-100k}"
ARCHIVE="benchmarks/data/$STUDY-runs"
RECORD="benchmarks/data/$STUDY.csv"
FIGURE="benchmarks/data/$STUDY-fig1.png"
SUMMARY="benchmarks/data/$STUDY-summary.md"
if [ "$STUDY" = mujoco-100k ]; then TRIALS="mujoco-100k mujoco-100k-causes"; else TRIALS="$STUDY"; fi
if [ ! -d "$RUNS/$STUDY" ]; then
  echo "error: $RUNS/$STUDY not found: RUNS_DIR is the --runs-dir the study's sweep was run with." >&2
  exit 2
fi
if [ ! -f "$RECORD" ]; then
  echo "error: $RECORD not found: run this from the repository root, with STUDY naming a study that has a record." >&2
  exit 2
fi
python - "$RUNS" "$ARCHIVE" $TRIALS <<'PYEOF'
import json, shutil, sys
from pathlib import Path

from maxentdp import rundir
from maxentdp.metric_names import EVAL_COLUMNS

runs, archive = Path(sys.argv[1]), Path(sys.argv[2])
trial_files = (f for study in sys.argv[3:] for f in runs.glob(f"{study}/*/*/seed*/trial.json"))
for trial_file in sorted(trial_files):
    src, trial = trial_file.parent, json.loads(trial_file.read_text())
    steps, returns = rundir.read_metrics(src).get(EVAL_COLUMNS[0], ([], []))
    if not len(steps) or int(steps[-1]) < trial["steps"]:
        continue  # unfinished: its checkpoints are on this machine only
    dst = archive / src.parent.parent.name / trial["variant"] / f"seed{trial['seed']}"
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("config.json", "trial.json", "metrics.csv", "wall.csv"):
        shutil.copy2(src / name, dst / name)
    print(f"archived {src.relative_to(runs)} (final evaluation {float(returns[-1]):.1f}) in {dst}")
PYEOF
mkdir -p "$ARCHIVE"
maxentdp report "$ARCHIVE" --evaluations "$RECORD" --out "$OUT" \
  --threshold Hopper-v5=1000 --threshold HalfCheetah-v5=3000
cp "$OUT/evaluations.csv" "$RECORD"
cp "$OUT/fig1_learning_curves.png" "$FIGURE"
# The study's standing summary, rewritten whole each time (the dated sections of RESULTS.md keep each day's reading).
N_EVALS=$(($(wc -l < "$RECORD") - 1))
{
  echo "# $STUDY: where the study stands"
  echo
  echo "Written by \`bash benchmarks/mujoco100k_record.sh\` on $(date -u '+%F %H:%M') UTC from the record"
  echo "(\`$STUDY.csv\`, $N_EVALS evaluations) and the archived run files (\`$STUDY-runs/\`):"
  echo "\`maxentdp report\`'s tables, unedited. What they mean, the causes of the missed targets and the time to"
  echo "return with per-step times measured alone: [docs/results/$STUDY.md](../../docs/results/$STUDY.md)."
  echo
  cat "$OUT/table1.md"
  echo
  cat "$OUT/steps_to_return.md"
  echo
  echo "![learning curves]($STUDY-fig1.png)"
} > "$SUMMARY"
echo "record: $N_EVALS evaluations in $RECORD; figure $FIGURE;" \
  "summary $SUMMARY; report in $OUT/"
