#!/usr/bin/env bash
# Creates .venv with torch 2.13.0 installed before anything else (a plain `torch` requirement
# would pull a multi-GB CUDA build), then the package in editable mode with its dev tools, the real-data
# extra and the viewer (viser), building the fused CPU kernel meanwhile. The viewer's browser test
# needs Chromium: Debian's package, installed here when missing and running as root (elsewhere that
# test skips, saying why). playwright drives it through /usr/bin/chromium; it downloads no browser.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e .
# the fused CPU kernel (softnerf.model.hash_kernel; 30-60 s, cached) builds while pip fetches the extras
.venv/bin/python -c "from softnerf.model.hash_kernel import available; raise SystemExit(not available())" &
kernel=$!
trap 'kill "$kernel" 2>/dev/null || true' EXIT  # an install that fails stops the build too
.venv/bin/python -m pip install -q -e ".[dev,real,viewer]"
wait "$kernel" || echo "setup: the fused CPU kernel did not build; training will use the pure-PyTorch grid"
trap - EXIT
if ! command -v chromium >/dev/null 2>&1; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
        echo "setup: installing Debian's chromium for the viewer's browser test"
        export DEBIAN_FRONTEND=noninteractive
        apt-get install -y -q chromium >/dev/null 2>&1 \
            || { apt-get update -q >/dev/null && apt-get install -y -q chromium >/dev/null; } \
            || echo "setup: could not install chromium; the viewer's browser test will be skipped"
    else
        echo "setup: chromium not found (needs root for apt-get); the viewer's browser test will be skipped"
    fi
fi
