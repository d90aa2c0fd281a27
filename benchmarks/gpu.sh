#!/usr/bin/env bash
# The prepared accelerator check (update speed, and several seeds against one): one script, ~8 minutes
# on one H100, on top of the machine's own CUDA build of JAX. The machine needs no network: if a wheelhouse
# built by benchmarks/gpu_wheelhouse.sh lies in $WHEELHOUSE (default wheelhouse/), the project and whatever
# the machine lacks are installed from it first (`--no-index --no-deps`; packages already there, JAX first of
# all, are kept).
#
#   bash benchmarks/gpu.sh [OUT_DIR]        # writes OUT_DIR/*.json and OUT_DIR/gpu.log
#   bash benchmarks/gpu.sh --install-only   # only the install from the wheelhouse and the import check
#
# 1. the paper update on HalfCheetah-v5 in both layouts (`flat`, the accelerator default, and
#    `blocked`, the CPU one), since the layout choice on a GPU has not been measured yet;
# 2. the same on Humanoid-v5 (the largest task) in the default layout;
# 3. five seeds in one vmapped update against one seed (goal: ratio <= 1.5);
# 4. whole training: steps per second and the share of wall time outside the update;
# 5. the matmul precisions: the update with TF32 and with bfloat16 products (the default, float32, is
#    item 1), and what bfloat16 does to QNE's weights and the log-probability (benchmarks/precision.py).
set -euo pipefail
INSTALL_ONLY=0
if [ "${1:-}" = "--install-only" ]; then INSTALL_ONLY=1; shift; fi
OUT=${1:-${OUT:-gpu_results}}
mkdir -p "$OUT"
cd "$(dirname "$0")/.."
WHEELHOUSE=${WHEELHOUSE:-wheelhouse}
if [ -d "$WHEELHOUSE" ]; then
  python - "$WHEELHOUSE" <<'PYEOF'
import importlib.metadata as md, pathlib, subprocess, sys
wheels, keep = [], []
for w in sorted(pathlib.Path(sys.argv[1]).glob("*.whl")):
    name = w.name.split("-")[0]
    try:
        if name != "maxentdp":
            keep.append(f"{name} {md.version(name)}")  # the machine's own (JAX and what it needs): kept
            continue
    except md.PackageNotFoundError:
        pass
    wheels.append(str(w))
print(f"installing {len(wheels)} wheels from {sys.argv[1]}; keeping the machine's {', '.join(keep) or 'none'}")
subprocess.check_call([sys.executable, "-m", "pip", "install", "--quiet", "--no-index", "--no-deps",
                       "--force-reinstall", *wheels])
PYEOF
  python -m pip check || echo "warning: pip check reports the conflicts above"
fi
python -c "import maxentdp, gymnasium, mujoco, jax; print('maxentdp', maxentdp.__version__, '| jax', jax.__version__, '| devices:', jax.devices())" | tee "$OUT/gpu.log"
if [ "$INSTALL_ONLY" = 1 ]; then exit 0; fi
run() { local name=$1; shift; echo "== $name: $*" | tee -a "$OUT/gpu.log"; "$@" 2>&1 | tee -a "$OUT/gpu.log" | tail -1 > "$OUT/$name.json"; }
run halfcheetah_flat    python benchmarks/update_step.py --preset paper --env HalfCheetah-v5 --layout flat --updates 50 --json
run halfcheetah_blocked python benchmarks/update_step.py --preset paper --env HalfCheetah-v5 --layout blocked --updates 50 --json
run humanoid            python benchmarks/update_step.py --preset paper --env Humanoid-v5 --updates 50 --json
run multi_seed          python benchmarks/multi_seed.py --env HalfCheetah-v5 --preset paper --seeds 5 --updates 20 --json
run train_speed         python benchmarks/train_speed.py --env HalfCheetah-v5 --preset paper --updates 300
run halfcheetah_tf32    python benchmarks/update_step.py --preset paper --env HalfCheetah-v5 --matmul-precision tensorfloat32 --updates 50 --json
run halfcheetah_bf16    python benchmarks/update_step.py --preset paper --env HalfCheetah-v5 --matmul-precision bfloat16 --updates 50 --json
run precision           python benchmarks/precision.py --env HalfCheetah-v5 --updates 20 --json
echo "done: $OUT" | tee -a "$OUT/gpu.log"
