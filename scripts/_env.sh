# Sourced by the set-up scripts: a virtual environment in .venv with bevkit installed.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
# torch first: 2.13.0 is a CPU build where this machine keeps it on disk. Without it a plain
# `torch` requirement would pull a multi-GB CUDA build.
python -c "import torch" 2>/dev/null || python -m pip install -q "torch==2.13.0" \
  || echo "note: torch 2.13.0 not found locally; pip will pick a torch build itself" >&2
python -m pip install -q -e ".[test]"
