#!/usr/bin/env bash
# One-step set-up on a fresh Debian/Ubuntu machine: system packages + a virtualenv in .venv
# with the relief package (and its test tools with --dev). Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

DEV=0
for arg in "$@"; do
  case "$arg" in
    --dev) DEV=1 ;;
    *) echo "usage: deploy/install.sh [--dev]" >&2; exit 2 ;;
  esac
done

APT_PACKAGES=(python3 python3-venv python3-dev
              libegl1 libegl-mesa0 libgl1-mesa-dri libgl1   # OpenGL through EGL (Mesa llvmpipe)
              xvfb                                        # virtual display for window tests
              ffmpeg)                                     # DV (IEEE-1394) decode, video output
if command -v apt-get >/dev/null 2>&1; then
  SUDO=""
  if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
  missing=()
  for p in "${APT_PACKAGES[@]}"; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
  done
  if [ "${#missing[@]}" -gt 0 ]; then
    echo "installing system packages: ${missing[*]}"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
  fi
else
  echo "apt-get not found: install the equivalents of ${APT_PACKAGES[*]} yourself" >&2
fi

PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
# the build requirements of pyproject.toml live in the venv too, so the package can be
# rebuilt offline (pip install --no-build-isolation; tests/integration/test_install.py)
.venv/bin/python -m pip install -q --upgrade pip "setuptools>=68" wheel
if [ "$DEV" = 1 ]; then
  .venv/bin/python -m pip install -q -e ".[dev]"
else
  .venv/bin/python -m pip install -q -e .
fi
# compile the stereo core's numba kernels once (about 20 s on a fresh machine), so the
# first client, test or bench does not pay for it, and parallel client processes do not
# all compile at the same time
echo "compiling the stereo kernels (numba, cached on disk)"
# numba keys its cache on each source file, not on the compile options the kernels share
# (sgm_kernels.JIT_OPTIONS): an install over an older checkout compiles them afresh
find capture_client -path '*/__pycache__/*' \( -name '*.nbi' -o -name '*.nbc' \) -delete
.venv/bin/python -c "from capture_client.stereo.warm_up import warm_up; warm_up()"
echo "relief installed in $(pwd)/.venv (activate with: source .venv/bin/activate)"
