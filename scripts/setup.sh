#!/usr/bin/env bash
# Creates .venv: torch 2.13.0 first (a plain `torch` requirement would pull whatever build PyPI has),
# then the package in editable mode, building the fused CPU kernel meanwhile (into the venv).
#
#   bash scripts/setup.sh [--cpu | --cuda] [--dev]
#
#   --cpu   torch's CPU build: a local wheel where pip's find-links hold one (offline), else PyTorch's CPU
#           index (download.pytorch.org/whl/cpu). The default where no NVIDIA GPU is seen.
#   --cuda  torch's CUDA build from PyPI (several GB). The default where `nvidia-smi -L` lists a GPU.
#   --dev   also what the tests need: the dev, real-data and viewer extras, and, for the viewer's browser
#           test, Debian's chromium (installed with apt-get when missing and running as root, said first;
#           elsewhere that test skips, saying why). The quick start does not need them.
set -euo pipefail
cd "$(dirname "$0")/.."
build=auto dev=0
for arg in "$@"; do
    case "$arg" in
        --cpu) build=cpu ;;
        --cuda) build=cuda ;;
        --dev) dev=1 ;;
        -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
        *) echo "setup.sh: unknown option $arg (expected --cpu, --cuda, --dev)" >&2; exit 2 ;;
    esac
done
if [ "$build" = auto ]; then
    if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then build=cuda; else build=cpu; fi
fi
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
pip=(.venv/bin/python -m pip install -q)
"${pip[@]}" --upgrade pip
if ! .venv/bin/python -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '2.13.0')" 2>/dev/null; then
    echo "setup: installing torch 2.13.0 ($build build)"
    if [ "$build" = cpu ]; then
        "${pip[@]}" --no-deps --no-index "torch==2.13.0" 2>/dev/null \
            || "${pip[@]}" --no-deps "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu
    fi
    "${pip[@]}" "torch==2.13.0"  # the CUDA build, or the CPU build's own dependencies
fi
.venv/bin/python -c "import torch; print('setup: torch', torch.__version__, 'CUDA', torch.version.cuda)"
"${pip[@]}" -e .
# the fused CPU kernel (softnerf.model.hash_kernel; 30-60 s, once) builds while pip fetches the extras; a
# build killed half-way (an install that fails stops it) leaves nothing that blocks the next one
.venv/bin/python -c "from softnerf.model.hash_kernel import available; raise SystemExit(not available())" &
kernel=$!
trap 'kill "$kernel" 2>/dev/null || true' EXIT
if [ "$dev" = 1 ]; then "${pip[@]}" -e ".[dev,real,viewer]"; fi
wait "$kernel" || echo "setup: the fused CPU kernel did not build; training will use the pure-PyTorch grid"
trap - EXIT
if [ "$dev" = 1 ] && ! command -v chromium >/dev/null 2>&1; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
        echo "setup: installing Debian's chromium with apt-get, for the viewer's browser test"
        export DEBIAN_FRONTEND=noninteractive
        apt-get install -y -q chromium >/dev/null 2>&1 \
            || { apt-get update -q >/dev/null && apt-get install -y -q chromium >/dev/null; } \
            || echo "setup: could not install chromium; the viewer's browser test will be skipped"
    else
        echo "setup: chromium not found (needs root for apt-get); the viewer's browser test will be skipped"
    fi
fi
