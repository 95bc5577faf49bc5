#!/usr/bin/env bash
# Set up a virtual environment in .venv with the project and its test extras.
#
# The project asks for torch>=2.2. On a machine without an NVIDIA GPU we first install the
# CPU build (pinned by TORCH_CPU_SPEC, default the 2.13.0 wheel these machines keep on
# disk), so that the range is already satisfied and pip never pulls a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
PIP=(.venv/bin/python -m pip install --quiet --disable-pip-version-check)
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    "${PIP[@]}" "torch>=2.2"
  else
    "${PIP[@]}" "${TORCH_CPU_SPEC:-torch==2.13.0}"
  fi
fi
# EXTRAS adds optional extras to the test ones (CI: EXTRAS=gym,pettingzoo,plot,ray,sb3).
# The torch build installed above is held as a constraint, so no extra (stable-baselines3,
# say) can replace it with another build: pip fails instead of downloading one.
CONSTRAINTS=$(mktemp)
trap 'rm -f "$CONSTRAINTS"' EXIT
.venv/bin/python -c "import torch; print('torch==' + torch.__version__)" > "$CONSTRAINTS"
"${PIP[@]}" -c "$CONSTRAINTS" -e ".[test${EXTRAS:+,$EXTRAS}]"
echo "set up: $(.venv/bin/python -c 'import numba, torch, zmq; print("torch", torch.__version__, "pyzmq", zmq.__version__, "numba", numba.__version__)')"
