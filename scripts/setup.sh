#!/usr/bin/env bash
# Idempotent set-up on a fresh Debian/Ubuntu machine: system packages (python venv,
# lavapipe when no Vulkan GPU), a .venv with torch and cvm-bench (editable, with extras).
# A second run reinstalls nothing: the venv step is skipped while its stamp is newer
# than pyproject.toml.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${VENV:-.venv}
EXTRAS=${EXTRAS:-dev,ray,mplib}
STAMP="$VENV/.cvm-bench-installed"
PYTHON=${PYTHON:-python3}

need_root() {
  echo "setup: '$1' must be installed by root. Run:" >&2
  echo "  sudo $2" >&2
  exit 1
}

# 1. a Python >= 3.10 with venv
if ! command -v "$PYTHON" >/dev/null 2>&1 || ! "$PYTHON" -c 'import venv, ensurepip' >/dev/null 2>&1; then
  cmd="apt-get update && apt-get install -y python3 python3-venv python3-pip python3-dev"
  [ "$(id -u)" -eq 0 ] || need_root "python3-venv" "$cmd"
  DEBIAN_FRONTEND=noninteractive bash -c "$cmd" >/dev/null
fi
"$PYTHON" -c 'import sys; assert sys.version_info >= (3, 10), sys.version' \
  || { echo "setup: cvm-bench needs Python >= 3.10, found $("$PYTHON" --version)" >&2; exit 1; }

# 1b. a C compiler: the coverage maps' C kernels (cvm_bench/coverage/native.py) are compiled on first
# use; without one coverage still works, several times slower
if ! command -v "${CC:-cc}" >/dev/null 2>&1; then
  cmd="apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev"
  if [ "$(id -u)" -eq 0 ]; then
    DEBIAN_FRONTEND=noninteractive bash -c "$cmd" >/dev/null
  else
    echo "setup: warning: no C compiler (the coverage kernels fall back to numpy, several times slower). Run:" >&2
    echo "  sudo $cmd" >&2
  fi
fi

# 2. a CPU Vulkan driver new enough for SAPIEN (no-op with a usable one)
bash scripts/setup_vulkan.sh

# 2b. a headless browser for the HTML report's test (tests/suites/test_report.py): Debian's chromium
if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then
  cmd="apt-get update && apt-get install -y --no-install-recommends chromium"
  if [ "$(id -u)" -eq 0 ]; then
    DEBIAN_FRONTEND=noninteractive bash -c "$cmd" >/dev/null
  else  # only the report's browser test needs it: say how to get it, do not stop the set-up
    echo "setup: warning: chromium is missing (the HTML report's browser test needs it). Run:" >&2
    echo "  sudo $cmd" >&2
  fi
fi

# 3. the virtual environment
if [ -f "$STAMP" ] && [ "$STAMP" -nt pyproject.toml ] && [ "$VENV/bin/cvm-bench" -nt pyproject.toml ]; then
  exit 0
fi
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
PIP=("$VENV/bin/python" -m pip install -q --disable-pip-version-check)
"${PIP[@]}" --upgrade pip
# torch first, pinned to the version the tests are measured with (the build is the index's: PyPI's Linux wheel
# is the CUDA one, which runs on a CPU; a pip config pointing at the CPU wheels gives the small one)
"${PIP[@]}" torch==2.13.0
"${PIP[@]}" -e ".[${EXTRAS}]"
touch "$STAMP"
echo "setup: $VENV ready ($("$VENV/bin/python" -c 'import torch; print("torch", torch.__version__)'))"
