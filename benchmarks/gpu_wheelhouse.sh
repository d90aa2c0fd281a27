#!/usr/bin/env bash
# Builds the wheelhouse that benchmarks/gpu.sh installs the project from on a GPU machine without network:
# the project's wheel and every wheel it needs besides JAX, for that machine's Python on manylinux x86_64.
#
#   bash benchmarks/gpu_wheelhouse.sh [DIR] [PYTHON_VERSION]     # defaults: wheelhouse/ and 3.12
#
# Run it on a machine with an index (any OS or Python: the wheels are chosen for the target), then carry DIR
# to the GPU machine beside the checkout. jax and jaxlib are left out on purpose: the GPU machine's own CUDA
# build of JAX stays; gpu.sh installs only the wheels of packages the machine does not have yet.
set -euo pipefail
DIR=${1:-wheelhouse}
PY=${2:-3.12}
cd "$(dirname "$0")/.."
mkdir -p "$DIR"
python -m pip wheel --quiet --no-deps --wheel-dir "$DIR" .
# The runtime dependencies (pyproject.toml's, less those that apply only to older Pythons), resolved with
# everything they need, as binary wheels for the target interpreter.
python - "$DIR/requirements.txt" <<'PYEOF'
import sys, tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]
open(sys.argv[1], "w").write("\n".join(d for d in deps if "python_version" not in d) + "\n")
PYEOF
python -m pip download --quiet --only-binary=:all: --implementation cp --python-version "$PY" \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  --platform manylinux1_x86_64 --platform any --dest "$DIR" -r "$DIR/requirements.txt"
rm -f "$DIR"/jax-*.whl "$DIR"/jaxlib-*.whl "$DIR"/jax_cuda*.whl "$DIR"/nvidia_*.whl
echo "wheelhouse $DIR for CPython $PY: $(ls "$DIR"/*.whl | wc -l) wheels, $(du -sh "$DIR" | cut -f1)"
