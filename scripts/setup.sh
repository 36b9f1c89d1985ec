#!/usr/bin/env bash
# Creates .venv with torch 2.13.0 installed before anything else (a plain `torch` requirement
# would pull a multi-GB CUDA build), then the package in editable mode with its dev tools.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[dev,real]"
