#!/usr/bin/env bash
# Sets up a virtual environment (torch 2.13.0 first, then the package) and runs the main job:
# a small simulated dataset, a short training and a report, all under ./out/demo.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/softnerf demo --out out/demo "$@"
